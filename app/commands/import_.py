"""``kinemesh import SOURCE --out SESSION [--json]``: a real rig's recording as an ordinary session folder.

SOURCE is the generic multi-camera folder (``rig.yaml`` + per camera ``intrinsics.json`` and ``depth/<t_ns>.png``),
a RealSense ``.bag``/``.db3`` or an Azure Kinect / Orbbec ``.mkv`` (``docs/import.md``). The reading is
:func:`kinemesh_core.importing.import_source`; this module parses the arguments and prints. Bad input is one line
on stderr naming the file and field, exit status 2, and no SESSION folder.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

from app.errors import CommandError


def register(sub: Any) -> None:
    p = sub.add_parser("import", help="import a real rig's recording (folder, RealSense .bag, K4A .mkv) as a session")
    p.add_argument("source", metavar="SOURCE", type=Path, help="folder with rig.yaml, or a .bag/.db3/.mkv file")
    p.add_argument("--out", required=True, type=Path, metavar="SESSION", help="the new session folder (must not exist)")
    p.add_argument("--workers", type=int, default=min(4, os.cpu_count() or 1),
                   help="threads decoding PNGs (default: up to 4)")  # fmt: skip
    p.add_argument("--json", action="store_true", help="print one JSON summary on stdout")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from kinemesh_core.importing import ImportFailure, import_source

    if args.workers < 1:
        raise CommandError(f"--workers must be at least 1, got {args.workers}")
    from tqdm import tqdm

    bars: list[tqdm[None]] = []  # opened on the first written capture: a refused source prints no bar

    def progress(n_done: int) -> None:
        if not bars:
            bars.append(tqdm(desc="importing", unit="frame", file=sys.stderr, mininterval=1.0))
        bars[0].update(n_done - bars[0].n)

    try:
        res = import_source(args.source, args.out, workers=args.workers, progress=progress)
    except ImportFailure as exc:
        raise CommandError(str(exc)) from None
    finally:
        for bar in bars:
            bar.close()
    if args.json:
        print(json.dumps(res.to_dict()))
    else:
        caps = ", ".join(f"{c.name} ({c.kind}, {sum(c.depth_frames.values())} frames)" for c in res.captures)
        cal = "calibration.json from rig.yaml" if res.calibration_written else "no poses: run `kinemesh calibrate`"
        print(f"wrote {res.session_dir}: {len(res.sensors)} cameras, {caps}; {cal} "
              f"({res.depth_frames} depth frames in {res.elapsed_s:.1f} s, {res.frames_per_s:.0f}/s)")  # fmt: skip
    print(f"next: kinemesh inspect {res.session_dir}", file=sys.stderr)
    return 0
