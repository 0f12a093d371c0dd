"""A subject-specific OpenSim model of the fitted body, its markers, and OpenSim's inverse kinematics of a take.

The model is built with OpenSim's Python API (the optional ``opensim`` extra). Bodies are the segments of
:data:`kinemesh_core.biomechanics.SEGMENTS`, with the mass, centre of mass and inertia of the subject's own mesh;
each body's frame sits at its proximal joint centre (the fitted shape's rest joints), with OpenSim's axes
(x anterior, y superior, z to the subject's right) in the **anatomical neutral** (limbs hanging straight down, as
``kinemesh_core.angles`` defines it). Every joint is a ``CustomJoint`` whose body-fixed rotations replay the
intrinsic X–Z–Y (flexion, ab/adduction, axial rotation) decomposition of ``kinemesh_core.angles``, so with all
coordinates at 0 the subject stands in the anatomical neutral and a coordinate equals the Kinemesh angle it names
(with the sign of the OpenSim convention, ``docs/joint_angles.md``). Markers are the TRC's virtual markers, fixed
in the body that carries most of their skin at their rest positions. The ground frame is the TRC's (y up).
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy.spatial.transform import Rotation

from kinemesh_core.angles import ANGLE_JOINTS, neutral_corrections
from kinemesh_core.biomechanics import SEGMENTS, BodySegmentParameters, SegmentedMesh
from kinemesh_core.body_model import BodyModel, global_transforms, rest_joints
from kinemesh_core.transforms import rotvec_to_matrix
from kinemesh_core.typed import Array

from ._opensim import WORLD_TO_OPENSIM

__all__ = [
    "JOINT_CENTRE_WEIGHT",
    "OSIM_JOINTS",
    "PELVIS_COORDINATES",
    "SMPL_TO_OPENSIM",
    "IKOutcome",
    "OpenSimError",
    "OpenSimMissing",
    "OsimCoordinate",
    "OsimJoint",
    "build_osim_model",
    "coordinate_axis",
    "coordinate_values",
    "marker_attachments",
    "marker_weights",
    "run_inverse_kinematics",
    "segment_corrections",
]

#: SMPL's model axes (x left, y up, z forward) → OpenSim body axes (x forward, y up, z right).
SMPL_TO_OPENSIM = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
SMPL_TO_OPENSIM.setflags(write=False)

_AXIS = {"flexion": 0, "abduction": 2, "rotation": 1}  # the SMPL axis each Kinemesh component turns about


class OpenSimError(RuntimeError):
    """OpenSim could not do what was asked (its inverse kinematics failed)."""


class OpenSimMissing(OpenSimError):
    """OpenSim's Python package is not installed."""


@dataclass(frozen=True)
class OsimCoordinate:
    """One coordinate: its OpenSim name, the Kinemesh angle component it is, the sign from that component to the
    coordinate (-1: e.g. adduction = -abduction) and its range in degrees."""

    name: str
    component: str
    sign: float
    range_deg: tuple[float, float]


@dataclass(frozen=True)
class OsimJoint:
    """A joint from the parent body's segment to ``child`` (a segment name), its Kinemesh flexion sign (the sign
    turning the rotation about the model's +x into flexion, as in ``kinemesh_core.angles``), side (+1 left,
    -1 right, 0 midline) and coordinates (in the order of the body-fixed rotations)."""

    name: str
    child: str
    flex_sign: float
    side: int
    coordinates: tuple[OsimCoordinate, ...]


def _flex_sign(joint: str) -> float:
    return next(s for _, j, _, s in ANGLE_JOINTS if j == joint)


