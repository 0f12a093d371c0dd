"""``kinemesh export SESSION --take NAME --format F [--out PATH]``: one processed take, every format.

Formats (details and axes/units per format in ``docs/exports.md``):

* ``c3d`` — virtual MHAD/Plug-in-Gait-like markers on the fitted surface + joint centres (``J_<joint>``), mm;
* ``trc`` / ``mot`` — OpenSim marker trajectories (mm, y-up) and joint angles (degrees);
* ``bvh`` — the 24-joint skeleton with the athlete's rest offsets and the resampled rotations;
* ``glb`` — the athlete's mesh skinned to the skeleton, animated, deformations baked;
* ``ply`` / ``obj`` — one deformed mesh per output frame (a folder);
* ``csv`` — joint angles, joint centres and their velocities per output frame; ``json`` — the same and more;
* ``report`` — a PNG + PDF summary (angle curves, fit quality over time).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from app.body_model import model_for_result as _model_for
from app.errors import CommandError

FORMATS = ("c3d", "trc", "mot", "bvh", "glb", "ply", "obj", "csv", "json", "report")
_EXT = {"report": "png"}


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("export", help="export a processed take (C3D, TRC/MOT, BVH, glTF, meshes, CSV/JSON, report)")
    p.add_argument("session", type=Path, help="session folder")
    p.add_argument("--take", required=True, help="take name, e.g. take-001")
    p.add_argument("--format", required=True, choices=FORMATS, dest="fmt")
    p.add_argument(
        "--out", type=Path, default=None, help="output file (folder for ply/obj); default SESSION/exports/TAKE/"
    )
    p.add_argument("--json", action="store_true", help="print one JSON object describing what was written")
    p.set_defaults(func=run)


def _surface(model: Any, result: Any) -> tuple[np.ndarray, np.ndarray]:
    """Deformed vertices (T, V, 3) and their normals, per output frame."""
    from kinemesh_core.body_model import forward_batch, vertex_normals

    verts, _ = forward_batch(model, result.betas, result.poses, result.transl)
    normals = vertex_normals(verts, model.faces)
    offsets = np.asarray(result.offsets, dtype=np.float64)
    if offsets.shape == (model.n_vertices,):
        verts = verts + offsets[None, :, None] * normals
        normals = vertex_normals(verts, model.faces)
    return verts, normals


def _markers(model: Any, result: Any, verts: np.ndarray, normals: np.ndarray) -> tuple[list[str], np.ndarray]:
    from kinemesh_core.simulation.markers import markers_from_surface, mhad_marker_set

    mset = mhad_marker_set(model, result.betas)
    pos = np.stack([markers_from_surface(model.faces, verts[t], normals[t], mset) for t in range(verts.shape[0])])
    labels = [*mset.names, *(f"J_{n}" for n in model.joint_names)]
    return labels, np.concatenate([pos, result.joints], axis=1)


def _angle_table(model: Any, result: Any) -> tuple[tuple[str, ...], np.ndarray]:
    from kinemesh_core.angles import joint_angles

    a = joint_angles(model, result.betas, result.poses)
    return a.names, a.values_deg


def _report(path: Path, take: str, result: Any, names: tuple[str, ...], deg: np.ndarray) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = (result.t_master_ns - result.t_master_ns[0]) / 1e9
    fig, axes = plt.subplots(3, 1, figsize=(10, 10), constrained_layout=True)
    for key in ("knee_l", "knee_r", "hip_l", "hip_r"):
        axes[0].plot(t, deg[:, names.index(f"{key}_flexion")], label=key.replace("_", " "))
    axes[0].set(title=f"{take}: lower-limb flexion", ylabel="degrees")
    axes[0].legend(loc="upper right")
    for key in ("elbow_l", "elbow_r", "shoulder_l", "shoulder_r"):
        axes[1].plot(t, deg[:, names.index(f"{key}_flexion")], label=key.replace("_", " "))
    axes[1].set(title="upper-limb flexion", ylabel="degrees")
    axes[1].legend(loc="upper right")
    ft = (result.fit_t_master_ns - result.t_master_ns[0]) / 1e9
    axes[2].plot(ft, result.fit_rms_mm, ".", ms=2, label="fit residual (RMS, mm)")
    axes[2].plot(ft, 100 * np.asarray(result.fit_inlier_fraction), ".", ms=2, label="matched vertices (%)")
    axes[2].set(title="fit quality per depth frame", xlabel="time (s)")
    axes[2].legend(loc="upper right")
    png = path.with_suffix(".png")
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=90)
    fig.savefig(png.with_suffix(".pdf"))
    plt.close(fig)
    return [png, png.with_suffix(".pdf")]


def export_take(session_dir: Path, take: str, fmt: str, out: Path | None) -> dict[str, Any]:
    """Write one format; returns what was written (paths, frames, rate)."""
    from kinemesh_core import export as ex
    from kinemesh_core.results import read_result

    if fmt not in FORMATS:
        raise CommandError(f"unknown format {fmt!r}; choose one of {', '.join(FORMATS)}")
    if not (session_dir / "session.json").is_file():
        raise CommandError(f"{session_dir} is not a session folder (no session.json)")
    try:
        result = read_result(session_dir, take)
    except (FileNotFoundError, ValueError) as exc:
        raise CommandError(str(exc)) from None
    model = _model_for(result, session_dir)
    target = out or session_dir / "exports" / take / (take if fmt in ("ply", "obj") else f"{take}.{_EXT.get(fmt, fmt)}")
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
        elif fmt == "bvh":
            written = [ex.write_bvh(target, model, result.betas, result.poses, result.transl, rate)]
        elif fmt == "glb":
            written = [
                ex.write_glb(target, model, result.betas, result.poses, result.transl, times, offsets=result.offsets)
            ]
        elif fmt in ("ply", "obj"):
            verts, _ = _surface(model, result)
            written = ex.write_mesh_sequence(target, verts, model.faces, fmt=fmt, stem=take)
        elif fmt in ("csv", "json"):
            names, deg = _angle_table(model, result)
            vel = np.gradient(result.joints, times, axis=0) if len(times) > 1 else np.zeros_like(result.joints)
            if fmt == "csv":
                cols: dict[str, Any] = {f"{n}_deg": deg[:, i] for i, n in enumerate(names)}
                for j, jn in enumerate(model.joint_names):
                    for a, axis in enumerate("xyz"):
                        cols[f"{jn}_{axis}_m"] = result.joints[:, j, a]
                        cols[f"{jn}_v{axis}_m_s"] = vel[:, j, a]
                written = [ex.write_joint_table_csv(target, times, cols)]
            else:
                doc = {
                    "format": "kinemesh-take-export",
                    "take": take,
                    "rate_hz": rate,
                    "time_s": times,
                    "joint_names": list(model.joint_names),
                    "joint_centres_m": result.joints,
                    "joint_velocities_m_s": vel,
                    "angles_deg": {n: deg[:, i] for i, n in enumerate(names)},
                    "betas": result.betas,
                    "summary": result.summary,
                    "conventions": "world z-up metres; angles per docs/joint_angles.md",
                }
                written = [ex.write_take_json(target, doc)]
        else:  # report
            names, deg = _angle_table(model, result)
            written = _report(target, take, result, names, deg)
    except OSError as exc:
        raise CommandError(f"cannot write {target}: {exc}") from None
    return {
        "take": take,
        "format": fmt,
        "files": [str(p) for p in written],
        "frames": result.n_frames,
        "rate_hz": rate,
    }


def run(args: argparse.Namespace) -> int:
    info = export_take(args.session, args.take, args.fmt, args.out)
    if args.json:
        print(json.dumps(info))
    else:
        n = len(info["files"])
        where = info["files"][0] if n == 1 else f"{n} files in {Path(info['files'][0]).parent}"
        print(
            f"exported {args.take} ({info['frames']} frames at {info['rate_hz']:g} Hz) as {args.fmt}: {where}",
            file=sys.stderr,
        )
    return 0
