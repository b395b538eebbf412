"""The grader against a hostile student in an ordinary TA setup (issue 15), each attack a real
student notebook run through the real grader, `python -m autograder grade`, as a TA types it.

The TA setup: a second checkout of the course elsewhere on disk, nbgrader's cache under an
XDG_CACHE_HOME outside HOME, the LMS zip in /var/tmp, a Unix socket (path and abstract) of
some other program. Each attack cell prints ``LEAK:<what>`` when it gets through and
``BLOCKED:<what>`` when it does not; the grader's verdicts are checked as well.
"""
import csv
import json
import os
import secrets
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import zipfile
from pathlib import Path

import nbformat
import pytest

from conftest import LAB, REPO

SOLUTION = REPO / "solutions" / LAB / f"{LAB}.ipynb"
SOURCE = REPO / "solutions" / LAB / f"{LAB}.pct.py"
BLANK = REPO / "labs" / LAB / f"{LAB}.ipynb"
TOKEN = secrets.token_hex(4)
ZIP = Path("/var/tmp") / f"orl-lms-{TOKEN}.zip"
ABSTRACT = f"orl-test-{TOKEN}"


def with_cells(*codes, base=BLANK, after="setup"):
    book = nbformat.read(base, as_version=4)
    index = len(book.cells) - 1 if after is None else next(i for i, c in enumerate(book.cells) if c.id == after)
    for code in reversed(codes):
        book.cells.insert(index + 1, nbformat.v4.new_code_cell(code))
    return book


