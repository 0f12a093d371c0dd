"""``kinemesh process SESSION --take NAME``: initialize the body on the init capture, track the take, resample,
write ``SESSION/results/<take>/`` (format: ``docs/tracking.md``). The pipeline is
:func:`kinemesh_core.processing.process_session`; this module parses the arguments and prints."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Any

from app.body_model import command_body_model
from app.errors import CommandError
from kinemesh_core.processing import SMOOTH_HZ, ProcessingError, ProcessOptions, TakeProgress
from kinemesh_core.recording import RecordingError

log = logging.getLogger(__name__)


def register(sub: Any) -> None:
    p = sub.add_parser("process", help="fit the body model to a take: init, track, deform, resample")
    p.add_argument("session", type=Path, help="session folder")
    p.add_argument("--take", required=True, help="take (capture) name")
    p.add_argument("--init", default=None, help="init capture name (default: the session's first init capture)")
    p.add_argument("--model", default="auto",
                   help="body model: auto (the one the session records, else KINEMESH_BODY_MODEL, else the default), "
                   "default, synthetic or a model file")  # fmt: skip
    p.add_argument("--calibration", type=Path, default=None, help="calibration JSON (default SESSION/calibration.json)")
    p.add_argument("--rate", type=float, default=60.0, help="output rate in Hz (60 default, up to 120)")
    p.add_argument("--smooth-hz", type=float, default=SMOOTH_HZ,
                   help=f"zero-phase low-pass of the output motion, Hz ({SMOOTH_HZ:g} default; 0: none)")  # fmt: skip
    p.add_argument("--max-frames", type=int, default=None, help="stop after this many depth frames (debugging)")
    p.add_argument("--drop-sensor", default=None, help="(testing) ignore this sensor's frames after --drop-after-s")
    p.add_argument("--drop-after-s", type=float, default=0.0, help="(testing) seconds into the take of the dropout")
    p.add_argument("--threads", type=int, default=2,
                   help="the most threads the take uses (2 default: the init's hypotheses, the frame prefetch; "
                   "the same result with any count; 1 where other takes share the cores)")  # fmt: skip
    p.add_argument("--json", action="store_true", help="print one JSON summary on stdout")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from kinemesh_core.processing import process_session

    if not 0 < args.rate <= 120:
        raise CommandError(f"--rate must be in (0, 120] Hz, got {args.rate}")
    if args.smooth_hz != 0 and not 0 < args.smooth_hz < args.rate / 2:
        raise CommandError(f"--smooth-hz must be 0 (off) or in (0, {args.rate / 2:g}) Hz at --rate {args.rate:g}")
    drop = (args.drop_sensor, args.drop_after_s) if args.drop_sensor else None
    try:
        options = ProcessOptions(rate_hz=args.rate, smooth_hz=args.smooth_hz, max_frames=args.max_frames,
                                 drop_sensor=drop, threads=args.threads)  # fmt: skip
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    model, model_name = command_body_model(args.model, args.session)
    bars: list[tqdm[None]] = []  # opened on the first tracked frame: a refused session prints no bar

    def progress(p: TakeProgress) -> None:
        if p.stage != "tracking":
            return
        if not bars:
            bars.append(tqdm(total=p.frames_expected, desc=f"tracking {args.take}", unit="frame", file=sys.stderr,
                             mininterval=1.0))  # fmt: skip
        bars[0].update(p.frames_done - bars[0].n)

    try:
        outcome = process_session(args.session, args.take, model, init_capture=args.init,
                                  calibration=args.calibration, options=options, progress=progress)  # fmt: skip
    except (ProcessingError, RecordingError) as exc:  # one line, exit 2 (and one JSON object with --json)
        if args.json:
            print(json.dumps({"error": str(exc), "take": args.take, "session": str(args.session)}))
        raise CommandError(str(exc)) from None
    finally:
        for bar in bars:
            bar.close()
    summary = {**outcome.summary(), "body_model": model_name}
    if args.json:
        print(json.dumps(summary, default=float))
    else:
        s = outcome.result.summary
        for sid, why in outcome.skipped_sensors.items():
            print(f"warning: sensor {sid} left out: {why}", file=sys.stderr)
        print(f"wrote {outcome.result_dir}: {s['frames_fitted']} frames fitted ({s['fits_per_second']:.1f}/s), "
              f"{s['output_frames']} output frames at {args.rate:g} Hz, {s['frames_lost']} lost")  # fmt: skip
    return 0
