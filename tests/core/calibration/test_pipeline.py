"""Calibration: recovery on simulated Kinect v2 rigs, and failures that give the right verdict and advice."""

from __future__ import annotations

import numpy as np
import pytest

from kinemesh_core.calibration import (
    CalibrationResult,
    CheckOptions,
    calibrate,
    check_calibration,
    format_report,
    load_calibration,
    save_calibration,
)
from kinemesh_core.marker_grid import MarkerGrid
from kinemesh_core.simulation.render import Box
from kinemesh_core.simulation.sensor import look_at
from tests._calibration_fixtures import CameraSpec, perturb, pose_errors, render_captures, ring_rig

ROT_BAR_DEG = 0.15
TRANS_BAR_MM = 3.0
RMS_BAR_MM = 3.0


def _assert_recovered(result: CalibrationResult, cams: list[CameraSpec]) -> None:
    assert result.verdict == "good", format_report(result)
    assert result.residual_rms_mm <= RMS_BAR_MM, f"residual RMS {result.residual_rms_mm:.2f} mm > {RMS_BAR_MM}"
    for cs in cams:
        c = result.camera(cs.name)
        assert c.T_world_camera is not None, c.advice
        dr, dt = pose_errors(cs.T_world_camera, c.T_world_camera)
        assert dr <= ROT_BAR_DEG, f"{cs.name}: rotation error {dr:.3f} deg > {ROT_BAR_DEG}"
        assert dt <= TRANS_BAR_MM, f"{cs.name}: translation error {dt:.2f} mm > {TRANS_BAR_MM}"
        assert c.held_out is not None and c.held_out.rms_mm < 5.0, f"{cs.name}: held-out {c.held_out}"


@pytest.mark.parametrize(
    ("grid", "radius", "height", "phase", "jitter", "look_at", "seed"),
    [
        (MarkerGrid(), 3.2, 2.2, 0.8, 0.0, 0.0, 1),
        (MarkerGrid(), 3.0, 2.5, 0.3, 0.3, 0.0, 2),
        (MarkerGrid(spacing_m=0.4, rows=8, cols=6, axis_x_count=2, axis_y_count=4), 2.8, 2.0, 1.2, 0.2, 0.0, 3),
        # The simulator's default studio: cameras on the diagonals aimed at 0.9 m; the one behind the origin
        # corner does not see the axis markers (they are just below its view) and must still be right.
        (MarkerGrid(), 2.7, 1.8, np.pi / 4, 0.05, 0.9, 11),
    ],
    ids=["ring", "jittered-aim", "rect-grid", "simulator-default-layout"],
)
def test_recovers_simulated_kinect_v2_rig(
    grid: MarkerGrid, radius: float, height: float, phase: float, jitter: float, look_at: float, seed: int
) -> None:
    cams = ring_rig(grid, radius=radius, height=height, phase=phase, jitter=jitter, seed=seed, look_at_height=look_at)
    result = calibrate(render_captures(grid, cams, n_frames=4), grid)
    _assert_recovered(result, cams)


def test_recovers_with_a_person_and_boxes_in_view() -> None:
    grid = MarkerGrid()
    cams = ring_rig(grid, seed=4, phase=0.5)
    # A person stands on a grid marker in the middle and a box covers markers near one edge.
    boxes = (Box((2.5, 1.0, 0.25), (0.45, 0.45, 0.5)),)
    caps = render_captures(grid, cams, n_frames=4, person_xy=(1.5, 1.5), boxes=boxes)
    result = calibrate(caps, grid)
    _assert_recovered(result, cams)
    # The markers under the person's feet and the box must not have been used.
    for c in result.cameras:
        used = {o.marker for o in c.observations if o.used}
        assert "r3c3" not in used, f"{c.sensor_id} used the marker under the person"
        assert "r2c5" not in used, f"{c.sensor_id} used the marker under the box"


