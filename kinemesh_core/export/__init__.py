"""Writers for the formats biomechanics and animation tools read (``docs/exports.md``).

Every writer is a function of arrays (no tracking-result I/O here), in SI units in memory and the
file format's own units and axes on disk, documented per format in ``docs/exports.md``.
"""

from ._bvh import write_bvh as write_bvh
from ._c3d import write_c3d as write_c3d
from ._gltf import write_glb as write_glb
from ._meshes import write_mesh_sequence as write_mesh_sequence
from ._opensim import WORLD_TO_OPENSIM as WORLD_TO_OPENSIM
from ._opensim import write_mot as write_mot
from ._opensim import write_trc as write_trc
from ._tables import write_joint_table_csv as write_joint_table_csv
from ._tables import write_take_json as write_take_json

__all__ = [
    "WORLD_TO_OPENSIM",
    "write_bvh",
    "write_c3d",
    "write_glb",
    "write_joint_table_csv",
    "write_mesh_sequence",
    "write_mot",
    "write_take_json",
    "write_trc",
]
