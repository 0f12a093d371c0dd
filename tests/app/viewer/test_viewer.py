"""The 3D viewer without a browser: skinning maths, residual colours, the review room, live frames, studio routes."""

from __future__ import annotations

import socket
import time
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from app.viewer import (
    RawClouds,
    ViewerServer,
    ViewerSettings,
    bone_transforms,
    load_review_take,
    skinned_body,
    top4_weights,
    vertex_residuals,
)
from kinemesh_core.body_model import forward, synthetic_smpl_like
from kinemesh_core.camera import kinect_v2_depth
from kinemesh_core.results import read_result
from kinemesh_core.transforms import quat_wxyz_to_matrix
from tests._viewer_fixtures import fake_clouds, make_session, write_take


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_session(tmp_path_factory.mktemp("viewer"))


@pytest.fixture(scope="module")
def viewer(session: Path) -> Iterator[ViewerServer]:
    v = ViewerServer("127.0.0.1", free_port(), ViewerSettings(live_max_hz=20.0, mesh_update_hz=4.0))
    v.load_take(session, "take-001", clouds=fake_clouds(read_result(session, "take-001")))
    yield v
    v.close()


def test_bones_at_T_world_joint_skin_the_rest_mesh_exactly_like_the_model() -> None:
    m = synthetic_smpl_like()
    rng = np.random.default_rng(3)
    poses = 0.4 * rng.normal(size=(3, m.n_joints, 3))
    transl = rng.normal(size=(3, 3))
    G = bone_transforms(m, None, poses, transl)
    body = skinned_body(m)
    for t in range(3):
        ref = forward(m, None, poses[t], transl[t])
        assert np.abs(G[t] - ref.T_world_joint).max() < 1e-12
        # What the browser computes: Σ_k w_ik · G_k · [I | −J_rest_k] · v_i with the bones' rest poses [I | J_k].
        A = G[t].copy()
        A[:, :3, 3] -= np.einsum("kab,kb->ka", G[t][:, :3, :3], body.rest_bone_positions)
        v = body.rest_vertices.astype(np.float64)
        skinned = np.einsum("vk,kab,vb->va", m.weights, A[:, :3, :3], v) + m.weights @ A[:, :3, 3]
        err = np.abs(skinned - ref.vertices).max()
        assert err < 1e-5, f"full-weight skinning differs from forward() by {err:.2e} m (float32 rest mesh)"


def test_top4_weights_keep_the_largest_four_and_sum_to_one() -> None:
    w = np.random.default_rng(0).random((50, 24))
    w /= w.sum(axis=1, keepdims=True)
    t = top4_weights(w)
    assert ((t > 0).sum(axis=1) <= 4).all()
    assert np.allclose(t.sum(axis=1), 1.0, atol=1e-6)
    order = np.argsort(w, axis=1)[:, -4:]
    assert (np.take_along_axis(t, order, axis=1) > 0).all(), "the four kept are the four largest"


def test_residuals_colour_distance_and_grey_out_unobserved_vertices() -> None:
    v = np.array([[0.0, 0, 0], [1.0, 0, 0], [5.0, 0, 0]])
    pts = np.array([[0.0, 0, 0.001], [1.0, 0, 0.025]])
    r = vertex_residuals(v, pts, max_mm=30.0, unseen_mm=60.0)
    assert np.allclose(r.distance_m[:2], [0.001, 0.025])
    assert list(r.observed) == [True, True, False]
    assert r.colors[0, 1] > r.colors[0, 0], "1 mm is green"
    assert r.colors[1, 0] > r.colors[1, 1], "25 mm of 30 is red-ish"
    assert tuple(r.colors[2]) == (150, 150, 150), "no point within 60 mm: grey, never a good colour"
    none = vertex_residuals(v, np.zeros((0, 3)), max_mm=30.0, unseen_mm=60.0)
    assert not none.observed.any()


