"""The fit's compiled kernels against their NumPy references and central differences."""

from __future__ import annotations

import numpy as np
import pytest

from kinemesh_core.body_model import forward, load_default, synthetic_smpl_like
from kinemesh_core.fitting._kernels import HAVE_NUMBA, point_to_plane_jacobian_sparse
from kinemesh_core.fitting._solver import numpy_point_to_plane_jacobian
from kinemesh_core.transforms import matrix_to_rotvec, rotvec_to_matrix

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="numba is not installed")


def _posed(model: object, seed: int) -> tuple[object, np.ndarray]:
    rng = np.random.default_rng(seed)
    m = model
    pose = rng.normal(0.0, 0.35, (m.n_joints, 3))  # type: ignore[attr-defined]
    betas = rng.normal(0.0, 1.0, m.n_betas)  # type: ignore[attr-defined]
    posed = forward(m, betas, pose, np.array([0.3, -0.2, 0.9]))  # type: ignore[arg-type]
    ids = rng.choice(m.n_vertices, min(2500, m.n_vertices), replace=False)  # type: ignore[attr-defined]
    return posed, np.sort(ids)


@pytest.mark.parametrize("which", ["synthetic", "default"])
def test_sparse_jacobian_equals_the_numpy_reference(which: str) -> None:
    m = synthetic_smpl_like() if which == "synthetic" else load_default()
    for seed in (0, 1):
        posed, ids = _posed(m, seed)
        nr = posed.normals[ids]  # type: ignore[attr-defined]
        ref = numpy_point_to_plane_jacobian(m, posed, ids, nr)  # type: ignore[arg-type]
        got = point_to_plane_jacobian_sparse(m, posed, ids, nr)  # type: ignore[arg-type]
        assert got.shape == ref.shape == (ids.shape[0], 3 + 3 * m.n_joints)
        err = np.abs(got - ref).max()
        assert err < 1e-12, f"{which}, seed {seed}: max difference {err:.2e} (entries up to {np.abs(ref).max():.2f})"


def test_sparse_jacobian_matches_central_differences() -> None:
    # r_i = n_iᵀ (v_i − p_i) with the normals held: the columns are ∂r/∂t and ∂r/∂δ_k for R_k ← R_k exp([δ_k]×).
    m = synthetic_smpl_like()
    rng = np.random.default_rng(3)
    pose = rng.normal(0.0, 0.3, (m.n_joints, 3))
    tr = np.array([0.1, 0.0, 0.9])
    posed = forward(m, None, pose, tr)
    ids = np.arange(0, m.n_vertices, 5)
    nr = posed.normals[ids]
    jac = point_to_plane_jacobian_sparse(m, posed, ids, nr)

    def r(p: np.ndarray, t: np.ndarray) -> np.ndarray:
        return np.einsum("ij,ij->i", nr, forward(m, None, p, t, compute_normals=False).vertices[ids])

    eps = 1e-6
    worst = 0.0
    for c in range(3):
        d = np.zeros(3)
        d[c] = eps
        num = (r(pose, tr + d) - r(pose, tr - d)) / (2 * eps)
        worst = max(worst, float(np.abs(num - jac[:, c]).max()))
    R = rotvec_to_matrix(pose)
    for k in range(m.n_joints):
        for c in range(3):
            d = np.zeros(3)
            d[c] = eps
            pp, pm = pose.copy(), pose.copy()
            pp[k] = matrix_to_rotvec(R[k] @ rotvec_to_matrix(d))
            pm[k] = matrix_to_rotvec(R[k] @ rotvec_to_matrix(-d))
            num = (r(pp, tr) - r(pm, tr)) / (2 * eps)
            worst = max(worst, float(np.abs(num - jac[:, 3 + 3 * k + c]).max()))
    assert worst < 1e-6, f"largest difference to central differences {worst:.2e}"


@pytest.mark.parametrize("which", ["synthetic", "default"])
def test_shape_rows_equal_the_projected_shape_jacobian(which: str) -> None:
    from kinemesh_core.body_model import shape_jacobian
    from kinemesh_core.fitting._kernels import shape_plane_jacobian_sparse

    m = synthetic_smpl_like() if which == "synthetic" else load_default()
    posed, ids = _posed(m, 4)
    nr = posed.normals[ids]  # type: ignore[attr-defined]
    B = min(10, m.n_betas)
    ref = np.einsum("nab,na->nb", shape_jacobian(m, posed, ids)[:, :, :B], nr)  # type: ignore[arg-type]
    buf = np.full((ids.shape[0], B + 5), 7.0)
    got = shape_plane_jacobian_sparse(m, posed, ids, nr, B, out=buf, col0=3)  # type: ignore[arg-type]
    err = np.abs(got[:, 3 : 3 + B] - ref).max()
    assert err < 1e-12, f"{which}: max difference {err:.2e} (entries up to {np.abs(ref).max():.2f})"
    assert np.all(buf[:, :3] == 7.0) and np.all(buf[:, 3 + B :] == 7.0), "columns outside the block were written"


