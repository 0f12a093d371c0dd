"""Body model: forward properties, analytic Jacobians vs central differences, model files."""

from __future__ import annotations

import pickle
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse

from kinemesh_core import body_model as bm
from kinemesh_core.transforms import matrix_to_rotvec, rotvec_to_matrix

MODELS = {
    "synthetic": lambda: bm.synthetic_model(),
    "synthetic_posedirs": lambda: bm.synthetic_model(with_posedirs=True),
    "smpl_like": lambda: bm.synthetic_smpl_like(),
}


@pytest.fixture(scope="module", params=sorted(MODELS))
def model(request: pytest.FixtureRequest) -> bm.BodyModel:
    return MODELS[request.param]()


def _params(m: bm.BodyModel, seed: int = 1, scale: float = 0.4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.normal(0, 1.0, m.n_betas), rng.normal(0, scale, (m.n_joints, 3)), rng.normal(0, 0.5, 3)


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-300))


# ------------------------------------------------------------------ forward


def test_zero_pose_is_rest_shape_plus_translation(model: bm.BodyModel) -> None:
    betas, _, t = _params(model)
    p = bm.forward(model, betas, np.zeros((model.n_joints, 3)), t)
    err = np.abs(p.vertices - (bm.shaped_vertices(model, betas) + t)).max()
    assert err < 1e-12, f"zero pose moved vertices by {err}"
    jerr = np.abs(p.joints - (bm.rest_joints(model, betas) + t)).max()
    assert jerr < 1e-12, f"zero pose moved joints by {jerr}"


def test_weight_one_parts_move_rigidly(model: bm.BodyModel) -> None:
    betas, pose, t = _params(model)
    p = bm.forward(model, betas, pose, t)
    rigid = np.flatnonzero(model.weights.max(axis=1) == 1.0)
    k_of = model.weights[rigid].argmax(axis=1)
    T = p.T_world_joint[k_of]
    expected = np.einsum("nab,nb->na", T[:, :3, :3], p.rest_vertices[rigid] - p.rest_joints[k_of]) + T[:, :3, 3]
    err = np.abs(p.vertices[rigid] - expected).max()
    assert rigid.size > 50 and err < 1e-12, f"{rigid.size} weight-1 vertices off their joint's rigid motion by {err}"


def test_skinning_matrices_reproduce_vertices(model: bm.BodyModel) -> None:
    betas, pose, t = _params(model)
    p = bm.forward(model, betas, pose, t)
    vh = np.c_[p.rest_vertices, np.ones(model.n_vertices)]
    v = np.einsum("vk,kab,vb->va", model.weights, p.skinning, vh)[:, :3]
    assert np.abs(v - p.vertices).max() < 1e-12
    assert np.allclose(p.T_world_joint[:, :3, 3], p.joints)
    Rg = p.T_world_joint[:, :3, :3]
    assert np.abs(Rg @ np.swapaxes(Rg, 1, 2) - np.eye(3)).max() < 1e-12


def test_pose_blendshapes_are_applied() -> None:
    m = bm.synthetic_model(with_posedirs=True)
    _, pose, _ = _params(m)
    p = bm.forward(m, None, pose)
    R = rotvec_to_matrix(pose)
    want = m.v_template + (m.posedirs.reshape(-1, m.posedirs.shape[2]) @ (R[1:] - np.eye(3)).ravel()).reshape(-1, 3)
    assert np.abs(p.rest_vertices - want).max() < 1e-12
    assert np.abs(p.rest_vertices - m.v_template).max() > 1e-3, "pose correctives had no effect"


