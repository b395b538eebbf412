"""The README's instructor commands (the block after "In short:"), parsed from README.md and run
exactly as printed (relative paths, default options), in the order printed, from a scratch copy
of the repo root: each exits 0 and leaves what it says. `terms check --n 50` is run as printed
by tests/test_claims.py (it is the suite's slowest claim test; running it twice buys nothing).

Two things differ from an instructor's shell, both on purpose: `.venv` in the copy is a symlink
to the repo's, whose editable install points at the repo, so PYTHONPATH names the copy's
`labs/` (its labkit, hence its data/); and the copy is a scratch folder, so a build of another
term never rewrites the repo's own labs/ and data/.
"""
import json
import re
import shutil
import subprocess
import zipfile

import pytest

from conftest import REPO

SKIP = {".git", ".venv", "work", "grading", "submissions", "artifacts", "__pycache__", ".pytest_cache"}
ELSEWHERE = {"terms check --n 50": "tests/test_claims.py"}    # run as printed by another test


def instructor_commands() -> list[str]:
    """Every command line of the README's instructor block, as printed."""
    text = (REPO / "README.md").read_text(encoding="utf-8")
    block = re.search(r"```bash\n(.*?)```", text.split("In short:", 1)[1], flags=re.S).group(1)
    lines = [line.split("#", 1)[0].strip() for line in block.splitlines()]
    return [line for line in lines if line]


def _args(command: str) -> str:
    return command.split("-m autograder", 1)[1].strip()


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    root = tmp_path_factory.mktemp("instructor")
    for entry in REPO.iterdir():
        if entry.name in SKIP or entry.suffix == ".zip":
            continue
        if entry.is_dir():
            shutil.copytree(entry, root / entry.name, ignore=shutil.ignore_patterns(*SKIP))
        else:
            shutil.copy2(entry, root / entry.name)
    (root / ".venv").symlink_to(REPO / ".venv")
    return root


@pytest.fixture(scope="module")
def ran(root):
    """{arguments after `-m autograder`: (exit status, output)} for each command, in order."""
    import os
    env = {**os.environ, "PYTHONPATH": str(root / "labs")}
    env.pop("LABKIT_DATA", None)
    out = {}
    for command in instructor_commands():
        if _args(command) in ELSEWHERE:
            continue
        run = subprocess.run(command, shell=True, cwd=root, env=env, capture_output=True, text=True, timeout=1200)
        out[_args(command)] = (run.returncode, run.stdout + run.stderr)
    return out


def test_the_block_is_the_commands_this_file_and_test_claims_run(ran):
    printed = [_args(c) for c in instructor_commands()]
    assert all(c.startswith(".venv/bin/python -m autograder ") for c in instructor_commands())
    assert {"doctor", "build --term 2027-spring", "check", "widgets", "bundle", "new ch10_model_based",
            "data"} <= set(ran), printed
    assert set(printed) == set(ran) | set(ELSEWHERE), printed
    for command, test in ELSEWHERE.items():
        assert f"-m autograder {command}" in (REPO / test).read_text(), f"{test} no longer runs `{command}`"


def test_every_instructor_command_exits_0(ran):
    for command, (rc, output) in ran.items():
        assert rc == 0, f"`python -m autograder {command}` exited {rc}:\n{output[-3000:]}"


def test_build_term_switches_the_copy_and_says_what_is_next(root, ran):
    rc, output = ran["build --term 2027-spring"]
    assert rc == 0 and "next: `python -m autograder check`" in output, output[-2000:]
    assert json.loads((root / "data" / "term.json").read_text())["term"] == "2027-spring"
    lab = root / "labs" / "ch00_runaway_bandit" / "ch00_runaway_bandit.ipynb"
    assert json.loads(lab.read_text())["metadata"]["offline_rl"]["term"] == "2027-spring"
    assert (REPO / "data" / "manifest.json").read_bytes() != (root / "data" / "manifest.json").read_bytes()


def test_doctor_check_and_widgets_report_a_healthy_copy(ran):
    assert "doctor: all good" in ran["doctor"][1], ran["doctor"][1][-2000:]
    assert "in sync with solutions/, nothing secret leaked" in ran["check"][1], ran["check"][1][-2000:]
    assert "slowest of all:" in ran["widgets"][1], ran["widgets"][1][-2000:]


def test_bundle_new_and_data_leave_what_they_say(root, ran):
    zips = sorted(root.glob("offline-rl-labs-*.zip"))
    assert [z.name for z in zips] == ["offline-rl-labs-2027-spring.zip"], ran["bundle"][1][-2000:]
    with zipfile.ZipFile(zips[0]) as zf:
        assert any(n.endswith("labs/ch00_runaway_bandit/ch00_runaway_bandit.ipynb") for n in zf.namelist())
    assert (root / "solutions" / "ch10_model_based" / "ch10_model_based.pct.py").exists(), ran["new ch10_model_based"]
    manifest = json.loads((root / "data" / "manifest.json").read_text())
    assert {entry.get("term") for entry in manifest.values()} == {"2027-spring"}, manifest
    assert "(term 2027-spring)" in ran["data"][1], ran["data"][1][-2000:]
