"""Whole-session simulation: a tiny session reads back through the recording API and matches its truth."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from kinemesh_core.evaluation import marker_rmse, point_to_mesh_distance, tracking_errors
from kinemesh_core.recording import open_session
from kinemesh_core.resources import bundled_scenarios, scenario_path
from kinemesh_core.simulation.render import FrameRenderer, StaticScene
from kinemesh_core.simulation.scenario import load_scenario, parse_scenario
from kinemesh_core.simulation.sensor import SensorModel, noise_model
from kinemesh_core.simulation.session import (
    SimBody,
    SimulationSummary,
    build_rig,
    look_at,
    rig_coverage,
    simulate_session,
)
from kinemesh_core.simulation.truth import read_truth
from tests._paths import DATA

SCENARIOS = [scenario_path(n) for n in bundled_scenarios()]

TINY: dict[str, Any] = {
    "name": "tiny",
    "seed": 3,
    "sensors": {
        "model": "kinect_v2",
        "count": 2,
        "layout": {"radius_m": 2.7, "height_m": 1.8, "jitter": {"angle_deg": 5, "radius_m": 0.1}},
        "clock": {"offset_s": [-3, 3], "drift_ppm": [-40, 40], "drop_rate": 0.05},
        "color": {"every": 2, "scale": 0.25},
    },
    "subject": {"body_model": "synthetic", "betas": [0.3, -0.2]},
    "captures": {
        "calibration": {"duration_s": 0.3},
        "init": {"duration_s": 0.3},
        "takes": [{"name": "take-001", "duration_s": 0.5, "motions": [{"name": "running_in_place"}]}],
    },
    "truth": {"frame_vertices": True},
}


@pytest.fixture(scope="module")
def tiny_session(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, SimulationSummary]:
    out = tmp_path_factory.mktemp("sim") / "session"
    calls: list[tuple[str, int, int]] = []
    summary = simulate_session(parse_scenario(TINY), out, workers=1, progress=lambda c, d, n: calls.append((c, d, n)))
    assert calls and calls[-1][0] == "take-001" and calls[-1][1] == calls[-1][2]
    return out, summary


def test_look_at_points_the_optical_axis() -> None:
    T = look_at(np.array([4.0, 1.0, 1.8]), np.array([1.5, 1.5, 0.9]))
    R = T[:3, :3]
    fwd = np.array([1.5, 1.5, 0.9]) - np.array([4.0, 1.0, 1.8])
    assert np.allclose(R[:, 2], fwd / np.linalg.norm(fwd))
    assert np.allclose(R.T @ R, np.eye(3)) and np.linalg.det(R) > 0.999
    assert R[2, 1] < 0 and abs(R[2, 0]) < 1e-12  # image y points down in the world, image x stays horizontal


@pytest.mark.parametrize("path", SCENARIOS, ids=[p.stem for p in SCENARIOS])
def test_shipped_rigs_see_markers_and_body(path: Path) -> None:
    """Every camera of every shipped rig sees >= 12 floor markers and the whole body during every take."""
    sc = load_scenario(path)
    body = SimBody.from_scenario(sc)  # the default model, as `kinemesh simulate` uses
    rig = build_rig(sc)
    markers = sc.marker_grid.all_points_world()
    standing = body.surface(*body.state(body.static_motion("a_pose", 1.0), np.zeros(1)))[0]
    assert standing[:, 2].max() > 1.5, standing[:, 2].max()
    cov = rig_coverage(rig, markers, standing)
    assert len(cov) == sc.sensors.count
    for c in cov:
        assert c.markers_in_view >= 12, f"{path.stem}/{c.sensor_id} sees only {c.markers_in_view} markers"
        assert c.body_points_in_view == 1.0, f"{path.stem}/{c.sensor_id} sees {c.body_points_in_view:.0%} of the body"
    for i, take in enumerate(sc.takes):  # every take's motions build and stay in view for the whole take
        t = np.linspace(0.0, take.duration_s, 40)
        poses, transl = body.state(body.take_motion(sc, i), t)
        assert np.all(np.isfinite(poses)) and transl[:, 2].min() > 0.3, transl[:, 2].min()
        for k, v in enumerate(body.surface(poses, transl)):
            worst = min(c.body_points_in_view for c in rig_coverage(rig, markers, v))
            assert worst == 1.0, f"{path.stem}/{take.name} at {t[k]:.2f} s: only {worst:.1%} of the body in view"


def test_rig_is_deterministic_and_clocks_differ() -> None:
    sc = parse_scenario(TINY)
    a, b = build_rig(sc), build_rig(sc)
    for sa, sb in zip(a.sensors, b.sensors, strict=True):
        assert np.array_equal(sa.T_world_camera, sb.T_world_camera) and sa.clock == sb.clock
    assert a.sensors[0].clock.offset_s != a.sensors[1].clock.offset_s


def test_tiny_session_reads_back(tiny_session: tuple[Path, SimulationSummary]) -> None:
    out, summary = tiny_session
    s = open_session(out)
    assert [c.name for c in s.captures()] == ["calibration", "init", "take-001"]
    assert s.manifest.sensor_ids == ("sensor-1", "sensor-2")
    assert s.manifest.marker_grid is not None
    report = s.report()
    problems = list(report.problems)
    assert all("dropped" in p for p in problems), problems  # drop_rate 5 %: gaps are reported, nothing else
    by_name = {c.name: c for c in summary.captures}
    for cap, dur in (("calibration", 0.3), ("init", 0.3), ("take-001", 0.5)):
        for sid in s.manifest.sensor_ids:
            e = report.entry(cap, sid)
            n = by_name[cap].frames[sid]
            assert e.n_frames == n, (cap, sid, e.n_frames, n)
            assert n + by_name[cap].dropped[sid] in range(round(dur * 30) - 1, round(dur * 30) + 2), (cap, sid, n)
    d = summary.to_dict()
    assert json.loads(json.dumps(d))["frames_rendered"] == sum(sum(c.frames.values()) for c in summary.captures)


def test_frames_match_truth_and_master_time(tiny_session: tuple[Path, SimulationSummary]) -> None:
    out, _ = tiny_session
    truth = read_truth(out)
    s = open_session(out)
    take = truth.capture("take-001")
    assert take.frames is not None and take.frames.vertices is not None
    frames = list(s.frames("take-001"))
    assert len(frames) == len(take.frames.t_s)
    key = {
        (str(sid), int(i)): k
        for k, (sid, i) in enumerate(zip(take.frames.sensor, take.frames.frame_index, strict=True))
    }
    colour = 0
    max_err_ms = 0.0
    checked = 0
    scene = StaticScene.from_marker_grid(parse_scenario(TINY).marker_grid)
    for f in frames:
        k = key[(f.sensor_id, f.frame_index)]
        assert f.t_sensor_ns == int(take.frames.t_sensor_ns[k])
        max_err_ms = max(max_err_ms, abs(f.t_master_ns - int(take.frames.t_master_ns[k])) * 1e-6)
        colour += f.color_jpeg is not None
        assert f.depth_mm.shape == (424, 512) and f.ir is not None
        if checked < 4:
            # The recorded depth is the true surface at the frame's true time: re-render the truth frame
            # vertices with a noise-free copy of the unit and compare on the body.
            st = truth.sensors[f.sensor_id]
            unit = SensorModel.from_dict(st.unit)
            ideal = replace(unit, noise=noise_model("ideal"), bias_mm=0.0)
            r = FrameRenderer(ideal, st.T_world_camera, scene).render(
                take.frames.vertices[k].astype(np.float64), truth.faces, rng=np.random.default_rng(0), with_color=False
            )
            assert r.body_mask is not None
            m = r.body_mask & (f.depth_mm > 0)
            e = np.abs(f.depth_mm[m].astype(float) - r.depth_mm[m].astype(float))
            assert m.sum() > 2000 and np.median(e) <= 6.0, (m.sum(), np.median(e))
            assert np.mean(e < 12) > 0.75, np.mean(e < 12)
            checked += 1
    assert max_err_ms <= 0.5, f"fitted clock maps frames to master time with {max_err_ms:.3f} ms error"
    assert 0 < colour < len(frames)  # colour every 2nd frame (by frame counter)
    assert np.all(np.diff(take.frames.t_master_ns) >= 0)


def test_truth_round_trip(tiny_session: tuple[Path, SimulationSummary]) -> None:
    out, _ = tiny_session
    truth = read_truth(out)
    sc = parse_scenario(TINY)
    rig = build_rig(sc)
    assert set(truth.sensors) == {"sensor-1", "sensor-2"}
    for rs in rig.sensors:
        assert np.array_equal(truth.sensors[rs.sensor_id].T_world_camera, rs.T_world_camera)
        assert truth.sensors[rs.sensor_id].clock == rs.clock
    assert truth.body_model_id.startswith("synthetic")
    assert np.allclose(truth.betas[:2], [0.3, -0.2])
    cal = truth.capture("calibration")
    assert not cal.person_in_view and cal.t_s.size == 0 and cal.frames is not None and cal.frames.t_s.size > 0
    take = truth.capture("take-001")
    from kinemesh_core.body_model import forward_batch, synthetic_smpl_like

    model = synthetic_smpl_like()
    _, joints = forward_batch(model, truth.betas, take.poses, take.transl)
    assert np.allclose(joints, take.joints, atol=1e-9)
    assert take.t_s.size == 61 and np.allclose(np.diff(take.t_s), 1 / 120)  # 0.5 s at 120 Hz, both ends
    assert take.vertices.dtype == np.float32 and take.vertices.shape[1:] == (model.n_vertices, 3)
    assert take.vertices[:, :, 2].min() > -0.02, "the body stands on the floor"
    assert np.all(truth.master_ns_to_s(take.t_master_ns) == pytest.approx(take.t_s, abs=1e-9))
    # Virtual markers at 480 Hz on the clothed surface; the MHAD protocol applied to the true surface itself
    # (markers attached in the first frame, followed on the surface) reproduces them to within a millimetre.
    mk = take.markers
    assert mk is not None and mk.positions.shape == (241, len(mk.names), 3) and len(mk.names) >= 30
    assert 0 < mk.extremity.sum() < len(mk.names)
    idx = np.searchsorted(mk.t_s, take.vertex_t_s - 1e-9)
    assert np.allclose(mk.t_s[idx], take.vertex_t_s, atol=1e-9)
    d = point_to_mesh_distance(mk.positions[idx[0]], take.vertices[0], truth.faces)
    assert np.all(d < 0.02), d.max()
    res = marker_rmse(take.vertices, truth.faces, mk.positions[idx], exclude=mk.extremity, names=mk.names)
    assert res.median_mm < 1.0, res.median_mm


def test_refuses_non_empty_folder(tmp_path: Path) -> None:
    (tmp_path / "x").write_text("keep me", encoding="utf-8")
    with pytest.raises(ValueError, match="not empty"):
        simulate_session(parse_scenario(TINY), tmp_path, workers=0)
    assert (tmp_path / "x").read_text(encoding="utf-8") == "keep me"


def test_tracking_errors_against_truth(tiny_session: tuple[Path, SimulationSummary]) -> None:
    out, _ = tiny_session
    truth = read_truth(out)
    take = truth.capture("take-001")
    fr = take.frames
    assert fr is not None and fr.vertices is not None
    # "Predictions" = the truth at the rendered frames' times (~60 Hz over both sensors): only the linear
    # interpolation to the 120 Hz truth times separates them.
    keep = np.concatenate([[True], np.diff(fr.t_master_ns) > 0])
    t, joints, verts = fr.t_master_ns[keep], fr.joints[keep], fr.vertices[keep].astype(np.float64)
    res = tracking_errors(truth, "take-001", t, joints, pred_vertices=verts, pred_faces=truth.faces)
    assert res.mpjpe_mm < 3.0, res.mpjpe_mm
    assert res.surface is not None and res.surface_error_mm_mean < 3.0, res.surface
    assert res.markers is not None and res.marker_rmse_mm_median < 3.0, res.markers.median_mm
    assert res.frames_evaluated >= 50
    shifted = tracking_errors(truth, "take-001", t, joints + np.array([0.0, 0.0, 0.02]))
    assert shifted.mpjpe_mm == pytest.approx(20.0, abs=3.0), shifted.mpjpe_mm
    assert set(res.to_dict()) >= {"mpjpe_mm", "marker_rmse_mm_median", "surface_error_mm_mean"}
    with pytest.raises(ValueError, match="no overlap"):
        tracking_errors(truth, "take-001", t + 10**11, joints)


def test_bvh_take_drives_the_body() -> None:
    bvh = DATA / "cmu_style_test.bvh"
    d = dict(TINY)
    d["captures"] = {"takes": [{"name": "b", "duration_s": 0.5, "bvh": {"file": str(bvh), "joint_map": "cmu"}}]}
    sc = parse_scenario(d)
    body = SimBody.from_scenario(sc)
    motion = body.take_motion(sc, 0)
    poses, transl = body.state(motion, np.linspace(0.0, 0.5, 7))
    verts = body.surface(poses, transl)
    assert np.all(np.isfinite(verts)) and verts.shape == (7, body.model.n_vertices, 3)
    assert abs(verts[0, :, 2].min()) < 0.02, "grounded on the floor"
    centre = verts[0].mean(axis=0)[:2]
    assert np.linalg.norm(centre - sc.marker_grid.centre_world[:2]) < 0.3, centre  # placed on the grid centre
    assert not np.allclose(poses[0], poses[1]), "the BVH moves the joints (t = 0.083 s, between frames 2 and 3)"
    assert np.linalg.norm(transl[-1] - transl[0]) > 0.1, "and the root (20 BVH units over the clip)"
