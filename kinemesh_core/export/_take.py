"""One processed take exported in one format: read ``SESSION/results/<take>/``, rebuild what the format needs
(the deformed surface, virtual markers, joint angles), write it."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from kinemesh_core.biomechanics import TakeBiomechanics
from kinemesh_core.body_model import BodyModel, forward_batch, rest_joints, vertex_normals
from kinemesh_core.results import TakeResult, moved_result
from kinemesh_core.typed import Array

from ._osim import OpenSimError

__all__ = [
    "FORMATS",
    "ExportError",
    "ExportOutcome",
    "default_target",
    "export_result",
    "export_take",
    "read_for_export",
]

#: Every format ``kinemesh export`` writes (``docs/exports.md``).
FORMATS: tuple[str, ...] = ("c3d", "trc", "mot", "osim", "bvh", "glb", "ply", "obj", "csv", "json", "report")
_FOLDERS = ("ply", "obj", "osim")
_EXT = {"report": "png"}


class ExportError(Exception):
    """An export that cannot be made (unknown format, no processed take, an unwritable target): the message says
    what to do."""


@dataclass(frozen=True)
class ExportOutcome:
    """What was written: the files, the take's output frames and rate."""

    take: str
    format: str
    files: tuple[Path, ...]
    frames: int
    rate_hz: float

    def as_dict(self) -> dict[str, object]:
        return {"take": self.take, "format": self.format, "files": [str(p) for p in self.files],
                "frames": self.frames, "rate_hz": self.rate_hz}  # fmt: skip


def read_for_export(session_dir: str | Path, take: str, fmt: str) -> TakeResult:
    """The processed ``take`` of a session, after checking the format and the folder (:class:`ExportError`)."""
    from kinemesh_core.results import read_result

    d = Path(session_dir)
    if fmt not in FORMATS:
        raise ExportError(f"unknown format {fmt!r}; choose one of {', '.join(FORMATS)}")
    if not (d / "session.json").is_file():
        raise ExportError(f"{d} is not a session folder (no session.json)")
    try:
        return read_result(d, take)
    except (FileNotFoundError, ValueError) as exc:
        raise ExportError(str(exc)) from None


def default_target(session_dir: str | Path, take: str, fmt: str) -> Path:
    """``SESSION/exports/<take>/<take>.<ext>`` (a folder ``<take>`` for the mesh sequences, ``opensim`` for the
    OpenSim model and its inverse kinematics)."""
    name = {"ply": take, "obj": take, "osim": "opensim"}.get(fmt, f"{take}.{_EXT.get(fmt, fmt)}")
    return Path(session_dir) / "exports" / take / name


def _surface(model: BodyModel, result: TakeResult) -> tuple[Array, Array]:
    """Deformed vertices (T, V, 3) and their normals, per output frame."""
    verts, _ = forward_batch(model, result.betas, result.poses, result.transl)
    normals = vertex_normals(verts, model.faces)
    offsets = np.asarray(result.offsets, dtype=np.float64)
    if offsets.shape == (model.n_vertices,):
        verts = verts + offsets[None, :, None] * normals
        normals = vertex_normals(verts, model.faces)
    return verts, normals


def _markers(model: BodyModel, result: TakeResult, verts: Array, normals: Array) -> tuple[list[str], Array]:
    from kinemesh_core.simulation.markers import markers_from_surface, mhad_marker_set

    mset = mhad_marker_set(model, result.betas)
    pos = np.stack([markers_from_surface(model.faces, verts[t], normals[t], mset) for t in range(verts.shape[0])])
    labels = [*mset.names, *(f"J_{n}" for n in model.joint_names)]
    return labels, np.concatenate([pos, result.joints], axis=1)


def _biomechanics(model: BodyModel, result: TakeResult, times: Array, mass_kg: float | None) -> TakeBiomechanics | None:
    """Segment parameters of the bare fitted shape, the CoM over the take and the jump, if any; ``None`` for a
    body model the segments cannot split (other joint names, a mesh that is not closed)."""
    from kinemesh_core.biomechanics import take_biomechanics

    try:
        return take_biomechanics(model, result.betas, result.poses, result.transl, times, mass_kg=mass_kg)
    except ValueError:
        return None


