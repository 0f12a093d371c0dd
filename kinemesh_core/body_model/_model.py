"""The body-model data: one frozen dataclass holding an SMPL-format model."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.sparse
from numpy.typing import NDArray

from kinemesh_core.typed import Array, IntArray

if TYPE_CHECKING:
    from ._identity import ModelId

from kinemesh_core.transforms import rotvec_to_matrix

__all__ = [
    "SMPL_JOINT_NAMES",
    "SMPL_PARENTS",
    "Y_UP_TO_Z_UP_MATRIX",
    "Y_UP_TO_Z_UP_ROTVEC",
    "BodyModel",
]

#: The 24 SMPL joint names, in SMPL's order.
SMPL_JOINT_NAMES: tuple[str, ...] = (
    "pelvis",
    "left_hip",
    "right_hip",
    "spine1",
    "left_knee",
    "right_knee",
    "spine2",
    "left_ankle",
    "right_ankle",
    "spine3",
    "left_foot",
    "right_foot",
    "neck",
    "left_collar",
    "right_collar",
    "head",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
    "left_hand",
    "right_hand",
)

#: SMPL's kinematic tree: parent index of each joint in :data:`SMPL_JOINT_NAMES`, root -1.
SMPL_PARENTS: tuple[int, ...] = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21)

#: Rotation vector of the +90° turn about x that maps a y-up model frame (SMPL's, the default model's)
#: into the z-up world: ``R @ (0, 1, 0) == (0, 0, 1)``. Compose it into the root rotation,
#: ``pose[0] = rotvec(R_world_heading @ Y_UP_TO_Z_UP_MATRIX)``; a y-up model facing +z then faces -y.
Y_UP_TO_Z_UP_ROTVEC: NDArray[np.float64] = np.array([np.pi / 2.0, 0.0, 0.0])
#: Matrix form of :data:`Y_UP_TO_Z_UP_ROTVEC`.
Y_UP_TO_Z_UP_MATRIX: NDArray[np.float64] = rotvec_to_matrix(Y_UP_TO_Z_UP_ROTVEC)
Y_UP_TO_Z_UP_ROTVEC.setflags(write=False)
Y_UP_TO_Z_UP_MATRIX.setflags(write=False)


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


@dataclass(frozen=True, eq=False)
class BodyModel:
    """An SMPL-format body model (arrays in metres, model frame as in its file).

    Attributes
    ----------
    v_template : (V, 3) float64
        Mean rest mesh.
    shapedirs : (V, 3, B) float64
        Shape blendshapes; rest mesh ``v_template + shapedirs @ betas``.
    posedirs : (V, 3, P) float64 or None
        Pose correctives, ``P = 9 (J - 1)``, driven by ``(R_local[1:] - I).ravel()``.
        ``None`` for models without them (the default model).
    J_regressor : (J, V) ndarray or scipy.sparse matrix or None
        Joint regressor applied to the shaped rest mesh; used when ``J_template`` is ``None``.
    J_template : (J, 3) float64 or None
        Rest joints of the mean shape; with ``J_shapedirs`` replaces the regressor.
    J_shapedirs : (J, 3, B) float64 or None
        Linear change of the rest joints with the betas.
    weights : (V, J) float64
        Skinning weights (rows sum to 1).
    parents : (J,) int64
        Parent of each joint (root -1); parents precede their children.
    faces : (F, 3) int64
        Triangles, counter-clockwise seen from outside (normals point out).
    joint_names : tuple of J str
    keypoint_regressor : (K, V) float64 or None
        Linear map from posed vertices to K keypoints (the default model: COCO).
    keypoint_names : tuple of K str
    up_axis : str
        ``"x"``, ``"y"`` or ``"z"``: the model frame's up axis (``"y"`` for SMPL and the default model).
    name : str
    phenotype_names : tuple of str
        Names of the phenotype values ``phenotype_to_betas`` takes (anny's, in [0, 1]).
    phenotype_to_betas : (1 + P_ph, B) float64 or None
        Affine map ``betas = [1, phenotype] @ phenotype_to_betas`` (least-squares fit).
    phenotype_default : (P_ph,) float64 or None
        Values :meth:`betas_from_phenotype` uses for names not given (the middle of the population
        the shape space was fitted to; 0.5 each when ``None``).
    """

    v_template: Array
    shapedirs: Array
    posedirs: Array | None
    J_regressor: Any
    J_template: Array | None
    J_shapedirs: Array | None
    weights: Array
    parents: IntArray
    faces: IntArray
    joint_names: tuple[str, ...]
    keypoint_regressor: Array | None = None
    keypoint_names: tuple[str, ...] = ()
    up_axis: str = "y"
    name: str = "body model"
    phenotype_names: tuple[str, ...] = ()
    phenotype_to_betas: Array | None = None
    phenotype_default: Array | None = None
    # Per-model precomputations (subtree masks, flattened blendshapes...), filled lazily.
    _cache: dict[str, Any] = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        def arr(name: str, dtype: type = np.float64) -> Any:
            value = getattr(self, name)
            if value is None:
                return None
            # A private read-only copy: the model is immutable and never aliases the caller's arrays.
            a: NDArray[Any] = np.array(value, dtype=dtype, order="C")
            a.setflags(write=False)
            object.__setattr__(self, name, a)
            return a

        vt = arr("v_template")
        _check(vt.ndim == 2 and vt.shape[1] == 3 and vt.shape[0] > 0, f"v_template must be (V, 3), got {vt.shape}")
        V = vt.shape[0]
        sd = arr("shapedirs")
        _check(sd.ndim == 3 and sd.shape[:2] == (V, 3), f"shapedirs must be (V={V}, 3, B), got {sd.shape}")
        B = sd.shape[2]
        w = arr("weights")
        _check(w.ndim == 2 and w.shape[0] == V, f"weights must be (V={V}, J), got {w.shape}")
        J = w.shape[1]
        _check(J >= 1, "weights must have at least one joint column")
        par = arr("parents", np.int64)
        _check(par.shape == (J,), f"parents must be (J={J},) to match weights (V, J), got {par.shape}")
        _check(par[0] == -1, f"parents[0] (the root) must be -1, got {par[0]}")
        bad = [k for k in range(1, J) if not 0 <= par[k] < k]
        _check(not bad, f"parents must precede their children (0 <= parents[k] < k); joints {bad[:5]} do not")
        f = arr("faces", np.int64)
        _check(f.ndim == 2 and f.shape[1] == 3, f"faces must be (F, 3), got {f.shape}")
        _check(f.size == 0 or (f.min() >= 0 and f.max() < V), f"faces index vertices outside [0, {V})")
        pd = arr("posedirs")
        if pd is not None:
            P = 9 * (J - 1)
            _check(pd.shape == (V, 3, P), f"posedirs must be (V={V}, 3, 9*(J-1)={P}), got {pd.shape}")
        jt = arr("J_template")
        js = arr("J_shapedirs")
        _check((jt is None) == (js is None), "J_template and J_shapedirs must be given together (or neither)")
        if jt is not None:
            _check(jt.shape == (J, 3), f"J_template must be (J={J}, 3), got {jt.shape}")
            _check(js.shape == (J, 3, B), f"J_shapedirs must be (J={J}, 3, B={B}), got {js.shape}")
        reg = self.J_regressor
        if reg is not None:
            if scipy.sparse.issparse(reg):
                reg = scipy.sparse.csr_matrix(reg, dtype=np.float64)
                object.__setattr__(self, "J_regressor", reg)
            else:
                reg = arr("J_regressor")
            _check(reg.shape == (J, V), f"J_regressor must be (J={J}, V={V}), got {reg.shape}")
        _check(jt is not None or reg is not None, "the model needs J_regressor or J_template + J_shapedirs")
        kr = arr("keypoint_regressor")
        object.__setattr__(self, "keypoint_names", tuple(self.keypoint_names))
        if kr is not None:
            _check(kr.ndim == 2 and kr.shape[1] == V, f"keypoint_regressor must be (K, V={V}), got {kr.shape}")
            _check(
                len(self.keypoint_names) == kr.shape[0],
                f"keypoint_names has {len(self.keypoint_names)} names for {kr.shape[0]} keypoints",
            )
        object.__setattr__(self, "joint_names", tuple(self.joint_names))
        _check(len(self.joint_names) == J, f"joint_names has {len(self.joint_names)} names for {J} joints")
        _check(self.up_axis in ("x", "y", "z"), f"up_axis must be 'x', 'y' or 'z', got {self.up_axis!r}")
        object.__setattr__(self, "phenotype_names", tuple(self.phenotype_names))
        pb = arr("phenotype_to_betas")
        if pb is not None:
            want = (1 + len(self.phenotype_names), B)
            _check(pb.shape == want, f"phenotype_to_betas must be (1 + n_phenotypes, B) = {want}, got {pb.shape}")
        pdft = arr("phenotype_default")
        if pdft is not None:
            want_d = (len(self.phenotype_names),)
            _check(pdft.shape == want_d, f"phenotype_default must have shape {want_d}, got {pdft.shape}")

    @property
    def n_vertices(self) -> int:
        return int(self.v_template.shape[0])

    @property
    def n_joints(self) -> int:
        return int(self.weights.shape[1])

    @property
    def n_betas(self) -> int:
        return int(self.shapedirs.shape[2])

    @property
    def identity(self) -> ModelId:
        """Name and content-hash version of this model (:class:`~kinemesh_core.body_model.ModelId`)."""
        from ._identity import model_identity

        return model_identity(self)

    def betas_from_phenotype(self, phenotype: dict[str, float] | NDArray[np.float64]) -> Array:
        """Betas for anny phenotype values in [0, 1] (e.g. ``{"gender": 0.2, "height": 0.7}``).

        Missing names take ``phenotype_default`` (0.5 when the model has none). For the default model
        gender 0 is male and 1 female; age 0.55–1 spans teenagers to the elderly (the shape space
        covers adults only). Raises ``ValueError`` when the model has no phenotype map or a name is unknown.
        """
        if self.phenotype_to_betas is None:
            raise ValueError(f"model {self.name!r} has no phenotype_to_betas map; give betas instead")
        if isinstance(phenotype, dict):
            unknown = sorted(set(phenotype) - set(self.phenotype_names))
            if unknown:
                raise ValueError(f"unknown phenotype names {unknown}; known: {list(self.phenotype_names)}")
            base = (
                self.phenotype_default
                if self.phenotype_default is not None
                else np.full(len(self.phenotype_names), 0.5)
            )
            x = np.array([float(phenotype.get(n, base[i])) for i, n in enumerate(self.phenotype_names)])
        else:
            x = np.asarray(phenotype, dtype=np.float64)
            if x.shape != (len(self.phenotype_names),):
                raise ValueError(f"phenotype must have shape ({len(self.phenotype_names)},), got {x.shape}")
        return np.concatenate([[1.0], x]) @ self.phenotype_to_betas

    # ---- cached derived arrays (private; used by the math functions) ----

    def _derived(self, key: str) -> Any:
        c = self._cache
        if key in c:
            return c[key]
        J = self.n_joints
        val: Any
        if key == "shapedirs_flat":
            val = np.ascontiguousarray(self.shapedirs.reshape(-1, self.n_betas))
        elif key == "posedirs_flat":
            val = (
                None
                if self.posedirs is None
                else np.ascontiguousarray(self.posedirs.reshape(-1, self.posedirs.shape[2]))
            )
        elif key == "subtree":
            # subtree[j, k] = 1 when joint j is in the subtree rooted at k (k itself included).
            m = np.eye(J)
            for j in range(J - 1, 0, -1):
                m[:, self.parents[j]] += m[:, j]
            val = (m > 0).astype(np.float64)
        elif key == "J_shape_basis":
            # (J, 3, B): how the rest joints move with the betas.
            if self.J_shapedirs is not None:
                val = self.J_shapedirs
            else:
                val = np.asarray(self.J_regressor @ self._derived("shapedirs_flat").reshape(self.n_vertices, -1))
                val = val.reshape(J, 3, self.n_betas)
        elif key == "J_rest_mean":
            if self.J_template is not None:
                val = self.J_template
            else:
                val = np.asarray(self.J_regressor @ self.v_template)
        elif key == "vertex_face_incidence":
            F = self.faces.shape[0]
            rows = self.faces.ravel()
            cols = np.repeat(np.arange(F), 3)
            val = scipy.sparse.csr_matrix((np.ones(3 * F), (rows, cols)), shape=(self.n_vertices, F))
        else:  # pragma: no cover - programming error
            raise KeyError(key)
        c[key] = val
        return val