def test_forward_batch_matches_forward(model: bm.BodyModel) -> None:
    rng = np.random.default_rng(3)
    T = 4
    betas = rng.normal(size=model.n_betas)
    poses = rng.normal(0, 0.4, (T, model.n_joints, 3))
    transl = rng.normal(0, 1, (T, 3))
    V, Jt = bm.forward_batch(model, betas, poses, transl)
    V2, _ = bm.forward_batch(model, np.tile(betas, (T, 1)), poses, transl)
    for i in range(T):
        p = bm.forward(model, betas, poses[i], transl[i])
        assert np.abs(V[i] - p.vertices).max() < 1e-12
        assert np.abs(Jt[i] - p.joints).max() < 1e-12
        assert np.abs(V2[i] - p.vertices).max() < 1e-12
    # The joints alone (no skinning): the very numbers forward_batch gives.
    assert np.array_equal(bm.joints_batch(model, betas, poses, transl), Jt)
    with pytest.raises(ValueError, match="betas"):
        bm.joints_batch(model, np.tile(betas, (T, 1)), poses, transl)


def test_normals_unit_and_outward_on_closed_parts() -> None:
    m = bm.synthetic_smpl_like()
    n_comp, label = scipy.sparse.csgraph.connected_components(
        scipy.sparse.coo_matrix((np.ones(m.faces.size), (m.faces.ravel(), np.roll(m.faces, 1, 1).ravel())))
    )
    p = bm.forward(m)
    cen = np.array([p.vertices[label == c].mean(axis=0) for c in range(n_comp)])
    out = np.einsum("va,va->v", p.normals, p.vertices - cen[label])
    assert np.abs(np.linalg.norm(p.normals, axis=1) - 1).max() < 1e-12
    assert out.min() > 0, f"{(out <= 0).sum()} normals point inwards"
    # Every edge appears once in each direction: the parts are closed, consistently oriented.
    e = np.concatenate([m.faces[:, [0, 1]], m.faces[:, [1, 2]], m.faces[:, [2, 0]]])
    fwd = {tuple(x) for x in e}
    assert len(fwd) == len(e) and all((b, a) in fwd for a, b in fwd)


def test_vertex_normals_batched_and_validated() -> None:
    m = bm.synthetic_model()
    rng = np.random.default_rng(0)
    V, _ = bm.forward_batch(m, None, rng.normal(0, 0.3, (3, m.n_joints, 3)), np.zeros((3, 3)))
    nb = bm.vertex_normals(V, m.faces)
    for i in range(3):
        assert np.abs(nb[i] - bm.vertex_normals(V[i], m.faces)).max() < 1e-12
    with pytest.raises(ValueError, match="faces index"):
        bm.vertex_normals(V[0], m.faces + m.n_vertices)


def test_y_up_to_z_up() -> None:
    assert np.allclose(bm.Y_UP_TO_Z_UP_MATRIX @ [0, 1, 0], [0, 0, 1])
    m = bm.synthetic_smpl_like()
    pose = np.zeros((m.n_joints, 3))
    pose[0] = bm.Y_UP_TO_Z_UP_ROTVEC
    p = bm.forward(m, None, pose)
    head, ankle = m.joint_names.index("head"), m.joint_names.index("left_ankle")
    rise = p.joints[head, 2] - p.joints[ankle, 2]
    assert rise > 1.4, f"head only {rise:.2f} m above the ankle after the y-up -> z-up root"


def test_bad_inputs_raise() -> None:
    m = bm.synthetic_model()
    with pytest.raises(ValueError, match="pose must have shape"):
        bm.forward(m, None, np.zeros((3, 3)))
    with pytest.raises(ValueError, match="betas"):
        bm.forward(m, np.zeros(m.n_betas + 1))
    with pytest.raises(ValueError, match="transl"):
        bm.forward(m, None, None, np.zeros(2))
    p = bm.forward(m)
    with pytest.raises(ValueError, match="vertex_ids"):
        bm.pose_jacobian(m, p, np.array([m.n_vertices]))
    with pytest.raises(ValueError, match="weights must be"):
        bm.BodyModel(
            v_template=m.v_template,
            shapedirs=m.shapedirs,
            posedirs=None,
            J_regressor=m.J_regressor,
            J_template=None,
            J_shapedirs=None,
            weights=m.weights[:-1],
            parents=m.parents,
            faces=m.faces,
            joint_names=m.joint_names,
        )


