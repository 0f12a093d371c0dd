"""``kinemesh calibrate SESSION [--json] [--check CAPTURE] [--grid FILE] [--from FILE]``: floor-marker calibration.

``--from FILE`` takes the camera poses from a file instead (a ``rig.yaml``-style ``cameras:`` block with
``T_world_camera``, or OpenCV ``rvec``/``tvec`` per camera; ``docs/calibration.md``): no marker grid needed.

Writes ``SESSION/calibration.json`` and prints a report table (verdict per camera, errors in mm, advice).
A calibration that failed never replaces a working one: it goes to ``calibration.failed.json`` instead.
With ``--check CAPTURE`` it compares a new capture with the stored calibration and reports moved cameras.
Exit status: 0 good or poor (check: all cameras in place), 1 failed (check: a camera moved or could not be
checked), 2 a usage error.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from pathlib import Path
from typing import Any

from app.errors import CommandError

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("calibrate", help="calibrate the cameras from the floor markers; report errors in mm")
    p.add_argument("session", metavar="SESSION", type=Path, help="session folder (with session.json)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--capture", metavar="NAME", help="calibration capture to use (default: the session's last)")
    p.add_argument("--check", metavar="CAPTURE", help="check a new capture against the stored calibration")
    p.add_argument(
        "--grid", metavar="FILE", help="grid layout YAML or bundled name (default: the session's, else default)"
    )
    p.add_argument("--from", dest="from_file", metavar="FILE", type=Path,
                   help="take the poses from FILE (cameras: {CAM: {T_world_camera: 4x4}} or {CAM: {rvec, tvec}})")  # fmt: skip
    p.add_argument("--frames", type=int, default=8, metavar="N", help="frames per camera to use (default 8)")
    p.add_argument("--max-rotation-deg", type=float, default=0.2, help="check: rotation that counts as moved")
    p.add_argument("--max-translation-mm", type=float, default=4.0, help="check: translation that counts as moved")
    p.set_defaults(func=run)


def _clean(x: Any) -> Any:
    """JSON has no NaN: write null."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_clean(v) for v in x]
    return x


def run(args: argparse.Namespace) -> int:
    from kinemesh_core.calibration import CheckOptions, format_report
    from kinemesh_core.calibration.grids import load_grid
    from kinemesh_core.calibration.session import (
        CALIBRATION_FILE,
        calibrate_session,
        calibrate_session_from,
        check_session,
    )

    session: Path = args.session
    if not (session / "session.json").is_file():
        raise CommandError(
            f"{session} is not a session folder (no session.json); pass one written by a studio or `kinemesh simulate`"
        )
    if args.frames < 1:
        raise CommandError(f"--frames must be at least 1, got {args.frames}")
    if args.from_file is not None and (args.check or args.capture or args.grid):
        raise CommandError(
            "--from takes the poses from a file: it cannot be combined with --check, --capture or --grid"
        )
    try:
        if args.from_file is not None:
            done = calibrate_session_from(session, args.from_file)
        elif args.check:
            opts = CheckOptions(max_rotation_deg=args.max_rotation_deg, max_translation_mm=args.max_translation_mm)
            res, name = check_session(session, args.check, frames=args.frames, options=opts)
        else:
            log.info("calibrating from capture %r", args.capture or "(the last calibration capture)")
            done = calibrate_session(session, args.capture, grid=load_grid(args.grid) if args.grid else None,
                                     frames=args.frames)  # fmt: skip
    except ValueError as exc:
        raise CommandError(str(exc)) from None

    if args.check:
        d = res.to_dict()
        d["capture"] = name
        if args.json:
            print(json.dumps(_clean(d)))
        else:
            print(f"Check of capture {name!r} against {session / CALIBRATION_FILE}: {res.status.upper()}")
            for c in res.cameras:
                rot = "-" if not math.isfinite(c.rotation_change_deg) else f"{c.rotation_change_deg:.3f} deg"
                tr = "-" if not math.isfinite(c.translation_change_mm) else f"{c.translation_change_mm:.1f} mm"
                print(
                    f"  {c.sensor_id:<12} {c.status:<14} rotation {rot:>10}  translation {tr:>9}  markers {c.n_markers}"
                )
            for a in res.advice:
                print(f"  - {a}")
        return 0 if res.status == "ok" else 1

    result = done.result
    if done.kept_previous:
        log.warning("calibration failed; kept the previous %s and wrote %s", CALIBRATION_FILE, done.written_to.name)
    if args.json:
        d = result.to_dict()
        d["written_to"] = str(done.written_to)
        d["capture"] = done.capture
        print(json.dumps(_clean(d)))
    else:
        print(format_report(result))
        print(f"\nwritten to {done.written_to}", file=sys.stderr)
    return 1 if result.verdict == "failed" else 0
