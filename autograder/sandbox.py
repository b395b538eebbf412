"""Where a student's kernel runs: an allowlist bubblewrap sandbox built from nothing.

The kernel's root file system is an empty tmpfs onto which bubblewrap binds, read-only,
only what the kernel needs: the Python runtime (the interpreter, its standard library, the
venv's site-packages), the shared libraries those load (found with ``ldd``, not hard-coded),
labkit and this term's data. Its only writable place is a private tmpfs of bounded size
(``/scratch``: cwd, HOME, TMPDIR), plus its own folder of ZeroMQ ipc sockets. It has its own
/proc (PID namespace), a read-only minimal /dev, and no /tmp, /var, /home, /root, sockets or
other checkouts: nothing else of the host exists in it. It runs as uid 65534 in a user
namespace with every other namespace unshared too (no network, no IPC, no other kernel),
with no new privileges, a seccomp filter refusing memfd_create and SysV shared memory (memory
that the address-space cap would not count), and rlimits on memory, processes, open files and
file size. The environment is cleared (``--clearenv``): the grader's configuration (paths of
submissions, OUT, zips) enters neither the kernel's files nor its environment.

Inside, a ``sitecustomize`` boot module (read-only) sets the rlimits and a Python audit hook
(PEP 578, cannot be removed) that refuses to start programs or to write outside scratch,
and reports each refusal to the grader on a Unix socket that it connects to and unlinks
before any student code runs: what was sent cannot be rewritten, and a socket cannot be
re-opened through /proc/self/fd.

Where bubblewrap cannot run, there is no sandbox: `grade` refuses (see ``require_bwrap``)
unless the TA opts in to `--unsandboxed`, which stamps every row.
"""
from __future__ import annotations

import functools
import json
import os
import shutil
import socket
import struct
import subprocess
import sys
import sysconfig
import threading
from dataclasses import dataclass, field
from pathlib import Path

UNSANDBOXED = "unsandboxed: not safe against hostile code"
UNSANDBOXED_ENV = "ORL_GRADER_UNSANDBOXED"     # "1": tests on platforms without bubblewrap
INSTALL_HINT = ("the grader runs student code only inside a bubblewrap sandbox. Install it "
                "(Debian/Ubuntu: `sudo apt-get install bubblewrap`; Fedora: `sudo dnf install "
                "bubblewrap`) and make sure unprivileged user namespaces are enabled "
                "(`sysctl kernel.unprivileged_userns_clone=1`; in Docker, run with "
                "`--security-opt seccomp=unconfined` or use a VM). On macOS or Windows, grade in a "
                "Linux VM. Or pass --unsandboxed to grade anyway, NOT safe against hostile code.")

# Paths inside the sandbox (none of them names anything of the host).
SCRATCH = "/scratch"
BOOT = "/opt/orl/boot"
LABS_IN = "/opt/orl/labs"
DATA_IN = "/opt/orl/data"
VENV_IN = "/opt/orl/venv"       # the venv, when the grader runs in one
IPC_IN = "/run/orl"             # the kernel's ZeroMQ ipc sockets and its connection file
SANDBOX_UID = 65534

