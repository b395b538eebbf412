"""Offline datasets: deterministic generators, a byte-stable .npz format, a loader.

Every dataset is a dict of arrays with D4RL-style keys
``observations, actions, rewards, next_observations, terminals, timeouts``,
stored as ``data/<name>.npz`` and listed with its SHA-256 in ``data/manifest.json``.
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import zipfile
from pathlib import Path

import numpy as np

from labkit.envs import CorridorEnv

KEYS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")


def corridor_dataset(seed: int = 0, n_transitions: int = 200, n_cells: int = 8,
                     logged_actions=(1, 2)) -> dict:
    """Roll out a cautious logger in ``CorridorEnv``: it only ever waits or steps.

    The logger picks uniformly among ``logged_actions`` (indices into
    ``CorridorEnv.MOVES``), so "back" and "jump" never appear in the log.
    """
    env = CorridorEnv(n_cells=n_cells)
    rng = np.random.default_rng(seed)
    rows = {k: [] for k in KEYS}
    obs, _ = env.reset(seed=seed)
    while len(rows["actions"]) < n_transitions:
        action = int(rng.choice(logged_actions))
        nxt, reward, terminated, truncated, _ = env.step(action)
        for key, value in zip(KEYS, (obs, action, reward, nxt, terminated, truncated)):
            rows[key].append(value)
        obs = env.reset()[0] if (terminated or truncated) else nxt
    dtypes = (np.int64, np.int64, np.float64, np.int64, bool, bool)
    return {k: np.asarray(rows[k], dtype=t) for k, t in zip(KEYS, dtypes)}


# Two kinds of artefact live in data/, each entry name -> (generator, keyword arguments). A
# generator is a function, or "module:function" for one that lives elsewhere (imported only
# when the data is rebuilt, which also keeps torch out of `load_dataset`).
#
# GENERATORS: pure numpy, byte-identical on every machine; rebuilt on every `data`/`build`
# and tested by digest.
GENERATORS = {
    "ch02_corridor": (corridor_dataset, {"seed": 17, "n_transitions": 200, "n_cells": 8}),
    "ch09_maze": ("labkit.capstone:maze_dataset", {"seed": 0}),
}
# TRAINED: a torch network, not byte-reproducible across CPUs (kernels picked at run time sum
# in different orders). Trained once per term by the instructor and shipped; a build reuses
# an entry whose term, arguments and generator version match (`--retrain` forces training),
# and tests check a retrain by its behaviour (autograder/checkpoints.py), not its bytes.
TRAINED = {
    "ch08_denoiser": ("autograder.checkpoints:denoiser_checkpoint", {"seed": 0}),   # instructor-only
}
ARTEFACTS = {**GENERATORS, **TRAINED}


def support_mask(observations, actions, n_states: int, n_actions: int) -> np.ndarray:
    """Boolean (n_states, n_actions): True where the log holds that (s, a) pair."""
    mask = np.zeros((n_states, n_actions), dtype=bool)
    mask[np.asarray(observations), np.asarray(actions)] = True
    return mask


def save_npz(path, arrays: dict) -> None:
    """Write an .npz that is byte-identical for identical arrays (fixed zip dates)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for key in sorted(arrays):
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            member = io.BytesIO()
            np.lib.format.write_array(member, np.ascontiguousarray(arrays[key]), allow_pickle=False)
            zf.writestr(info, member.getvalue())
    Path(path).write_bytes(buf.getvalue())


