"""The instructor's commands: term variants, the student bundle, data, `new`, `doctor`.

Each command is tested on its success path and on the mistakes an instructor makes
(an invalid term, an unknown lab, a dataset without a generator, a damaged data folder).
"""
import json
import os
import subprocess
import sys
import venv
import zipfile
from pathlib import Path

import pytest

from autograder.course import all_labs
from conftest import ANOTHER_CPU, REPO

SPRING, FALL = "2027-spring", "2027-fall"


def cli(capsys, *argv):
    from autograder.cli import main
    rc = main(list(argv))
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


# --- failure paths ------------------------------------------------------------------

@pytest.mark.parametrize("argv", [["build", "--term", "spring"], ["data", "--term", "2027-sprung"],
                                  ["bundle", "--term", "27-spring"]])
def test_an_invalid_term_is_refused_with_the_forms_that_work(capsys, argv):
    rc, _, err = cli(capsys, *argv)
    assert rc == 2 and "is not valid" in err and "YEAR-SEASON, e.g. 2027-spring" in err, err


def test_an_unknown_lab_is_named_with_the_labs_that_exist(capsys):
    rc, _, err = cli(capsys, "build", "ch99_nope")
    assert rc == 2 and "ch99_nope" in err and "ch02_ood_overestimation" in err, err


def test_a_dataset_without_a_generator_is_named(tmp_path):
    from labkit.datasets import write_all
    with pytest.raises(KeyError, match="no generator for ch99_missing"):
        write_all(tmp_path, names=["ch99_missing"])


def test_doctor_names_the_damaged_file_and_the_fix(tmp_path):
    import shutil
    from autograder.doctor import check_data
    data = tmp_path / "data"
    shutil.copytree(REPO / "data", data)
    assert check_data(data) == []
    npz = sorted(data.glob("*.npz"))[0]
    npz.write_bytes(npz.read_bytes()[:-10])
    (data / "term.json").write_text('{"term": "someday"}')
    problems = check_data(data)
    assert any(npz.name in p and "python -m autograder data" in p for p in problems), problems
    assert any("term.json is damaged" in p and "build --term" in p for p in problems), problems
    npz.unlink()
    assert any(f"{npz.name} is missing" in p for p in check_data(data))


def test_doctor_passes_on_this_installation(capsys):
    rc, out, _ = cli(capsys, "doctor")
    assert rc == 0 and "doctor: all good" in out, out


# --- new LAB_ID ------------------------------------------------------------------------

def test_new_scaffolds_a_lab_that_builds_checks_and_grades(tmp_path, capsys):
    from autograder.build import build_lab
    from autograder.check import run_checks
    from autograder.course import DATA
    from autograder.scaffold import new_lab
    from conftest import errors, execute
    solutions, labs = tmp_path / "solutions", tmp_path / "labs"
    path = new_lab("ch10_model_based", "Model-based offline RL", solutions)
    assert "# # Chapter 10 — Model-based offline RL" in path.read_text()
    build_lab("ch10_model_based", solutions, labs, DATA)
    assert run_checks(["ch10_model_based"], solutions, labs, DATA) == []
    solved, _ = execute(solutions / "ch10_model_based" / "ch10_model_based.ipynb")
    blank, _ = execute(labs / "ch10_model_based" / "ch10_model_based.ipynb")
    assert errors(solved) == []
    assert {e for _, e, _ in errors(blank)} == {"NotImplementedError"}
    with pytest.raises(Exception, match="already exists"):
        new_lab("ch10_model_based", None, solutions)
    rc, _, err = cli(capsys, "new", "Chapter10")
    assert rc == 2 and "chNN_short_name" in err


# --- term variants ---------------------------------------------------------------------

@pytest.fixture(scope="module")
def terms(tmp_path_factory):
    """Two terms built side by side: spring here, fall in a process where torch acts as
    another CPU (with its own cache, so its denoiser is trained there); then spring again."""
    from autograder.bundle import stage
    fall = tmp_path_factory.mktemp(FALL)
    other = subprocess.Popen(
        [sys.executable, "-c", "import sys; from pathlib import Path; from autograder.bundle import stage; "
         "stage(Path(sys.argv[1]), sys.argv[2])", str(fall), FALL], cwd=REPO,
        env={**os.environ, **ANOTHER_CPU, "XDG_CACHE_HOME": str(tmp_path_factory.mktemp("fall-cache"))})
    built = {SPRING: stage(tmp_path_factory.mktemp(SPRING), SPRING)[0]}
    again = stage(tmp_path_factory.mktemp("again"), SPRING)[0]
    assert other.wait(timeout=900) == 0, f"building {FALL} as another CPU failed"
    built[FALL] = fall
    return built, again


