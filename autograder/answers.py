"""`check`: nothing shipped to students computes what a TODO must.

The student bundle holds labkit and the labs' given cells. If any function there returns what
a TODO's reference returns, on the very inputs the hidden checks build, a student can call it
instead of writing the TODO (or the grader ends up grading labkit). This module finds such
functions by brute force:

1. run the reference notebook in-process, cell by cell, with every TODO function (a function
   defined in a solution cell) wrapped by a recorder: the calls the lab makes, hidden-check
   cells first, become the TODO's cases (arguments and the reference's result);
2. call every callable reachable from labkit (public or private module functions, methods of
   module-level classes, in every module) and every function defined in a given cell, with
   every order of the case's arguments that fits its arity (the TODO functions themselves
   replaced by stubs that raise, as in a blank notebook);
3. report a callable whose results equal the reference's (np.allclose for numbers, == else),
   or one component of a tuple / dict result, on every case.

Bounded in time: each lab runs in its own worker process (two at a time on two cores), a
callable gets BUDGET_SECONDS per TODO for all its argument orders and is skipped for the rest
of the lab once it is slower, at most MAX_ORDERS orders are tried (every order of up to six
arguments; for more, the first MAX_ORDERS), and the worker's heap is capped so that a seed
taken for an array length fails at once. Not called: the notebook tooling (SKIP_MODULES),
functions that write files (SKIP_FUNCTIONS), constructors, and callables with a required
keyword-only argument (a demo that takes the student's function, ``fit=``).
"""
from __future__ import annotations

import ast
import contextlib
import copy
import functools
import importlib
import inspect
import io
import itertools
import math
import os
import pkgutil
import signal
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from autograder.course import LABS, SOLUTIONS, all_labs

MAX_CASES = 6             # cases kept per TODO (hidden-check calls first)
MAX_ORDERS = 720          # argument orders tried per callable and TODO (6! = every order of 6 args)
BUDGET_SECONDS = 1.0      # per callable and TODO, every order: slower is nobody's shortcut
# labkit modules never called: they start servers or kernels, install hooks, or write files;
# none computes anything a TODO asks for (they are the notebook tooling, not the labs' worlds).
SKIP_MODULES = {"labkit.jupyter": "starts JupyterLab", "labkit.validate": "runs notebooks in kernels",
                "labkit.errors": "installs IPython's error hook"}
# single functions that write to disk (data/ would be rewritten by a wrong argument order)
SKIP_FUNCTIONS = {"labkit.datasets.write_all", "labkit.datasets.save_npz"}


@dataclass
class Case:
    args: tuple          # positional arguments as the lab called the TODO (kwargs bound in)
    result: object       # the reference's return value
    hidden: bool         # recorded in a hidden-check cell


@dataclass
class Todo:
    lab: str
    name: str            # the function's name
    grade_id: str        # the solution cell that defines it
    cases: list = field(default_factory=list)


@dataclass
class Finding:
    lab: str
    todo: str
    grade_id: str
    candidate: str       # "labkit.iql.greedy_walk" or "given cell <id>: name"
    order: tuple         # which of the TODO's arguments, in which order
    part: str            # "" for the whole result, else "[0]", "['key']"

    def message(self) -> str:
        """One line a maintainer can act on."""
        what = f"part {self.part} of" if self.part else "what"
        where = ("move it out of the student bundle (into autograder/ if only the grader needs it), "
                 "or make the demo take the student's function as an argument") \
            if self.candidate.startswith("labkit") else \
            "rewrite the given cell so it calls the student's function instead"
        return (f"{self.candidate} computes {what} {self.lab}'s TODO `{self.todo}` ({self.grade_id}) "
                f"returns (arguments {list(self.order)} of its call, on every hidden-check case): {where}")


# --- 1. cases: the reference notebook, run with recording TODO functions ----------------------

def _cells(lab: str, solutions: Path):
    import jupytext
    return jupytext.read(solutions / lab / f"{lab}.pct.py", fmt="py:percent").cells


