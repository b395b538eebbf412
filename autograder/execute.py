"""Run one notebook in a sandboxed kernel with a per-notebook time bound and an output cap."""
from __future__ import annotations

import json
import os
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import nbformat
from labkit.checks import RECORD_MIME
from jupyter_client import AsyncKernelManager
from jupyter_client.kernelspec import KernelSpecManager
from nbclient import NotebookClient
from nbclient.exceptions import CellTimeoutError, DeadKernelError

from autograder.sandbox import Sandbox, kernel_spec_dir, wrap_launch


@dataclass
class Execution:
    notebook: nbformat.NotebookNode   # executed in place: outputs of every cell that ran
    state: str                        # ok | interrupted (a cell over its bound) | timeout | died | output
    reason: str
    seconds: float
    audit: list[str]                  # what the sandbox refused (its own channel)
    records: list = None              # [(cell index, record payload)] as they arrived
    cleared: list = None              # indexes of cells whose outputs the kernel cleared


class CappedClient(NotebookClient):
    """nbclient that stops keeping outputs past ``cap_bytes`` and notes that it did."""

    cap_bytes = 20 * 2**20
    kept_bytes = 0
    overflow = False

    def reset_capture(self) -> None:
        # Records are copied here the moment they arrive, in the grader's process: a later
        # clear_output, display hook or rewrite inside the kernel cannot remove one.
        self.captured, self.cleared, self.interrupted = [], [], []

    def output(self, outs, msg, display_id, cell_index):
        data = msg.get("content", {}).get("data")
        if isinstance(data, dict) and RECORD_MIME in data:
            self.captured.append((cell_index, data[RECORD_MIME]))
        size = len(json.dumps(msg.get("content", {}), default=str))
        if self.kept_bytes + size > self.cap_bytes:
            if not self.overflow:
                self.overflow = True
                _kill(self.km)      # stop the flood now rather than at the time bound
            return None
        self.kept_bytes += size
        return super().output(outs, msg, display_id, cell_index)

    def clear_output(self, outs, msg, cell_index):
        self.cleared.append(cell_index)
        return super().clear_output(outs, msg, cell_index)

    async def _async_handle_timeout(self, timeout, cell=None):
        """A cell past its bound: interrupt it (KeyboardInterrupt in the kernel) and go on with
        the next cell, so that a slow or endless TODO costs its own cells only. A kernel that
        ignores the interrupt is stopped by the notebook's own bound (the watchdog)."""
        self.interrupted.append(cell)
        await self.km.interrupt_kernel()
        return {"content": {"status": "error", "ename": "CellTimeout", "evalue": f"over {timeout} s",
                            "traceback": []}}


def _kill(km: AsyncKernelManager) -> None:
    """Kill the kernel (the bwrap sandbox, with everything in it) right now."""
    process = getattr(getattr(km, "provisioner", None), "process", None)
    if process is not None and process.poll() is None:
        kill_tree(process.pid)


def alive(kernel: "Kernel") -> bool:
    """Whether the kernel's process (the sandbox) still runs."""
    process = getattr(getattr(kernel.km, "provisioner", None), "process", None)
    return process is not None and process.poll() is None


def _children() -> dict[int, list[int]]:
    """Every process's children, from /proc (Linux; {} elsewhere)."""
    kids: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
        except OSError:
            continue
        ppid = int(text[text.rindex(")") + 2:].split()[1])      # the name may hold spaces and ")"
        kids.setdefault(ppid, []).append(int(stat.parent.name))
    return kids