def test_raw_clouds_pick_the_nearest_frame_within_the_gap() -> None:
    c = RawClouds(sensors=("k1",))
    c.times_ns["k1"] = np.array([0, 33_000_000, 66_000_000], dtype=np.int64)
    c.points["k1"] = [np.full((2, 3), i, dtype=np.float32) for i in range(3)]
    got = c.nearest("k1", 40_000_000, 20_000_000)
    assert got is not None and got[0, 0] == 1
    assert c.nearest("k1", 200_000_000, 20_000_000) is None
    assert c.nearest("k2", 0, 10) is None


def test_review_take_matches_the_result(session: Path) -> None:
    rt = load_review_take(session, "take-001")
    r = read_result(session, "take-001")
    assert rt.n_frames == r.n_frames and rt.rate_hz == 30.0
    assert np.abs(rt.T_world_joint[:, :, :3, 3] - r.joints).max() < 1e-9, "bone positions are the result's joints"
    assert "knee_r_flexion" in rt.angle_names and rt.angles_deg.shape == (r.n_frames, len(rt.angle_names))
    assert np.allclose(rt.frame_rms_mm, r.fit_rms_mm[r.nearest_fit])
    with pytest.raises(ValueError, match="no result"):
        load_review_take(session, "take-099")


def _bones_equal(viewer: ViewerServer, G: np.ndarray, which: str = "review") -> float:
    wxyz, pos = viewer.body_bone_state(which)
    return max(float(np.abs(quat_wxyz_to_matrix(wxyz) - G[:, :3, :3]).max()), float(np.abs(pos - G[:, :3, 3]).max()))


def test_no_public_share_links(viewer: ViewerServer) -> None:
    from app.viewer._viser_adapter import accepts_share_requests

    assert not accepts_share_requests(viewer.server), "a client cannot ask viser to tunnel the scene outside"


def test_timeline_moves_the_mesh_to_that_frames_bones(viewer: ViewerServer) -> None:
    rt = viewer.review
    assert rt is not None
    for k in (0, 17, rt.n_frames - 1):
        viewer.set_frame(k)
        assert viewer.frame_index == k and int(viewer.gui.frame.value) == k
        err = _bones_equal(viewer, rt.T_world_joint[k])
        assert err < 1e-6, f"frame {k}: server-side bones differ from T_world_joint by {err:.2e}"
    viewer.set_frame(5)
    viewer.step(1)
    assert viewer.frame_index == 6 and _bones_equal(viewer, rt.T_world_joint[6]) < 1e-6
    viewer.set_frame(10_000)
    assert viewer.frame_index == rt.n_frames - 1, "clipped to the take"


def test_scene_has_every_layer_and_the_clouds_follow_the_cursor(viewer: ViewerServer) -> None:
    names = set(viewer.scene_node_names())
    for n in ("/floor", "/review/mesh", "/review/skeleton", "/review/joints", "/review/residuals"):
        assert n in names, f"{n} missing from {sorted(names)}"
    assert {f"/clouds/k{i}" for i in range(1, 5)} <= names
    rt = viewer.review
    assert rt is not None
    viewer.set_frame(12)
    t = int(rt.result.t_master_ns[12])
    want = viewer.clouds.nearest("k3", t, int(1e9 / 15))
    assert want is not None
    assert np.array_equal(np.asarray(viewer._ctx.clouds["k3"].points), want), "k3's cloud is its frame nearest t"
    viewer.gui.residuals.value = True
    viewer.set_frame(12)
    res = viewer.last_residuals
    assert res is not None and res.observed_fraction > 0.5, (
        f"points around the joints cover the body ({res.observed_fraction:.2f})"
    )
    viewer.gui.residuals.value = False