BOOT_MODULE = '''\
"""Loaded before the kernel (written by autograder.sandbox): rlimits and the audit hook."""
import os, resource, socket, sys

_cfg = {cfg!r}
for _name, _value in _cfg["rlimits"].items():
    if _value:
        try:
            resource.setrlimit(getattr(resource, _name), (_value, _value))
        except (ValueError, OSError):
            pass
_sock = None
if _cfg["audit_socket"]:
    try:
        _sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        _sock.connect(_cfg["audit_socket"])
        os.unlink(_cfg["audit_socket"])      # nobody else can connect once it is gone
    except OSError:
        _sock = None
_writable = tuple(_cfg["writable"])
_quiet = ("uname", "fc-list")   # platform.processor(), matplotlib's font lookup: refused unlogged
_WRITE = os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_APPEND | os.O_TRUNC


def _under(path, roots):
    return any(path == r or path.startswith(r.rstrip("/") + "/") for r in roots)


def _refuse(what):
    if _sock is not None:
        try:
            _sock.sendall((what.replace("\\n", " ")[:300] + "\\n").encode("utf-8", "replace"))
        except OSError:
            pass
    raise PermissionError("refused by the course grader's sandbox: " + what)


def _hook(event, args):
    if event == "open":
        path, mode, flags = args
        if not isinstance(path, (str, bytes)):
            return
        path = os.path.realpath(os.fsdecode(path))
        writing = (isinstance(mode, str) and any(c in mode for c in "wax+")) or bool(flags & _WRITE)
        if writing and not _under(path, _writable):
            _refuse("write " + path)
    elif event in ("os.truncate", "os.remove", "os.rename", "os.rmdir", "shutil.rmtree", "os.link",
                   "os.symlink", "os.chmod", "os.chown", "os.mkdir", "os.utime"):
        # what is changed: the first path, or the new name for link/symlink/rename
        paths = args[1:2] if event in ("os.link", "os.symlink") else args[:2] if event == "os.rename" else args[:1]
        for path in paths:
            if isinstance(path, (str, bytes)) and not _under(os.path.realpath(os.fsdecode(path)), _writable):
                _refuse(event + " " + os.fsdecode(path))
    elif event in ("subprocess.Popen", "os.system", "os.exec", "os.posix_spawn", "os.spawn", "pty.spawn",
                   "os.fork", "os.forkpty"):
        program = args[0] if args and isinstance(args[0], (str, bytes)) else ""
        if event == "subprocess.Popen" and os.fsdecode(program) in _quiet:     # bare names only
            raise PermissionError("no programs in the course grader's sandbox")
        _refuse(event + " " + repr(args)[:200])


sys.addaudithook(_hook)
'''


@dataclass
class Limits:
    timeout: float = 120.0          # seconds for the whole notebook
    cell_timeout: float = 60.0      # seconds for one cell: it is interrupted, the notebook goes on
    memory_mb: int = 4096           # address-space cap of the kernel (0: none)
    output_mb: float = 20.0         # total output kept per notebook; more is an error
    scratch_mb: int = 256           # size of the kernel's only writable place
    processes: int = 64             # RLIMIT_NPROC (threads count too)
    open_files: int = 256           # RLIMIT_NOFILE
    file_mb: int = 128              # RLIMIT_FSIZE: the largest file it may write


