"""The one decorator of the compiled hot path (issue 16): numba's ``njit(cache=True)``.

A function under :func:`compiled` is machine code, callable from Python (numba picks or compiles the
specialisation for the argument types) and from other compiled functions. ``cache=True`` keeps the machine code in
``__pycache__`` beside the source (or numba's cache directory where that is not writable), so only the first process
after a change of the source pays the compilation; every later process loads it. The function keeps its own type
for mypy. Compiled code sticks to what numba compiles without BLAS (no ``@``, no ``np.dot``, no ``np.linalg``) and
raises with constant messages.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar, cast

import numba

F = TypeVar("F", bound=Callable[..., object])


def compiled(fn: F) -> F:
    """``fn`` compiled by numba (no Python objects inside, machine code cached on disk)."""
    return cast(F, numba.njit(cache=True)(fn))