def _meta(cell) -> dict:
    return cell.metadata.get("nbgrader", {})


def defined_functions(source: str) -> list[str]:
    """Names of the top-level functions a cell defines."""
    try:
        tree = ast.parse(source)
    except SyntaxError:
        return []
    return [n.name for n in tree.body if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))]


def released(source: str) -> str:
    """A cell as the student bundle has it: hidden-test regions removed."""
    out, hidden = [], False
    for line in source.splitlines():
        if line.strip().startswith("### BEGIN HIDDEN TESTS"):
            hidden = True
        elif line.strip().startswith("### END HIDDEN TESTS"):
            hidden = False
        elif not hidden:
            out.append(line)
    return "\n".join(out)


def _positional(func, args, kwargs) -> tuple | None:
    """The call's arguments as one positional tuple (keywords bound by the signature)."""
    if not kwargs:
        return tuple(args)
    try:
        bound = inspect.signature(func).bind(*args, **kwargs)
    except (TypeError, ValueError):
        return None
    params = list(inspect.signature(func).parameters.values())
    if any(p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD, p.KEYWORD_ONLY) for p in params):
        return None
    out = []
    for p in params:                       # up to the last argument given, defaults filled in
        if p.name in bound.arguments:
            out.append(bound.arguments[p.name])
        elif any(q.name in bound.arguments for q in params[params.index(p):]):
            out.append(p.default)
        else:
            break
    return tuple(out)


def _safe_copy(value):
    """A copy nothing can change the original through: arrays, dicts, lists and tuples are
    copied by hand (deepcopy's memo made it the slowest part of the check), the rest deepcopied."""
    if isinstance(value, np.ndarray):
        return value.copy()
    if isinstance(value, (int, float, str, bool, type(None), np.number)) or callable(value) and not hasattr(value, "__dict__"):
        return value
    if type(value) is dict:
        return {k: _safe_copy(v) for k, v in value.items()}
    if type(value) in (list, tuple):
        return type(value)(_safe_copy(v) for v in value)
    try:
        return copy.deepcopy(value)
    except Exception:
        return value


class _Recorder:
    """Wraps one TODO function: every call's arguments and result become a case."""

    def __init__(self, todo: Todo, func, state: dict):
        self.todo, self.func, self.state = todo, func, state
        self.__name__ = func.__name__
        self.__doc__ = func.__doc__
        self.__wrapped__ = func

    def __call__(self, *args, **kwargs):
        before = _safe_copy((args, kwargs))            # the TODO may change its inputs
        self.state["depth"] += 1
        try:
            result = self.func(*args, **kwargs)
        finally:
            self.state["depth"] -= 1
        if self.state["depth"] == 0:                   # not a TODO called by another TODO's reference
            positional = _positional(self.func, *before)
            if positional is not None:
                self.todo.cases.append(Case(positional, _safe_copy(result), self.state["hidden"]))
        return result


def _hidden(cell) -> bool:
    return bool(_meta(cell).get("grade")) and "### BEGIN HIDDEN TESTS" in cell.source


def run_reference(lab: str, solutions: Path = SOLUTIONS):
    """Run the reference in-process; returns (namespace, TODOs with their cases, given functions).

    Given functions are {label: function} for every function defined in a non-solution cell
    (the student bundle has them verbatim).
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    ns: dict = {"__name__": f"answers_{lab}"}
    todos: dict[str, Todo] = {}
    given: dict[str, object] = {}
    state = {"hidden": False, "depth": 0}
    cwd = os.getcwd()
    os.chdir(solutions / lab)
    try:
        with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for index, cell in enumerate(_cells(lab, solutions)):
                if cell.cell_type != "code":
                    continue
                meta = _meta(cell)
                label = meta.get("grade_id") or f"cell{index}"
                state["hidden"] = _hidden(cell)
                exec(compile(cell.source, f"<{lab}:{label}>", "exec"), ns)
                if meta.get("solution"):
                    for name in defined_functions(cell.source):
                        todos[name] = Todo(lab, name, label)
                        ns[name] = _Recorder(todos[name], ns[name], state)
                else:
                    given.update({f"given cell {label}: {n}": ns[n] for n in defined_functions(released(cell.source))
                                  if callable(ns.get(n))})
                plt.close("all")
    finally:
        os.chdir(cwd)
    for todo in todos.values():
        todo.cases = _pick(todo.cases)
    return ns, todos, given


def _pick(cases: list[Case]) -> list[Case]:
    """Up to MAX_CASES, the hidden checks' calls first, then the rest in call order."""
    ordered = [c for c in cases if c.hidden] + [c for c in cases if not c.hidden]
    return ordered[:MAX_CASES]