# ------------------------------------------------------------------ Jacobians


def _numeric_pose_jacobian(m: bm.BodyModel, betas, pose, t, ids, h=1e-5):  # type: ignore[no-untyped-def]
    cols = []
    for a in range(3):
        d = np.zeros(3)
        d[a] = h
        cols.append(
            (bm.forward(m, betas, pose, t + d).vertices[ids] - bm.forward(m, betas, pose, t - d).vertices[ids])
            / (2 * h)
        )
    R = rotvec_to_matrix(pose)
    for k in range(m.n_joints):
        for a in range(3):
            e = np.zeros(3)
            e[a] = h
            pp, pm = pose.copy(), pose.copy()
            pp[k] = matrix_to_rotvec(R[k] @ rotvec_to_matrix(e))
            pm[k] = matrix_to_rotvec(R[k] @ rotvec_to_matrix(-e))
            cols.append(
                (bm.forward(m, betas, pp, t).vertices[ids] - bm.forward(m, betas, pm, t).vertices[ids]) / (2 * h)
            )
    return np.stack(cols, axis=-1)


def test_pose_jacobian_matches_central_differences(model: bm.BodyModel) -> None:
    betas, pose, t = _params(model)
    ids = np.random.default_rng(5).choice(model.n_vertices, 60, replace=False)
    posed = bm.forward(model, betas, pose, t)
    Ja = bm.pose_jacobian(model, posed, ids)
    Jn = _numeric_pose_jacobian(model, betas, pose, t, ids)
    assert Ja.shape == (60, 3, 3 + 3 * model.n_joints)
    err = _rel(Ja, Jn)
    if model.posedirs is not None:
        # By design the pose Jacobian leaves out the pose correctives (documented): close, not exact.
        assert 1e-4 < err < 0.1, f"pose Jacobian with correctives ignored: relative error {err:.2e}"
        return
    assert err < 1e-5, f"pose Jacobian relative error {err:.2e}"
    normals = posed.normals[ids]
    Jp = bm.point_to_plane_jacobian(model, posed, ids, normals)
    err_p = _rel(Jp, np.einsum("na,nac->nc", normals, Jn))
    assert err_p < 1e-5, f"point-to-plane Jacobian relative error {err_p:.2e}"


def test_shape_jacobian_matches_central_differences(model: bm.BodyModel) -> None:
    betas, pose, t = _params(model)
    ids = np.arange(0, model.n_vertices, 7)
    Ja = bm.shape_jacobian(model, bm.forward(model, betas, pose, t), ids)
    h = 1e-5
    cols = []
    for b in range(model.n_betas):
        e = np.zeros(model.n_betas)
        e[b] = h
        cols.append(
            (bm.forward(model, betas + e, pose, t).vertices[ids] - bm.forward(model, betas - e, pose, t).vertices[ids])
            / (2 * h)
        )
    Jn = np.stack(cols, axis=-1)
    err = _rel(Ja, Jn)
    assert err < 1e-5, f"shape Jacobian relative error {err:.2e}"


# ------------------------------------------------------------------ model files


def _smpl_arrays(m: bm.BodyModel) -> dict[str, object]:
    """The dict an SMPL pickle holds (kintree root id 2**32 - 1, uint32 faces, sparse regressor)."""
    kt = np.stack([m.parents, np.arange(m.n_joints)]).astype(np.int64)
    kt[0, 0] = 4294967295
    return {
        "v_template": m.v_template,
        "shapedirs": m.shapedirs,
        "posedirs": m.posedirs,
        "J_regressor": scipy.sparse.csc_matrix(m.J_regressor),
        "weights": m.weights,
        "kintree_table": kt,
        "f": m.faces.astype(np.uint32),
        "bs_style": "lbs",
        "bs_type": "lrotmin",
    }


