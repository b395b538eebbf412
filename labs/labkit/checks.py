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