def sha256(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def data_dir() -> Path:
    """``$LABKIT_DATA`` if set, else the ``data/`` folder next to ``labs/``."""
    if os.environ.get("LABKIT_DATA"):
        return Path(os.environ["LABKIT_DATA"])
    return Path(__file__).resolve().parents[2] / "data"


def resolve(generator):
    """A generator function from GENERATORS' entry (a function or "module:function")."""
    if callable(generator):
        return generator
    import importlib
    module, _, name = generator.partition(":")
    return getattr(importlib.import_module(module), name)


def term_kwargs(name: str, kwargs: dict, term=None) -> dict:
    """The generator's keyword arguments for ``term``: its ``seed`` is the term's (if it has one).

    The lecture term keeps the seeds written in ``GENERATORS``; any other term derives a
    seed per dataset from the term, so next term's logs differ from this term's.
    """
    from labkit.term import current, term_seed
    term = term or current()
    if term.seed and "seed" in kwargs:
        return {**kwargs, "seed": term_seed(f"data:{name}", term)}
    return dict(kwargs)


def expected_entry(name: str, term=None) -> dict:
    """The manifest entry ``name`` must have for ``term`` (all but its digest and build facts)."""
    from labkit.term import current
    term = term or current()
    fn, kwargs = ARTEFACTS[name]
    fn = resolve(fn)
    return {"generator": f"{fn.__module__}:{fn.__name__}", "kwargs": term_kwargs(name, kwargs, term),
            "term": term.name, "kind": "trained" if name in TRAINED else "generated",
            "version": getattr(fn, "version", 1)}


def matching(entry: dict | None, expected: dict) -> bool:
    """True if a manifest entry was built by the same generator, version, arguments and term."""
    return bool(entry) and all(entry.get(k) == v for k, v in expected.items())


def machine_facts() -> dict:
    """What a trained artefact's bytes depend on: torch's build and the CPU kernels it used."""
    import platform
    import torch
    return {"torch": torch.__version__, "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "machine": platform.machine(), "numpy": np.__version__}


def _reusable(name: str, directory: Path, manifest: dict, expected: dict) -> bool:
    entry = manifest.get(f"{name}.npz")
    path = directory / f"{name}.npz"
    return matching(entry, expected) and path.exists() and sha256(path) == entry["sha256"]


def write_all(directory=None, names=None, term=None, retrain: bool = False, reuse=None, log=None) -> dict:
    """Rebuild data/ (``directory``) for ``term`` (default: the current term) and its manifest.

    Generated datasets are always rebuilt (cheap, byte-identical). A trained artefact is kept
    if its manifest entry already matches the term and generator version, else copied from
    ``reuse`` (a folder with its own manifest.json, e.g. the trained cache of the term) if it
    matches there, else trained; ``retrain`` forces training. ``log(line)`` hears each step.
    Returns the manifest.
    """
    import shutil
    from labkit.term import current
    log = log or (lambda line: None)
    directory = Path(directory or data_dir())
    directory.mkdir(parents=True, exist_ok=True)
    term = term or current()
    manifest_path = directory / "manifest.json"
    manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else {}
    unknown = sorted(set(names or ()) - set(ARTEFACTS))
    if unknown:
        raise KeyError(f"no generator for {', '.join(unknown)} in labkit.datasets.GENERATORS or TRAINED "
                       f"(known: {', '.join(sorted(ARTEFACTS))}); add one there first")
    reuse = Path(reuse) if reuse else None
    cached = json.loads((reuse / "manifest.json").read_text()) if reuse and (reuse / "manifest.json").exists() else {}
    for name in names or sorted(ARTEFACTS):
        expected = expected_entry(name, term)
        path = directory / f"{name}.npz"
        if name in TRAINED and not retrain:
            if _reusable(name, directory, manifest, expected):
                log(f"{name}: kept (built for term {term.name}, version {expected['version']}; --retrain rebuilds it)")
                continue
            if reuse and _reusable(name, reuse, cached, expected):
                shutil.copyfile(reuse / path.name, path)
                manifest[path.name] = cached[path.name]
                log(f"{name}: reused the build of term {term.name} from {reuse}")
                continue
        if name in TRAINED:
            log(f"{name}: training for term {term.name} (about a minute) ...")
        save_npz(path, resolve(ARTEFACTS[name][0])(**expected["kwargs"]))
        manifest[path.name] = {"sha256": sha256(path), **expected}
        if name in TRAINED:
            manifest[path.name]["built_with"] = machine_facts()
            log(f"{name}: trained ({manifest[path.name]['built_with']['cpu_capability']} kernels)")
    manifest_path.write_text(json.dumps(dict(sorted(manifest.items())), indent=2) + "\n")
    return manifest


def load_dataset(name: str) -> dict:
    """Load ``data/<name>.npz`` as a dict of arrays, checking it against the manifest."""
    directory = data_dir()
    path = directory / f"{name}.npz"
    if not path.exists():
        raise FileNotFoundError(
            f"{path} is missing. Run `python -m autograder data` from the course repo, "
            f"or set LABKIT_DATA to the folder that holds {name}.npz.")
    manifest_path = directory / "manifest.json"
    if manifest_path.exists():
        expected = json.loads(manifest_path.read_text()).get(path.name, {}).get("sha256")
        if expected and expected != sha256(path):
            raise ValueError(f"{path} does not match data/manifest.json (was it edited?). "
                             "Regenerate it with `python -m autograder data`.")
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}