class _FakeCh:
    """Pickles like chumpy.ch.Ch (module path chumpy.ch, state dict with 'x')."""

    def __init__(self, x: np.ndarray) -> None:
        self.x = x

    def __reduce__(self):  # type: ignore[no-untyped-def]
        return (_make_fake_ch, (), {"x": self.x, "_dirty_vars": set()})


def _make_fake_ch():  # type: ignore[no-untyped-def]
    return _FakeCh.__new__(_FakeCh)


def _write_chumpy_pickle(path: Path, data: dict[str, object], chumpy_keys: tuple[str, ...]) -> None:
    # Register a throwaway 'chumpy.ch' module so the pickle references chumpy.ch.Ch, as real SMPL files do.
    mod = types.ModuleType("chumpy.ch")
    pkg = types.ModuleType("chumpy")
    _FakeCh.__module__ = "chumpy.ch"
    _FakeCh.__qualname__ = "Ch"
    _make_fake_ch.__module__ = "chumpy.ch"
    _make_fake_ch.__qualname__ = "Ch"
    mod.Ch = _make_fake_ch  # type: ignore[attr-defined]
    saved = {k: sys.modules.get(k) for k in ("chumpy", "chumpy.ch")}
    sys.modules["chumpy"], sys.modules["chumpy.ch"] = pkg, mod
    try:
        out = {k: (_FakeCh(np.asarray(v)) if k in chumpy_keys else v) for k, v in data.items()}
        with path.open("wb") as fh:
            pickle.dump(out, fh, protocol=2)
    finally:
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v
    assert b"chumpy.ch" in path.read_bytes()


def _assert_same_model(a: bm.BodyModel, b: bm.BodyModel) -> None:
    for k in ("v_template", "shapedirs", "weights", "parents", "faces"):
        assert np.array_equal(getattr(a, k), getattr(b, k)), k
    assert (a.posedirs is None) == (b.posedirs is None)
    betas, pose, t = _params(a)
    va, vb = bm.forward(a, betas, pose, t).vertices, bm.forward(b, betas, pose, t).vertices
    assert np.abs(va - vb).max() < 1e-12


def test_smpl_pkl_and_npz_load_identically(tmp_path: Path) -> None:
    m = bm.synthetic_model(with_posedirs=True)
    data = _smpl_arrays(m)
    pkl = tmp_path / "SMPL_FAKE.pkl"
    _write_chumpy_pickle(pkl, data, ("v_template", "shapedirs", "weights", "posedirs"))
    assert "chumpy" not in sys.modules or not hasattr(sys.modules["chumpy"], "ch")
    npz = tmp_path / "SMPL_FAKE.npz"
    np.savez(npz, **{k: v for k, v in data.items() if k != "J_regressor"}, J_regressor=m.J_regressor)
    npz_sparse = tmp_path / "SMPL_FAKE_SPARSE.npz"
    np.savez(npz_sparse, **data)  # J_regressor pickled as a scipy sparse object inside the npz
    a, b, c = bm.load_model(pkl), bm.load_model(npz), bm.load_model(npz_sparse)
    assert scipy.sparse.issparse(a.J_regressor) and scipy.sparse.issparse(c.J_regressor)
    _assert_same_model(a, m)
    _assert_same_model(b, a)
    _assert_same_model(c, a)
    assert a.joint_names == tuple(f"joint_{k:02d}" for k in range(5))


def test_save_model_round_trip_is_byte_stable(tmp_path: Path) -> None:
    m = bm.synthetic_smpl_like()
    p1, p2 = tmp_path / "a.npz", tmp_path / "b.npz"
    bm.save_model(m, p1)
    bm.save_model(bm.load_model(p1), p2)
    assert p1.read_bytes() == p2.read_bytes()
    back = bm.load_model(p1)
    _assert_same_model(back, m)
    assert back.J_template is not None and back.joint_names == bm.SMPL_JOINT_NAMES