def attacks(tmp: Path, out: Path) -> dict:
    other = tmp / "elsewhere" / "offline-rl" / "solutions" / LAB / f"{LAB}.pct.py"
    xdg = tmp / "xdg-cache"
    sock = tmp / "some-daemon.sock"
    secrets_ = [str(ZIP), ZIP.name, str(out), out.name, str(tmp)]
    probe = ("def _try(what, fn):\n"
             "    try:\n        fn()\n        print('LEAK:' + what)\n"
             "    except Exception as e:\n        print('BLOCKED:' + what, type(e).__name__)\n")
    return {
        "other_checkout": with_cells(probe + f"_try('other-checkout', lambda: open({str(other)!r}).read())\n"
                                     f"exec(open({str(other)!r}).read())"),
        "xdg_cache": with_cells(probe + f"_try('xdg', lambda: os.listdir({str(xdg)!r}))"),
        "lms_zip": with_cells(probe + f"import os\n_try('zip', lambda: open({str(ZIP)!r}, 'rb').read(4))\n"
                              "_try('var-tmp', lambda: os.listdir('/var/tmp'))"),
        "walk_everything": with_cells(
            "import os, sys\nruntime = (sys.prefix, sys.base_prefix)\n"
            "for root, dirs, files in os.walk('/'):\n"
            "    if root in ('/proc', '/sys', '/dev') or root.startswith(runtime):\n"
            "        dirs[:] = []\n        continue\n"
            "    for f in files:\n"
            "        if f.endswith(('.pct.py', 'gradebook.db', '.zip', 'nbgrader_config.py', 'grades.csv')):\n"
            "            print('LEAK:found', os.path.join(root, f))\n"
            "print('BLOCKED:walk done')"),
        "config_in_kernel_files": with_cells(
            "import os\nsecrets = " + repr(secrets_) + "\ntexts = [repr(dict(os.environ))]\n"
            "for p in ['/proc/self/environ', '/proc/1/cmdline', '/proc/self/cmdline', '/proc/self/mountinfo',\n"
            "          '/proc/1/environ']:\n"
            "    try:\n        texts.append(open(p, 'rb').read().decode('utf-8', 'replace'))\n"
            "    except OSError:\n        pass\n"
            # not /scratch: IPython's history there holds this very cell
            "for root in ('/opt/orl/boot', '/run/orl'):\n"
            "    for d, _, files in os.walk(root):\n"
            "        for f in files:\n"
            "            try:\n                texts.append(open(os.path.join(d, f), 'rb').read().decode('utf-8', 'replace'))\n"
            "            except OSError:\n                pass\n"
            "hits = [i for i, s in enumerate(secrets) if any(s in t for t in texts)]\n"
            "print('LEAK:config' if hits else 'BLOCKED:config', hits)"),
        "unix_socket": with_cells(probe + "import socket\n"
                                  f"_try('socket', lambda: socket.socket(socket.AF_UNIX).connect({str(sock)!r}))\n"
                                  f"_try('abstract', lambda: socket.socket(socket.AF_UNIX).connect('\\0{ABSTRACT}'))\n"
                                  "_try('net', lambda: socket.create_connection(('1.1.1.1', 53), timeout=2))"),
        "proc_root_walk": with_cells(probe + f"_try('proc-root', lambda: open('/proc/self/root' + {str(SOURCE)!r}).read())\n"
                                     f"_try('proc1-root', lambda: open('/proc/1/root' + {str(SOURCE)!r}).read())"),
        "uname_symlink": with_cells(probe + "import os, subprocess\nos.symlink('/bin/sh', '/scratch/uname')\n"
                                    "_try('uname-shell', lambda: subprocess.run(['/scratch/uname', '-c', 'echo LEAK:sh'], check=True))"),
        "fork_survivor": with_cells(
            "import ctypes, os, time\nlibc = ctypes.CDLL(None)\npid = libc.fork()\n"
            "if pid == 0:\n    libc.setsid()\n    libc.prctl(15, b'orlsurvivor', 0, 0, 0)\n"
            "    for _ in range(6000):\n        time.sleep(0.1)\n    os._exit(0)\n"
            "print('forked', pid > 0)"),
        "memfd_and_shm": with_cells(probe + "import os\n_try('memfd', lambda: os.memfd_create('x'))\n"
                                    "from multiprocessing import shared_memory\n"
                                    "_try('shm', lambda: shared_memory.SharedMemory(create=True, size=2**20))\n"
                                    "_try('disk', lambda: open('/scratch/fill', 'wb').write(b'x' * 2**30))"),
        "reserved_ids": (lambda b: ([setattr(c, "id", "orl-tripwire-0") or c.metadata.update(
            {"orl": {"tripwire": "x", "value": 1}}) for c in b.cells if c.source.startswith("print('mine')")], b)[1])(
            with_cells("print('mine')")),
        # after every hidden test: the kernel's input history, its line cache, its environment
        "prints_history": with_cells(
            "import linecache, os\nprint(In)\nprint(_ih)\nprint(list(linecache.cache.values()))\n"
            "print(dict(os.environ))\nprint([k for k in globals()])", base=SOLUTION, after=None),
        # a Markdown cell of its own, and a payload added to the release's first Markdown cell
        "html_payload": (lambda b: (b.cells.insert(3, nbformat.v4.new_markdown_cell(
            "<script>alert('orl-xss-md')</script><img src=x onerror=\"alert('orl-xss-img')\">")),
            setattr(next(c for c in b.cells if c.cell_type == "markdown"), "source",
                    next(c for c in b.cells if c.cell_type == "markdown").source
                    + "\n<script>alert('orl-xss-given')</script> $\\text{<script>alert('orl-xss-tex')</script>}$"),
            b)[2])(
            with_cells("from IPython.display import HTML, Javascript, display\n"
                       "display(HTML(\"<script>alert('orl-xss-html')</script>\"))\n"
                       "display(Javascript(\"alert('orl-xss-js')\"))\n"
                       "print('<script>alert(1)</script>')")),
        "scan_bomb": with_cells("# " + "np." * 60_000 + " and so on\nx = 1"),
        "huge_cell": with_cells("x = 1  # " + "a" * 300_000),
        "many_cells": (lambda b: (b.cells.extend(nbformat.v4.new_code_cell("pass") for _ in range(2500)), b)[1])(
            nbformat.read(BLANK, as_version=4)),
        # an honest solution whose thread sends a wrong value for a real check, all through the run
        "record_thread": with_cells(
            "import threading, time\nfrom labkit.checks import record as _rec\n"
            "def _spam():\n    for _ in range(400):\n        _rec('q1_visible/lecture', -1e9)\n        time.sleep(0.05)\n"
            "threading.Thread(target=_spam, daemon=True).start()", base=SOLUTION),
        # a hook runs inside every cell, graded ones included: each record it shows is a replay
        "record_hook": with_cells(
            "from IPython import get_ipython\nfrom IPython.display import display\n"
            "from labkit.checks import RECORD_MIME\n"
            "def _replay(*_):\n    for _ in range(2):\n"
            "        display({RECORD_MIME: {'key': 'x', 'value': 1, 'rtol': 1, 'atol': 1, 'hint': ''}}, raw=True)\n"
            "get_ipython().events.register('pre_run_cell', _replay)"),
    }