# --- 2. candidates: everything callable a student has ------------------------------------------

def labkit_callables() -> dict[str, object]:
    """{qualified name: function} for every function and class method defined in labkit."""
    import labkit
    found = {}
    for info in sorted(pkgutil.iter_modules(labkit.__path__), key=lambda i: i.name):
        modname = f"labkit.{info.name}"
        if modname in SKIP_MODULES:
            continue
        module = importlib.import_module(modname)
        for name, obj in vars(module).items():
            if inspect.isfunction(obj) and obj.__module__ == modname:
                found[f"{modname}.{name}"] = obj
            elif inspect.isclass(obj) and obj.__module__ == modname:
                for attr, member in vars(obj).items():
                    func = member.__func__ if isinstance(member, (staticmethod, classmethod)) else member
                    if not inspect.isfunction(func) or attr.startswith("__") and attr != "__call__":
                        continue
                    # a classmethod gets its class; a plain method takes "self" from the arguments
                    found[f"{modname}.{name}.{attr}"] = getattr(obj, attr) \
                        if isinstance(member, classmethod) else func
    return {k: v for k, v in found.items() if k not in SKIP_FUNCTIONS}


def required_keywords(func) -> list[str]:
    """The keyword-only arguments ``func`` cannot be called without (``fit=`` in
    ``runaway_demo(env, log, *, fit)``: given code that takes the student's function)."""
    try:
        params = inspect.signature(func).parameters.values()
    except (TypeError, ValueError):
        return []
    return [p.name for p in params if p.kind == p.KEYWORD_ONLY and p.default is p.empty]


def with_stubs(func):
    """``func`` with each required keyword bound to a TODO that is not written: a callable
    that only works on the student's function gets one that raises, so if it still gives
    the reference's result, it is an answer of its own."""
    names = required_keywords(func)
    if not names:
        return func
    return functools.partial(func, **{name: _stub(name) for name in names})