def test_json_round_trip(tmp_path) -> None:  # type: ignore[no-untyped-def]
    grid = MarkerGrid()
    cams = ring_rig(grid, n=2, seed=5)
    result = calibrate(render_captures(grid, cams, n_frames=2), grid)
    p = save_calibration(tmp_path / "calibration.json", result)
    back = load_calibration(p)
    assert back.verdict == result.verdict
    for a, b in zip(result.cameras, back.cameras, strict=True):
        assert a.sensor_id == b.sensor_id and a.verdict == b.verdict
        assert a.T_world_camera is not None and b.T_world_camera is not None
        np.testing.assert_allclose(a.T_world_camera, b.T_world_camera, atol=1e-12)
        assert len(a.observations) == len(b.observations)
    with pytest.raises(ValueError, match="no calibration file"):
        load_calibration(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text('{"format": "something else"}')
    with pytest.raises(ValueError, match="not a kinemesh calibration"):
        load_calibration(tmp_path / "bad.json")


# ---------------------------------------------------------------- failures: right verdict, right advice


def test_no_axis_markers_fails_everywhere_with_advice() -> None:
    grid = MarkerGrid()
    cams = ring_rig(grid, seed=6)
    caps = render_captures(grid, cams, n_frames=2, markers_world=grid.grid_points_world())
    result = calibrate(caps, grid)
    assert result.verdict == "failed"
    assert all(c.verdict == "failed" and c.T_world_camera is None for c in result.cameras), format_report(result)
    assert any("axis markers not found in any camera" in a for a in result.advice), result.advice
    assert "3 x-axis and 2 y-axis markers" in result.advice[0]


def test_camera_facing_away_and_too_few_markers() -> None:
    grid = MarkerGrid()
    cams = ring_rig(grid, seed=7)[:2]
    c = grid.centre_world
    away = CameraSpec("away", look_at(c + np.array([4.0, 0.0, 2.0]), c + np.array([8.0, 0.0, 3.5])), 71)
    # Looks at the floor well outside the grid: only a few markers at the grid's edge are in view.
    edge = CameraSpec("edge", look_at(np.array([4.4, -1.0, 1.3]), np.array([3.9, -0.5, 0.0])), 72)
    result = calibrate(render_captures(grid, [*cams, away, edge], n_frames=2), grid)
    assert result.verdict == "failed"
    a = result.camera("away")
    assert a.verdict == "failed" and a.T_world_camera is None
    assert "faces_away" in a.issues and "face away from the floor" in a.advice[0], a.advice
    e = result.camera("edge")
    assert e.verdict in ("failed", "poor"), format_report(result)
    assert any("sees only" in s for s in e.advice), e.advice
    if e.T_world_camera is not None:
        dr, dt = pose_errors(edge.T_world_camera, e.T_world_camera)
        assert dr < 1.0 and dt < 20.0, f"a poor camera's pose must still be right: {dr:.2f} deg, {dt:.1f} mm"
    # The good cameras are unaffected.
    for cs in cams:
        assert result.camera(cs.name).verdict == "good", format_report(result)


def test_upside_down_camera_is_flagged_but_correct() -> None:
    grid = MarkerGrid()
    cams = ring_rig(grid, seed=8)
    T = cams[1].T_world_camera
    flipped = CameraSpec("k1", T @ np.diag([-1.0, -1.0, 1.0, 1.0]), cams[1].seed)  # rolled 180 degrees
    cams[1] = flipped
    result = calibrate(render_captures(grid, cams, n_frames=3), grid)
    c = result.camera("k1")
    assert c.upside_down and c.verdict == "poor", format_report(result)
    assert any("upside down" in a for a in c.advice)
    assert c.T_world_camera is not None
    dr, dt = pose_errors(flipped.T_world_camera, c.T_world_camera)
    assert dr <= ROT_BAR_DEG and dt <= TRANS_BAR_MM, f"upside-down camera pose off by {dr:.3f} deg, {dt:.2f} mm"
    assert result.verdict == "poor"


def test_camera_moved_during_capture_fails() -> None:
    grid = MarkerGrid()
    cams = ring_rig(grid, n=2, seed=9)
    bumped = {"k0": perturb(cams[0].T_world_camera, 0.8, 5.0, seed=1)}
    result = calibrate(render_captures(grid, cams, n_frames=4, moved_halfway=bumped), grid)
    c = result.camera("k0")
    assert c.verdict == "failed" and c.T_world_camera is None, format_report(result)
    assert "moved_during_capture" in c.issues and "moved during the calibration capture" in c.advice[0]
    assert result.camera("k1").verdict == "good"


@pytest.mark.slow
def test_check_mode_detects_a_moved_camera() -> None:
    grid = MarkerGrid()
    cams = ring_rig(grid, seed=10)
    stored = calibrate(render_captures(grid, cams, n_frames=3), grid)
    assert stored.verdict == "good", format_report(stored)
    # Same units (same seeds: intrinsics, bias), new noise draws; k2 is bumped a little, k0 knocked hard
    # (its markers move by tens of pixels: check mode must re-identify the grid).
    bumps = {"k2": (0.6, 8.0), "k0": (4.0, 60.0)}
    moved = [
        CameraSpec(
            cs.name,
            perturb(cs.T_world_camera, *bumps[cs.name], seed=3) if cs.name in bumps else cs.T_world_camera,
            cs.seed,
        )
        for cs in cams
    ]
    res = check_calibration(stored, render_captures(grid, moved, n_frames=2), CheckOptions())
    by = {c.sensor_id: c for c in res.cameras}
    assert res.status == "moved" and by["k2"].status == "moved", res.to_dict()
    assert 0.4 < by["k2"].rotation_change_deg < 0.8, by["k2"]
    assert "has moved since calibration" in by["k2"].advice
    assert by["k0"].status == "moved" and 3.5 < by["k0"].rotation_change_deg < 4.5, by["k0"]
    assert 50.0 < by["k0"].translation_change_mm < 70.0, by["k0"]
    for k in ("k1", "k3"):
        assert by[k].status == "ok", by[k]
        assert by[k].rotation_change_deg < 0.1 and by[k].translation_change_mm < 2.0, by[k]
