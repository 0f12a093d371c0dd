"""Independent pieces of work on a few threads, results in order (:func:`thread_map`)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

__all__ = ["thread_map"]

_T = TypeVar("_T")
_R = TypeVar("_R")


def thread_map(fn: Callable[[_T], _R], items: Sequence[_T], workers: int) -> list[_R]:
    """``[fn(x) for x in items]`` on up to ``workers`` threads (serial for 1 or a single item).

    Worth it where ``fn`` spends its time outside the GIL: the fits' compiled kernels (numba, ``nogil``), the
    k-d tree queries and BLAS release it, so two independent fits use two cores. The results and their order
    are the serial ones; an exception in ``fn`` is raised here."""
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if workers == 1 or len(items) <= 1:
        return [fn(x) for x in items]
    with ThreadPoolExecutor(max_workers=min(workers, len(items)), thread_name_prefix="kinemesh") as ex:
        return list(ex.map(fn, items))
