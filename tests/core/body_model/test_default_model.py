"""The shipped default model (derived from anny): structure, agreement with anny, Jacobians."""

from __future__ import annotations

import numpy as np
import pytest

from kinemesh_core import body_model as bm
from kinemesh_core.transforms import matrix_to_rotvec, rotvec_to_matrix
from tests._paths import DATA, ROOT

GOLDEN = DATA / "body_model_golden.npz"


@pytest.fixture(scope="module")
def model() -> bm.BodyModel:
    return bm.load_default()


def test_default_model_structure(model: bm.BodyModel) -> None:
    assert model is bm.load_default(), "load_default must be cached"
    assert model.joint_names == bm.SMPL_JOINT_NAMES
    assert tuple(model.parents) == bm.SMPL_PARENTS
    assert 6000 <= model.n_vertices <= 8000, f"{model.n_vertices} vertices"
    assert model.n_betas >= 16 and model.posedirs is None and model.up_axis == "y"
    assert model.J_template is not None and model.J_shapedirs is not None
    assert model.keypoint_regressor is not None and len(model.keypoint_names) == 23
    assert "nose" in model.keypoint_names and "left_heel" in model.keypoint_names
    assert np.abs(model.weights.sum(axis=1) - 1).max() < 1e-6
    assert np.abs(model.keypoint_regressor.sum(axis=1) - 1).max() < 1e-3
    assert model.phenotype_names == ("gender", "age", "muscle", "weight", "height", "proportions")
    assert bm.DEFAULT_MODEL_PATH.stat().st_size < 4.5e6