def _started(pid: int) -> int | None:
    """The start time of ``pid`` (clock ticks since boot), None if it is gone: with the pid it
    names one process, never a later one that reuses the pid."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2:].split()
    return None if fields[0] == "Z" else int(fields[19])


def _tree(pid: int) -> list[tuple[int, int]]:
    """[(pid, start time)] of ``pid`` and every process below it."""
    kids, tree = _children(), [pid]
    for p in tree:
        tree += kids.get(p, [])
    return [(p, t) for p in tree if (t := _started(p)) is not None]


def kill_tree(pid: int) -> None:
    """SIGKILL ``pid``, its process group and every process below it.

    Killing the outer bwrap alone is not enough: the sandbox's init (the inner bwrap) runs in
    a session of its own and dies with its parent only through PR_SET_PDEATHSIG, which a kill
    during its set-up can miss; it then lives on under pid 1 with an idle kernel. So the tree
    is frozen first (a stopped process cannot fork), read from /proc, and killed whole."""
    frozen: set[int] = set()
    todo = {pid}
    for _ in range(4):                 # a fork in flight at one stop shows up in the next round
        for p in todo:
            try:
                os.kill(p, signal.SIGSTOP)
                frozen.add(p)
            except OSError:
                pass
        kids = _children()
        todo = {c for p in frozen for c in kids.get(p, ())} - frozen
        if not todo:
            break
    for p in frozen:
        try:
            os.kill(p, signal.SIGKILL)
        except OSError:
            pass
    try:
        os.killpg(pid, signal.SIGKILL)
    except OSError:
        pass


# Heavy modules a fresh kernel may import before the student's notebook arrives, when the
# lab's reference imports them (a pure import: no figure, no RNG draw, nothing the student's
# code can tell apart from importing it itself). labkit itself is never pre-imported.
WARM_MODULES = ("numpy", "matplotlib", "matplotlib.pyplot", "ipywidgets", "torch")


@dataclass
class Kernel:
    """A started kernel in its sandbox, waiting for the one notebook it will run."""
    sandbox: Sandbox
    km: AsyncKernelManager
    kc: object = None                 # the started, ready client; None if the start failed
    error: str = ""                   # why it failed to start
    tree: list = field(default_factory=list)   # [(pid, start time)] of the sandbox once ready


async def start_kernel(sandbox: Sandbox, mpl_cache: Path | None = None, warm: tuple = ()) -> Kernel:
    """Start a kernel inside ``sandbox``, wait until it answers, import ``warm`` modules."""
    spec = sandbox.prepare(mpl_cache)
    if sandbox.sandboxed:
        spec["argv"] = wrap_launch(spec["argv"], sandbox.scratch / "seccomp.bpf")
    specs = kernel_spec_dir(spec, sandbox.scratch / "kernelspec")
    km = AsyncKernelManager(kernel_name="orl-sandbox", kernel_spec_manager=KernelSpecManager(kernel_dirs=[str(specs)]))
    km.transport = "ipc"                       # unix sockets: works across --unshare-net
    km.ip = str(sandbox.scratch / "ipc" / "k")
    km.connection_file = str(sandbox.scratch / "connection.json")   # the kernel gets its own copy
    kernel = Kernel(sandbox, km)
    try:
        await km.start_kernel(env=spec["env"], cwd=str(sandbox.scratch))
        kc = km.client()
        kc.start_channels()
        await kc.wait_for_ready(timeout=60)
        kc.allow_stdin = False
        modules = [m for m in warm if m in WARM_MODULES]
        if modules:
            code = "\n".join(f"try:\n    import {m}\nexcept Exception:\n    pass" for m in modules)
            msg_id = kc.execute(code, silent=True, store_history=False)
            while (await kc.get_shell_msg(timeout=60))["parent_header"].get("msg_id") != msg_id:
                pass
        kernel.kc = kc
        kernel.tree = _tree(km.provisioner.process.pid)
    except Exception as err:
        kernel.error = f"the kernel failed to start: {type(err).__name__}: {err}"[:300]
    return kernel


def close_kernel(kernel: Kernel) -> None:
    """Kill the kernel and stop its client; its sandbox folder is the caller's to remove."""
    _kill(kernel.km)
    for pid, started in kernel.tree:       # in case the sandbox's init outlived its bwrap
        if _started(pid) == started:
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass
    if kernel.kc is not None:
        try:
            kernel.kc.stop_channels()
        except Exception:
            pass
    if kernel.sandbox.audit:
        kernel.sandbox.audit.close(wait=0)


