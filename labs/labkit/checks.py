"""The ladder of checks the test cells use: exists -> type -> shape -> finite -> values.

Each helper raises AssertionError with a message that tells the student what to look at.
A value that is still ``None`` (a TODO not done yet) raises NotImplementedError instead,
so an unfinished lab reports "not implemented", never a confusing crash.
"""
from __future__ import annotations

import numpy as np


def _exists(value, name: str) -> None:
    if value is None:
        raise NotImplementedError(f"{name} is None: finish its TODO (assign it, or `return` the result)")


def expect_choice(value, choices, name: str) -> str:
    """Assert ``value`` is one of the answer letters ``choices``; return it."""
    _exists(value, name)
    assert value in choices, f"{name} should be one of {', '.join(map(repr, choices))} (a string), got {value!r}"
    return value


def expect_array(value, shape, name: str) -> np.ndarray:
    """Assert ``value`` is a finite float ndarray of ``shape``; return it."""
    _exists(value, name)
    assert isinstance(value, np.ndarray), (
        f"{name} should return a numpy array, got {type(value).__name__}")
    assert value.shape == tuple(shape), (
        f"{name} should have shape {tuple(shape)}, got {value.shape}: "
        "check which axis you reduce over")
    assert np.issubdtype(value.dtype, np.floating), (
        f"{name} should hold floats, got dtype {value.dtype}")
    assert np.all(np.isfinite(value)), (
        f"{name} holds inf or nan at {np.argwhere(~np.isfinite(value)).ravel().tolist()}: "
        "a masked max must not leak -inf")
    return value


def expect_float(value, name: str) -> float:
    """Assert ``value`` is a finite real number (python or numpy scalar); return it."""
    _exists(value, name)
    assert isinstance(value, (float, int, np.floating, np.integer)) and not isinstance(value, bool), (
        f"{name} should be a number, got {type(value).__name__}")
    assert np.isfinite(value), f"{name} is {value}: it should be a finite number"
    return float(value)


def expect_close(actual, expected, message: str, atol: float = 1e-6, rtol: float = 1e-6) -> None:
    """Assert elementwise |actual - expected| <= atol + rtol |expected|, with ``message``."""
    actual = np.asarray(actual, dtype=float)
    expected = np.asarray(expected, dtype=float)
    bad = ~(np.abs(actual - expected) <= atol + rtol * np.abs(expected))
    assert not bad.any(), (
        f"{message}\n  first mismatch at index {np.argwhere(bad)[0].tolist()}: "
        f"got {actual[bad].ravel()[0]:.6g}, expected {expected[bad].ravel()[0]:.6g}")


# --- The grading channel -------------------------------------------------------------
# Graded cells hand the values they check to the course grader with `record`. The grader
# re-runs the reference notebook with the same grading seed and compares the two sets of
# records *outside* the student's kernel, so nothing a notebook does to numpy, to the
# checks or to IPython can turn a wrong value into points. Outside the grader `record`
# displays nothing: in JupyterLab and under plain `nbgrader autograde` the in-kernel
# checks decide, as usual.
RECORD_MIME = "application/vnd.offline-rl.record+json"
SEED_ENV, GRADING_ENV = "ORL_GRADING_SEED", "ORL_GRADING"
DEFAULT_SEED = 20260


def grading_rng(salt: str) -> np.random.Generator:
    """The generator hidden checks draw inputs from: seeded by the grader at grading time."""
    import os
    import zlib
    seed = int(os.environ.get(SEED_ENV, DEFAULT_SEED))
    return np.random.default_rng([seed, zlib.crc32(salt.encode())])


def plain(value):
    """A JSON-able copy of a checked value: numbers, strings, float arrays, lists of these."""
    if isinstance(value, (bool, np.bool_)):
        return {"bool": bool(value)}
    if isinstance(value, str):
        return {"str": str(value)}
    if isinstance(value, (tuple, list)):
        return {"list": [plain(v) for v in value]}
    if value is None:
        return {"none": True}
    array = np.asarray(value, dtype=float)   # refuses objects that only pretend to be numbers
    return {"shape": list(array.shape), "data": [float(x) if np.isfinite(x) else repr(float(x))
                                                 for x in array.ravel()]}


def record(key: str, value, *, rtol: float = 1e-6, atol: float = 1e-8, hint: str = "") -> None:
    """Hand ``value`` to the course grader under ``key`` (a no-op outside grading).

    rtol/atol/hint are read from the *reference* run only; ``hint`` is what feedback
    shows when the value differs (it must not contain a reference value).
    """
    import os
    if os.environ.get(GRADING_ENV) != "1":
        return
    from IPython.display import display
    display({RECORD_MIME: {"key": key, "value": plain(value), "rtol": rtol, "atol": atol,
                           "hint": hint}}, raw=True)