def _side_joints(s: str) -> tuple[OsimJoint, ...]:
    side = +1 if s == "l" else -1
    full = "left" if s == "l" else "right"
    C = OsimCoordinate
    return (
        OsimJoint(f"hip_{s}", f"femur_{s}", _flex_sign(f"{full}_hip"), side, (
            C(f"hip_flexion_{s}", "flexion", 1.0, (-30.0, 120.0)),
            C(f"hip_adduction_{s}", "abduction", -1.0, (-50.0, 30.0)),
            C(f"hip_rotation_{s}", "rotation", 1.0, (-40.0, 40.0)),
        )),
        OsimJoint(f"knee_{s}", f"tibia_{s}", _flex_sign(f"{full}_knee"), side, (
            C(f"knee_angle_{s}", "flexion", 1.0, (-10.0, 140.0)),
        )),
        OsimJoint(f"ankle_{s}", f"foot_{s}", _flex_sign(f"{full}_ankle"), side, (
            C(f"ankle_angle_{s}", "flexion", 1.0, (-40.0, 30.0)),
            C(f"subtalar_angle_{s}", "abduction", -1.0, (-20.0, 20.0)),
        )),
        OsimJoint(f"shoulder_{s}", f"humerus_{s}", _flex_sign(f"{full}_shoulder"), side, (
            C(f"arm_flex_{s}", "flexion", 1.0, (-90.0, 180.0)),
            C(f"arm_add_{s}", "abduction", -1.0, (-180.0, 40.0)),
            C(f"arm_rot_{s}", "rotation", 1.0, (-90.0, 90.0)),
        )),
        OsimJoint(f"elbow_{s}", f"forearm_{s}", _flex_sign(f"{full}_elbow"), side, (
            C(f"elbow_flex_{s}", "flexion", 1.0, (-5.0, 160.0)),
            C(f"pro_sup_{s}", "rotation", 1.0, (-90.0, 90.0)),
        )),
        OsimJoint(f"wrist_{s}", f"hand_{s}", _flex_sign(f"{full}_elbow"), side, (
            C(f"wrist_flex_{s}", "flexion", 1.0, (-70.0, 70.0)),
            C(f"wrist_dev_{s}", "abduction", 1.0, (-25.0, 35.0)),
        )),
    )  # fmt: skip


#: Every joint below the pelvis; the pelvis hangs from the ground by ``ground_pelvis`` (6 DOF).
OSIM_JOINTS: tuple[OsimJoint, ...] = (
    OsimJoint("lumbar", "torso", 1.0, 0, (
        OsimCoordinate("lumbar_extension", "flexion", -1.0, (-90.0, 90.0)),
        OsimCoordinate("lumbar_bending", "abduction", 1.0, (-90.0, 90.0)),
        OsimCoordinate("lumbar_rotation", "rotation", 1.0, (-90.0, 90.0)),
    )),
    OsimJoint("neck", "head", 1.0, 0, (
        OsimCoordinate("neck_flexion", "flexion", 1.0, (-90.0, 90.0)),
        OsimCoordinate("neck_bending", "abduction", 1.0, (-90.0, 90.0)),
        OsimCoordinate("neck_rotation", "rotation", 1.0, (-90.0, 90.0)),
    )),
    *_side_joints("r"),
    *_side_joints("l"),
)  # fmt: skip

#: The ground-to-pelvis coordinates (body-fixed rotations about OpenSim's z, x, y, then translations), as gait2392.
PELVIS_COORDINATES = ("pelvis_tilt", "pelvis_list", "pelvis_rotation", "pelvis_tx", "pelvis_ty", "pelvis_tz")


def coordinate_axis(joint: OsimJoint, coord: OsimCoordinate) -> Array:
    """The coordinate's rotation axis in OpenSim body axes: a Kinemesh component ``c`` with sign ``s`` turns
    about the model axis by ``s_kinemesh · c`` (``kinemesh_core.angles``: flexion ``flex_sign``, abduction
    ``side``, rotation ``-side``; midline +1), so the coordinate ``q = sign · c`` turns about that axis times
    ``s_kinemesh · sign``."""
    midline = joint.side == 0
    s_kin = {
        "flexion": joint.flex_sign,
        "abduction": 1.0 if midline else float(joint.side),
        "rotation": 1.0 if midline else -float(joint.side),
    }[coord.component]
    axis = np.zeros(3)
    axis[_AXIS[coord.component]] = s_kin * coord.sign
    return np.asarray(SMPL_TO_OPENSIM @ axis)


def segment_corrections(model: BodyModel, betas: ArrayLike | None) -> dict[str, Array]:
    """Per segment: the constant rotation from its anatomical-neutral frame to the model's rest pose (SMPL axes),
    as ``kinemesh_core.angles`` uses (the hand takes the forearm's)."""
    C = neutral_corrections(model, betas)
    names = model.joint_names
    out = {s.name: C[names.index(s.origin)] for s in SEGMENTS}
    for s in ("l", "r"):
        out[f"hand_{s}"] = out[f"forearm_{s}"]
    return out