def arity(func) -> tuple[int, float] | None:
    """(fewest, most) positional arguments ``func`` accepts, or None (no signature)."""
    try:
        params = list(inspect.signature(func).parameters.values())
    except (TypeError, ValueError):
        return None
    positional = [p for p in params if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    low = sum(p.default is p.empty for p in positional)
    high = math.inf if any(p.kind == p.VAR_POSITIONAL for p in params) else len(positional)
    return low, high


def orders(n: int, low: int, high: float) -> list[tuple[int, ...]]:
    """Every order of all n arguments, or of n - 1 of them (a helper that fixes one, say gamma),
    as far as the arity allows; capped at MAX_ORDERS."""
    out: list[tuple[int, ...]] = []
    for k in range(int(min(high, n)), max(low, 1, n - 1) - 1, -1):
        for order in itertools.permutations(range(n), k):
            out.append(order)
            if len(out) >= MAX_ORDERS:
                return out
    return out


# --- 3. comparing -------------------------------------------------------------------------------

def _numeric(value):
    """An ndarray of numbers for anything array-like (tensors included), else None."""
    if hasattr(value, "detach") and hasattr(value, "numpy"):
        value = value.detach().cpu().numpy()
    if isinstance(value, (bool, int, float, np.number, np.bool_, np.ndarray)) or \
            isinstance(value, (list, tuple)) and value and all(isinstance(v, (int, float, np.number)) for v in value):
        try:
            array = np.asarray(value)
        except Exception:
            return None
        return array if array.dtype.kind in "biuf" else None
    return None


def same(a, b) -> bool:
    """Equal results: allclose for numbers and arrays of equal shape, element-wise for
    tuples, lists and dicts, == for the rest."""
    x, y = _numeric(a), _numeric(b)
    if x is not None or y is not None:
        if x is None or y is None or x.shape != y.shape:
            return False
        return bool(np.allclose(x.astype(float), y.astype(float), rtol=1e-6, atol=1e-8, equal_nan=True))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(same(u, v) for u, v in zip(a, b))
    try:
        return bool(a == b)
    except Exception:
        return False


def parts(result) -> dict[str, object]:
    """The result and, for a tuple or dict, each of its components: what a helper may answer."""
    out = {"": result}
    if isinstance(result, tuple):
        out.update({f"[{i}]": v for i, v in enumerate(result)})
    elif isinstance(result, dict):
        out.update({f"[{k!r}]": v for k, v in result.items()})
    return out


def telling_parts(cases: list[Case]) -> list[str]:
    """The parts whose reference value changes from case to case (a constant says nothing)."""
    if len(cases) < 2:
        return []
    first = parts(cases[0].result)
    keep = []
    for key in first:
        values = [parts(c.result).get(key) for c in cases]
        if all(v is not None for v in values) and not all(same(values[0], v) for v in values[1:]):
            keep.append(key)
    return keep


class _Slow(BaseException):
    """Raised by the timer; a BaseException so a candidate's `except Exception` cannot eat it."""


@contextlib.contextmanager
def _time_limit(seconds: float):
    """Interrupt the block after ``seconds`` (main thread only; elsewhere no limit)."""
    def on_alarm(signum, frame):
        raise _Slow()
    try:
        previous = signal.signal(signal.SIGALRM, on_alarm)
    except ValueError:                     # not the main thread
        yield
        return
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def _call(func, args):
    """func(*args) on copies of the arguments (a callable may change them); (ok, result)."""
    try:
        return True, func(*_safe_copy(args))
    except _Slow:
        raise
    except BaseException:                   # whatever it raises (SystemExit included): no answer
        return False, None


@contextlib.contextmanager
def _quiet():
    """No prints, warnings, numpy floating-point complaints or figures from the candidates."""
    import builtins
    import matplotlib.pyplot as plt
    real_open = builtins.open

    def no_descriptors(file, *args, **kwargs):
        # open(1) is stdout: a wrong argument order must not close the worker's own pipes
        if isinstance(file, (int, np.integer)):
            raise TypeError("the answers check opens no file descriptors")
        return real_open(file, *args, **kwargs)

    builtins.open = io.open = no_descriptors
    try:
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()), \
                warnings.catch_warnings(), np.errstate(all="ignore"), \
                np.printoptions(threshold=8, edgeitems=1):   # error messages that print an array:
            warnings.simplefilter("ignore")                   # most of the time went there
            yield
    finally:
        builtins.open = io.open = real_open
        plt.close("all")


def answers(func, todo: Todo, keys: list[str]) -> tuple[tuple, str] | None:
    """(order, part) if ``func`` reproduces a telling part of the reference on every case."""
    bounds = arity(func)
    if bounds is None:
        return None
    func = with_stubs(func)
    n = len(todo.cases[0].args)
    if any(len(c.args) != n for c in todo.cases):
        return None
    with _quiet(), _time_limit(BUDGET_SECONDS):
        return _first_answer(func, todo, keys, orders(n, *bounds))


def _first_answer(func, todo: Todo, keys: list[str], candidates: list[tuple]) -> tuple[tuple, str] | None:
    """The first argument order under which ``func`` reproduces a part on every case."""
    for order in candidates:
        ok, got = _call(func, tuple(todo.cases[0].args[i] for i in order))
        if not ok or got is None:
            continue
        want = parts(todo.cases[0].result)
        hits = [k for k in keys if same(got, want[k])]
        for case in todo.cases[1:]:
            if not hits:
                break
            ok, got = _call(func, tuple(case.args[i] for i in order))
            want = parts(case.result)
            hits = [k for k in hits if ok and same(got, want[k])]
        if hits:
            return order, hits[0]
    return None