def _tree(root: Path) -> dict:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.suffix in (".ipynb", ".npz", ".json")}


def test_building_a_term_twice_is_byte_identical(terms):
    built, again = terms
    assert _tree(built[SPRING]) == _tree(again)


def test_two_terms_differ_where_they_should(terms):
    from labkit.term import Choices, parse_term
    built, _ = terms
    spring, fall = _tree(built[SPRING]), _tree(built[FALL])
    assert spring.keys() == fall.keys()
    datasets = [k for k in spring if k.endswith(".npz")]
    assert datasets and all(spring[k] != fall[k] for k in datasets), "every dataset's seed follows the term"
    for lab in all_labs():
        nb = json.loads(spring[f"labs/{lab}/{lab}.ipynb"])
        assert nb["metadata"]["offline_rl"] == {"term": SPRING}
    # Multiple-choice options change order (the ids of ch00-ch03's questions; the order
    # depends on the id and the number of options, not on the keys' names).
    keys = dict.fromkeys(["first", "second", "third", "fourth"])
    orders = [(Choices(q, keys, parse_term(SPRING)).keys, Choices(q, keys, parse_term(FALL)).keys)
              for q in ("ch00-q6", "ch01-q6", "ch02-q7", "ch03-q6")]
    assert any(a != b for a, b in orders), orders
    # The lecture's own worked examples do not move: the sources are the same in both terms.
    for lab in all_labs():
        a = json.loads(spring[f"solutions/{lab}/{lab}.ipynb"])
        b = json.loads(fall[f"solutions/{lab}/{lab}.ipynb"])
        assert [c["source"] for c in a["cells"]] == [c["source"] for c in b["cells"]]


def test_each_term_grades_its_reference_with_full_marks(terms, tmp_path):
    import csv
    import shutil
    from autograder.grade import grade_lab
    built, _ = terms
    for name, root in built.items():
        for lab in all_labs():
            subs = tmp_path / name / lab / "subs"
            (subs / "reference").mkdir(parents=True)
            shutil.copy(root / "solutions" / lab / f"{lab}.ipynb", subs / "reference" / f"{lab}.ipynb")
            shutil.copy(root / "labs" / lab / f"{lab}.ipynb", subs / "blank.ipynb")
            out = tmp_path / name / lab / "out"
            grade_lab(lab, subs, out, solutions=root / "solutions", data=root / "data")
            with open(out / "grades.csv", encoding="utf-8") as fh:
                rows = {r["student_id"]: r for r in csv.DictReader(fh)}
            ref = rows["reference"]
            assert ref["status"] == "graded" and float(ref["total"]) == float(ref["max"]) > 0, (name, lab, ref)
            assert float(rows["blank"]["total"]) == 0, (name, lab, rows["blank"])


# --- the student bundle ---------------------------------------------------------------

@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    from autograder.bundle import make_bundle
    tmp = tmp_path_factory.mktemp("bundle")
    path, info = make_bundle(tmp / "students.zip", SPRING)
    with zipfile.ZipFile(path) as zf:
        zf.extractall(tmp / "unpacked")
    return path, info, tmp / "unpacked" / f"offline-rl-labs-{SPRING}"


def test_the_bundle_holds_the_labs_data_and_labkit_and_nothing_secret(bundle):
    from autograder.bundle import scan_tree
    path, info, root = bundle
    names = {p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file()}
    for lab in all_labs():
        assert f"labs/{lab}/{lab}.ipynb" in names
    assert {"README.md", "requirements.txt", "pyproject.toml", "nbgrader_config.py",
            "data/manifest.json", "data/term.json", "labs/labkit/checks.py"} <= names
    assert not any(n.startswith("solutions") or n.endswith((".pct.py", ".db")) for n in names)
    assert json.loads((root / "data" / "term.json").read_text()) == {"term": SPRING}
    assert scan_tree(root) == []
    print(f"\nbundle: {info['bytes'] / 1e6:.2f} MB, {info['files']} files")


def test_the_leak_scan_catches_a_planted_solution_line(bundle, tmp_path):
    import shutil
    from autograder.bundle import course_secrets, scan_tree
    _, _, root = bundle
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    line, (kind, lab) = next(iter(course_secrets().items()))
    with open(copy / "labs" / "labkit" / "checks.py", "a") as fh:
        fh.write(f"\n{line}\n")
    found = scan_tree(copy)
    assert any("checks.py" in f and lab in f for f in found), found


