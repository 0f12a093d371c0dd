"""Each export format read back by an independent reader, positions within 0.1 mm, rates and units right."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from kinemesh_core.body_model import Y_UP_TO_Z_UP_ROTVEC, forward, forward_batch, synthetic_smpl_like
from kinemesh_core.export import (
    WORLD_TO_OPENSIM,
    write_bvh,
    write_c3d,
    write_glb,
    write_joint_table_csv,
    write_mesh_sequence,
    write_mot,
    write_trc,
)
from kinemesh_core.transforms import quat_wxyz_to_matrix, quat_xyzw_to_wxyz, rotvec_to_matrix

RATE = 60.0
T = 12


@pytest.fixture(scope="module")
def take():  # type: ignore[no-untyped-def]
    model = synthetic_smpl_like()
    rng = np.random.default_rng(7)
    betas = 0.5 * rng.normal(size=model.n_betas)
    times = np.arange(T) / RATE
    poses = 0.25 * rng.normal(size=(T, model.n_joints, 3))
    poses[:, 0] = Y_UP_TO_Z_UP_ROTVEC + 0.1 * rng.normal(size=(T, 3))
    transl = np.stack([np.linspace(1.0, 1.5, T), np.full(T, 2.0), np.full(T, 0.05)], axis=-1)
    vertices, joints = forward_batch(model, betas, poses, transl)
    return model, betas, times, poses, transl, vertices, joints


def test_c3d_read_by_ezc3d_and_c3d(tmp_path: Path, take) -> None:  # type: ignore[no-untyped-def]
    import c3d
    import ezc3d

    model, _, _, _, _, _, joints = take
    labels = list(model.joint_names)
    pts = joints.copy()
    pts[3, 2] = np.nan  # an occluded sample
    path = write_c3d(tmp_path / "take.c3d", labels, pts, RATE)
    r = ezc3d.c3d(str(path))
    assert r["parameters"]["POINT"]["RATE"]["value"][0] == RATE
    assert r["parameters"]["POINT"]["UNITS"]["value"] == ["mm"]
    assert list(r["parameters"]["POINT"]["LABELS"]["value"]) == labels
    got = np.transpose(r["data"]["points"][:3], (2, 1, 0)) / 1000.0
    ok = ~np.isnan(pts)
    err = np.abs(got[ok] - pts[ok]).max()
    assert err < 1e-4, f"ezc3d reads positions {err * 1000:.4f} mm off"
    assert np.isnan(got[3, 2]).all(), "occluded sample must read as missing"
    with open(path, "rb") as f, warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "no analog data" is expected
        reader = c3d.Reader(f)
        assert reader.point_rate == RATE
        assert [s.strip() for s in reader.point_labels] == labels
        frames = [points.copy() for _, points, _ in reader.read_frames()]
    assert len(frames) == T
    assert np.abs(frames[0][:, :3] / 1000.0 - pts[0]).max() < 1e-4
    assert frames[3][2, 3] < 0, "c3d marks the occluded sample with a negative residual"


def test_trc_and_mot_load_in_opensim(tmp_path: Path, take) -> None:  # type: ignore[no-untyped-def]
    osim = pytest.importorskip("opensim")
    model, _, times, _, _, _, joints = take
    labels = list(model.joint_names)
    trc = write_trc(tmp_path / "markers.trc", labels, joints, RATE, times_s=times)
    table = osim.TimeSeriesTableVec3(str(trc))
    assert table.getNumRows() == T and table.getNumColumns() == len(labels)
    assert table.getTableMetaDataAsString("Units") == "mm"
    assert float(table.getTableMetaDataAsString("DataRate")) == RATE
    col = table.getDependentColumn(labels[5])
    v = col[4]
    expected = WORLD_TO_OPENSIM @ joints[4, 5] * 1000.0
    got = np.array([v.get(0), v.get(1), v.get(2)])
    assert np.abs(got - expected).max() < 0.1, f"TRC marker off by {np.abs(got - expected).max():.4f} mm"
    assert abs(table.getIndependentColumn()[4] - times[4]) < 1e-6

    angles = np.degrees(np.random.default_rng(1).normal(size=(T, 3)))
    mot = write_mot(tmp_path / "angles.mot", ["knee_r_flexion", "hip_r_flexion", "elbow_l_flexion"], angles, times)
    st = osim.TimeSeriesTable(str(mot))
    assert st.getNumRows() == T and list(st.getColumnLabels()) == ["knee_r_flexion", "hip_r_flexion", "elbow_l_flexion"]
    assert abs(st.getDependentColumn("hip_r_flexion")[7] - angles[7, 1]) < 1e-5
    assert st.getTableMetaDataAsString("inDegrees") == "yes"


def _bvh_fk(mocap, names: list[str], frame: int) -> dict[str, np.ndarray]:  # type: ignore[no-untyped-def]
    """Forward kinematics from what the independent parser read (offsets, channels, values)."""
    from scipy.spatial.transform import Rotation

    out: dict[str, np.ndarray] = {}
    glob: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for name in names:
        off = np.array(mocap.joint_offset(name), dtype=float)
        chans = mocap.joint_channels(name)
        vals = mocap.frame_joint_channels(frame, name, chans)
        rot_ch = [c for c in chans if c.endswith("rotation")]
        rot_vals = [vals[chans.index(c)] for c in rot_ch]
        R = Rotation.from_euler("".join(c[0] for c in rot_ch), rot_vals, degrees=True).as_matrix()
        parent = mocap.joint_parent(name)
        if parent is None:
            pos = np.array([vals[chans.index(c)] for c in ("Xposition", "Yposition", "Zposition")]) + off
            glob[name] = (R, pos)
        else:
            Rp, pp = glob[parent.name]
            glob[name] = (Rp @ R, pp + Rp @ off)
        out[name] = glob[name][1]
    return out


def test_bvh_parsed_by_independent_reader_matches_our_joints(tmp_path: Path, take) -> None:  # type: ignore[no-untyped-def]
    from bvh import Bvh

    model, betas, _, poses, transl, _, joints = take
    path = write_bvh(tmp_path / "take.bvh", model, betas, poses, transl, RATE)
    mocap = Bvh(path.read_text())
    assert mocap.nframes == T
    assert abs(mocap.frame_time - 1.0 / RATE) < 1e-7
    names = mocap.get_joints_names()
    assert sorted(names) == sorted(model.joint_names)  # depth-first order in the file
    z_up_to_y_up = rotvec_to_matrix(Y_UP_TO_Z_UP_ROTVEC).T
    for frame in (0, 5, T - 1):
        fk = _bvh_fk(mocap, names, frame)
        for name in names:
            k = model.joint_names.index(name)
            expected = z_up_to_y_up @ joints[frame, k] * 100.0
            err = np.abs(fk[name] - expected).max() * 10.0  # cm -> mm
            assert err < 0.1, f"BVH joint {name} frame {frame} off by {err:.4f} mm"


def test_glb_round_trip_skinning_matches_our_mesh(tmp_path: Path, take) -> None:  # type: ignore[no-untyped-def]
    import pygltflib

    model, betas, times, poses, transl, vertices, joints = take
    path = write_glb(tmp_path / "take.glb", model, betas, poses, transl, times)
    g = pygltflib.GLTF2().load(str(path))
    blob = g.binary_blob()

    def read(i: int) -> np.ndarray:
        acc = g.accessors[i]
        view = g.bufferViews[acc.bufferView]
        dtype = {pygltflib.FLOAT: np.float32, pygltflib.UNSIGNED_SHORT: np.uint16, pygltflib.UNSIGNED_INT: np.uint32}[
            acc.componentType
        ]
        n = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}[acc.type]
        a = np.frombuffer(blob, dtype=dtype, count=acc.count * n, offset=view.byteOffset)
        return a.reshape(acc.count, n) if n > 1 else a

    prim = g.meshes[0].primitives[0]
    pos = read(prim.attributes.POSITION).astype(np.float64)
    jid = read(prim.attributes.JOINTS_0).astype(int)
    w = read(prim.attributes.WEIGHTS_0).astype(np.float64)
    ibm = np.transpose(read(g.skins[0].inverseBindMatrices).reshape(-1, 4, 4), (0, 2, 1)).astype(np.float64)
    anim = g.animations[0]
    frame = 6
    assert abs(read(anim.samplers[0].input)[frame] - (times[frame] - times[0])) < 1e-6
    # Node TRS at this frame from the animation channels
    trs = {
        i: (np.array(n.translation or [0, 0, 0], float), np.array(n.rotation or [0, 0, 0, 1], float))
        for i, n in enumerate(g.nodes)
    }
    for ch in anim.channels:
        out = read(anim.samplers[ch.sampler].output)[frame].astype(np.float64)
        t_, q_ = trs[ch.target.node]
        trs[ch.target.node] = (out, q_) if ch.target.path == "translation" else (t_, out)

    def local(i: int) -> np.ndarray:
        M = np.eye(4)
        M[:3, :3] = quat_wxyz_to_matrix(quat_xyzw_to_wxyz(trs[i][1]))
        M[:3, 3] = trs[i][0]
        return M

    parent = {c: i for i, n in enumerate(g.nodes) for c in (n.children or [])}

    def world(i: int) -> np.ndarray:
        return world(parent[i]) @ local(i) if i in parent else local(i)

    skin_joints = g.skins[0].joints
    mats = np.stack([world(n) @ ibm[k] for k, n in enumerate(skin_joints)])
    skinned = np.einsum("vk,vkij,vj->vi", w, mats[jid], np.c_[pos, np.ones(len(pos))])[:, :3]
    y_up = rotvec_to_matrix(Y_UP_TO_Z_UP_ROTVEC).T
    # The GLB keeps the 4 largest weights: compare joints exactly, the mesh where weights are <= 4-sparse.
    jw = np.stack([world(n)[:3, 3] for n in skin_joints])
    err_j = np.abs(jw - joints[frame] @ y_up.T).max()
    assert err_j < 1e-4, f"glTF joints off by {err_j * 1000:.4f} mm"
    sparse = (model.weights > 1e-9).sum(axis=1) <= 4
    assert sparse.mean() > 0.5
    err_v = np.abs(skinned[sparse] - vertices[frame][sparse] @ y_up.T).max()
    assert err_v < 1e-4, f"glTF skinned vertices off by {err_v * 1000:.4f} mm"


def test_mesh_sequence_is_watertight_and_readable(tmp_path: Path, take) -> None:  # type: ignore[no-untyped-def]
    import trimesh

    model, _, _, _, _, vertices, _ = take
    paths = write_mesh_sequence(tmp_path / "meshes", vertices[:3], model.faces, fmt="ply")
    assert [p.name for p in paths] == ["frame_000000.ply", "frame_000001.ply", "frame_000002.ply"]
    m = trimesh.load(paths[1], process=False)
    assert np.abs(np.asarray(m.vertices) - vertices[1]).max() < 1e-6
    assert m.is_watertight == trimesh.Trimesh(vertices[1], model.faces, process=False).is_watertight
    with pytest.raises(ValueError, match="unknown mesh format"):
        write_mesh_sequence(tmp_path / "m2", vertices[:1], model.faces, fmt="stl")


def test_csv_table_and_bad_inputs(tmp_path: Path, take) -> None:  # type: ignore[no-untyped-def]
    import csv

    model, _, times, _, _, _, joints = take
    path = write_joint_table_csv(tmp_path / "t.csv", times, {"pelvis_x_m": joints[:, 0, 0], "gap": np.full(T, np.nan)})
    rows = list(csv.reader(path.open()))
    assert rows[0] == ["time_s", "pelvis_x_m", "gap"] and len(rows) == T + 1
    assert abs(float(rows[3][1]) - joints[2, 0, 0]) < 1e-6 and rows[3][2] == ""
    with pytest.raises(ValueError, match="labels"):
        write_c3d(tmp_path / "x.c3d", ["a"], joints, RATE)
    with pytest.raises(ValueError, match="rate_hz"):
        write_trc(tmp_path / "x.trc", list(model.joint_names), joints, 0.0)
    with pytest.raises(IsADirectoryError):
        write_trc(tmp_path, list(model.joint_names), joints, RATE)
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(OSError, match="cannot create the folder"):
        write_c3d(blocker / "sub" / "x.c3d", list(model.joint_names), joints, RATE)
    assert forward(model).vertices.shape == (model.n_vertices, 3)


def test_a_take_from_a_calibration_off_level_is_exported_level(tmp_path: Path) -> None:
    """A take processed from a calibration whose world is y up (its ``summary["T_level_world"]``) is exported in
    the level world every format expects: its joint table equals the one of the same motion tracked z up."""
    import csv
    from dataclasses import replace

    from kinemesh_core.body_model import rest_joints
    from kinemesh_core.export import export_result, level_result
    from kinemesh_core.results import TakeResult, moved_result
    from kinemesh_core.transforms import invert_transform
    from tests._viewer_fixtures import write_take

    model = synthetic_smpl_like()
    level = write_take(tmp_path, "take-001", 12, rate_hz=60.0, seed=4)
    T = np.eye(4)  # from a y-up world with its origin elsewhere into the level one
    T[:3, :3] = rotvec_to_matrix(np.array([np.pi / 2, 0.0, 0.0]))
    T[:3, 3] = [0.2, -0.4, 0.9]
    j0 = rest_joints(model, level.betas)[0]
    tilted = moved_result(level, invert_transform(T), j0)
    tilted = replace(tilted, summary={**tilted.summary, "T_level_world": T.tolist()})
    assert np.abs(tilted.joints - level.joints).max() > 0.5, "the y-up result differs from the level one"

    def table(result: TakeResult, name: str) -> np.ndarray:
        out = export_result(result, model, "csv", tmp_path / name)
        with open(out.files[0], newline="") as fh:
            rows = list(csv.reader(fh))
        return np.array(rows[1:], dtype=np.float64)

    assert np.abs(table(tilted, "tilted.csv") - table(level, "level.csv")).max() < 1e-9
    once = level_result(tilted, model)
    assert "T_level_world" not in once.summary and level_result(once, model) is once, "levelled once only"