def test_calibrated_cameras_become_frusta_and_markers(viewer: ViewerServer) -> None:
    from kinemesh_core.marker_grid import MarkerGrid

    T = np.eye(4)
    T[:3, 3] = [3.0, 0.5, 1.6]
    cal = SimpleNamespace(
        cameras=(
            SimpleNamespace(sensor_id="k1", T_world_camera=T, intrinsics=kinect_v2_depth()),
            SimpleNamespace(sensor_id="k2", T_world_camera=None, intrinsics=kinect_v2_depth()),
        ),
        markers=(SimpleNamespace(position_world=(0.5, 0.5, 0.0)), SimpleNamespace(position_world=(1.0, 0.5, 0.0))),
        grid=MarkerGrid(),
    )
    viewer.show_calibration(cal)
    names = set(viewer.scene_node_names())
    assert "/cameras/k1" in names and "/cameras/k2" not in names, "a failed camera gets no frustum"
    assert "/markers" in names
    f = viewer._calibration.frusta["k1"]
    assert np.allclose(f.position, [3.0, 0.5, 1.6])
    assert abs(f.fov - 2 * np.arctan2(424 / 2, kinect_v2_depth().fy)) < 1e-9


def test_compare_overlays_or_places_a_second_take_beside(viewer: ViewerServer, session: Path) -> None:
    viewer.load_compare(session, "take-002")
    rt, cmp = viewer.review, viewer.compare
    assert rt is not None and cmp is not None
    viewer.set_frame(9)
    assert _bones_equal(viewer, cmp.T_world_joint[9], "compare") < 1e-6, "same time from each take's start"
    viewer.gui.compare_mode.value = "side by side"
    viewer._review.place_compare()
    body = viewer._review.compare_body
    assert body is not None and np.allclose(body.frame.position, [0.0, 1.2, 0.0])
    viewer.clear_compare()
    assert "/compare/mesh" not in viewer.scene_node_names()


def test_playback_advances_at_the_take_rate_and_loops(viewer: ViewerServer) -> None:
    viewer.set_frame(0)
    viewer.set_playing(True)
    t0 = time.monotonic()
    time.sleep(0.5)
    # Playback follows the wall clock (frames are skipped, never slowed): 30 Hz × dt, within a few frames. One
    # tick of the loop may stall on a loaded machine (a mesh push; CI once read frame 8 at 0.58 s), so the frame
    # is read again for up to 0.3 s: a playback running at another rate matches at none of those reads.
    reads = []
    while True:
        k, dt = viewer.frame_index, time.monotonic() - t0
        reads.append((k, round(dt, 2)))
        if abs(k - 30 * dt) <= 4 or dt > 0.8:
            break
        time.sleep(0.02)
    viewer.set_playing(False)
    assert abs(k - 30 * dt) <= 4, f"frames read (frame, seconds) during 30 Hz playback: {reads}"
    viewer.gui.range.value = (20, 25)
    viewer.set_frame(24)
    viewer.set_playing(True)
    time.sleep(0.4)
    k = viewer.frame_index
    viewer.set_playing(False)
    viewer.gui.range.value = (0, 29)
    assert 20 <= k <= 25, f"looping 20-25 left the range: frame {k}"


def test_export_clip_writes_a_viser_recording(viewer: ViewerServer, tmp_path: Path) -> None:
    data, path = viewer.export_clip(2, 8, tmp_path / "clip.viser")
    assert path.is_file() and path.stat().st_size == len(data) > 10_000
    with pytest.raises(ValueError, match="clip frames"):
        viewer.export_clip(8, 2)
    viewer.server.get_scene_serializer().serialize()  # the serializer API is still reusable after an export