@dataclass
class Sandbox:
    """Everything needed to start one student kernel; ``scratch`` is the host folder of its
    kernelspec and ipc sockets (the kernel's own scratch is a tmpfs inside the sandbox)."""
    scratch: Path
    data_dir: Path | None = None
    labs_dir: Path | None = None          # the folder holding labkit/
    seed: int = 0
    limits: Limits = field(default_factory=Limits)
    sandboxed: bool = True                # False: the TA's explicit --unsandboxed
    audit: "AuditListener | None" = None

    @property
    def ipc_dir(self) -> Path:
        return self.scratch / "ipc"

    def prepare(self, mpl_cache: Path | None = None) -> dict:
        """Write the boot module, start the audit listener; return the kernel spec (argv, env)."""
        for sub in ("boot", "ipc", "home", "tmp"):
            (self.scratch / sub).mkdir(parents=True, exist_ok=True)
        os.chmod(self.ipc_dir, 0o700)
        self.audit = AuditListener(self.ipc_dir / "audit.sock")
        lim = self.limits
        home = f"{SCRATCH}/home" if self.sandboxed else str(self.scratch / "home")
        tmp = f"{SCRATCH}/tmp" if self.sandboxed else str(self.scratch / "tmp")
        cfg = {"rlimits": {"RLIMIT_AS": lim.memory_mb * 2**20 if lim.memory_mb else 0,
                           "RLIMIT_NPROC": lim.processes if self.sandboxed else 0,
                           "RLIMIT_NOFILE": lim.open_files, "RLIMIT_FSIZE": lim.file_mb * 2**20,
                           "RLIMIT_CORE": 0},
               "audit_socket": f"{IPC_IN}/audit.sock" if self.sandboxed else str(self.audit.path),
               "writable": [SCRATCH, IPC_IN, "/dev/null"] if self.sandboxed else [str(self.scratch), "/dev/null"]}
        (self.scratch / "boot" / "sitecustomize.py").write_text(BOOT_MODULE.format(cfg=cfg))
        boot = BOOT if self.sandboxed else str(self.scratch / "boot")
        labs = LABS_IN if self.sandboxed else str(self.labs_dir or "")
        env = {"PATH": f"{Path(sys.executable).parent}", "HOME": home, "TMPDIR": tmp,
               "IPYTHONDIR": f"{home}/.ipython", "MPLCONFIGDIR": f"{home}/.mpl", "MPLBACKEND": "Agg",
               "PYTHONPATH": f"{boot}:{labs}", "PYTHONHASHSEED": "0",
               "PYTHONDONTWRITEBYTECODE": "1",      # site-packages and labkit are read-only here
               "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
               "LANG": "C.UTF-8", "ORL_GRADING": "1", "ORL_GRADING_SEED": str(self.seed),
               # ipykernel polls its parent's pid, which does not exist in the new pid
               # namespace; --die-with-parent does that job instead.
               "JPY_PARENT_PID": "1"}
        if self.data_dir:
            env["LABKIT_DATA"] = DATA_IN if self.sandboxed else str(self.data_dir)
        kernel = [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"]
        if not self.sandboxed:
            if mpl_cache and mpl_cache.exists():
                shutil.copytree(mpl_cache, self.scratch / "home" / ".mpl", dirs_exist_ok=True)
            return {"argv": kernel, "env": env, "display_name": "course grader (unsandboxed)",
                    "language": "python", "interrupt_mode": "message"}
        argv = bwrap_argv(kernel, env, self.limits, boot=self.scratch / "boot", ipc=self.ipc_dir,
                          labs=self.labs_dir, data=self.data_dir, mpl_cache=mpl_cache)
        # bubblewrap clears the environment and sets the kernel's own: this env is bwrap's only.
        # interrupt_mode message: SIGINT sent to bwrap would never reach the kernel inside it
        return {"argv": argv, "env": {"PATH": "/usr/bin:/bin", "ORL_GRADER_PID": str(os.getpid())},
                "display_name": "course grader sandbox",
                "language": "python", "interrupt_mode": "message"}


class AuditListener:
    """The grader's end of the audit channel: accepts the kernel's one connection (the boot
    module unlinks the path right after), collects its lines until the kernel is gone."""

    def __init__(self, path: Path):
        self.path = path
        self.lines: list[str] = []
        self.connected = False
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self._sock.bind(str(path))
        self._sock.listen(1)
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        try:
            conn, _ = self._sock.accept()
        except OSError:
            return
        self.connected = True
        self._sock.close()           # one connection only: the boot module's
        buf = b""
        with conn:
            while len(buf) < 2**20:
                chunk = conn.recv(65536)
                if not chunk:
                    break
                buf += chunk
        self.lines = buf.decode("utf-8", "replace").splitlines()

    def close(self, wait: float = 2.0) -> list[str]:
        """Lines received (the kernel must be dead by now, so the stream has ended)."""
        if not self.connected:
            try:
                self._sock.close()
            except OSError:
                pass
        self._thread.join(wait)
        return self.lines[:50]


def kernel_spec_dir(spec: dict, where: Path) -> Path:
    """Write ``spec`` as a Jupyter kernel spec named orl-sandbox under ``where``."""
    target = where / "orl-sandbox"
    target.mkdir(parents=True, exist_ok=True)
    (target / "kernel.json").write_text(json.dumps(spec))
    return where


# --- what the kernel's file system is made of ------------------------------------------

def python_dirs() -> list[Path]:
    """Folders of the Python runtime the kernel needs, resolved from this interpreter:
    the standard library (with lib-dynload), the venv's site-packages and pyvenv.cfg.
    Not the base interpreter's own site-packages when a venv hides it, and not what .pth
    files add (an editable install points at a checkout of the course)."""
    paths = sysconfig.get_paths()
    dirs = {Path(paths["stdlib"]), Path(paths["platstdlib"]), Path(paths["purelib"]), Path(paths["platlib"])}
    import site
    for sp in site.getsitepackages():
        if Path(sp).resolve().is_relative_to(Path(sys.prefix).resolve()):
            dirs.add(Path(sp))
    return sorted({d for d in dirs if d.exists()})


def _unused_site_packages() -> list[str]:
    """The base interpreter's site-packages, bound with its standard library, but not on
    this venv's path: mounted empty."""
    base = Path(sysconfig.get_paths(vars={"base": sys.base_prefix, "platbase": sys.base_prefix})["purelib"])
    on_path = {os.path.realpath(p) for p in sys.path if p}
    if base.is_dir() and os.path.realpath(base) not in on_path and sys.prefix != sys.base_prefix:
        return [os.path.realpath(base)]
    return []


def _venv() -> Path | None:
    """The venv's folder (bound at VENV_IN, so its host path, maybe inside a checkout, is
    not named in the sandbox), or None when Python runs outside a venv."""
    return Path(sys.prefix) if sys.prefix != sys.base_prefix else None


def _inside(path: Path, root: Path) -> bool:
    path, root = os.path.abspath(path), os.path.abspath(root)     # as named, links unresolved
    return path == root or path.startswith(root + "/")


def _venv_links(venv: Path) -> list[Path]:
    """Absolute targets of the venv's interpreter links (they point at the base Python)."""
    out = []
    for link in (venv / "bin").glob("python*"):
        if link.is_symlink() and os.path.isabs(os.readlink(link)):
            out.append(link)
    return out


def in_sandbox(text: str) -> str:
    """A host path under the venv, as the kernel sees it."""
    venv = _venv()
    if venv and (text == str(venv) or text.startswith(str(venv) + "/")):
        return VENV_IN + text[len(str(venv)):]
    return text


def python_files() -> list[Path]:
    """Single files: the interpreter (every link of its chain) and the venv's pyvenv.cfg."""
    files = [Path(sys.executable)]
    cfg = Path(sys.prefix) / "pyvenv.cfg"
    if cfg.exists():
        files.append(cfg)
    return files


@functools.lru_cache(maxsize=1)
def shared_libraries() -> tuple[str, ...]:
    """Every shared library the interpreter and the extension modules of ``python_dirs``
    load from outside those folders (libc, libstdc++, libgomp, the loader...), from ``ldd``."""
    roots = [str(d.resolve()) for d in python_dirs()]
    objects = [os.path.realpath(sys.executable)]
    for root in roots:
        for dirpath, _dirs, names in os.walk(root):
            objects += [os.path.join(dirpath, n) for n in names if ".so" in n and not n.endswith(".py")]
    found: set[str] = set()
    ldd = shutil.which("ldd")
    if not ldd:
        return ()
    for i in range(0, len(objects), 200):
        out = subprocess.run([ldd, *objects[i:i + 200]], capture_output=True, text=True).stdout
        for line in out.splitlines():
            line = line.strip()
            path = line.split("=>", 1)[1].strip() if "=>" in line else line
            path = path.split(" (", 1)[0].strip()
            if path.startswith("/") and os.path.exists(path):
                found.add(path)
    found.add("/etc/ld.so.cache") if os.path.exists("/etc/ld.so.cache") else None
    return tuple(sorted(p for p in found if not any(os.path.realpath(p).startswith(r + "/") for r in roots)))


def _resolve(path: str) -> tuple[list[tuple[str, str]], str]:
    """The symlinks met while resolving ``path`` ([(link, target)]) and its real path."""
    links, cur, todo = [], "/", [p for p in path.split("/") if p]
    for _ in range(200):
        if not todo:
            break
        name = todo.pop(0)
        if name in (".", ""):
            continue
        if name == "..":
            cur = os.path.dirname(cur) or "/"
            continue
        nxt = os.path.join(cur, name)
        if os.path.islink(nxt):
            target = os.readlink(nxt)
            links.append((nxt, target))
            if target.startswith("/"):
                cur = "/"
            todo = [p for p in target.split("/") if p] + todo
        else:
            cur = nxt
    return links, cur


def ro_binds(paths) -> list[str]:
    """bwrap arguments making each host path resolve inside the sandbox as it does outside:
    the symlinks on its way recreated, the real file or folder bound read-only."""
    bound: list[str] = []
    links: dict[str, str] = {}
    for path in paths:
        chain, real = _resolve(str(path))
        for link, target in chain:
            links.setdefault(link, target)
        if os.path.exists(real):
            bound.append(real)
    keep = sorted(set(bound), key=lambda p: (p.count("/"), p))
    top: list[str] = []
    for p in keep:                 # a folder bound once covers everything under it
        if not any(p.startswith(t.rstrip("/") + "/") for t in top):
            top.append(p)
    args: list[str] = []
    for link, target in sorted(links.items()):
        if not any(link.startswith(t.rstrip("/") + "/") for t in top):
            args += ["--symlink", target, link]
    for p in top:
        args += ["--ro-bind", p, p]
    return args


def _seccomp_filter() -> bytes:
    """A classic-BPF seccomp program: memfd_create and shmget fail with EPERM (their memory
    escapes RLIMIT_AS until mapped); every other system call is allowed."""
    import platform
    arch = platform.machine()
    table = {"x86_64": (0xC000003E, [319, 29, 319 | 0x40000000, 29 | 0x40000000]),
             "aarch64": (0xC00000B7, [279, 194])}
    if arch not in table:
        return b""
    audit_arch, numbers = table[arch]
    ld_abs, jeq, ret = 0x20, 0x15, 0x06
    allow, eperm = 0x7FFF0000, 0x00050000 | 1
    # another ABI (i386 system calls from a 64-bit process) is refused wholesale
    prog = [(ld_abs, 0, 0, 4), (jeq, 0, len(numbers) + 2, audit_arch), (ld_abs, 0, 0, 0)]
    for i, nr in enumerate(numbers):
        prog.append((jeq, len(numbers) - i, 0, nr))      # -> the EPERM return
    prog += [(ret, 0, 0, allow), (ret, 0, 0, eperm)]
    return b"".join(struct.pack("HBBI", *ins) for ins in prog)


def bwrap_argv(kernel: list[str], env: dict, limits: Limits, boot: Path, ipc: Path,
               labs: Path | None, data: Path | None, mpl_cache: Path | None = None) -> list[str]:
    """The bubblewrap command line around ``kernel`` (see the module docstring)."""
    argv = ["bwrap", "--unshare-all", "--unshare-user", "--disable-userns", "--die-with-parent", "--new-session",
            "--uid", str(SANDBOX_UID), "--gid", str(SANDBOX_UID), "--hostname", "grader",
            "--cap-drop", "ALL", "--proc", "/proc", "--dev", "/dev"]
    venv = _venv()
    outside = [p for p in [*python_dirs(), *python_files()] if not (venv and _inside(p, venv))]
    targets = [Path(os.readlink(p)) for p in _venv_links(venv)] if venv else []
    argv += ro_binds([*outside, *targets, *shared_libraries()])
    if venv:
        argv += ["--ro-bind", str(venv), VENV_IN]
        kernel = [in_sandbox(a) for a in kernel]
        env = {k: in_sandbox(v) for k, v in env.items()}
    for hidden in _unused_site_packages():
        argv += ["--tmpfs", hidden]
    argv += ["--ro-bind", str(boot), BOOT]
    if labs is not None:
        argv += ["--ro-bind", str(labs / "labkit"), f"{LABS_IN}/labkit"]
    if data is not None:
        argv += ["--ro-bind", str(data), DATA_IN]
    argv += ["--size", str(limits.scratch_mb * 2**20), "--tmpfs", SCRATCH,
             "--dir", f"{SCRATCH}/home", "--dir", f"{SCRATCH}/tmp", "--dir", f"{SCRATCH}/home/.mpl"]
    if mpl_cache and mpl_cache.exists():
        # a copy next to the boot module: a bind's source shows in /proc/self/mountinfo, and
        # the cache's own path may name the TA's folders (XDG_CACHE_HOME)
        for font_list in mpl_cache.glob("fontlist-*.json"):
            copy = boot.parent / "mpl" / font_list.name
            copy.parent.mkdir(exist_ok=True)
            shutil.copyfile(font_list, copy)
            argv += ["--ro-bind", str(copy), f"{SCRATCH}/home/.mpl/{font_list.name}"]
    argv += ["--bind", str(ipc), IPC_IN, "--remount-ro", "/dev", "--remount-ro", "/",
             "--chdir", SCRATCH, "--clearenv"]
    for key, value in env.items():
        argv += ["--setenv", key, value]
    return argv + ["--seccomp", "{seccomp_fd}", "--"] + kernel


# A tiny exec wrapper: opens the seccomp filter as an fd bubblewrap inherits, then execs
# bwrap (jupyter_client's launcher closes every other fd).
# It also gives the kernel its own copy of the connection file, naming the sockets by their
# path inside the sandbox (/run/orl/...): no host path enters the kernel's files.
LAUNCH = r'''
import ctypes, json, os, sys
# Die with the grader's worker (PR_SET_PDEATHSIG survives the exec into bwrap): a worker that
# is killed or times out at its exit leaves no sandbox behind. Gone already: stop here.
ctypes.CDLL(None, use_errno=True).prctl(1, 9, 0, 0, 0)
if os.getppid() != int(os.environ.pop("ORL_GRADER_PID", "") or os.getppid()):
    os._exit(1)
fd = os.open(sys.argv[1], os.O_RDONLY)
os.set_inheritable(fd, True)
argv = [a.replace("{seccomp_fd}", str(fd)) for a in sys.argv[3:]]
if "-f" in argv:
    i = len(argv) - 1 - argv[::-1].index("-f")
    info = json.load(open(argv[i + 1]))
    ipc = os.path.dirname(info["ip"])
    info["ip"] = sys.argv[2] + "/" + os.path.basename(info["ip"])
    with open(os.path.join(ipc, "kernel.json"), "w") as fh:
        json.dump(info, fh)
    argv[i + 1] = sys.argv[2] + "/kernel.json"
# bwrap reads its arguments from a file (--args): its command line, which the sandbox's
# /proc/1/cmdline shows, names no host path.
args = os.path.join(os.path.dirname(sys.argv[1]), "bwrap.args")
with open(args, "wb") as fh:
    end = argv.index("--")          # the command itself (in-sandbox paths only) stays here
    fh.write(b"".join(a.encode() + b"\0" for a in argv[1:end]))
afd = os.open(args, os.O_RDONLY)
os.set_inheritable(afd, True)
os.execv(argv[0], [argv[0], "--args", str(afd), *argv[end:]])
'''


def wrap_launch(argv: list[str], filter_path: Path) -> list[str]:
    """``argv`` (bwrap ...) run through LAUNCH, which supplies the seccomp fd."""
    filter_path.write_bytes(_seccomp_filter())
    if not filter_path.stat().st_size:
        i = argv.index("--seccomp")
        argv = argv[:i] + argv[i + 2:]
    return [sys.executable, "-I", "-S", "-c", LAUNCH, str(filter_path), IPC_IN, shutil.which("bwrap") or "bwrap",
            *argv[1:]]


# --- can this machine sandbox at all? ------------------------------------------------------

@functools.lru_cache(maxsize=1)
def probe() -> str:
    """"" when the sandbox runs here (tried once: the real sandbox, a trivial Python),
    else why not."""
    if not sys.platform.startswith("linux"):
        return f"bubblewrap needs Linux (this is {sys.platform})"
    if not shutil.which("bwrap"):
        return "bubblewrap (bwrap) is not installed"
    import tempfile
    with tempfile.TemporaryDirectory(prefix="orl-probe-") as tmp:
        tmp = Path(tmp)
        (tmp / "boot").mkdir()
        (tmp / "ipc").mkdir()
        argv = bwrap_argv([sys.executable, "-c", "import sys; print('sandbox-ok')"], {"PATH": "/"}, Limits(),
                          boot=tmp / "boot", ipc=tmp / "ipc", labs=None, data=None)
        try:
            run = subprocess.run(wrap_launch(argv, tmp / "filter.bpf"), capture_output=True, text=True,
                                 timeout=60)
        except (OSError, subprocess.TimeoutExpired) as err:
            return f"bubblewrap failed to start: {err}"
        if "sandbox-ok" not in run.stdout:
            return f"bubblewrap cannot run here: {(run.stderr or run.stdout).strip()[:300]}"
    return ""


def require_bwrap(unsandboxed: bool = False) -> bool:
    """True: sandbox; False: the TA opted out (--unsandboxed or $ORL_GRADER_UNSANDBOXED=1).
    Raises UsageError with what to do when the sandbox cannot run and nobody opted out."""
    if unsandboxed or os.environ.get(UNSANDBOXED_ENV) == "1":
        return False
    why = probe()
    if why:
        from autograder.course import UsageError
        raise UsageError(f"no sandbox, no grade: {why}. {INSTALL_HINT}")
    return True