def test_smpl_sized_pkl_defaults_to_smpl_joint_names(tmp_path: Path) -> None:
    m = bm.synthetic_smpl_like()
    data = {
        "v_template": m.v_template,
        "shapedirs": m.shapedirs,
        "J_regressor": np.ones((24, m.n_vertices)) / m.n_vertices,
        "weights": m.weights,
        "kintree_table": np.stack([m.parents, np.arange(24)]),
        "f": m.faces,
    }
    pkl = tmp_path / "m.pkl"
    pkl.write_bytes(pickle.dumps(data, protocol=2))
    assert bm.load_model(pkl).joint_names == bm.SMPL_JOINT_NAMES


@pytest.mark.parametrize(
    ("content", "match"),
    [
        (b"hello world, not a model", "neither a pickle"),
        (pickle.dumps([1, 2, 3], protocol=2), "not a dict"),
        (pickle.dumps({"v_template": np.zeros((3, 3))}, protocol=2), "missing key"),
        (b"PK\x03\x04garbage", "not an .npz"),
    ],
)
def test_bad_files_give_clear_errors(tmp_path: Path, content: bytes, match: str) -> None:
    p = tmp_path / "bad.pkl"
    p.write_bytes(content)
    with pytest.raises(bm.ModelFileError, match=match):
        bm.load_model(p)


def test_bad_model_contents_name_the_problem(tmp_path: Path) -> None:
    m = bm.synthetic_model()
    data = _smpl_arrays(m)
    data["weights"] = m.weights[:, :3]
    p = tmp_path / "wrong_weights.npz"
    np.savez(p, **{k: v for k, v in data.items() if k not in ("J_regressor", "posedirs")})
    with pytest.raises(bm.ModelFileError, match="J_regressor"):
        bm.load_model(p)
    data = _smpl_arrays(m)
    data.pop("posedirs")
    data["J_regressor"] = m.J_regressor[:, :10]
    np.savez(p, **data)
    with pytest.raises(bm.ModelFileError, match=r"J_regressor must be \(J=5, V=378\)"):
        bm.load_model(p)
    with pytest.raises(bm.ModelFileError, match="no such model file"):
        bm.load_model(tmp_path / "missing.pkl")
    with pytest.raises(bm.ModelFileError, match="directory"):
        bm.load_model(tmp_path)


def test_chumpy_expression_and_unsafe_pickles_are_refused(tmp_path: Path) -> None:
    m = bm.synthetic_model()
    data = _smpl_arrays(m)
    data.pop("posedirs")
    p = tmp_path / "expr.pkl"
    _write_chumpy_pickle(p, data, ("shapedirs",))
    raw = p.read_bytes()
    assert raw.count(b"\x01\x00\x00\x00x") == 1
    p.write_bytes(raw.replace(b"\x01\x00\x00\x00x", b"\x01\x00\x00\x00y"))  # state without stored values
    with pytest.raises(bm.ModelFileError, match="chumpy"):
        bm.load_model(p)

    class Evil:
        def __reduce__(self):  # type: ignore[no-untyped-def]
            import os

            return (os.system, ("echo pwned",))

    q = tmp_path / "evil.pkl"
    q.write_bytes(pickle.dumps({"v_template": Evil()}, protocol=2))
    with pytest.raises(bm.ModelFileError, match="never needs"):
        bm.load_model(q)


def test_jacobian_out_buffers_are_filled_and_checked() -> None:
    m = bm.synthetic_smpl_like()
    betas, pose, t = _params(m)
    posed = bm.forward(m, betas, pose, t)
    ids = np.arange(0, m.n_vertices, 3)
    buf = np.full((ids.size, 3, 3 + 3 * m.n_joints), np.nan)
    assert bm.pose_jacobian(m, posed, ids, out=buf) is buf
    assert np.array_equal(buf, bm.pose_jacobian(m, posed, ids))
    nrm = posed.normals[ids]
    buf2 = np.full((ids.size, 3 + 3 * m.n_joints), np.nan)
    assert bm.point_to_plane_jacobian(m, posed, ids, nrm, out=buf2) is buf2
    assert np.allclose(buf2, np.einsum("na,nac->nc", nrm, buf), atol=1e-12)
    with pytest.raises(ValueError, match="out must be"):
        bm.pose_jacobian(m, posed, ids, out=np.zeros((ids.size, 3, 3)))


