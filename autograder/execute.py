"""Run one notebook in a sandboxed kernel with a per-notebook time bound and an output cap."""
from __future__ import annotations

import json
import os
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import nbformat
from jupyter_client import AsyncKernelManager
from jupyter_client.kernelspec import KernelSpecManager
from nbclient import NotebookClient
from nbclient.exceptions import CellTimeoutError, DeadKernelError

from autograder.sandbox import Sandbox, kernel_spec_dir


@dataclass
class Execution:
    notebook: nbformat.NotebookNode   # executed in place: outputs of every cell that ran
    state: str                        # ok | timeout | died | output
    reason: str
    seconds: float
    audit: list[str]                  # what the sandbox refused


class CappedClient(NotebookClient):
    """nbclient that stops keeping outputs past ``cap_bytes`` and notes that it did."""

    cap_bytes = 20 * 2**20
    kept_bytes = 0
    overflow = False

    def output(self, outs, msg, display_id, cell_index):
        size = len(json.dumps(msg.get("content", {}), default=str))
        if self.kept_bytes + size > self.cap_bytes:
            if not self.overflow:
                self.overflow = True
                _kill(self.km)      # stop the flood now rather than at the time bound
            return None
        self.kept_bytes += size
        return super().output(outs, msg, display_id, cell_index)


def _kill(km: AsyncKernelManager) -> None:
    """Kill the kernel (the bwrap sandbox, with everything in it) right now."""
    process = getattr(getattr(km, "provisioner", None), "process", None)
    if process is not None and process.poll() is None:
        try:
            os.killpg(process.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError, OSError):
            process.kill()


def run_notebook(nb: nbformat.NotebookNode, sandbox: Sandbox, mpl_cache: Path | None = None) -> Execution:
    """Execute ``nb`` (modified in place) in a fresh kernel inside ``sandbox``."""
    limits = sandbox.limits
    spec = sandbox.prepare(mpl_cache)
    specs = kernel_spec_dir(spec, sandbox.scratch / "kernelspec")
    km = AsyncKernelManager(kernel_name="orl-sandbox", kernel_spec_manager=KernelSpecManager(kernel_dirs=[str(specs)]))
    km.transport = "ipc"                       # unix sockets: works across --unshare-net
    km.ip = str(sandbox.scratch / "ipc" / "k")
    km.connection_file = str(sandbox.scratch / "ipc" / "connection.json")
    client = CappedClient(nb, km=km, timeout=int(limits.timeout) + 1, allow_errors=True,
                          startup_timeout=60, store_widget_state=False, record_timing=False,
                          resources={"metadata": {"path": str(sandbox.scratch)}})
    client.cap_bytes = int(limits.output_mb * 2**20)
    timed_out = threading.Event()

    def watchdog():
        timed_out.set()
        _kill(km)

    start = time.perf_counter()
    state, reason = "ok", ""
    timer = threading.Timer(limits.timeout, watchdog)
    timer.daemon = True
    client.reset_execution_trackers()
    try:
        with client.setup_kernel(env=spec["env"], cwd=str(sandbox.scratch)):
            timer.start()
            for index, cell in enumerate(nb.cells):
                if client.overflow:
                    break
                client.execute_cell(cell, index)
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
            if timed_out.is_set() else ("died", f"the kernel failed: {type(err).__name__}: {err}"[:300])
    finally:
        timer.cancel()
        _kill(km)
    if state == "ok" and client.overflow:
        state, reason = "output", f"the notebook printed more than {limits.output_mb:g} MB of output"
    log = sandbox.scratch / "audit.log"
    audit = log.read_text(errors="replace").splitlines() if log.exists() else []
    return Execution(nb, state, reason, time.perf_counter() - start, audit[:50])
