"""Where a student's kernel runs: a scratch directory, a scrubbed environment, and on
Linux a bubblewrap sandbox.

Layers (each one holds if the one above is missing):
1. bubblewrap (Linux, `bwrap` on PATH): the course repo, the grading output, the
   submissions folder, /tmp and HOME are empty tmpfs mounts inside the sandbox, with only
   the Python environment, labkit and data/ bound back read-only; the scratch directory is
   the only writable place; no network; the kernel dies with its worker.
2. A `sitecustomize` boot module loaded before any student code: caps memory
   (RLIMIT_AS), and installs a Python audit hook (PEP 578; it cannot be removed) that
   refuses to open secret paths, to write outside the scratch directory, or to start
   processes, and notes every refusal in an audit log the grader reads.
3. The scrubbed environment: no variables of the grader's, HOME and TMPDIR in scratch.
"""
from __future__ import annotations

import json
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path

BOOT = '''\
"""Loaded before the kernel: memory cap and the audit hook (written by autograder.sandbox)."""
import os, resource, sys

_cfg = {cfg!r}
_mem = _cfg["memory_bytes"]
if _mem:
    resource.setrlimit(resource.RLIMIT_AS, (_mem, _mem))
_log = os.open(_cfg["audit_log"], os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o600)
_forbidden = tuple(_cfg["forbidden"])
_allowed = tuple(_cfg["allowed"])
_writable = tuple(_cfg["writable"])
_tools = ("uname", "fc-list")   # platform.processor(), matplotlib font discovery
_WRITE = os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_APPEND | os.O_TRUNC


def _under(path, roots):
    return any(path == r or path.startswith(r.rstrip("/") + "/") for r in roots)


def _refuse(what):
    os.write(_log, (what.replace("\\n", " ") + "\\n").encode("utf-8", "replace"))
    raise PermissionError("refused by the course grader's sandbox: " + what)


def _hook(event, args):
    if event == "open":
        path, mode, flags = args
        if not isinstance(path, (str, bytes)):
            return
        path = os.path.abspath(os.fsdecode(path))
        if _under(path, _forbidden) and not _under(path, _allowed):
            _refuse("open " + path)
        writing = (isinstance(mode, str) and any(c in mode for c in "wax+")) or bool(flags & _WRITE)
        if writing and not _under(path, _writable):
            _refuse("write " + path)
    elif event == "subprocess.Popen" and os.path.basename(os.fsdecode(args[0])) in _tools:
        return
    elif event in ("subprocess.Popen", "os.system", "os.exec", "os.posix_spawn", "os.spawn", "pty.spawn"):
        _refuse(event + " " + repr(args)[:200])


sys.addaudithook(_hook)
'''


@dataclass
class Limits:
    timeout: float = 120.0          # seconds for the whole notebook
    memory_mb: int = 4096           # address-space cap of the kernel (0: none)
    output_mb: float = 20.0         # total output kept per notebook; more is an error


@dataclass
class Sandbox:
    """Everything needed to start one student kernel in ``scratch``."""
    scratch: Path
    hide: list[Path] = field(default_factory=list)        # mounted empty / refused
    expose: list[Path] = field(default_factory=list)      # bound back read-only
    data_dir: Path | None = None
    seed: int = 0
    limits: Limits = field(default_factory=Limits)
    use_bwrap: bool | None = None                          # None: when available

    @property
    def bwrap(self) -> str | None:
        found = shutil.which("bwrap") if sys.platform.startswith("linux") else None
        return found if self.use_bwrap in (None, True) else None

    def prepare(self, mpl_cache: Path | None = None) -> dict:
        """Write the boot module, return the kernel spec dict (argv, env)."""
        for sub in ("boot", "home", "tmp", "ipc"):
            (self.scratch / sub).mkdir(parents=True, exist_ok=True)
        if mpl_cache and mpl_cache.exists():
            shutil.copytree(mpl_cache, self.scratch / "home" / ".mpl", dirs_exist_ok=True)
        cfg = {"memory_bytes": self.limits.memory_mb * 2**20 if self.limits.memory_mb else 0,
               "audit_log": str(self.scratch / "audit.log"),
               "forbidden": [str(p) for p in self.hide],
               "allowed": [str(p) for p in self.expose],
               "writable": [str(self.scratch), "/dev/null"]}
        (self.scratch / "boot" / "sitecustomize.py").write_text(BOOT.format(cfg=cfg))
        env = {"PATH": f"{Path(sys.executable).parent}:/usr/local/bin:/usr/bin:/bin",
               "HOME": str(self.scratch / "home"), "TMPDIR": str(self.scratch / "tmp"),
               "IPYTHONDIR": str(self.scratch / "home" / ".ipython"),
               "MPLCONFIGDIR": str(self.scratch / "home" / ".mpl"),
               "PYTHONPATH": str(self.scratch / "boot"), "PYTHONHASHSEED": "0",
               "PYTHONDONTWRITEBYTECODE": "1",      # site-packages and labkit are read-only here
               "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "LANG": "C.UTF-8",
               "ORL_GRADING": "1", "ORL_GRADING_SEED": str(self.seed)}
        if self.data_dir:
            env["LABKIT_DATA"] = str(self.data_dir)
        kernel = [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"]
        argv = self._bwrap_argv(kernel) if self.bwrap else kernel
        return {"argv": argv, "env": env, "display_name": "course grader sandbox", "language": "python"}

    def _bwrap_argv(self, kernel: list[str]) -> list[str]:
        argv = [self.bwrap, "--ro-bind", "/", "/", "--dev", "/dev", "--proc", "/proc",
                "--tmpfs", "/tmp", "--unshare-net", "--unshare-pid", "--unshare-ipc",
                "--die-with-parent", "--new-session",
                # ipykernel polls its parent's pid, which does not exist in the new pid
                # namespace; --die-with-parent does that job instead.
                "--setenv", "JPY_PARENT_PID", "1"]
        for path in self.hide:
            if path.exists() and path.is_dir():
                argv += ["--tmpfs", str(path)]
        for path in self.expose:
            if path.exists():
                argv += ["--ro-bind", str(path), str(path)]
        argv += ["--bind", str(self.scratch), str(self.scratch), "--chdir", str(self.scratch), "--"]
        return argv + kernel


def kernel_spec_dir(spec: dict, where: Path) -> Path:
    """Write ``spec`` as a Jupyter kernel spec named orl-sandbox under ``where``."""
    target = where / "orl-sandbox"
    target.mkdir(parents=True, exist_ok=True)
    (target / "kernel.json").write_text(json.dumps(spec))
    return where


def python_env_roots() -> list[Path]:
    """Folders the kernel's Python needs (the venv and the base interpreter)."""
    roots = {Path(sys.prefix).resolve(), Path(sys.base_prefix).resolve()}
    return sorted(roots)
