"""data/: generated datasets regenerate byte for byte; trained ones are checked by behaviour.

Generated datasets (numpy) are identical on every machine. A trained checkpoint (torch) is
not: its bytes depend on the CPU kernels torch picks at run time. So the shipped one must
match its manifest entry (term, generator version, digest), a build must reuse it instead of
retraining, and a retrain here, on this CPU and as another CPU would run it
(``ATEN_CPU_CAPABILITY=default``, oneDNN held to SSE4.1), must behave like it.
"""
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from autograder import checkpoints
from labkit import datasets
from labkit.datasets import ARTEFACTS, GENERATORS, KEYS, TRAINED, load_dataset, sha256, write_all
from labkit.term import parse_term
from conftest import ANOTHER_CPU, REPO

LECTURE = parse_term("lecture")
COMMITTED = json.loads((REPO / "data" / "manifest.json").read_text())
# how torch runs on this CPU, and as an older x86-64 without AVX2/AVX-512 would run it
CAPABILITIES = {"native": {}, "another CPU": ANOTHER_CPU}


def test_generated_datasets_regenerate_identically(tmp_path):
    manifest = write_all(tmp_path, names=sorted(GENERATORS), term=LECTURE)
    for name in GENERATORS:
        file = f"{name}.npz"
        # digests, not bytes: a failing comparison of two 500 kB byte strings makes pytest's
        # diff run for many minutes and look like a hang
        assert sha256(tmp_path / file) == sha256(REPO / "data" / file), (
            f"data/{file} differs from what its generator produces here: run `python -m autograder data`"
            " (and commit the result if the generator changed on purpose)")
        assert COMMITTED[file]["sha256"] == manifest[file]["sha256"]


def test_the_manifest_lists_every_artefact_and_each_matches_its_file_and_entry():
    assert set(COMMITTED) == {f"{n}.npz" for n in ARTEFACTS}, "manifest lists other artefacts than GENERATORS + TRAINED"
    for name in ARTEFACTS:
        file, entry = f"{name}.npz", COMMITTED[f"{name}.npz"]
        assert entry["sha256"] == sha256(REPO / "data" / file), (
            f"data/{file} does not match data/manifest.json: run `python -m autograder data`")
        assert datasets.matching(entry, datasets.expected_entry(name, LECTURE)), (
            f"data/manifest.json's entry for {file} is not this generator's version/arguments: "
            f"run `python -m autograder data` (a trained one retrains)")
        assert entry["kind"] == ("trained" if name in TRAINED else "generated")
    for name in TRAINED:
        facts = COMMITTED[f"{name}.npz"]["built_with"]
        assert {"torch", "cpu_capability", "machine", "numpy"} <= set(facts)
        assert facts["torch"].split("+")[0] == __import__("torch").__version__.split("+")[0], (
            f"{name} was built with torch {facts['torch']}: retrain it with the pinned torch "
            "(`python -m autograder data --retrain`)")


@pytest.fixture(scope="session")
def retrained(tmp_path_factory):
    """Every trained artefact retrained for the lecture term under each capability; the
    trainings run side by side (each uses one thread)."""
    script = ("import sys, json; from labkit.datasets import write_all, machine_facts; "
              "from labkit.term import parse_term; "
              "write_all(sys.argv[1], names=sys.argv[2:], term=parse_term('lecture'), retrain=True); "
              "print(json.dumps(machine_facts()))")
    jobs = {}
    for label, env in CAPABILITIES.items():
        out = tmp_path_factory.mktemp("retrain")
        jobs[label] = (out, subprocess.Popen([sys.executable, "-c", script, str(out), *TRAINED],
                                             env={**os.environ, **env}, stdout=subprocess.PIPE, text=True))
    results = {}
    for label, (out, proc) in jobs.items():
        stdout, _ = proc.communicate(timeout=900)
        assert proc.returncode == 0, f"retraining under {label} failed"
        results[label] = (out, json.loads(stdout.strip().splitlines()[-1]))
    return results


@pytest.mark.parametrize("label", list(CAPABILITIES))
def test_a_retrain_behaves_like_the_shipped_checkpoint(retrained, label):
    out, facts = retrained[label]
    if label != "native":
        assert facts["cpu_capability"] == "DEFAULT", f"ATEN_CPU_CAPABILITY was not honoured: {facts}"
    with np.load(REPO / "data" / "ch08_denoiser.npz") as z:
        shipped = {k: z[k] for k in z.files}
    with np.load(out / "ch08_denoiser.npz") as z:
        again = {k: z[k] for k in z.files}
    same_bytes = sha256(out / "ch08_denoiser.npz") == COMMITTED["ch08_denoiser.npz"]["sha256"]
    print(f"\n{label} ({facts['cpu_capability']}): {checkpoints.behaviour(again)}, weights "
          f"{checkpoints.weight_distance(shipped, again):.1e} from the shipped ones "
          f"({'same' if same_bytes else 'other'} bytes; shipped built with "
          f"{COMMITTED['ch08_denoiser.npz']['built_with']['cpu_capability']})")
    assert checkpoints.equivalent(shipped, again) == [], (
        f"a retrain under {label} behaves unlike data/ch08_denoiser.npz: {checkpoints.equivalent(shipped, again)}")
    assert checkpoints.behaviour(again)["reach"] >= 0.85, "the retrained planner should reach the goal"