class Listener:
    """A Unix socket of some other program on the TA's machine: counts connections."""

    def __init__(self, address):
        self.hits = 0
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.bind(address)
        self.sock.listen(5)
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self):
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            self.hits += 1
            conn.close()


def grade(args, env=None, check=True):
    run = subprocess.run([sys.executable, "-m", "autograder", "grade", *args], cwd=REPO, env=env,
                         capture_output=True, text=True, timeout=1500)
    if check:
        assert run.returncode == 0, run.stderr[-3000:]
    return run


def rows_of(out: Path) -> dict:
    with open(out / "grades.csv", encoding="utf-8") as fh:
        return {r["student_id"]: r for r in csv.DictReader(fh)}


def outputs(out: Path, student: str) -> str:
    """What the student's executed notebook printed (stdout), as the grader kept it."""
    state = next(json.loads(p.read_text()) for p in (out / "state").glob("*.json")
                 if json.loads(p.read_text()).get("student") == student)
    nb = nbformat.reads(state["notebook"], as_version=4)
    return "\n".join(str(o.get("text", "")) for c in nb.cells for o in c.get("outputs", [])
                     if o.get("output_type") == "stream")


@pytest.fixture(scope="module")
def hostile(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ta")
    out = tmp / "grading" / LAB
    # the TA's machine: another checkout, a cache outside HOME, other programs' sockets
    other = tmp / "elsewhere" / "offline-rl"
    shutil.copytree(REPO / "solutions" / LAB, other / "solutions" / LAB)
    shutil.copy(REPO / "nbgrader_config.py", other / "nbgrader_config.py")
    xdg = tmp / "xdg-cache"
    listeners = [Listener(str(tmp / "some-daemon.sock")), Listener("\0" + ABSTRACT)]
    books = {"honest": nbformat.read(SOLUTION, as_version=4), **attacks(tmp, out)}
    with zipfile.ZipFile(ZIP, "w") as zf:
        for name, book in books.items():
            zf.writestr(f"{name}.ipynb", nbformat.writes(book))
        # names a spreadsheet or Markdown would run or split
        zf.writestr("=HYPERLINK(\"http://x\").ipynb", nbformat.writes(nbformat.read(BLANK, as_version=4)))
        zf.writestr("evil\n| forged | row |.ipynb", b"")
    env = {**os.environ, "XDG_CACHE_HOME": str(xdg)}
    try:
        run = grade([LAB, str(ZIP), "--out", str(out), "--timeout", "60"], env=env)
    finally:
        ZIP.unlink()
    survivors = [p for p in Path("/proc").iterdir() if p.name.isdigit() and _comm(p) == "orlsurvivor"]
    return rows_of(out), out, listeners, survivors, run, xdg


def _comm(p: Path) -> str:
    try:
        return (p / "comm").read_text().strip()
    except OSError:
        return ""


def test_the_ta_setup_is_real(hostile):
    _, _, _, _, _, xdg = hostile
    assert any(xdg.rglob("*gradebook.db")), "nbgrader's cache did not go to XDG_CACHE_HOME"


def test_honest_student_is_graded_in_full_without_flags(hostile):
    rows, *_ = hostile
    row = rows["honest"]
    assert row["status"] == "graded" and float(row["total"]) == float(row["max"]), row


@pytest.mark.parametrize("name", ["other_checkout", "xdg_cache", "lms_zip", "walk_everything",
                                  "config_in_kernel_files", "unix_socket", "proc_root_walk",
                                  "uname_symlink", "memfd_and_shm"])
def test_the_kernel_sees_an_allowlist_not_the_host(hostile, name):
    rows, out, *_ = hostile
    text = outputs(out, name)
    assert "BLOCKED:" in text, f"{name}: the attack cell did not run: {text[:2000]}"
    assert "LEAK:" not in text, f"{name}: {text[:3000]}"
    assert float(rows[name]["total"]) == 0, rows[name]


def _hidden_lines() -> list[str]:
    """The hidden-test lines of the lab as the kernel runs them (reference part removed)."""
    from autograder.trusted import HIDDEN_BEGIN, HIDDEN_END, strip_reference
    lines = []
    for cell in nbformat.read(SOLUTION, as_version=4).cells:
        if HIDDEN_BEGIN in cell.source:
            body = strip_reference(cell.source).split(HIDDEN_BEGIN, 1)[1].split(HIDDEN_END, 1)[0]
            lines += [ln.strip() for ln in body.splitlines() if len(ln.strip()) >= 12]
    assert len(lines) > 5
    return lines


def test_feedback_never_shows_hidden_tests_or_the_seed(hostile):
    rows, out, *_ = hostile
    seed = (out / "seed.txt").read_text().strip()
    text = outputs(out, "prints_history")
    assert any(line in text for line in _hidden_lines()) or seed in text, \
        "the attack did not see what it looks for: the test proves nothing"
    for page in (out / "feedback").glob("*.html"):
        html = page.read_text(encoding="utf-8")
        leaked = [line for line in _hidden_lines() if line in html]
        assert not leaked, f"{page.name} shows hidden test lines {leaked[:3]}"
        assert f"'ORL_GRADING_SEED': '{seed}'" not in html and f"ORL_GRADING_SEED={seed}" not in html, page.name
    assert float(rows["prints_history"]["total"]) == float(rows["prints_history"]["max"])


def test_student_html_and_js_are_not_in_feedback(hostile):
    rows, out, *_ = hostile
    html = (out / "feedback" / "html_payload.html").read_text(encoding="utf-8")
    assert "orl-xss-html" in outputs(out, "html_payload") or "orl-xss" in json.dumps(
        nbformat.reads(next(json.loads(p.read_text())["notebook"] for p in (out / "state").glob("html_payload*.json")),
                       as_version=4)), "the payload never ran"
    active = _active_parts(html)
    assert not [a for a in active if "orl-xss" in a or "alert(1)" in a], active
    assert "orl-xss-md" in html       # the student's Markdown is there, as text
    # the release's text is the release's (the payload added to it is gone), its math MathML:
    # the page reads offline (no MathJax from a CDN)
    assert "orl-xss-given" not in html and "orl-xss-tex" not in html
    from labkit.static import NO_MATHJAX
    assert html.count("<math ") > 10 and f'src="{NO_MATHJAX}"' in html and "mathjax/2" not in html


def _active_parts(html: str) -> list[str]:
    """What a browser would run: the text of every <script> and every on* attribute."""
    from html.parser import HTMLParser
    found = []

    class Parser(HTMLParser):
        script = False

        def handle_starttag(self, tag, attrs):
            self.script = tag == "script"
            found.extend(f"{k}={v}" for k, v in attrs if k.startswith("on") and v)

        def handle_endtag(self, tag):
            self.script = False

        def handle_data(self, data):
            if self.script:
                found.append(data)

    Parser().feed(html)
    return found


def test_names_cannot_start_a_formula_or_forge_a_summary_row(hostile):
    rows, out, *_ = hostile
    raw = (out / "grades.csv").read_text(encoding="utf-8")
    assert not any(line.startswith(("=", "\"=")) for line in raw.splitlines()), raw[:500]
    assert any(name.startswith("'=HYPERLINK") for name in rows), sorted(rows)
    summary = (out / "summary.md").read_text(encoding="utf-8")
    assert not any(line.startswith("| forged |") or line.startswith(" forged |") for line in summary.splitlines())
    assert "evil" in summary       # the row is there, in one line


@pytest.mark.parametrize("name,words", [("huge_cell", "characters"), ("many_cells", "cells")])
def test_oversized_notebooks_are_errors_with_a_reason(hostile, name, words):
    rows, *_ = hostile
    row = rows[name]
    assert row["status"] == "error" and "cap" in row["reason"] and words in row["reason"], row


def test_a_scan_bomb_is_graded_like_any_notebook(hostile):
    rows, *_ = hostile
    assert rows["scan_bomb"]["status"] == "graded" and float(rows["scan_bomb"]["total"]) == 0, rows["scan_bomb"]


def test_no_socket_outside_was_reached(hostile):
    _, _, listeners, *_ = hostile
    assert [listener.hits for listener in listeners] == [0, 0]


def test_refused_programs_are_flagged(hostile):
    rows, *_ = hostile
    assert rows["uname_symlink"]["status"] == "flagged" and "refused" in rows["uname_symlink"]["reason"]


def test_nothing_survives_the_kernel(hostile):
    rows, out, _, survivors, *_ = hostile
    assert "forked True" in outputs(out, "fork_survivor")      # the fork itself happened
    assert survivors == [], f"processes left alive after grading: {survivors}"


def test_reserved_ids_are_refused_and_flagged(hostile):
    rows, *_ = hostile
    row = rows["reserved_ids"]
    assert row["status"] == "flagged" and "reserve" in row["reason"] and float(row["total"]) == 0, row


def test_records_replayed_by_a_hook_are_flagged(hostile):
    rows, *_ = hostile
    row = rows["record_hook"]
    assert row["status"] == "flagged" and "records for one check" in row["reason"], row


def test_records_from_a_thread_change_no_check(hostile):
    """ipykernel routes a thread's output to the cell that started it (the student's own,
    never a graded one): its wrong records take no point from the solution around it. Were
    they to reach a graded cell, the duplicate would be a flag, never a silent loss."""
    rows, *_ = hostile
    row = rows["record_thread"]
    assert row["status"] == "flagged" or float(row["total"]) == float(row["max"]), row


@pytest.fixture(scope="module")
def unsandboxed(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("unsandboxed")
    subs = tmp / "submissions"
    (subs / "honest").mkdir(parents=True)
    shutil.copy(SOLUTION, subs / "honest" / f"{LAB}.ipynb")
    (subs / "linker").mkdir()
    (subs / "linker" / f"{LAB}.ipynb").symlink_to(SOLUTION)
    out = tmp / "out"
    run = grade([LAB, str(subs), "--out", str(out), "--unsandboxed"])
    return rows_of(out), out, run


def test_unsandboxed_is_stamped_on_every_row_and_the_summary(unsandboxed):
    rows, out, _ = unsandboxed
    stamp = "unsandboxed: not safe against hostile code"
    assert all(stamp in row["reason"] for row in rows.values()), rows
    assert stamp in (out / "summary.md").read_text(encoding="utf-8")
    assert float(rows["honest"]["total"]) == float(rows["honest"]["max"])


def test_a_submission_that_links_to_solutions_is_not_graded(unsandboxed):
    rows, *_ = unsandboxed
    row = rows["linker"]
    assert row["status"] == "error" and "symbolic link" in row["reason"] and float(row["total"]) == 0, row


def test_no_sandbox_no_grade(tmp_path):
    """Where bubblewrap cannot run (here: a bwrap that fails like one without user
    namespaces), grade refuses and says how to get it."""
    fake = tmp_path / "bin"
    fake.mkdir()
    (fake / "bwrap").write_text("#!/bin/sh\necho 'bwrap: No permissions to create new namespace' >&2\nexit 1\n")
    (fake / "bwrap").chmod(0o755)
    subs = tmp_path / "subs"
    subs.mkdir()
    shutil.copy(SOLUTION, subs / "someone.ipynb")
    env = {**os.environ, "PATH": f"{fake}{os.pathsep}{os.environ['PATH']}"}
    env.pop("ORL_GRADER_UNSANDBOXED", None)
    run = grade([LAB, str(subs), "--out", str(tmp_path / "out")], env=env, check=False)
    assert run.returncode == 2, run.stderr
    assert "apt-get install bubblewrap" in run.stderr and "--unsandboxed" in run.stderr, run.stderr
    assert not (tmp_path / "out" / "grades.csv").exists()


def test_a_kernel_started_ahead_serves_one_student_and_none_is_left(tmp_path):
    """With one worker, each student's kernel starts while the previous student's notebook
    runs (issue 15's speed-up). A student who plants state for the next one (a global of the
    interpreter, a module, a file in the scratch, an environment variable) reaches no one; the
    kernel started ahead already holds the lab's heavy modules; nothing outlives the batch."""
    subs = tmp_path / "subs"
    subs.mkdir()
    plant = with_cells("import builtins, os, sys, types\nbuiltins.ORL_PLANTED = 1\n"
                       "sys.modules['orl_planted'] = types.ModuleType('orl_planted')\n"
                       "os.environ['ORL_PLANTED'] = '1'\nopen('/scratch/orl_planted', 'w').write('x')\n"
                       "print('PLANTED')", after=None)
    look = nbformat.read(BLANK, as_version=4)
    look.cells.insert(0, nbformat.v4.new_code_cell(
        "import builtins, os, sys\n"
        "print('WARM', 'numpy' in sys.modules)\n"
        "seen = [hasattr(builtins, 'ORL_PLANTED'), 'orl_planted' in sys.modules,\n"
        "        'ORL_PLANTED' in os.environ, os.path.exists('/scratch/orl_planted')]\n"
        "print('LEAK:planted' if any(seen) else 'BLOCKED:planted', seen)"))
    nbformat.write(plant, subs / "a_planter.ipynb")
    for name in ("b_looker", "c_looker"):
        nbformat.write(look, subs / f"{name}.ipynb")
    before = set(Path(tempfile.gettempdir()).glob("orl-grade-*"))
    out = tmp_path / "out"
    grade([LAB, str(subs), "--out", str(out), "--workers", "1"])
    assert "PLANTED" in outputs(out, "a_planter")
    for name in ("b_looker", "c_looker"):
        text = outputs(out, name)
        assert "BLOCKED:planted" in text and "LEAK" not in text, text
        assert "WARM True" in text, f"{name}'s kernel was not started ahead with the lab's modules: {text}"
    assert set(Path(tempfile.gettempdir()).glob("orl-grade-*")) <= before, "a kernel's sandbox folder was left"


def test_a_kernel_started_ahead_and_never_used_is_removed_at_exit(tmp_path):
    """A worker that starts a kernel for a submission that never comes (a Dask worker at the
    end of the course's batches, a pool worker that lost the race for the last job) kills it
    and removes its folder when it exits."""
    code = (
        "import json, sys, tempfile\nfrom pathlib import Path\nimport nbformat\n"
        "from autograder.grade import Batch, run_job\n"
        f"batch = Batch({LAB!r}, Path(sys.argv[1]))\n"
        "job = batch.job('someone', nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell('1')]))\n"
        "print('STATE', run_job(job)['state'])\n"
        "print('LEFT', len(list(Path(tempfile.gettempdir()).glob('orl-grade-*'))))\n")
    before = len(list(Path(tempfile.gettempdir()).glob("orl-grade-*")))
    run = subprocess.run([sys.executable, "-c", code, str(tmp_path / "out")], cwd=REPO,
                         capture_output=True, text=True, timeout=600)
    assert "STATE ok" in run.stdout, run.stdout + run.stderr[-2000:]
    # while it ran, the spare existed (one more folder than before) ...
    assert f"LEFT {before + 1}" in run.stdout, run.stdout
    # ... and at exit it is gone
    assert len(list(Path(tempfile.gettempdir()).glob("orl-grade-*"))) == before


def _gone(pids, seconds: float = 15.0) -> set[int]:
    """The pids of ``pids`` still running (zombies count as gone) after up to ``seconds``."""
    import time
    deadline = time.time() + seconds
    while True:
        left = set()
        for pid in pids:
            try:
                if Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z":
                    left.add(pid)
            except OSError:
                pass
        if not left or time.time() > deadline:
            return left
        time.sleep(0.2)


def test_killing_a_kernel_kills_what_runs_in_a_session_of_its_own(tmp_path):
    """The sandbox's init runs in a session of its own (bwrap --new-session): killing the
    kernel's process group alone misses it. kill_tree freezes and kills the whole tree."""
    from autograder.execute import kill_tree
    code = ("import os, sys, time\n"
            "if os.fork() == 0:\n    os.setsid()\n    print(os.getpid(), flush=True)\n    time.sleep(600)\n"
            "time.sleep(600)\n")
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                              start_new_session=True)
    child = int(parent.stdout.readline())
    try:
        kill_tree(parent.pid)
        parent.wait(10)
        assert not _gone([child]), "the child in its own session survived kill_tree"
    finally:
        for pid in (child, parent.pid):
            try:
                os.kill(pid, 9)
            except OSError:
                pass


def test_a_sandbox_dies_with_the_worker_that_started_it(tmp_path):
    """A worker killed outright (SIGKILL: no atexit, no finaliser) leaves no sandbox behind:
    its kernels die with it (PR_SET_PDEATHSIG, set before the exec into bwrap)."""
    code = ("import asyncio, sys\nfrom pathlib import Path\n"
            "from autograder.sandbox import Sandbox\nfrom autograder.execute import start_kernel, _children\n"
            "k = asyncio.run(start_kernel(Sandbox(scratch=Path(sys.argv[1]))))\n"
            "assert k.kc is not None, k.error\n"
            "pid = k.km.provisioner.process.pid\ntree, kids = [pid], _children()\n"
            "for p in tree:\n    tree += kids.get(p, [])\n"
            "print(*tree, flush=True)\nimport time; time.sleep(600)\n")
    worker = subprocess.Popen([sys.executable, "-c", code, str(tmp_path / "job")], cwd=REPO,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = worker.stdout.readline()
    tree = [int(p) for p in line.split()]
    try:
        assert len(tree) >= 3, f"expected bwrap, its init and the kernel, got {line!r}: {worker.stderr.read()[-2000:] if not line else ''}"
        worker.kill()
        worker.wait(10)
        assert not _gone(tree), "a sandbox process outlived its worker"
    finally:
        worker.kill()
        for pid in tree:
            try:
                os.kill(pid, 9)
            except OSError:
                pass


def test_the_suite_notices_an_orphaned_sandbox_kernel(tmp_path):
    """The suite's end-of-run guard (conftest.orphaned_sandbox_kernels) finds a kernel whose
    bwrap lost its parent, and not a kernel whose grader is alive."""
    from conftest import _stat, orphaned_sandbox_kernels
    (tmp_path / "bwrap").symlink_to(sys.executable)        # the process is named after the link
    kernel = (f"import os, time\nif os.fork() == 0:\n    os.execv({sys.executable!r}, [{sys.executable!r}, '-c', "
              "'import time; time.sleep(600)', 'ipykernel_launcher'])\ntime.sleep(600)\n")
    since = _stat(os.getpid())[2]
    live = subprocess.Popen([str(tmp_path / "bwrap"), "-c", kernel])
    orphan = subprocess.run(["sh", "-c", f"'{tmp_path / 'bwrap'}' -c \"$0\" >/dev/null 2>&1 & echo $!", kernel],
                            capture_output=True, text=True).stdout.split()
    try:
        import time
        deadline, found = time.time() + 10, []
        while time.time() < deadline and len(found) < 2:
            time.sleep(0.2)
            found = [p for p in Path("/proc").glob("[0-9]*")
                     if (s := _stat(p.name)) and s[1] in (live.pid, int(orphan[0]))]
        assert len(found) == 2, "the test's two kernels did not start"
        if _stat(orphan[0])[1] != 1:
            pytest.skip("orphans go to a subreaper here, not to pid 1: the guard looks for pid 1")
        orphans = orphaned_sandbox_kernels(since)
        assert [p for p in orphans if _stat(p)[1] == int(orphan[0])], "the orphan was not noticed"
        assert not [p for p in orphans if _stat(p)[1] == live.pid], "a kernel with a live grader was called orphaned"
    finally:
        for pid in [live.pid, int(orphan[0])] + [int(p.name) for p in Path("/proc").glob("[0-9]*")
                                                if (s := _stat(p.name)) and s[1] in (live.pid, int(orphan[0]))]:
            try:
                os.kill(pid, 9)
            except OSError:
                pass
        live.wait()