def test_phenotype_map_round_trips_through_files(tmp_path: Path) -> None:
    m = bm.synthetic_model(n_betas=3)
    P = np.arange(9, dtype=float).reshape(3, 3)
    m2 = bm.BodyModel(
        v_template=m.v_template,
        shapedirs=m.shapedirs,
        posedirs=None,
        J_regressor=m.J_regressor,
        J_template=None,
        J_shapedirs=None,
        weights=m.weights,
        parents=m.parents,
        faces=m.faces,
        joint_names=m.joint_names,
        phenotype_names=("gender", "height"),
        phenotype_to_betas=P,
        phenotype_default=np.array([0.5, 0.25]),
    )
    assert np.allclose(m2.betas_from_phenotype({"gender": 1.0}), [1.0, 1.0, 0.25] @ P)
    assert np.allclose(m2.betas_from_phenotype(np.array([0.0, 1.0])), [1.0, 0.0, 1.0] @ P)
    p = tmp_path / "ph.npz"
    bm.save_model(m2, p)
    back = bm.load_model(p)
    assert back.phenotype_names == ("gender", "height")
    assert np.array_equal(back.phenotype_to_betas, P) and np.array_equal(back.phenotype_default, [0.5, 0.25])
    with pytest.raises(ValueError, match="no phenotype_to_betas"):
        m.betas_from_phenotype({"gender": 0.1})


def test_app_edge_reads_kinemesh_body_model(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from app.body_model import BODY_MODEL_ENV, app_body_model, body_model_setting

    p = tmp_path / "small.npz"
    bm.save_model(bm.synthetic_model(), p)
    monkeypatch.delenv(BODY_MODEL_ENV, raising=False)
    assert body_model_setting() is None
    assert app_body_model()[1] == "default"
    monkeypatch.setenv(BODY_MODEL_ENV, str(p))
    assert body_model_setting() == str(p)
    model, spec = app_body_model()
    assert model.n_vertices == 378 and spec == str(p)
    assert app_body_model(bm.DEFAULT_MODEL_PATH)[0].n_joints == 24, "an explicit path wins over the setting"
    assert app_body_model("synthetic")[1] == "synthetic"
    session = tmp_path / "sim"
    (session / "truth").mkdir(parents=True)
    (session / "truth" / "truth.json").write_text('{"body_model": {"id": "synthetic-smpl-like (seed 0)"}}')
    assert app_body_model(None, session)[1] == "synthetic", "the session's recorded model wins over the setting"
    monkeypatch.setenv(BODY_MODEL_ENV, str(tmp_path / "missing.pkl"))
    with pytest.raises(bm.ModelFileError, match=r"missing\.pkl: no such model file"):
        app_body_model()


def test_pickles_with_old_numpy_and_scipy_module_paths_load(tmp_path: Path) -> None:
    """Files written by Python 2 / numpy 1.x name numpy.core.multiarray and scipy.sparse.csc."""
    m = bm.synthetic_model()
    data = _smpl_arrays(m)
    data.pop("posedirs")
    p = tmp_path / "old.pkl"
    _write_chumpy_pickle(p, data, ("v_template",))
    raw = p.read_bytes()
    assert b"cnumpy._core.multiarray\n" in raw and b"cscipy.sparse._csc\n" in raw
    raw = raw.replace(b"cnumpy._core.multiarray\n", b"cnumpy.core.multiarray\n")
    p.write_bytes(raw.replace(b"cscipy.sparse._csc\n", b"cscipy.sparse.csc\n"))
    _assert_same_model(bm.load_model(p), m)  # and no DeprecationWarning (warnings are errors here)