def _import_opensim() -> Any:
    try:
        import opensim
    except ImportError:
        raise OpenSimMissing(
            "the osim format needs OpenSim's Python package: pip install 'kinemesh[opensim]' (or conda's opensim)"
        ) from None
    opensim.Logger.setLevelString("error")
    opensim.Logger.removeFileSink()
    return opensim


def _vec3(osim: Any, v: ArrayLike) -> Any:
    a = np.asarray(v, dtype=np.float64)
    return osim.Vec3(float(a[0]), float(a[1]), float(a[2]))


def anatomical_frames(
    model: BodyModel, betas: ArrayLike | None, poses: ArrayLike, transl: ArrayLike
) -> dict[str, tuple[Array, Array]]:
    """Per segment, its anatomical frame over time in the world: rotation (T, 3, 3, SMPL axes) and origin (T, 3)."""
    p = np.asarray(poses, dtype=np.float64)
    J = rest_joints(model, betas)
    G = global_transforms(model.parents, rotvec_to_matrix(p), J)
    G[..., :3, 3] += np.asarray(transl, dtype=np.float64)[:, None, :]
    C = segment_corrections(model, betas)
    names = model.joint_names
    return {
        s.name: (G[:, names.index(s.origin), :3, :3] @ C[s.name], G[:, names.index(s.origin), :3, 3]) for s in SEGMENTS
    }


def coordinate_values(
    model: BodyModel, betas: ArrayLike | None, poses: ArrayLike, transl: ArrayLike
) -> dict[str, Array]:
    """Every model coordinate over time (radians / metres) from the body model's own pose: the pelvis from its
    world frame, each joint from the X–Z–Y decomposition of its relative anatomical rotation. IK's first guess."""
    frames = anatomical_frames(model, betas, poses, transl)
    by_name = {s.name: s for s in SEGMENTS}
    out: dict[str, Array] = {}
    Rp, op = frames["pelvis"]
    pelvis_in_ground = WORLD_TO_OPENSIM @ Rp @ SMPL_TO_OPENSIM.T
    tilt, lst, rot = Rotation.from_matrix(pelvis_in_ground).as_euler("ZXY").T
    tr = op @ WORLD_TO_OPENSIM.T
    for n, v in zip(PELVIS_COORDINATES, (tilt, lst, rot, tr[:, 0], tr[:, 1], tr[:, 2]), strict=True):
        out[n] = np.asarray(v)
    for j in OSIM_JOINTS:
        parent = by_name[j.child].parent
        R_rel = np.swapaxes(frames[parent][0], -1, -2) @ frames[j.child][0]
        a, b, c = Rotation.from_matrix(R_rel).as_euler("XZY").T
        raw = {"flexion": a, "abduction": b, "rotation": c}
        for q in j.coordinates:
            axis_smpl = SMPL_TO_OPENSIM.T @ coordinate_axis(j, q)
            out[q.name] = raw[q.component] * float(axis_smpl[_AXIS[q.component]])
    return out


