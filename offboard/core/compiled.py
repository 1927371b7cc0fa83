"""The one decorator of the compiled hot path (issue 16): numba's ``njit(cache=True)``.

A function under :func:`compiled` is machine code, callable from Python (numba picks or compiles the
specialisation for the argument types) and from other compiled functions. ``cache=True`` keeps the machine code in
``__pycache__`` beside the source (or numba's cache directory where that is not writable), so only the first process
after a change of the source pays the compilation; every later process loads it. The function keeps its own type
for mypy. Compiled code sticks to what numba compiles without BLAS (no ``@``, no ``np.dot``, no ``np.linalg``) and
raises with constant messages.

numba checks a cached function against its own file only, and the machine code of a caller holds its callees':
changed in ``geometry.py``, ``quat_to_rot`` would stay old inside the plant's cached RK4. So the stamp a function's
cache is checked against also holds the stamps of the compiled functions it calls (each holding its callees'), and
a change anywhere below a function recompiles it (``tests/test_plant.py`` checks this against numba).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, TypeVar, cast

import numba
from numba.core.registry import CPUDispatcher

F = TypeVar("F", bound=Callable[..., object])


class _CacheIndex(Protocol):
    """numba's on-disk index of a function's machine code (``IndexDataCacheFile``): valid while its stamp is."""

    _source_stamp: object


def compiled(fn: F) -> F:
    """``fn`` compiled by numba (no Python objects inside, machine code cached on disk)."""
    dispatcher = numba.njit(cache=True)(fn)
    callees = [g for g in (fn.__globals__.get(name) for name in fn.__code__.co_names) if isinstance(g, CPUDispatcher)]
    index = _index(dispatcher)
    index._source_stamp = (index._source_stamp, *(_index(c)._source_stamp for c in callees))
    return cast(F, dispatcher)


def _index(dispatcher: object) -> _CacheIndex:
    return cast(_CacheIndex, vars(dispatcher)["_cache"]._cache_file)