def _osim(
    folder: Path, name: str, model: BodyModel, result: TakeResult, times: Array, rate: float, mass_kg: float | None
) -> list[Path]:
    """The OpenSim folder: model, TRC, IK setup, IK motion and marker errors (``docs/exports.md``)."""
    from kinemesh_core.biomechanics import body_segment_parameters, rest_surface, segment_mesh
    from kinemesh_core.body_model import rest_joints, vertex_normals
    from kinemesh_core.simulation.markers import markers_from_surface, mhad_marker_set

    from . import _osim as ko
    from ._opensim import write_trc

    ko._import_opensim()  # fail before writing anything when OpenSim is missing
    verts, normals = _surface(model, result)
    labels, pos = _markers(model, result, verts, normals)
    folder.mkdir(parents=True, exist_ok=True)
    trc = write_trc(folder / f"{name}.trc", labels, pos, rate, times_s=times)
    seg = segment_mesh(model)
    bsip = body_segment_parameters(model, result.betas, mass_kg=mass_kg, segmented=seg)
    offsets = result.offsets if np.shape(result.offsets) == (model.n_vertices,) else None
    rest_v = rest_surface(model, result.betas, offsets)
    mset = mhad_marker_set(model, result.betas)
    rest_m = markers_from_surface(model.faces, rest_v, vertex_normals(rest_v, model.faces), mset)
    rest = np.concatenate([rest_m, rest_joints(model, result.betas)], axis=0)
    attach = ko.marker_attachments(model, seg, labels, rest, mset.face_ids)
    first = {
        k: float(v[0])
        for k, v in ko.coordinate_values(model, result.betas, result.poses[:1], result.transl[:1]).items()
    }
    om = ko.build_osim_model(model, result.betas, bsip, attach, name=name, defaults=first)
    model_path = folder / f"{name}.osim"
    om.printToXML(str(model_path))
    ik = ko.run_inverse_kinematics(om, model_path, trc, folder, name, times, weights=ko.marker_weights(attach))
    return [model_path, trc, ik.setup, ik.motion, ik.errors]


def _angle_table(model: BodyModel, result: TakeResult) -> tuple[tuple[str, ...], Array]:
    from kinemesh_core.angles import joint_angles

    a = joint_angles(model, result.betas, result.poses)
    return a.names, a.values_deg


def _report(
    path: Path, take: str, result: TakeResult, names: tuple[str, ...], deg: Array, bio: TakeBiomechanics | None
) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = (result.t_master_ns - result.t_master_ns[0]) / 1e9
    fig, axes = plt.subplots(4, 1, figsize=(10, 13), constrained_layout=True)
    for key in ("knee_l", "knee_r", "hip_l", "hip_r"):
        axes[0].plot(t, deg[:, names.index(f"{key}_flexion")], label=key.replace("_", " "))
    axes[0].set(
        title=f"{take}: lower-limb flexion (hip: + thigh forward; knee: + heel back)",
        ylabel="flexion (°) from the anatomical neutral",
    )
    axes[0].legend(loc="upper right")
    for key in ("elbow_l", "elbow_r", "shoulder_l", "shoulder_r"):
        axes[1].plot(t, deg[:, names.index(f"{key}_flexion")], label=key.replace("_", " "))
    axes[1].set(title="upper-limb flexion (+ distal segment forward)", ylabel="flexion (°) from the anatomical neutral")
    axes[1].legend(loc="upper right")
    ax = axes[2]
    if bio is not None:
        com = bio.com
        ax.plot(t, com.position_m[:, 2], label="CoM height (m)")
        ax.plot(t, com.feet_lowest_m, label="feet, lowest point (m)", lw=0.8)
        ax2 = ax.twinx()
        ax2.plot(t, com.velocity_m_s[:, 2], color="tab:red", lw=0.8, label="CoM vertical velocity (m/s)")
        ax2.set_ylabel("m/s (+ up)")
        ax2.legend(loc="lower right")
        jump = bio.jump
        title = f"whole-body centre of mass ({bio.bsip.total_mass_kg:.1f} kg, {bio.bsip.mass_source})"
        if jump is not None:
            ax.axvspan(jump.takeoff_s, jump.landing_s, color="0.9")
            ax.plot([jump.takeoff_s, jump.apex_s], [jump.com_takeoff_m, jump.com_apex_m], "k.-")
            title += f"; jump height {100 * jump.height_m:.1f} cm (CoM rise take-off → apex)"
        ax.set(title=title, ylabel="world z (m, up)")
        ax.legend(loc="upper left")
    else:
        ax.set(title="centre of mass: not available for this body model")
    ft = (result.fit_t_master_ns - result.t_master_ns[0]) / 1e9
    axes[3].plot(ft, result.fit_rms_mm, ".", ms=2, label="fit residual (RMS, mm)")
    axes[3].plot(ft, 100 * np.asarray(result.fit_inlier_fraction), ".", ms=2, label="matched vertices (%)")
    axes[3].set(title="fit quality per depth frame", xlabel="time (s)")
    axes[3].legend(loc="upper right")
    png = path.with_suffix(".png")
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=90)
    fig.savefig(png.with_suffix(".pdf"))
    plt.close(fig)
    return [png, png.with_suffix(".pdf")]


def level_result(result: TakeResult, model: BodyModel) -> TakeResult:
    """``result`` in a world z up with the floor at 0, as every format's axes expect: a take processed from a
    calibration whose world is not (``summary["T_level_world"]``, written by ``kinemesh process`` where the floor
    was found off level or off z = 0) is moved by that transform; any other result is returned as it is."""
    T = result.summary.get("T_level_world")
    if T is None:
        return result
    level = moved_result(result, np.asarray(T, dtype=np.float64), rest_joints(model, result.betas)[0])
    return replace(level, summary={k: v for k, v in level.summary.items() if k != "T_level_world"})  # level now