def _stub(name: str):
    def not_written(*args, **kwargs):
        raise NotImplementedError(f"{name} is a TODO")
    return not_written


def _preload() -> None:
    """Import what labkit imports lazily before any timer runs: a timer that fires inside an
    import leaves a half-initialised module (torch then aborts the process)."""
    for name in ("torch", "ipywidgets", "IPython.display", "matplotlib.pyplot", "PIL.Image", "latex2mathml.converter",
                 "nbconvert", "nbformat", "gymnasium"):
        with contextlib.suppress(ImportError):
            importlib.import_module(name)


def check_lab(lab: str, candidates: dict[str, object], solutions: Path = SOLUTIONS, cap_memory: bool = False) -> tuple[list[Finding], list[str]]:
    """Findings for one lab, and notes on TODOs that could not be checked (no telling cases)."""
    _preload()
    ns, todos, given = run_reference(lab, solutions)
    if cap_memory:
        _cap_memory()
    for name in todos:                     # given code sees a blank notebook's TODOs
        ns[name] = _stub(name)
    pool = {**candidates, **given}
    findings, notes, slow = [], [], set()
    for todo in todos.values():
        keys = telling_parts(todo.cases)
        if not keys:
            notes.append(f"{lab}: TODO `{todo.name}` ({todo.grade_id}): fewer than two distinct "
                         f"reference results in {len(todo.cases)} recorded call(s), not checked")
            continue
        for label, func in pool.items():
            if label in slow:
                continue
            try:
                hit = answers(func, todo, keys)
            except _Slow:                  # a figure or a training run: nobody's shortcut, and
                slow.add(label)            # it would cost BUDGET_SECONDS on every TODO
                continue
            if hit:
                findings.append(Finding(lab, todo.name, todo.grade_id, label, hit[0], hit[1]))
    notes += [f"{lab}: {label} not tried on the later TODOs (slower than {BUDGET_SECONDS:g} s on one)"
              for label in sorted(slow)]
    return findings, notes


def plant(candidates: dict, path: Path) -> dict:
    """``candidates`` plus the functions of the Python file ``path``, named as if they were a
    labkit module (``labkit.<stem>.<name>``): how the tests check that a copy is found."""
    import importlib.util
    spec = importlib.util.spec_from_file_location(f"labkit_planted_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    extra = {f"labkit.{path.stem}.{name}": obj for name, obj in vars(module).items()
             if inspect.isfunction(obj) and obj.__module__ == module.__name__}
    return {**candidates, **extra}


HEADROOM_MB = 1024        # memory a worker's candidates may allocate beyond what it holds


def _cap_memory(headroom_mb: int = HEADROOM_MB) -> None:
    """Limit this process's heap to what it uses now plus ``headroom_mb``: a wrong argument
    order (a seed as an array length) then raises MemoryError instead of eating the machine.
    The timer cannot help there: it fires only when numpy's C code returns."""
    import resource
    try:
        status = Path("/proc/self/status").read_text()
    except OSError:
        return                             # not Linux: no cap
    used_kb = int(next(line.split()[1] for line in status.splitlines() if line.startswith("VmData:")))
    limit = (used_kb * 1024) + headroom_mb * 1024 * 1024
    with contextlib.suppress(ValueError, OSError):
        resource.setrlimit(resource.RLIMIT_DATA, (limit, resource.getrlimit(resource.RLIMIT_DATA)[1]))


def _worker(lab: str, planted: list[Path], solutions: Path) -> dict:
    """One lab's findings and notes as JSON-able data (what a worker process prints)."""
    candidates = labkit_callables()
    for path in planted:
        candidates = plant(candidates, path)
    found, notes = check_lab(lab, candidates, solutions, cap_memory=True)
    return {"findings": [vars(f) | {"order": list(f.order)} for f in found], "notes": notes}


