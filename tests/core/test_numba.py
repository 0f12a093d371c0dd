"""The core's shared compiled kernels against the NumPy functions they replace."""

from __future__ import annotations

import numpy as np
import pytest

from kinemesh_core import _numba
from kinemesh_core.transforms import matrix_to_rotvec, rotvec_to_matrix

pytestmark = pytest.mark.skipif(not _numba.HAVE_NUMBA, reason="numba is not installed")


def test_matrix_to_rotvec_gives_the_same_values_as_transforms() -> None:
    rng = np.random.default_rng(0)
    rv = rng.normal(0.0, 1.5, (4000, 3))
    rv[:50] *= 1e-8  # the small-angle series
    rv[50:100] *= np.pi / np.linalg.norm(rv[50:100], axis=1, keepdims=True)  # half turns (a 0 quaternion w)
    R = rotvec_to_matrix(rv)
    R[100:110] = np.eye(3)
    ref = matrix_to_rotvec(R)
    got = _numba.matrix_to_rotvec(R)
    # The same operations in the same order: equal to the last bit or two (NumPy's own arctan2 and sqrt loops
    # differ by an ulp from the compiled ones on some CPUs: 8.9e-16 on an AMD EPYC, 0 on the earlier machines).
    err = np.abs(got - ref).max()
    assert err < 4e-15, f"max difference {err:.1e}"
    assert _numba.matrix_to_rotvec(R.reshape(40, 100, 3, 3)).shape == (40, 100, 3)
    with pytest.raises(ValueError, match="must be"):
        _numba.matrix_to_rotvec(np.zeros((4, 3)))


def test_rotvec_to_matrix_equals_transforms_to_rounding() -> None:
    rng = np.random.default_rng(1)
    rv = rng.normal(0.0, 1.5, (4000, 3))
    rv[:50] *= 1e-8  # the small-angle series
    rv[50] = 0.0
    ref = rotvec_to_matrix(rv)
    got = _numba.rotvec_to_matrix(rv)
    # K² is summed in its own order: equal to the last bit or two.
    err = np.abs(got - ref).max()
    assert err < 4e-15, f"max difference {err:.1e}"
    assert np.array_equal(got[:51], ref[:51]), "the small-angle series differs"
    assert _numba.rotvec_to_matrix(rv.reshape(40, 100, 3)).shape == (40, 100, 3, 3)
    with pytest.raises(ValueError, match="must be"):
        _numba.rotvec_to_matrix(np.zeros((4, 2)))