def test_live_keeps_only_the_newest_pose(viewer: ViewerServer) -> None:
    m = synthetic_smpl_like()
    viewer.start_live(m)
    rng = np.random.default_rng(1)
    poses = 0.3 * rng.normal(size=(60, m.n_joints, 3))
    transl = rng.normal(size=(60, 3))
    for i in range(60):  # far faster than live_max_hz = 20
        viewer.push_live(poses[i], transl[i], offsets=np.full(m.n_vertices, 0.01))
    deadline = time.monotonic() + 3.0
    G = bone_transforms(m, None, poses[-1:], transl[-1:])[0]
    while time.monotonic() < deadline and _bones_equal(viewer, G, "live") > 1e-6:
        time.sleep(0.02)
    s = viewer.stats
    assert _bones_equal(viewer, G, "live") < 1e-6, "the last pose pushed is the one shown"
    assert s.live_pushed >= 60 and s.live_replaced >= 40, f"{s}: bursts are replaced, not queued"
    assert s.live_sent <= 20 and s.mesh_vertex_updates >= 1
    with pytest.raises(ValueError, match="push_live needs"):
        viewer.push_live(np.zeros((3, 3)), np.zeros(3))
    viewer.stop_live()


@pytest.mark.slow
def test_a_client_that_never_reads_does_not_grow_the_server_buffer(viewer: ViewerServer) -> None:
    """Slow browsers get the newest state, not a backlog: viser replaces pending bone updates by key."""
    import viser
    from websockets.sync.client import connect

    from app.viewer._viser_adapter import pending_broadcast_messages

    m = synthetic_smpl_like()
    viewer.start_live(m)
    with connect(
        f"ws://127.0.0.1:{viewer.get_port()}", subprotocols=[f"viser-v{viser.__version__}"], open_timeout=5
    ) as ws:  # type: ignore[list-item]
        ws.recv(timeout=5)
        time.sleep(0.2)
        before = pending_broadcast_messages(viewer.server)
        for i in range(200):
            viewer.push_live(0.01 * i * np.ones((m.n_joints, 3)), np.zeros(3))
            viewer._live.send_pending()
        after = pending_broadcast_messages(viewer.server)
    viewer.stop_live()
    # 200 frames × (48 bone + 3 skeleton/axes) messages would be >10k if queued; replaced ones are dropped.
    assert after - before < 200, f"buffer grew by {after - before} messages for 200 frames"


def test_studio_routes_give_the_viewer_url_and_load_a_review(tmp_path: Path) -> None:
    from fastapi.testclient import TestClient

    from app.studio.server import create_app
    from app.studio.settings import StudioSettings

    settings = StudioSettings(data_dir=tmp_path / "data", port=0, viewer_port=free_port())
    app = create_app(settings, setup_token="tok", preview_relay=False, viewer=True)
    with TestClient(app) as c:
        r = c.post("/api/v1/auth/setup", json={"setup_token": "tok", "username": "coach", "password": "a-strong-pass"})
        h = {"X-CSRF-Token": r.json()["csrf_token"]}
        info = c.get("/api/v1/viewer").json()
        # The console embeds the studio's own /viewer/ proxy, never viser's private loopback port.
        assert info["embed_url"] == "/viewer/" and info["websocket"] == "ws://testserver/viewer", info
        assert "port" not in info
        sid = c.post("/api/v1/sessions", json={"name": "S"}, headers=h).json()["id"]
        d = Path(app.state.store.get_session(sid)["directory"])
        r = c.post(f"/api/v1/sessions/{sid}/review", json={"take": "take-001"}, headers=h)
        assert r.status_code == 409 and "not been processed" in r.json()["detail"]
        write_take(d, "take-001", 12)
        r = c.post(f"/api/v1/sessions/{sid}/review", json={"take": "take-001"}, headers=h)
        assert r.status_code == 200, r.text
        assert r.json()["n_frames"] == 12 and "no raw point clouds" in r.json()["clouds"]
        assert c.get("/api/v1/viewer").json()["review"]["take"] == "take-001"
        # Compare with another athlete's session.
        sid2 = c.post("/api/v1/sessions", json={"name": "Other"}, headers=h).json()["id"]
        body = {"take": "take-001", "compare_take": "take-001", "compare_session_id": sid2}
        assert c.post(f"/api/v1/sessions/{sid}/review", json=body, headers=h).status_code == 409, "not processed"
        write_take(Path(app.state.store.get_session(sid2)["directory"]), "take-001", 10, seed=4)
        r = c.post(f"/api/v1/sessions/{sid}/review", json=body, headers=h)
        assert r.status_code == 200 and r.json()["compare"] == "take-001", r.text
        assert app.state.viewer.compare is not None and app.state.viewer.compare.n_frames == 10
    assert app.state.viewer is None, "the viewer stops with the studio"


