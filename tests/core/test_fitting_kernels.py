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