@pytest.mark.parametrize("shape_cols, clothing", [(0, False), (10, False), (10, True)])
def test_grouped_normal_equations_equal_the_dense_products(shape_cols: int, clothing: bool) -> None:
    from kinemesh_core.fitting import _solver as S

    m = load_default()
    rng = np.random.default_rng(5)
    posed = forward(m, rng.normal(0, 1, m.n_betas), rng.normal(0, 0.3, (m.n_joints, 3)), np.array([0.1, 0.2, 0.9]))
    for n in (800, 30000):  # below and above the size where the rows are grouped
        ids = rng.choice(m.n_vertices, n)
        nr = posed.normals[ids]
        r = rng.normal(0.0, 0.02, n)
        w = S.tukey_weights(r, 0.035)
        rows = S._data_rows(m, posed, ids, nr, shape_cols, clothing)
        Jw = rows * (w * 1e4)[:, None]
        H_ref, g_ref = Jw.T @ rows, Jw.T @ r
        H, g = S._data_normal_equations(m, posed, ids, nr, r, w, 1e4, shape_cols, clothing)
        eh = np.abs(H - H_ref).max() / np.abs(H_ref).max()
        eg = np.abs(g - g_ref).max() / np.abs(g_ref).max()
        assert eh < 1e-12 and eg < 1e-12, f"n={n}: relative differences H {eh:.1e}, g {eg:.1e}"
        assert np.array_equal(H, H.T), "H is not symmetric"


def test_compiled_visibility_equals_the_numpy_reference() -> None:
    from kinemesh_core.fitting import visible_vertices

    m = load_default()
    for seed in (0, 1, 2):
        rng = np.random.default_rng(seed)
        posed = forward(m, None, rng.normal(0.0, 0.3, (m.n_joints, 3)), np.array([0.0, 0.0, 1.0]))
        for view, axis in (
            ((2.5, 0.4, 1.2), None),
            ((-0.5, -2.0, 3.0), (0.1, 0.6, -0.8)),
            ((0.0, 0.0, 4.0), (0, 0, -1)),
        ):
            vp = np.array(view)
            ax = None if axis is None else np.array(axis, dtype=float)
            for cand in (None, np.arange(0, m.n_vertices, 3)):
                kw = dict(candidates=cand, min_view_cos=0.3)
                ref = visible_vertices(posed.vertices, posed.normals, vp, ax, compiled=False, **kw)  # type: ignore[arg-type]
                got = visible_vertices(posed.vertices, posed.normals, vp, ax, **kw)  # type: ignore[arg-type]
                assert ref.size > 100, f"seed {seed}, view {view}: only {ref.size} visible vertices"
                assert np.array_equal(got, ref), f"seed {seed}, view {view}: {np.setxor1d(got, ref).size} differ"


def test_compiled_rotation_prior_adds_the_numpy_blocks() -> None:
    from kinemesh_core.fitting import _solver as S
    from kinemesh_core.fitting._kernels import rotation_prior_compiled

    rng = np.random.default_rng(9)
    J = 24
    e = rng.normal(0.0, 0.4, (J, 3))
    e[3] = 1e-8  # the small-angle branch
    wk = rng.uniform(1.0, 100.0, J)
    H0, g0 = rng.normal(0, 1, (90, 90)), rng.normal(0, 1, 90)
    Jr = S._inv_right_jacobian(e)
    H_ref, g_ref = H0.copy(), g0.copy()
    rows, cols = S._rotation_blocks(J)
    H_ref[rows, cols] += np.einsum("kab,kac->kbc", Jr, Jr) * wk[:, None, None]
    g_ref[3 : 3 + 3 * J] += (np.einsum("kab,ka->kb", Jr, e) * wk[:, None]).ravel()
    E_ref = float(np.sum(wk * np.sum(e**2, axis=1)))
    H, g = H0.copy(), g0.copy()
    E = rotation_prior_compiled(e, wk, H, g)
    dh, dg = np.abs(H - H_ref).max(), np.abs(g - g_ref).max()
    assert dh < 1e-12 and dg < 1e-12 and abs(E - E_ref) < 1e-9 * E_ref, f"H {dh:.1e}, g {dg:.1e}, E {E - E_ref:.1e}"
    assert np.array_equal(H[75:, :], H0[75:, :]), "rows past the rotations changed"


def test_compiled_residuals_weights_and_loss_equal_the_numpy_ones() -> None:
    from kinemesh_core.fitting import _solver as S
    from kinemesh_core.fitting._kernels import residuals_compiled

    rng = np.random.default_rng(10)
    V = rng.normal(0.0, 1.0, (500, 3))
    ids = rng.choice(500, 900)
    P = V[ids] + rng.normal(0.0, 0.03, (900, 3))
    N = rng.normal(0.0, 1.0, (900, 3))
    N /= np.linalg.norm(N, axis=1)[:, None]
    c = 0.035
    r_ref = np.einsum("ij,ij->i", N, V[ids] - P)
    r, w, rho = residuals_compiled(V, ids, P, N, c)
    assert np.abs(r - r_ref).max() < 1e-15
    assert np.abs(w - S.tukey_weights(r_ref, c)).max() < 1e-13 and 0 < np.mean(w == 0) < 1
    assert rho == pytest.approx(float(S.tukey_rho(r_ref, c).sum()), rel=1e-12)