def test_raw_clouds_are_the_projected_depth_frames_of_the_take(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import kinemesh_core.processing._rig as rig_module
    import tests._recording_fixtures as rf
    from app.viewer import load_raw_clouds
    from kinemesh_core.clock import ClockModel
    from kinemesh_core.observations import DepthProjector, ObservationOptions
    from kinemesh_core.recording import Frame, open_session
    from tests._recording_fixtures import tiny_intrinsics
    from tests._recording_fixtures import write_session as write_recorded_session

    def smooth_frame(sensor_id: str, capture: str, i: int, t_ns: int, rng: np.random.Generator) -> Frame:
        depth = (1800 + 10 * np.arange(rf.W)[None, :] + 0 * np.arange(rf.H)[:, None] + i).astype(np.uint16)
        return Frame(sensor_id, capture, i, t_ns, depth, None, None)

    monkeypatch.setattr(rf, "make_frame", smooth_frame)  # a tilted plane ~2 m away instead of random depth
    epoch = 1_765_000_000_000_000_000
    write_recorded_session(
        tmp_path, {"k1": ClockModel(1e9, 0.0, epoch), "k2": ClockModel(2e9, 0.0, epoch)}, n_frames=12
    )
    T = np.diag([1.0, -1.0, -1.0, 1.0])  # looking straight down from 3 m
    T[:3, 3] = [0.0, 0.0, 3.0]
    cal = SimpleNamespace(
        cameras=[
            SimpleNamespace(sensor_id="k1", T_world_camera=T, intrinsics=tiny_intrinsics()),
            SimpleNamespace(sensor_id="k2", T_world_camera=None, intrinsics=tiny_intrinsics()),
        ]
    )
    monkeypatch.setattr(rig_module, "load_calibration", lambda _path: cal)  # fmt: skip
    clouds = load_raw_clouds(tmp_path, "take-001", points_per_cloud=50, stride=1)
    assert clouds.reason == "" and clouds.sensors == ("k1",), "the uncalibrated sensor is left out"
    assert clouds.times_ns["k1"].shape == (12,) and np.all(np.diff(clouds.times_ns["k1"]) > 0)
    first = next(f for f in open_session(tmp_path).frames("take-001", ["k1"]))
    want = DepthProjector(tiny_intrinsics(), T, ObservationOptions(stride=1, compute_normals=False))(first.depth_mm)
    got = clouds.points["k1"][0]
    assert want.n_points > 100 and got.shape[0] == 50, f"{want.n_points} valid pixels, subsampled to 50"
    assert np.all((got[:, 2] > 0.85) & (got[:, 2] < 1.25)), "1.8-2.1 m below a camera 3 m up: z in 0.9-1.2 m"
    d = np.abs(got[:, None, :] - want.points_world[None].astype(np.float32)).sum(-1).min(axis=1)
    assert d.max() < 1e-5, "every cloud point is a projected depth pixel of that frame"
    assert clouds.thumbnails["k1"][0].shape == (6, 8, 3), "a 1/4-size depth image per frame for the frustum"
    assert "no raw point clouds" in load_raw_clouds(tmp_path / "nowhere", "take-001", points_per_cloud=5).reason


def test_frusta_show_the_studio_previews_or_the_takes_depth_frames(session: Path) -> None:
    from kinemesh_core.marker_grid import MarkerGrid

    img = np.zeros((24, 32, 3), dtype=np.uint8)
    img[:, :, 1] = 200
    cal = SimpleNamespace(
        cameras=(SimpleNamespace(sensor_id="k1", T_world_camera=np.eye(4), intrinsics=kinect_v2_depth()),),
        markers=(),
        grid=MarkerGrid(),
    )
    with ViewerServer(
        "127.0.0.1", free_port(), ViewerSettings(preview_interval_s=0.05), preview_source=lambda sid: img
    ) as v:
        v.show_calibration(cal)
        deadline = time.monotonic() + 5
        while v._calibration.frusta["k1"].image is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert v._calibration.frusta["k1"].image is not None and np.array_equal(
            v._calibration.frusta["k1"].image, img
        ), "live preview"
        assert "/markers" in v.scene_node_names(), "no estimated markers: the nominal grid is drawn"
        # In review the take's own depth frames replace the previews, following the cursor.
        clouds = fake_clouds(read_result(session, "take-001"), n_sensors=1)
        clouds.thumbnails["k1"] = [np.full((6, 8, 3), i, dtype=np.uint8) for i in range(len(clouds.points["k1"]))]
        v.load_take(session, "take-001", clouds=clouds)
        v.show_calibration(cal)  # the fixture session has no calibration.json
        rt = v.review
        assert rt is not None
        v.set_frame(20)
        j = clouds.nearest_index("k1", int(rt.result.t_master_ns[20]), int(1e9 / 15))
        assert j is not None and int(np.asarray(v._calibration.frusta["k1"].image)[0, 0, 0]) == j


def test_live_clouds_from_depth_previews_at_the_rig_calibration(tmp_path: Path, session: Path) -> None:
    from kinemesh_core.calibration import load_calibration
    from kinemesh_core.transforms import apply_transform, invert_transform
    from tests._viewer_fixtures import write_calibration

    (tmp_path / "s1").mkdir()
    cal_path = write_calibration(tmp_path / "s1")
    small = np.full((106, 128), 2500, dtype=np.uint16)  # a Kinect v2 frame's every 4th pixel, all at 2.5 m
    settings = ViewerSettings(preview_interval_s=0.05, points_per_cloud=500)
    with ViewerServer(
        "127.0.0.1", free_port(), settings, depth_source=lambda sid: small, calibration_source=lambda: cal_path
    ) as v:
        deadline = time.monotonic() + 5
        while len(v._calibration.live_clouds) < 4 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert {f"/cameras/k{i}" for i in range(1, 5)} <= set(v.scene_node_names()), "the rig's calibration is shown"
        assert len(v._calibration.live_clouds) == 4, "one live cloud per calibrated sensor"
        cam = load_calibration(cal_path).camera("k2")
        pts = np.asarray(v._calibration.live_clouds["k2"].points, dtype=np.float64)
        assert pts.shape == (500, 3), "subsampled to points_per_cloud"
        z_cam = apply_transform(invert_transform(cam.T_world_camera), pts)[:, 2]
        assert np.abs(z_cam - 2.5).max() < 1e-4, "each preview pixel lands at its depth along the camera's axis"
        v.load_take(session, "take-001", clouds=RawClouds())
        time.sleep(0.3)
        assert not v._calibration.live_clouds["k2"].visible, "in review the take's own clouds replace the live ones"


def test_the_review_shows_the_centre_of_mass_and_the_segments(viewer: ViewerServer) -> None:
    plot, table = viewer._review._biomechanics
    t, z, vz = plot.data
    rt = viewer._review.review
    assert rt is not None and len(t) == rt.n_frames
    # The synthetic take's root rises 0.9 m above the floor; the CoM follows it, its velocity is the derivative.
    assert np.all(np.isfinite(z)) and np.all(np.isfinite(vz)) and np.all(z > 0.3)
    np.testing.assert_allclose(vz, np.gradient(z, t), atol=1e-9)
    assert "| femur_l |" in table.content and "| hand_r |" in table.content and "kg" in table.content