RUN_ALL = r"""
import json, sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

def run(path):
    import nbformat
    from nbclient import NotebookClient
    nb = nbformat.read(path, as_version=4)
    NotebookClient(nb, timeout=300, kernel_name="python3", allow_errors=True,
                   resources={"metadata": {"path": str(Path(path).parent)}}).execute()
    return path, sorted({o.ename for c in nb.cells if c.cell_type == "code"
                         for o in c.outputs if o.output_type == "error"})

if __name__ == "__main__":
    with ProcessPoolExecutor(2) as pool:
        print(json.dumps(dict(pool.map(run, sys.argv[1:]))))
"""


def test_the_bundle_installs_in_a_fresh_venv_and_every_lab_runs(bundle, tmp_path):
    """A fresh venv; the heavy pinned packages come from this one's site-packages (a .pth
    line, to keep the test fast and offline); pip then installs the bundle's requirements
    file, which satisfies the pins and installs labkit from the bundle."""
    import sysconfig
    _, _, root = bundle
    env_dir = tmp_path / "fresh"
    venv.create(env_dir, with_pip=False, symlinks=True)
    python = env_dir / "bin" / "python"
    site = Path(subprocess.check_output([python, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                                        text=True).strip())
    (site / "_course_packages.pth").write_text(sysconfig.get_path("purelib") + "\n")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "LABKIT_DATA")}
    env["PATH"] = f"{env_dir / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    pip = subprocess.run([python, "-m", "pip", "install", "-q", "--no-build-isolation", "--no-index",
                          "-r", "requirements.txt"], cwd=root, env=env, capture_output=True, text=True)
    assert pip.returncode == 0, pip.stderr[-2000:]
    where = subprocess.check_output([python, "-c", "import labkit; print(labkit.__file__)"], cwd=tmp_path,
                                    env=env, text=True).strip()
    assert Path(where).is_relative_to(root), f"labkit came from {where}, not from the bundle"
    labs = [str(root / "labs" / lab / f"{lab}.ipynb") for lab in all_labs()]
    script = tmp_path / "run_all.py"
    script.write_text(RUN_ALL)
    run = subprocess.run([python, script, *labs], cwd=tmp_path, env={**env, "MPLBACKEND": "Agg"},
                         capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stderr[-3000:]
    found = json.loads(run.stdout.strip().splitlines()[-1])
    assert found and all(names == ["NotImplementedError"] for names in found.values()), found


def test_doctor_groups_the_problems_of_a_release_folder_someone_worked_in(tmp_path):
    """JupyterLab opened on labs/ itself leaves checkpoints and edited notebooks in every lab:
    doctor says so in one line per kind of problem, with the fix once, not once per file."""
    import shutil
    from autograder.check import run_checks
    from autograder.course import all_labs
    from autograder.doctor import grouped
    labs = tmp_path / "labs"
    shutil.copytree(REPO / "labs", labs, ignore=shutil.ignore_patterns("__pycache__"))
    for lab in all_labs():
        nb = labs / lab / f"{lab}.ipynb"
        (labs / lab / ".ipynb_checkpoints").mkdir()
        shutil.copy(nb, labs / lab / ".ipynb_checkpoints" / f"{lab}-checkpoint.ipynb")
        nb.write_text(nb.read_text().replace("TODO", "TODO (mine)", 1))
    problems = run_checks(all_labs(), labs_dir=labs)
    n = len(all_labs())
    assert len(problems) == 2 * n, problems
    lines = grouped(problems, all_labs())
    assert lines == [
        f"{n} files: not part of the release of solutions/<lab> (stale or hand-added) "
        f"(labs/{all_labs()[0]}/.ipynb_checkpoints/{all_labs()[0]}-checkpoint.ipynb, "
        f"labs/{all_labs()[1]}/.ipynb_checkpoints/{all_labs()[1]}-checkpoint.ipynb, "
        f"labs/{all_labs()[2]}/.ipynb_checkpoints/{all_labs()[2]}-checkpoint.ipynb, and {n - 3} more)",
        f"{n} files: out of sync with solutions/<lab> (hand-edited or stale; run `python -m autograder build`) "
        f"(labs/{all_labs()[0]}/{all_labs()[0]}.ipynb, labs/{all_labs()[1]}/{all_labs()[1]}.ipynb, "
        f"labs/{all_labs()[2]}/{all_labs()[2]}.ipynb, and {n - 3} more)"], lines
    one = grouped(problems[:1], all_labs())
    assert one == problems[:1], "a problem of its own kind keeps its own words"
