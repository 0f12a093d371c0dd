"""SMPL-format body models: data, forward kinematics/skinning, analytic Jacobians, model files.

The math follows SMPL's formulation (``docs/body_model.md``):

* rest mesh ``T(β, θ) = v_template + shapedirs·β + posedirs·(R(θ) − I)`` (pose correctives only when
  the model has them);
* rest joints ``J(β) = J_template + J_shapedirs·β`` when present, else ``J_regressor · T(β)``;
* linear blend skinning with ``G_k = G_parent(k) · [R_k | J_k − J_parent(k)]`` and
  ``v_i = Σ_k w_ik · G_k · [I | −J_k] · [T_i; 1] + transl``.

``pose[0]`` is the root's global orientation; mapping the y-up model frame into the z-up world is part
of it (:data:`Y_UP_TO_Z_UP_ROTVEC`). Which model a session uses is decided in one place,
:func:`resolve_body_model`; every stored shape carries its model's :class:`ModelId`. See ``docs/body_model.md``.
"""

from ._identity import KnownShape as KnownShape
from ._identity import ModelId as ModelId
from ._identity import model_identity as model_identity
from ._io import DEFAULT_MODEL_PATH as DEFAULT_MODEL_PATH
from ._io import ModelFileError as ModelFileError
from ._io import load_default as load_default
from ._io import load_model as load_model
from ._io import model_from_arrays as model_from_arrays
from ._io import save_model as save_model
from ._io import write_npz_deterministic as write_npz_deterministic
from ._jacobian import point_to_plane_jacobian as point_to_plane_jacobian
from ._jacobian import pose_jacobian as pose_jacobian
from ._jacobian import shape_jacobian as shape_jacobian
from ._lbs import PosedBody as PosedBody
from ._lbs import forward as forward
from ._lbs import forward_batch as forward_batch
from ._lbs import global_transforms as global_transforms
from ._lbs import joints_batch as joints_batch
from ._lbs import rest_joints as rest_joints
from ._lbs import shaped_vertices as shaped_vertices
from ._lbs import vertex_normals as vertex_normals
from ._model import SMPL_JOINT_NAMES as SMPL_JOINT_NAMES
from ._model import SMPL_PARENTS as SMPL_PARENTS
from ._model import Y_UP_TO_Z_UP_MATRIX as Y_UP_TO_Z_UP_MATRIX
from ._model import Y_UP_TO_Z_UP_ROTVEC as Y_UP_TO_Z_UP_ROTVEC
from ._model import BodyModel as BodyModel
from ._resolve import KNOWN_SHAPE_FILE as KNOWN_SHAPE_FILE
from ._resolve import read_known_shape as read_known_shape
from ._resolve import resolve_body_model as resolve_body_model
from ._resolve import session_model_id as session_model_id
from ._resolve import spec_for_model_id as spec_for_model_id
from ._resolve import write_known_shape as write_known_shape
from ._synthetic import synthetic_model as synthetic_model
from ._synthetic import synthetic_smpl_like as synthetic_smpl_like

__all__ = [
    "DEFAULT_MODEL_PATH",
    "KNOWN_SHAPE_FILE",
    "SMPL_JOINT_NAMES",
    "SMPL_PARENTS",
    "Y_UP_TO_Z_UP_MATRIX",
    "Y_UP_TO_Z_UP_ROTVEC",
    "BodyModel",
    "KnownShape",
    "ModelFileError",
    "ModelId",
    "PosedBody",
    "forward",
    "forward_batch",
    "global_transforms",
    "joints_batch",
    "load_default",
    "load_model",
    "model_from_arrays",
    "model_identity",
    "point_to_plane_jacobian",
    "pose_jacobian",
    "read_known_shape",
    "resolve_body_model",
    "rest_joints",
    "save_model",
    "session_model_id",
    "shape_jacobian",
    "shaped_vertices",
    "spec_for_model_id",
    "synthetic_model",
    "synthetic_smpl_like",
    "vertex_normals",
    "write_known_shape",
    "write_npz_deterministic",
]
