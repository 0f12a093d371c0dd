"""Writers for the formats biomechanics and animation tools read (``docs/exports.md``).

Every ``write_*`` writer is a function of arrays, in SI units in memory and the file format's own units and axes
on disk, documented per format in ``docs/exports.md``. :func:`export_result` rebuilds what a format needs from a
processed take (the deformed surface, virtual markers, joint angles) and calls its writer.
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
from ._take import FORMATS as FORMATS
from ._take import ExportError as ExportError
from ._take import ExportOutcome as ExportOutcome
from ._take import default_target as default_target
from ._take import export_result as export_result
from ._take import export_take as export_take
from ._take import level_result as level_result
from ._take import read_for_export as read_for_export

__all__ = [
    "FORMATS",
    "WORLD_TO_OPENSIM",
    "ExportError",
    "ExportOutcome",
    "default_target",
    "export_result",
    "export_take",
    "level_result",
    "read_for_export",
    "write_bvh",
    "write_c3d",
    "write_glb",
    "write_joint_table_csv",
    "write_mesh_sequence",
    "write_mot",
    "write_take_json",
    "write_trc",
]