def test_default_mesh_is_closed_and_outward(model: bm.BodyModel) -> None:
    f = model.faces
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    directed = {tuple(x) for x in e.tolist()}
    assert len(directed) == len(e), "an edge is used twice in the same direction (inconsistent orientation)"
    open_edges = sum((b, a) not in directed for a, b in directed)
    assert open_edges == 0, f"{open_edges} boundary edges: the mesh has holes"
    assert len(np.unique(f)) == model.n_vertices, "unreferenced vertices"
    v = bm.forward(model).vertices
    volume = np.einsum("fa,fa->f", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6.0
    assert 0.03 < volume < 0.15, f"enclosed volume {volume:.4f} m³ (negative: normals point inwards)"


def test_default_rest_pose_is_human_sized(model: bm.BodyModel) -> None:
    p = bm.forward(model)
    height = p.vertices[:, 1].max() - p.vertices[:, 1].min()
    assert 1.5 < height < 1.9, f"mean adult is {height:.2f} m tall"
    j = dict(zip(model.joint_names, p.joints, strict=True))
    assert j["head"][1] > j["neck"][1] > j["spine3"][1] > j["pelvis"][1] > j["left_knee"][1] > j["left_ankle"][1]
    assert j["left_shoulder"][0] > 0.1 and j["right_shoulder"][0] < -0.1, "SMPL convention: left is +x"
    assert j["left_foot"][2] > j["left_ankle"][2], "toes point forward (+z)"
    assert j["left_wrist"][1] < j["left_shoulder"][1] - 0.2, "A-pose: wrists well below the shoulders"


def test_phenotype_betas_change_height(model: bm.BodyModel) -> None:
    def height(**ph: float) -> float:
        v = bm.shaped_vertices(model, model.betas_from_phenotype(ph))
        return float(v[:, 1].max() - v[:, 1].min())

    short, tall = height(height=0.1), height(height=0.9)
    assert tall - short > 0.1, f"height phenotype 0.1 -> {short:.3f} m, 0.9 -> {tall:.3f} m"
    with pytest.raises(ValueError, match="unknown phenotype"):
        model.betas_from_phenotype({"shoe_size": 0.3})


def test_matches_anny_golden(model: bm.BodyModel) -> None:
    g = np.load(GOLDEN)
    ids = g["vertex_ids"]
    worst = 0.0
    for s in range(g["betas"].shape[0]):
        for p in range(g["poses"].shape[0]):
            v = bm.forward(model, g["betas"][s], g["poses"][p], g["transl"][p], compute_normals=False).vertices
            worst = max(worst, float(np.abs(v[ids] - g["vertices"][s, p]).max()))
    assert worst < 1e-5, f"posed vertices differ from anny's forward pass by up to {worst:.2e} m"


def test_keypoints_close_to_anny(model: bm.BodyModel) -> None:
    g = np.load(GOLDEN)
    v = bm.forward(model, g["betas"][1], g["poses"][1], g["transl"][1]).vertices
    kp = model.keypoint_regressor @ v
    err = np.linalg.norm(kp - g["keypoints_anny"][1, 1], axis=1)
    assert err.max() < 5e-3, f"keypoints off anny's COCO regressor by up to {err.max() * 1e3:.1f} mm"


def test_default_jacobians_match_central_differences(model: bm.BodyModel) -> None:
    rng = np.random.default_rng(2)
    betas = rng.normal(0, 1, model.n_betas)
    pose = rng.normal(0, 0.3, (model.n_joints, 3))
    t = np.array([0.5, -0.2, 1.0])
    ids = rng.choice(model.n_vertices, 40, replace=False)
    posed = bm.forward(model, betas, pose, t)
    Ja = bm.pose_jacobian(model, posed, ids)
    h = 1e-6
    R = rotvec_to_matrix(pose)
    cols = [np.zeros((40, 3)) + np.eye(3)[a] for a in range(3)]
    for k in range(model.n_joints):
        for a in range(3):
            e = np.zeros(3)
            e[a] = h
            pp, pm = pose.copy(), pose.copy()
            pp[k] = matrix_to_rotvec(R[k] @ rotvec_to_matrix(e))
            pm[k] = matrix_to_rotvec(R[k] @ rotvec_to_matrix(-e))
            vp = bm.forward(model, betas, pp, t, compute_normals=False).vertices[ids]
            vm = bm.forward(model, betas, pm, t, compute_normals=False).vertices[ids]
            cols.append((vp - vm) / (2 * h))
    Jn = np.stack(cols, axis=-1)
    err = np.linalg.norm(Ja - Jn) / np.linalg.norm(Jn)
    assert err < 1e-5, f"pose Jacobian relative error {err:.2e}"
    Js = bm.shape_jacobian(model, posed, ids)
    Jsn = np.stack(
        [
            (
                bm.forward(model, betas + h * np.eye(model.n_betas)[b], pose, t, compute_normals=False).vertices[ids]
                - bm.forward(model, betas - h * np.eye(model.n_betas)[b], pose, t, compute_normals=False).vertices[ids]
            )
            / (2 * h)
            for b in range(model.n_betas)
        ],
        axis=-1,
    )
    err_s = np.linalg.norm(Js - Jsn) / np.linalg.norm(Jsn)
    assert err_s < 1e-5, f"shape Jacobian relative error {err_s:.2e}"


@pytest.mark.slow
def test_matches_anny_directly(model: bm.BodyModel) -> None:
    """Runs anny itself (only where the model-build extra is installed; building anny takes minutes)."""
    torch = pytest.importorskip("torch")
    anny = pytest.importorskip("anny")
    from anny.models.rigged_model import RiggedModelWithLinearBlendShapes

    g = np.load(GOLDEN)
    m = anny.Anny()
    if m.dtype != torch.float64:
        m = m.double()
    C = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # anny -> y-up frame
    Cf, Ci = np.eye(4), np.eye(4)
    Cf[:3, :3], Ci[:3, :3] = C, C.T
    labels = list(m.bone_labels)
    # Every anny bone moves with the SMPL joint its name was merged into (scripts/build_body_model.py).
    import importlib.util

    spec = importlib.util.spec_from_file_location("bbm", ROOT / "scripts" / "build_body_model.py")
    assert spec is not None and spec.loader is not None
    bbm = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bbm)
    group_of = np.array(
        [
            next(j for j, n in enumerate(bm.SMPL_JOINT_NAMES) if any(bbm._match(lab, pat) for pat in bbm._GROUPS[n]))
            for lab in labels
        ]
    )
    with torch.no_grad():
        for s in range(g["betas"].shape[0]):
            c = torch.from_numpy(g["anny_coefficients"][s][None])
            P = RiggedModelWithLinearBlendShapes.get_rest_model(m, c)["rest_bone_poses"][0].numpy()
            ours = bm.forward(model, g["betas"][s], g["poses"][1], g["transl"][1])
            D = (Ci @ ours.skinning @ Cf)[group_of] @ P
            out = RiggedModelWithLinearBlendShapes.forward(
                m, torch.from_numpy(D[None]), c, pose_parameterization="world"
            )
            v = out["vertices"][0].numpy() @ C.T
            err = np.abs(v[g["vertex_ids_in_anny"]] - ours.vertices[g["vertex_ids"]]).max()
            assert err < 1e-5, f"shape {s}: {err:.2e} m from anny's own output"
