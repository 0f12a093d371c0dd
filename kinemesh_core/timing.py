"""Per-stage wall and CPU time of the pipeline, collected only when asked for.

:func:`collect_stages` installs a :class:`StageTimes` for the code run inside it (a context variable, so
concurrent pipelines in other threads or tasks do not mix); :func:`stage` marks a stage. Stages are *exclusive*:
a stage entered inside another pauses the outer one, so the stages of a run add up to the time spent inside any
of them. With no collector installed :func:`stage` costs one context-variable read.

Work on another thread (the take's frame prefetcher) collects into its own :class:`StageTimes` with the thread's
CPU clock (:meth:`StageTimes.for_thread`), merged afterwards as *background* stages (:meth:`StageTimes.merge_background`,
named ``"<stage> (background)"``): they overlap the main thread's, so :attr:`StageTimes.total_wall_s` leaves them out.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass, field
from typing import TypeVar

__all__ = ["STAGES", "StageTimes", "collect_stages", "current_stages", "stage", "timed_iter"]

T = TypeVar("T")

#: The stages of ``kinemesh process``, in pipeline order (``check``: reading every recording's chunks first).
STAGES: tuple[str, ...] = (
    "check",
    "decode",
    "points",
    "crop",
    "init",
    "take_start",
    "fit",
    "deformation",
    "resampling",
    "writing",
)


@dataclass
class StageTimes:
    """Seconds of wall and CPU time (this process) per stage, and how often each was entered."""

    wall_s: dict[str, float] = field(default_factory=dict)
    cpu_s: dict[str, float] = field(default_factory=dict)
    count: dict[str, int] = field(default_factory=dict)
    cpu_clock: Callable[[], float] = field(default=time.process_time, repr=False)
    background: set[str] = field(default_factory=set)
    _stack: list[list[object]] = field(default_factory=list, repr=False)

    @classmethod
    def for_thread(cls) -> StageTimes:
        """A collector for one worker thread: its CPU is that thread's (``time.thread_time``), not the process's."""
        return cls(cpu_clock=time.thread_time)

    def merge_background(self, other: StageTimes, suffix: str = " (background)") -> None:
        """Add ``other``'s stages (run on another thread, overlapping these) as ``name + suffix``."""
        for name, w in other.wall_s.items():
            key = name + suffix
            self._charge(key, w, other.cpu_s.get(name, 0.0))
            self.count[key] = self.count.get(key, 0) + other.count.get(name, 0)
            self.background.add(key)

    def _charge(self, name: str, wall: float, cpu: float) -> None:
        self.wall_s[name] = self.wall_s.get(name, 0.0) + wall
        self.cpu_s[name] = self.cpu_s.get(name, 0.0) + cpu

    def enter(self, name: str) -> None:
        now, cpu = time.perf_counter(), self.cpu_clock()
        if self._stack:  # pause the enclosing stage
            outer = self._stack[-1]
            self._charge(str(outer[0]), now - float(outer[1]), cpu - float(outer[2]))  # type: ignore[arg-type]
        self._stack.append([name, now, cpu])
        self.count[name] = self.count.get(name, 0) + 1

    def leave(self) -> None:
        now, cpu = time.perf_counter(), self.cpu_clock()
        name, w0, c0 = self._stack.pop()
        self._charge(str(name), now - float(w0), cpu - float(c0))  # type: ignore[arg-type]
        if self._stack:  # resume the enclosing stage
            self._stack[-1][1] = now
            self._stack[-1][2] = cpu

    @property
    def total_wall_s(self) -> float:
        """Wall seconds of the main thread's stages (the background stages overlap them)."""
        return sum(v for k, v in self.wall_s.items() if k not in self.background)

    def as_dict(self) -> dict[str, dict[str, float]]:
        """``{stage: {"wall_s", "cpu_s", "count"}}`` in :data:`STAGES` order, other stages after."""
        names = [s for s in STAGES if s in self.wall_s] + [s for s in self.wall_s if s not in STAGES]
        return {
            s: {"wall_s": self.wall_s[s], "cpu_s": self.cpu_s.get(s, 0.0), "count": float(self.count.get(s, 0))}
            for s in names
        }


_CURRENT: ContextVar[StageTimes | None] = ContextVar("kinemesh_stage_times", default=None)


def current_stages() -> StageTimes | None:
    """The collector installed for the code running now (None: none)."""
    return _CURRENT.get()


@contextmanager
def collect_stages(times: StageTimes | None = None) -> Iterator[StageTimes]:
    """Collect the stages of the code run inside into ``times`` (a new :class:`StageTimes` by default)."""
    st = times if times is not None else StageTimes()
    token = _CURRENT.set(st)
    try:
        yield st
    finally:
        _CURRENT.reset(token)


@contextmanager
def stage(name: str) -> Iterator[None]:
    """Charge the time spent inside to stage ``name`` when a collector is installed (else: nothing)."""
    st = _CURRENT.get()
    if st is None:
        yield
        return
    st.enter(name)
    try:
        yield
    finally:
        st.leave()


def timed_iter(items: Iterable[T], name: str) -> Iterator[T]:
    """``items`` with the time spent producing each (a decoder's ``next``) charged to stage ``name``."""
    it = iter(items)
    if _CURRENT.get() is None:
        yield from it
        return
    while True:
        with stage(name):
            try:
                item = next(it)
            except StopIteration:
                return
        yield item
