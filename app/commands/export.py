"""``kinemesh export SESSION --take NAME --format F [--out PATH]``: one processed take, every format.

Formats (details and axes/units per format in ``docs/exports.md``):

* ``c3d`` — virtual MHAD/Plug-in-Gait-like markers on the fitted surface + joint centres (``J_<joint>``), mm;
* ``trc`` / ``mot`` — OpenSim marker trajectories (mm, y-up) and joint angles (degrees);
* ``osim`` — a folder for OpenSim: the subject's model (segment masses and inertia from the mesh), the TRC, an IK
  setup and the IK result computed by OpenSim (needs the ``opensim`` extra);
* ``bvh`` — the 24-joint skeleton with the athlete's rest offsets and the resampled rotations;
* ``glb`` — the athlete's mesh skinned to the skeleton, animated, deformations baked;
* ``ply`` / ``obj`` — one deformed mesh per output frame (a folder);
* ``csv`` — joint angles, joint centres, their velocities and the centre of mass per output frame; ``json`` — the
  same and more (segment inertial parameters, the jump);
* ``report`` — a PNG + PDF summary (angle curves, centre of mass and jump, fit quality over time).

The export itself is :func:`kinemesh_core.export.export_take`; this module parses the arguments and prints.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from app.athlete import MASS_FORMATS, AthleteFileError, resolve_mass
from app.body_model import model_for_result
from app.errors import CommandError
from kinemesh_core.export import FORMATS, ExportError
from kinemesh_core.export import export_take as export_session_take


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "export", help="export a processed take (C3D, TRC/MOT, OpenSim model + IK, BVH, glTF, meshes, CSV/JSON, report)"
    )
    p.add_argument("session", type=Path, help="session folder")
    p.add_argument("--take", required=True, help="take name, e.g. take-001")
    p.add_argument("--format", required=True, choices=FORMATS, dest="fmt")
    p.add_argument(
        "--out", type=Path, default=None, help="output file (folder for ply/obj/osim); default SESSION/exports/TAKE/"
    )
    p.add_argument(
        "--mass-kg",
        type=float,
        default=None,
        help="the athlete's body mass for the segment masses (osim, csv, json, report); default: the session's "
        "athlete.json (the studio's athlete profile), else mesh volume x density",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object describing what was written")
    p.set_defaults(func=run)


def export_take(
    session_dir: Path, take: str, fmt: str, out: Path | None, mass_kg: float | None = None
) -> dict[str, Any]:
    """Write one format of a processed take; returns what was written (paths, frames, rate; for the formats
    with segment masses, the body mass used and ``mass_source``: ``--mass-kg``, ``athlete profile`` — the
    session's ``athlete.json``, written by the studio — or ``mesh volume × densities``)."""
    if mass_kg is not None and not (math.isfinite(mass_kg) and mass_kg > 0):
        raise CommandError(f"--mass-kg must be a positive number of kilograms, got {mass_kg}")
    try:
        mass, source = resolve_mass(session_dir, mass_kg) if fmt in MASS_FORMATS else (None, "")
        outcome = export_session_take(
            session_dir, take, fmt, out, model_for=lambda r: model_for_result(r, session_dir), mass_kg=mass
        )
    except (ExportError, AthleteFileError) as exc:
        raise CommandError(str(exc)) from None
    except ValueError as exc:  # a result the format cannot be made from (e.g. no skin to put a marker on)
        raise CommandError(f"cannot export {take} as {fmt}: {exc}") from None
    info = outcome.as_dict()
    if fmt in MASS_FORMATS:
        info |= {"mass_kg": mass, "mass_source": source}
    return info


def run(args: argparse.Namespace) -> int:
    info = export_take(args.session, args.take, args.fmt, args.out, args.mass_kg)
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