def build_osim_model(
    model: BodyModel,
    betas: ArrayLike | None,
    bsip: BodySegmentParameters,
    markers: dict[str, tuple[str, Array]],
    *,
    name: str = "kinemesh",
    defaults: dict[str, float] | None = None,
) -> Any:
    """The subject's ``opensim.Model``.

    markers : name -> (segment, rest position in the model frame); defaults : coordinate -> default value
    (radians / metres), e.g. the take's first frame. Raises :class:`OpenSimMissing` without OpenSim.
    """
    osim = _import_opensim()
    J = rest_joints(model, betas)
    names = model.joint_names
    C = segment_corrections(model, betas)
    by_name = {s.name: s for s in SEGMENTS}
    origin = {s.name: J[names.index(s.origin)] for s in SEGMENTS}
    to_body = {s: SMPL_TO_OPENSIM @ C[s].T for s in C}  # model-frame vectors → body axes

    m = osim.Model()
    m.setName(name)
    m.set_gravity(osim.Vec3(0.0, -9.81, 0.0))
    m.set_length_units("meters")
    m.set_force_units("N")
    bodies: dict[str, Any] = {}
    for seg in SEGMENTS:
        si = bsip.segment(seg.name)
        R = to_body[seg.name]
        ib = R @ si.inertia_kg_m2 @ R.T
        inertia = osim.Inertia(ib[0, 0], ib[1, 1], ib[2, 2], ib[0, 1], ib[0, 2], ib[1, 2])
        b = osim.Body(seg.name, si.mass_kg, _vec3(osim, R @ (si.com_m - origin[seg.name])), inertia)
        bodies[seg.name] = b
        m.addBody(b)

    def custom_joint(jname: str, parent: Any, loc: Array, child: Any, axes: list[tuple[str | None, Array]]) -> Any:
        st = osim.SpatialTransform()
        used = [a for _, a in axes]
        for e in np.eye(3):  # unused rotations: remaining independent axes, held at 0
            if len(used) < 3 and all(abs(float(np.dot(e, u))) < 0.99 for u in used):
                if np.linalg.matrix_rank(np.stack([*used, e])) == len(used) + 1:
                    used.append(e)
        for i, axis in enumerate(used):
            ta = st.updTransformAxis(i)
            ta.setAxis(_vec3(osim, axis))
            if i < len(axes) and axes[i][0] is not None:
                ta.setCoordinateNames(osim.ArrayStr(str(axes[i][0]), 1))
                ta.set_function(osim.LinearFunction())
            else:
                ta.set_function(osim.Constant(0.0))
        zero = osim.Vec3(0.0, 0.0, 0.0)
        return osim.CustomJoint(jname, parent, _vec3(osim, loc), zero, child, zero, zero, st)

    # Ground → pelvis: body-fixed rotations about z, x, y (tilt, list, rotation), translations along x, y, z.
    st = osim.SpatialTransform()
    pelvis_axes = [(0, 0, 1), (1, 0, 0), (0, 1, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1)]
    for i, (cname, axis) in enumerate(zip(PELVIS_COORDINATES, pelvis_axes, strict=True)):
        ta = st.updTransformAxis(i)
        ta.setAxis(osim.Vec3(*map(float, axis)))
        ta.setCoordinateNames(osim.ArrayStr(cname, 1))
        ta.set_function(osim.LinearFunction())
    zero = osim.Vec3(0.0, 0.0, 0.0)
    m.addJoint(osim.CustomJoint("ground_pelvis", m.getGround(), zero, zero, bodies["pelvis"], zero, zero, st))
    for j in OSIM_JOINTS:
        parent = by_name[j.child].parent
        loc = to_body[parent] @ (origin[j.child] - origin[parent])
        axes: list[tuple[str | None, Array]] = [(q.name, coordinate_axis(j, q)) for q in j.coordinates]
        m.addJoint(custom_joint(j.name, bodies[parent], loc, bodies[j.child], axes))

    ranges = {q.name: q.range_deg for j in OSIM_JOINTS for q in j.coordinates}
    cs = m.updCoordinateSet()
    for i in range(cs.getSize()):
        c = cs.get(i)
        n = c.getName()
        if n in ranges:
            lo, hi = np.radians(ranges[n])
            c.setRangeMin(float(lo))
            c.setRangeMax(float(hi))
        elif n in ("pelvis_tx", "pelvis_ty", "pelvis_tz"):
            c.setRangeMin(-10.0)
            c.setRangeMax(10.0)
        else:
            c.setRangeMin(-np.pi)
            c.setRangeMax(np.pi)
        c.set_clamped(False)
        if defaults and n in defaults:
            c.setDefaultValue(float(defaults[n]))

    for mname, (seg_name, pos) in markers.items():
        local = to_body[seg_name] @ (np.asarray(pos, dtype=np.float64) - origin[seg_name])
        m.addMarker(osim.Marker(mname, bodies[seg_name], _vec3(osim, local)))
    m.finalizeConnections()
    m.initSystem()
    return m