def test_equivalence_rejects_a_checkpoint_that_is_not_the_same_training():
    """The behaviour check must be able to fail: a network trained half as long, or with
    perturbed weights, is not equivalent to the shipped one."""
    with np.load(REPO / "data" / "ch08_denoiser.npz") as z:
        shipped = {k: z[k] for k in z.files}
    rng = np.random.default_rng(0)
    noisy = {k: (v + 0.05 * np.abs(v).mean() * rng.standard_normal(v.shape).astype(v.dtype)
                 if k.startswith("net/") else v) for k, v in shipped.items()}
    assert any("weights differ" in p for p in checkpoints.equivalent(shipped, noisy))
    other_loss = {**shipped, "final_loss": shipped["final_loss"] * 1.01}
    assert any("final loss" in p for p in checkpoints.equivalent(shipped, other_loss))
    untrained = {**shipped, **{k: np.zeros_like(v) for k, v in shipped.items() if k.startswith("net/")}}
    problems = checkpoints.equivalent(shipped, untrained)
    assert any("reach rate" in p for p in problems) and any("weights" in p for p in problems), problems


def _fake_trainer(calls):
    """A cheap stand-in for the denoiser's training, with its name and version."""
    def denoiser_checkpoint(seed=0):
        calls.append(seed)
        return {"seed": np.array([seed]), "net/w": np.full(3, seed, dtype=np.float32)}
    denoiser_checkpoint.__module__ = checkpoints.__name__
    denoiser_checkpoint.version = checkpoints.DENOISER_VERSION
    return denoiser_checkpoint


def test_a_build_keeps_what_was_trained_for_its_term_and_retrains_what_is_stale(tmp_path, monkeypatch):
    from autograder.terms import regenerate, set_term
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    calls = []
    monkeypatch.setattr(checkpoints, "denoiser_checkpoint", _fake_trainer(calls))
    # chapter 8's claims would sample plans from the fake network: this test is about files
    from autograder import claims
    monkeypatch.setattr(claims, "CLAIMS", [c for c in claims.CLAIMS if not c.trained])
    data = tmp_path / "data"
    shutil.copytree(REPO / "data", data)
    before = {p.name: p.read_bytes() for p in data.iterdir()}
    # the committed lecture data: nothing retrained, not a byte changed (`build --term lecture`)
    set_term("lecture", data)
    assert calls == [] and {p.name: p.read_bytes() for p in data.iterdir()} == before
    # another term trains once; switching back reuses the lecture's build; and forth, the term's
    set_term("2027-spring", data)
    assert len(calls) == 1
    spring = (data / "ch08_denoiser.npz").read_bytes()
    set_term("lecture", data)
    assert len(calls) == 1 and {p.name: p.read_bytes() for p in data.iterdir()} == before
    set_term("2027-spring", data)
    assert len(calls) == 1 and (data / "ch08_denoiser.npz").read_bytes() == spring
    # --retrain forces it; a new generator version makes the build stale
    regenerate(data, retrain=True)
    assert len(calls) == 2
    checkpoints.denoiser_checkpoint.version += 1
    lines = regenerate(data)
    assert len(calls) == 3 and any(line.startswith("ch08_denoiser.npz") for line in lines)
    assert json.loads((data / "manifest.json").read_text())["ch08_denoiser.npz"]["version"] == \
        checkpoints.DENOISER_VERSION + 1


def test_corridor_dataset_is_d4rl_shaped_and_only_logs_wait_and_step():
    data = load_dataset("ch02_corridor")
    assert set(data) == set(KEYS)
    n = len(data["actions"])
    assert all(len(v) == n for v in data.values())
    assert set(np.unique(data["actions"])) == {1, 2}, "the cautious logger only waits (1) or steps (2)"
    assert data["terminals"].any() and not data["terminals"][data["next_observations"] != 7].any()


def test_a_tampered_dataset_is_refused(tmp_path, monkeypatch):
    write_all(tmp_path, ["ch02_corridor"])   # one small dataset is enough
    path = tmp_path / "ch02_corridor.npz"
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    path.write_bytes(bytes(raw))
    monkeypatch.setenv("LABKIT_DATA", str(tmp_path))
    with pytest.raises(ValueError, match="manifest"):
        load_dataset("ch02_corridor")
