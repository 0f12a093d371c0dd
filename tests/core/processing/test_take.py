"""The take's frame prefetcher and the stage times of work on another thread."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np
import pytest

from kinemesh_core.processing._take import ProcessOptions, _holds, _Prefetcher
from kinemesh_core.timing import StageTimes, collect_stages, stage


@dataclass
class _Frame:
    sensor_id: str
    t_master_ns: int


class _Rig:
    """Stands in for CalibratedRig: records the box each frame was made for."""

    def __init__(self, fail_at: int | None = None) -> None:
        self.made: list[tuple[int, object]] = []
        self.fail_at = fail_at
        self.threads: set[str] = set()

    def observe_frame(self, fr: _Frame, box: object = None) -> tuple[str, int]:
        self.threads.add(threading.current_thread().name)
        if fr.t_master_ns == self.fail_at:
            raise RuntimeError("unreadable frame")
        with stage("points"):
            self.made.append((fr.t_master_ns, box))
        return ("obs", fr.t_master_ns)


def _box(c: float) -> tuple[np.ndarray, np.ndarray]:
    return np.full(3, c - 1.0), np.full(3, c + 1.0)


def test_holds_is_box_containment_and_the_whole_frame_holds_every_box() -> None:
    assert _holds(None, None) and _holds(None, _box(0.0))
    assert not _holds(_box(0.0), None), "a cropped frame does not hold the whole frame"
    big = (np.full(3, -1.1), np.full(3, 1.1))
    assert _holds(big, _box(0.0)) and not _holds(_box(0.0), big)
    assert not _holds(big, _box(0.2)), "a box reaching out of the prefetched one"


def test_the_prefetcher_yields_every_frame_in_order_on_its_thread_with_the_widened_hint() -> None:
    rig = _Rig()
    frames = [_Frame("k1" if i % 2 else "k2", i) for i in range(30)]
    pf = _Prefetcher(rig, iter(frames), 0.1, skip=lambda fr: fr.t_master_ns in (3, 17), depth=2)  # type: ignore[arg-type]
    got = []
    try:
        for fr, box, obs in pf:
            got.append(fr.t_master_ns)
            assert obs == ("obs", fr.t_master_ns)
            if fr.t_master_ns == 5:
                pf.hint(_box(0.0))
                time.sleep(0.05)  # the frames already made keep their box; later ones get the new one
            if fr.t_master_ns >= 12:
                assert box is not None and np.allclose(box[0], -1.1) and np.allclose(box[1], 1.1), box
    finally:
        pf.close()
    assert got == [i for i in range(30) if i not in (3, 17)]
    assert rig.threads == {"kinemesh-prefetch"}
    assert rig.made[0][1] is None, "no box before the first hint: the whole frame"


def test_a_failing_frame_raises_in_the_consumer_and_close_stops_the_thread() -> None:
    pf = _Prefetcher(_Rig(fail_at=4), iter([_Frame("k1", i) for i in range(10)]), 0.1, skip=lambda fr: False)  # type: ignore[arg-type]
    seen = []
    with pytest.raises(RuntimeError, match="unreadable"):
        for fr, _, _ in pf:
            seen.append(fr.t_master_ns)
    pf.close()
    assert seen == [0, 1, 2, 3]
    # Stopping early: the thread ends although it still has frames to make.
    pf2 = _Prefetcher(_Rig(), iter([_Frame("k1", i) for i in range(1000)]), 0.1, skip=lambda fr: False, depth=1)  # type: ignore[arg-type]
    next(iter(pf2))
    pf2.close()
    assert not pf2._thread.is_alive()


def test_background_stages_are_collected_on_their_thread_and_left_out_of_the_total() -> None:
    with collect_stages() as st:
        with stage("fit"):
            time.sleep(0.02)
        pf = _Prefetcher(_Rig(), iter([_Frame("k1", i) for i in range(5)]), 0.1, skip=lambda fr: False)  # type: ignore[arg-type]
        assert len(list(pf)) == 5
        pf.close()
        assert pf.times is not None
        st.merge_background(pf.times)
    assert st.count["points (background)"] == 5 and "points" not in st.count
    assert st.total_wall_s == pytest.approx(st.wall_s["fit"]), "background stages counted in the total"
    assert StageTimes.for_thread().cpu_clock is time.thread_time
    with pytest.raises(ValueError, match="prefetch_margin_m"):
        ProcessOptions(prefetch_margin_m=-0.1)