def export_result(
    result: TakeResult,
    model: BodyModel,
    fmt: str,
    target: str | Path,
    *,
    take: str | None = None,
    mass_kg: float | None = None,
) -> ExportOutcome:
    """Write ``result`` (fitted with ``model``) as ``fmt`` to ``target`` (a folder for ``ply``/``obj``/``osim``),
    in its level world (:func:`level_result`).
    ``mass_kg``: the subject's known mass for the segment masses (default: the mesh's volume × densities).
    Raises :class:`ExportError` for an unknown format, a target that cannot be written, or ``osim`` without
    OpenSim installed."""
    from kinemesh_core import export as ex

    if fmt not in FORMATS:
        raise ExportError(f"unknown format {fmt!r}; choose one of {', '.join(FORMATS)}")
    result = level_result(result, model)
    name = take or result.take
    target = Path(target)
    times = (result.t_master_ns - result.t_master_ns[0]) / 1e9
    rate = float(result.rate_hz)
    written: list[Path]
    try:
        if fmt in ("c3d", "trc"):
            verts, normals = _surface(model, result)
            labels, pos = _markers(model, result, verts, normals)
            if fmt == "c3d":
                written = [ex.write_c3d(target, labels, pos, rate)]
            else:
                written = [ex.write_trc(target, labels, pos, rate, times_s=times)]
        elif fmt == "mot":
            names, deg = _angle_table(model, result)
            written = [ex.write_mot(target, list(names), deg, times)]
        elif fmt == "osim":
            written = _osim(target, name, model, result, times, rate, mass_kg)
        elif fmt == "bvh":
            written = [ex.write_bvh(target, model, result.betas, result.poses, result.transl, rate)]
        elif fmt == "glb":
            written = [
                ex.write_glb(target, model, result.betas, result.poses, result.transl, times, offsets=result.offsets)
            ]
        elif fmt in ("ply", "obj"):
            verts, _ = _surface(model, result)
            written = ex.write_mesh_sequence(target, verts, model.faces, fmt=fmt, stem=name)
        elif fmt in ("csv", "json"):
            names, deg = _angle_table(model, result)
            vel = np.gradient(result.joints, times, axis=0) if len(times) > 1 else np.zeros_like(result.joints)
            bio = _biomechanics(model, result, times, mass_kg)
            if fmt == "csv":
                cols: dict[str, Any] = {f"{n}_deg": deg[:, i] for i, n in enumerate(names)}
                for j, jn in enumerate(model.joint_names):
                    for a, axis in enumerate("xyz"):
                        cols[f"{jn}_{axis}_m"] = result.joints[:, j, a]
                        cols[f"{jn}_v{axis}_m_s"] = vel[:, j, a]
                if bio is not None:
                    for a, axis in enumerate("xyz"):
                        cols[f"com_{axis}_m"] = bio.com.position_m[:, a]
                        cols[f"com_v{axis}_m_s"] = bio.com.velocity_m_s[:, a]
                written = [ex.write_joint_table_csv(target, times, cols)]
            else:
                doc = {
                    "format": "kinemesh-take-export",
                    "take": name,
                    "rate_hz": rate,
                    "time_s": times,
                    "joint_names": list(model.joint_names),
                    "joint_centres_m": result.joints,
                    "joint_velocities_m_s": vel,
                    "angles_deg": {n: deg[:, i] for i, n in enumerate(names)},
                    "betas": result.betas,
                    "summary": result.summary,
                    "conventions": "world z-up metres; angles per docs/joint_angles.md; "
                    "segments, CoM and jump per docs/biomechanics.md",
                }
                if bio is not None:
                    doc["segments"] = bio.bsip.as_dict()
                    doc["centre_of_mass"] = {
                        "position_m": bio.com.position_m,
                        "velocity_m_s": bio.com.velocity_m_s,
                        "feet_lowest_m": bio.com.feet_lowest_m,
                    }
                    doc["jump"] = bio.jump.as_dict() if bio.jump is not None else None
                written = [ex.write_take_json(target, doc)]
        else:  # report
            names, deg = _angle_table(model, result)
            written = _report(target, name, result, names, deg, _biomechanics(model, result, times, mass_kg))
    except OSError as exc:
        raise ExportError(f"cannot write {target}: {exc}") from None
    except OpenSimError as exc:  # OpenSim missing or its IK failed
        raise ExportError(str(exc)) from None
    return ExportOutcome(name, fmt, tuple(written), result.n_frames, rate)


def export_take(
    session_dir: str | Path,
    take: str,
    fmt: str,
    out: str | Path | None = None,
    *,
    model_for: Callable[[TakeResult], BodyModel],
    mass_kg: float | None = None,
) -> ExportOutcome:
    """Read the processed ``take`` of a session and write it as ``fmt`` to ``out`` (default
    :func:`default_target`), drawn with ``model_for(result)`` (the model it was fitted with). :class:`ExportError`
    with what to do when it cannot."""
    result = read_for_export(session_dir, take, fmt)
    target = Path(out) if out is not None else default_target(session_dir, take, fmt)
    return export_result(result, model_for(result), fmt, target, take=take, mass_kg=mass_kg)
