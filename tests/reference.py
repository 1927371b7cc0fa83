"""Comparing a run with its recorded reference trajectory (tests/data/*.npz)."""

from __future__ import annotations

import numpy as np


def assert_within_reference(actual: np.ndarray, expected: np.ndarray, rel_tol: float, name: str) -> None:
    """``|actual - expected| <= rel_tol * (the component's largest |expected| through time)``, componentwise."""
    assert actual.shape == expected.shape, name
    scale = np.abs(expected).max(axis=0) if expected.ndim else np.abs(expected)
    deviation = np.abs(actual - expected).max(axis=0) if expected.ndim else np.abs(actual - expected)
    worst = float(np.max(deviation / np.where(scale > 0.0, scale, 1.0)))
    assert np.all(deviation <= rel_tol * scale), f"{name}: deviates by {worst:.3g} of its scale (> {rel_tol:g})"