async def run_in_kernel(nb: nbformat.NotebookNode, kernel: Kernel) -> Execution:
    """Execute ``nb`` (modified in place) in ``kernel``, which serves this notebook only."""
    sandbox = kernel.sandbox
    limits = sandbox.limits
    # iopub_timeout: nbclient's default (4 s) drops a cell's outputs, records included, when a
    # loaded machine delivers them late after the cell's reply; the watchdog bounds the wait.
    cell_bound = max(1, int(min(limits.cell_timeout, limits.timeout)))
    client = CappedClient(nb, km=kernel.km, timeout=cell_bound, allow_errors=True,
                          iopub_timeout=int(limits.timeout) + 1, startup_timeout=60, store_widget_state=False, record_timing=False,
                          resources={"metadata": {"path": str(sandbox.scratch)}})
    client.kc = kernel.kc
    client.cap_bytes = int(limits.output_mb * 2**20)
    client.reset_capture()
    timed_out = threading.Event()

    def watchdog():
        timed_out.set()
        _kill(kernel.km)

    start = time.perf_counter()
    state, reason = "ok", ""
    timer = threading.Timer(limits.timeout, watchdog)
    timer.daemon = True
    client.reset_execution_trackers()
    try:
        if kernel.kc is None:
            raise RuntimeError(kernel.error)
        timer.start()
        for index, cell in enumerate(nb.cells):
            if client.overflow:
                break
            # test cells stay out of the kernel's input history (In, _ih)
            await client.async_execute_cell(cell, index, store_history=not _is_test(cell))
            if client.interrupted and client.interrupted[-1] is cell:
                cell.outputs.append(nbformat.v4.new_output("stream", name="stderr", text=(
                    f"[course grader] this cell ran longer than {cell_bound} s and was stopped; "
                    "the notebook went on with the next cell\n")))
    except CellTimeoutError:
        state, reason = "timeout", f"the notebook ran longer than {limits.timeout:g} s"
    except DeadKernelError:
        if client.overflow:
            state, reason = "output", f"the notebook printed more than {limits.output_mb:g} MB of output"
        elif timed_out.is_set():
            state, reason = "timeout", f"the notebook ran longer than {limits.timeout:g} s"
        else:
            state, reason = "died", ("the kernel died (os._exit, a crash, or the memory cap of "
                                     f"{limits.memory_mb} MB)")
    except Exception as err:  # kernel failed to start, a broken message: the worker goes on
        state, reason = ("timeout", f"the notebook ran longer than {limits.timeout:g} s") \
            if timed_out.is_set() else ("died", (kernel.error or f"the kernel failed: {type(err).__name__}: {err}")[:300])
    finally:
        timer.cancel()
        _kill(kernel.km)
    if state == "ok" and client.overflow:
        state, reason = "output", f"the notebook printed more than {limits.output_mb:g} MB of output"
    audit = sandbox.audit.close() if sandbox.audit else []
    if sandbox.audit and not sandbox.audit.connected and state == "ok":
        audit.append("the kernel's audit channel never connected (boot module bypassed)")
    if state == "ok" and client.interrupted:
        state = "interrupted"
        reason = "; ".join(f"{_cell_name(c, nb)} ran longer than {cell_bound} s and was stopped"
                           for c in client.interrupted[:5])
    return Execution(nb, state, reason, time.perf_counter() - start, audit[:50],
                     records=client.captured, cleared=sorted(set(client.cleared)))


def _cell_name(cell, nb) -> str:
    gid = (cell.get("metadata", {}).get("nbgrader", {}) or {}).get("grade_id")
    return gid or f"cell {nb.cells.index(cell) + 1}"


def _is_test(cell) -> bool:
    meta = cell.get("metadata", {})
    nbg = meta.get("nbgrader", {}) or {}
    return bool((nbg.get("grade") and not nbg.get("solution")) or "orl" in meta)
