"""Term variants: switch the course to a term, which regenerates data/ for it.

The term is recorded in ``data/term.json`` (absent for the lecture term). Labs read it at
run time through ``labkit.term`` and the build stamps it into every notebook's metadata.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

from autograder.course import DATA, UsageError


def parse(name: str):
    from labkit.term import parse_term
    try:
        return parse_term(name)
    except ValueError as err:
        raise UsageError(str(err)) from None


def trained_cache(term) -> Path:
    """Where trained artefacts of ``term`` are kept between term switches (per user, rebuildable)."""
    from autograder.course import cache_dir
    path = cache_dir("trained") / term.name
    path.mkdir(parents=True, exist_ok=True)
    return path


def stash(data: Path = DATA) -> None:
    """Keep the trained artefacts of ``data``'s current term (those whose manifest entry
    matches it) in that term's trained cache, so switching back reuses them, byte for byte."""
    import shutil
    from labkit.datasets import TRAINED, _reusable, expected_entry
    from labkit.term import current
    manifest_path = data / "manifest.json"
    if not manifest_path.exists():
        return
    term = current(data)
    manifest = json.loads(manifest_path.read_text())
    cache = trained_cache(term)
    cached_path = cache / "manifest.json"
    cached = json.loads(cached_path.read_text()) if cached_path.exists() else {}
    for name in TRAINED:
        if _reusable(name, data, manifest, expected_entry(name, term)):
            tmp = cache / f"{name}.npz.{os.getpid()}.tmp"
            shutil.copyfile(data / f"{name}.npz", tmp)
            os.replace(tmp, cache / f"{name}.npz")
            cached[f"{name}.npz"] = manifest[f"{name}.npz"]
    tmp = cached_path.with_name(f"manifest.json.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(dict(sorted(cached.items())), indent=2) + "\n")
    os.replace(tmp, cached_path)


def set_term(name: str, data: Path = DATA, retrain: bool = False, log=None, then=None) -> list[str]:
    """Make ``name`` the current term of ``data`` and rebuild its datasets (trained ones are
    reused when already built for that term: see ``labkit.datasets.write_all``). ``then()``,
    if given, is called once the term is recorded, before the datasets are rebuilt.

    Returns one line per dataset: its new checksum and whether it changed.
    """
    import threading
    from autograder.claims import CLAIMS, ch08_checkpoint, ch08_is_built, choose_redraws
    from labkit.datasets import TRAINED
    from labkit.term import LECTURE, TERM_FILE
    log = log or (lambda line: None)
    said = lambda redraws, which: (", ".join(f"{salt} redrawn {k}x" for salt, k in redraws.items())
                                   + f" so that {which} hold" if redraws else f"{which} hold as drawn")
    untrained = [c for c in CLAIMS if not c.trained]
    trained = [c for c in CLAIMS if c.trained in TRAINED] if parse(name).seed else []
    # Chapter 8's claims need the term's denoiser trained (the slowest step of a build): once
    # the parameters it is drawn from are settled (by the claims that share them), it trains
    # in a thread while the other claims are checked and the labs are built.
    trainer, failed = None, []
    if trained:
        shared = {s for c in trained for s in c.salts}
        first, _ = choose_redraws(parse(name), [c for c in untrained if shared & set(c.salts)])

        def train() -> None:
            try:
                ch08_checkpoint(first)
            except BaseException as err:   # raised again below, in this thread
                failed.append(err)
        log(f"term {first.name}: " + ("chapter 8's denoiser is built already" if ch08_is_built(first) else
                                      "training chapter 8's denoiser (about a minute of one core) ..."))
        trainer = threading.Thread(target=train, name="orl-denoiser", daemon=True)
        trainer.start()
    term, redraws = choose_redraws(parse(name), untrained)
    log(f"term {term.name}: " + said(redraws, "every lab's claims"))
    data.mkdir(parents=True, exist_ok=True)
    stash(data)
    path = data / TERM_FILE

    def record(term) -> None:
        if term.name == LECTURE:
            path.unlink(missing_ok=True)
        else:
            redraws = dict(term.redraws)
            path.write_text(json.dumps({"term": term.name, **({"redraws": redraws} if redraws else {})}) + "\n")
    record(term)
    if then:
        then()
    # A lab's notebooks carry the term's name, not its redraws: the labs built meanwhile stay
    # valid if chapter 8's claims redraw a parameter. The denoiser lands in the term's trained
    # cache, where the datasets step below finds it.
    if trainer:
        trainer.join()
        if failed:
            raise failed[0]
        term, more = choose_redraws(term, trained)
        log(f"term {term.name}: " + said(more, "chapter 8's claims on its trained denoiser"))
        record(term)
    return regenerate(data, term, retrain=retrain, log=log)


def regenerate(data: Path = DATA, term=None, retrain: bool = False, log=None) -> list[str]:
    """Rebuild every dataset of ``data`` for its term; a line per dataset for the CLI."""
    from labkit.datasets import sha256, write_all
    from labkit.term import current
    term = term or current(data)
    before = {p.name: sha256(p) for p in data.glob("*.npz")}
    manifest = write_all(data, term=term, retrain=retrain, reuse=trained_cache(term), log=log)
    stash(data)
    return [f"{name}: {entry['sha256'][:16]}… "
            + ("unchanged" if before.get(name) == entry["sha256"] else "changed")
            + f" (term {term.name})" for name, entry in manifest.items()]