def marker_attachments(
    model: BodyModel, segmented: SegmentedMesh, labels: list[str], rest_markers: Array, face_ids: ArrayLike
) -> dict[str, tuple[str, Array]]:
    """Where each TRC marker sits on the model: surface markers (the first ``len(face_ids)`` labels) on the
    segment of their face, joint centres ``J_<joint>`` on the segment whose skin that joint moves."""
    seg_of_joint = {j: s.name for s in SEGMENTS for j in s.joints}
    f = np.asarray(face_ids, dtype=np.int64)
    out: dict[str, tuple[str, Array]] = {}
    for i, lab in enumerate(labels):
        if i < len(f):
            out[lab] = (SEGMENTS[int(segmented.face_segment[f[i]])].name, rest_markers[i])
        elif lab.startswith("J_") and lab[2:] in seg_of_joint:
            out[lab] = (seg_of_joint[lab[2:]], rest_markers[i])
    return out


#: IK weight of a joint-centre marker at a body's origin (the fit's joint centres, rigid in both bodies they join);
#: surface markers, which the skin's blending moves a little about their body, and joint centres lumped into a
#: rigid body (spine2/3, collars, toes, hand, head) weigh 1.
JOINT_CENTRE_WEIGHT = 10.0


def marker_weights(attachments: dict[str, tuple[str, Array]]) -> dict[str, float]:
    """IK weight per marker (see :data:`JOINT_CENTRE_WEIGHT`)."""
    origins = {f"J_{s.origin}" for s in SEGMENTS}
    return {n: JOINT_CENTRE_WEIGHT if n in origins else 1.0 for n in attachments}


@dataclass(frozen=True)
class IKOutcome:
    """What OpenSim's IK wrote and how well the markers fit: RMS marker error per frame (m)."""

    motion: Path
    setup: Path
    errors: Path
    marker_rms_m: Array


@contextlib.contextmanager
def _stdout_to_stderr() -> Iterator[None]:
    """OpenSim's IK prints the model's summary on the C++ stdout, which would break a command's JSON output:
    send file descriptor 1 to stderr while it runs."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        os.dup2(2, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def run_inverse_kinematics(
    osim_model: Any,
    model_path: Path,
    trc_path: Path,
    out_dir: Path,
    name: str,
    times_s: ArrayLike,
    weights: dict[str, float] | None = None,
) -> IKOutcome:
    """Write the IK setup (relative paths, runnable in OpenSim's GUI or ``opensim-cmd run-tool``) and run
    ``InverseKinematicsTool`` on ``osim_model`` (absolute paths), writing ``<name>_ik.mot`` and the marker
    errors ``<name>_ik_marker_errors.sto`` into ``out_dir``."""
    osim = _import_opensim()
    t = np.asarray(times_s, dtype=np.float64)
    mset = osim_model.getMarkerSet()
    marker_names = [mset.get(i).getName() for i in range(mset.getSize())]

    def tool(relative: bool) -> Any:
        ik = osim.InverseKinematicsTool()
        ik.setName(name)
        ik.set_model_file(model_path.name if relative else str(model_path))
        ik.set_marker_file(trc_path.name if relative else str(trc_path))
        ik.set_output_motion_file(f"{name}_ik.mot" if relative else str(out_dir / f"{name}_ik.mot"))
        ik.set_results_directory("." if relative else str(out_dir))
        ik.setStartTime(float(t[0]))
        ik.setEndTime(float(t[-1]))
        ik.set_report_errors(True)
        ik.set_accuracy(1e-6)
        tasks = ik.upd_IKTaskSet()
        for mn in marker_names:
            task = osim.IKMarkerTask()
            task.setName(mn)
            task.setWeight(float((weights or {}).get(mn, 1.0)))
            task.setApply(True)
            tasks.cloneAndAppend(task)
        return ik

    setup = out_dir / f"{name}_ik_setup.xml"
    tool(relative=True).printToXML(str(setup))
    ik = tool(relative=False)
    ik.setModel(osim_model)
    with _stdout_to_stderr():
        ok = ik.run()
    if not ok:
        raise OpenSimError("OpenSim's inverse kinematics failed (its log says why; rerun the setup in the folder)")
    errors = out_dir / f"{name}_ik_marker_errors.sto"
    table = osim.TimeSeriesTable(str(errors))
    rms = np.array(table.getDependentColumn("marker_error_RMS").to_numpy())
    return IKOutcome(out_dir / f"{name}_ik.mot", setup, errors, rms)
