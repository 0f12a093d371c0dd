"""The OpenSim export: the model OpenSim loads, its geometry and coordinates against the body model's, IK run
by OpenSim, and the message without OpenSim."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from kinemesh_core.angles import joint_angles, neutral_corrections
from kinemesh_core.biomechanics import SEGMENTS, body_segment_parameters
from kinemesh_core.body_model import Y_UP_TO_Z_UP_ROTVEC, forward_batch, load_default
from kinemesh_core.export import WORLD_TO_OPENSIM
from kinemesh_core.export._osim import OSIM_JOINTS, PELVIS_COORDINATES, build_osim_model, coordinate_values
from kinemesh_core.transforms import matrix_to_rotvec, rotvec_to_matrix
from tests._take_fixtures import make_processed_take

osim = pytest.importorskip("opensim")

EXPECTED = {
    *PELVIS_COORDINATES,
    "lumbar_extension", "lumbar_bending", "lumbar_rotation", "neck_flexion", "neck_bending", "neck_rotation",
    *(f"{c}_{s}" for s in "lr" for c in (
        "hip_flexion", "hip_adduction", "hip_rotation", "knee_angle", "ankle_angle", "subtalar_angle",
        "arm_flex", "arm_add", "arm_rot", "elbow_flex", "pro_sup", "wrist_flex", "wrist_dev",
    )),
}  # fmt: skip


def _pose(model, rng):  # type: ignore[no-untyped-def]
    """A pose the model can take exactly: 3-DOF joints free, the knees and elbows flexed about their anatomical
    medio-lateral axis only, the joints lumped into rigid bodies (spine2/3, collars, toes, hands) at rest."""
    names = model.joint_names
    C = neutral_corrections(model, None)
    p = np.zeros((model.n_joints, 3))
    p[0] = matrix_to_rotvec(rotvec_to_matrix(np.array([0.0, 0.0, 0.6])) @ rotvec_to_matrix(Y_UP_TO_Z_UP_ROTVEC))
    for j in ("left_hip", "right_hip", "spine1", "neck", "left_shoulder", "right_shoulder"):
        p[names.index(j)] = rng.normal(scale=0.35, size=3)
    for j, theta in (("left_knee", 0.9), ("right_knee", 0.4), ("left_elbow", -1.0), ("right_elbow", -0.6)):
        k = names.index(j)
        Cp, Ck = C[model.parents[k]], C[k]
        p[k] = matrix_to_rotvec(Cp @ rotvec_to_matrix(np.array([theta, 0.0, 0.0])) @ Ck.T)
    return p


def test_the_model_reproduces_the_body_models_joint_centres_and_angles() -> None:
    model = load_default()
    rng = np.random.default_rng(1)
    pose = _pose(model, rng)
    transl = np.array([0.3, -0.2, 0.1])
    _, joints = forward_batch(model, None, pose[None], transl[None])
    q = {k: float(v[0]) for k, v in coordinate_values(model, None, pose[None], transl[None]).items()}
    om = build_osim_model(model, None, body_segment_parameters(model, None), {}, defaults=q)
    s = om.initSystem()
    coords = om.getCoordinateSet()
    assert {coords.get(i).getName() for i in range(coords.getSize())} == EXPECTED
    bodies = om.getBodySet()
    for seg in SEGMENTS:
        o = bodies.get(seg.name).getPositionInGround(s)
        want = WORLD_TO_OPENSIM @ joints[0, model.joint_names.index(seg.origin)]
        np.testing.assert_allclose([o.get(i) for i in range(3)], want, atol=1e-6, err_msg=seg.name)
    a = joint_angles(model, None, pose[None])
    for coord, angle, sign in (
        ("knee_angle_l", "knee_l_flexion", 1), ("knee_angle_r", "knee_r_flexion", 1),
        ("hip_flexion_r", "hip_r_flexion", 1), ("hip_adduction_r", "hip_r_abduction", -1),
        ("hip_rotation_l", "hip_l_rotation", 1), ("elbow_flex_l", "elbow_l_flexion", 1),
        ("lumbar_extension", "lumbar_flexion", -1), ("lumbar_bending", "lumbar_abduction", 1),
    ):  # fmt: skip
        assert coords.get(coord).getValue(s) == pytest.approx(sign * float(a.column(angle)[0]), abs=1e-9), coord
    assert q["knee_angle_l"] == pytest.approx(0.9) and q["elbow_flex_r"] == pytest.approx(0.6)


def test_body_masses_and_inertia_come_from_the_mesh() -> None:
    model = load_default()
    bsip = body_segment_parameters(model, None, mass_kg=72.0)
    om = build_osim_model(model, None, bsip, {})
    bodies = om.getBodySet()
    assert sum(bodies.get(i).getMass() for i in range(bodies.getSize())) == pytest.approx(72.0)
    for seg in bsip.segments:
        b = bodies.get(seg.name)
        assert b.getMass() == pytest.approx(seg.mass_kg)
        moments = b.getInertia().getMoments()
        products = b.getInertia().getProducts()
        tensor = np.array([[moments.get(0), products.get(0), products.get(1)],
                      [products.get(0), moments.get(1), products.get(2)],
                      [products.get(1), products.get(2), moments.get(2)]])  # fmt: skip
        # The same tensor in turned axes: same eigenvalues.
        np.testing.assert_allclose(np.linalg.eigvalsh(tensor), np.linalg.eigvalsh(seg.inertia_kg_m2), rtol=1e-9)
    assert [j.name for j in OSIM_JOINTS][:2] == ["lumbar", "neck"]


def test_export_writes_a_folder_opensim_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = make_processed_take(tmp_path / "s", n_frames=6)
    assert main(["export", str(d), "--take", "take-001", "--format", "osim", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)  # OpenSim's own printing does not reach stdout
    files = {Path(p).name: Path(p) for p in info["files"]}
    assert set(files) == {"take-001.osim", "take-001.trc", "take-001_ik_setup.xml", "take-001_ik.mot",
                          "take-001_ik_marker_errors.sto"}  # fmt: skip
    assert all(p.parent == d / "exports" / "take-001" / "opensim" for p in files.values())
    m = osim.Model(str(files["take-001.osim"]))
    m.initSystem()
    assert m.getBodySet().getSize() == 15 and m.getMarkerSet().getSize() > 43
    mot = osim.TimeSeriesTable(str(files["take-001_ik.mot"]))
    assert mot.getNumRows() == 6 and EXPECTED <= set(mot.getColumnLabels())
    rms = osim.TimeSeriesTable(str(files["take-001_ik_marker_errors.sto"])).getDependentColumn("marker_error_RMS")
    assert np.all(np.isfinite(rms.to_numpy())) and np.max(rms.to_numpy()) < 0.05
    setup = files["take-001_ik_setup.xml"].read_text()
    assert "<model_file>take-001.osim</model_file>" in setup and "<marker_file>take-001.trc</marker_file>" in setup


def test_without_opensim_the_extra_is_named(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    d = make_processed_take(tmp_path / "s", n_frames=3)
    monkeypatch.setitem(sys.modules, "opensim", None)
    assert main(["export", str(d), "--take", "take-001", "--format", "osim"]) == 2
    err = capsys.readouterr().err
    assert "kinemesh[opensim]" in err and len(err.strip().splitlines()) == 1, err
    assert not (d / "exports" / "take-001" / "opensim").exists()