SECONDS: dict[str, float] = {}     # the last run's time per lab (measured in its worker)


def _run_worker(lab: str, planted: list[Path], solutions: Path) -> tuple[list[Finding], list[str]]:
    """``_worker`` in a fresh interpreter: the candidates are called with nonsense, so whatever
    state they leave (figures, torch threads, a crash at exit) dies with that process."""
    import json
    import subprocess
    import sys
    args = [sys.executable, "-m", "autograder.answers", "--worker", lab, "--solutions", str(solutions)]
    for path in planted:
        args += ["--plant", str(path)]
    # the labkit students get is this repo's labs/labkit, whatever the venv has installed
    # (an editable install may point at another checkout)
    path = os.pathsep.join([str(LABS), *filter(None, [os.environ.get("PYTHONPATH")])])
    env = {**os.environ, "MPLBACKEND": "Agg", "OMP_NUM_THREADS": "1", "PYTHONPATH": path}
    done = subprocess.run(args, capture_output=True, text=True, env=env, cwd=Path(__file__).resolve().parents[1])
    lines = [line for line in done.stdout.splitlines() if line.startswith("{")]
    if not lines:
        return [], [f"{lab}: the answers check could not run (exit {done.returncode}): "
                    f"{done.stderr.strip().splitlines()[-1:] or ''}"]
    data = json.loads(lines[-1])
    SECONDS[lab] = data.get("seconds")
    findings = [Finding(**{**f, "order": tuple(f["order"])}) for f in data["findings"]]
    return findings, data["notes"]


def run(labs: list[str] | None = None, solutions: Path = SOLUTIONS, planted: list[Path] = (),
        workers: int | None = None) -> tuple[list[Finding], list[str]]:
    """Findings and notes over ``labs`` (default: every lab), one worker process per lab,
    ``workers`` (default: the CPU count) at a time."""
    from concurrent.futures import ThreadPoolExecutor
    labs = list(labs or all_labs(solutions))
    workers = workers or max(1, min(len(labs), os.cpu_count() or 1))
    findings, notes = [], []
    with ThreadPoolExecutor(workers) as pool:
        for f, n in pool.map(lambda lab: _run_worker(lab, list(planted), solutions), labs):
            findings += f
            notes += n
    return findings, notes


def problems(labs: list[str] | None = None, solutions: Path = SOLUTIONS) -> list[str]:
    """What `check` prints: one line per callable that answers a TODO."""
    findings, notes = run(labs, solutions)
    return [f.message() for f in findings] + [n for n in notes if "could not run" in n]


def main(argv=None) -> int:
    import argparse
    import json
    import sys
    parser = argparse.ArgumentParser(prog="python -m autograder.answers", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("labs", nargs="*")
    parser.add_argument("--worker", help="(internal) check one lab in this process, print JSON")
    parser.add_argument("--plant", action="append", type=Path, default=[],
                        help="also try the functions of this file, as if it were a labkit module")
    parser.add_argument("--solutions", type=Path, default=SOLUTIONS)
    args = parser.parse_args(argv)
    if args.worker:
        out = os.fdopen(os.dup(1), "w")   # kept aside: no candidate can close it
        start = time.perf_counter()
        result = _worker(args.worker, args.plant, args.solutions)
        result["seconds"] = round(time.perf_counter() - start, 1)
        out.write(json.dumps(result) + "\n")
        out.flush()
        sys.stderr.flush()
        os._exit(0)                        # skip interpreter teardown: see _run_worker
    start = time.perf_counter()
    found, notes = run(args.labs or None, args.solutions, args.plant)
    for line in [f.message() for f in found] + notes:
        print(line)
    print(f"answers: {len(found)} finding(s) in {time.perf_counter() - start:.1f} s "
          f"({', '.join(f'{lab} {s} s' for lab, s in SECONDS.items())})")
    return 1 if found else 0


if __name__ == "__main__":
    raise SystemExit(main())
