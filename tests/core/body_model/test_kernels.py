"""The forward pass's compiled kernels (sparse skinning, vertex normals) against the NumPy code they replace."""

from __future__ import annotations

import numpy as np
import pytest

from kinemesh_core.body_model import forward, load_default, synthetic_smpl_like
from kinemesh_core.body_model._kernels import HAVE_NUMBA, normals_kernel, skin_kernel
from kinemesh_core.body_model._lbs import _apply_blended, _incidence_normals

pytestmark = pytest.mark.skipif(not HAVE_NUMBA, reason="numba is not installed")


@pytest.mark.parametrize("which", ["synthetic", "default"])
def test_skinning_and_normals_kernels_equal_the_numpy_path(which: str) -> None:
    m = synthetic_smpl_like() if which == "synthetic" else load_default()
    rng = np.random.default_rng(7)
    for _ in range(2):
        p = forward(m, rng.normal(0, 1, m.n_betas), rng.normal(0, 0.4, (m.n_joints, 3)), rng.normal(0, 1, 3))
        M = (m.weights @ p.skinning[:, :3, :].reshape(-1, 12)).reshape(-1, 3, 4)
        v_ref = _apply_blended(M, p.rest_vertices)
        n_ref = _incidence_normals(m._derived("vertex_face_incidence"), v_ref, m.faces)
        v = skin_kernel(m, p.skinning, p.rest_vertices)
        n = normals_kernel(m, v)
        dv, dn = np.abs(v - v_ref).max(), np.abs(n - n_ref).max()
        assert dv < 1e-12 and dn < 1e-9, f"{which}: vertices differ by {dv:.1e} m, normals by {dn:.1e}"
        # forward() uses them: its output is the NumPy path's to rounding.
        assert np.abs(p.vertices - v_ref).max() < 1e-12 and np.abs(p.normals - n_ref).max() < 1e-9


def test_a_vertex_in_no_face_keeps_a_zero_normal() -> None:
    m = synthetic_smpl_like()
    p = forward(m)
    v = p.vertices.copy()
    used = np.zeros(m.n_vertices, dtype=bool)
    used[m.faces.ravel()] = True
    n = normals_kernel(m, v)
    assert np.all(np.isfinite(n))
    assert np.allclose(np.linalg.norm(n[used], axis=1), 1.0)
    assert np.all(n[~used] == 0.0)


@pytest.mark.parametrize("which", ["synthetic", "default"])
def test_kinematics_kernel_equals_global_transforms(which: str) -> None:
    from kinemesh_core.body_model import global_transforms, rest_joints
    from kinemesh_core.body_model._kernels import kinematics_kernel
    from kinemesh_core.transforms import rotvec_to_matrix

    m = synthetic_smpl_like() if which == "synthetic" else load_default()
    rng = np.random.default_rng(8)
    for _ in range(3):
        R = rotvec_to_matrix(rng.normal(0, 0.6, (m.n_joints, 3)))
        jr = rest_joints(m, rng.normal(0, 1, m.n_betas))
        t = rng.normal(0, 1, 3)
        G_ref = global_transforms(m.parents, R, jr)
        G_ref[:, :3, 3] += t
        A_ref = G_ref.copy()
        A_ref[:, :3, 3] -= np.einsum("kab,kb->ka", G_ref[:, :3, :3], jr)
        G, A = kinematics_kernel(m, R, jr, t)
        dg, da = np.abs(G - G_ref).max(), np.abs(A - A_ref).max()
        assert dg < 1e-13 and da < 1e-13, f"{which}: G differs by {dg:.1e}, A by {da:.1e}"
