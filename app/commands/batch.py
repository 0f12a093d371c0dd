"""``kinemesh batch SESSION... [--take T] [--scheduler ADDRESS] [--export FORMATS]``: many takes on Dask."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from app.errors import CommandError
from kinemesh_core.export import FORMATS

#: Every format ``kinemesh export`` writes (``osim`` needs the opensim extra: without it that export fails alone).
EXPORTS = FORMATS


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("batch", help="process many sessions' takes on a Dask cluster (local by default)")
    p.add_argument("sessions", nargs="+", type=Path, help="session folders")
    p.add_argument("--take", action="append", default=[], help="only these takes (repeatable)")
    p.add_argument("--scheduler", default=None, help="Dask scheduler address (default: a local cluster)")
    p.add_argument("--workers", type=int, default=2, help="local cluster worker processes (default 2)")
    p.add_argument("--export", default="", help="comma-separated export formats for every processed take")
    p.add_argument("--rate", type=float, default=None, help="output rate passed to `kinemesh process`")
    p.add_argument("--force", action="store_true", help="reprocess takes even when they are up to date")
    p.add_argument("--json", action="store_true", help="print one JSON report on stdout")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import logging

    from tqdm import tqdm

    from app.batch import TaskOutcome, run_batch

    # Dask logs every worker start and stop at INFO; the progress bar and the final table say what matters.
    for name in ("distributed", "distributed.scheduler", "distributed.nanny", "distributed.worker", "distributed.core"):
        logging.getLogger(name).setLevel(logging.DEBUG if args.verbose else logging.WARNING)

    fmts = [f.strip() for f in args.export.split(",") if f.strip()]
    bad = sorted(set(fmts) - set(EXPORTS))
    if bad:
        raise CommandError(f"unknown export format(s) {', '.join(bad)}; choose from {', '.join(EXPORTS)}")
    if args.workers < 1:
        raise CommandError("--workers must be at least 1")
    settings = {"rate": args.rate} if args.rate else {}
    bar = tqdm(desc="batch", unit="task", file=sys.stderr)

    def progress(o: TaskOutcome) -> None:
        bar.update(1)
        if not o.ok:
            bar.write(f"{Path(o.session).name}/{o.take} {o.step}: FAILED — {o.reason}", file=sys.stderr)

    try:
        report = run_batch(
            args.sessions,
            takes=args.take,
            exports=fmts,
            scheduler=args.scheduler,
            workers=args.workers,
            force=args.force,
            settings=settings,
            progress=progress,
        )
    except OSError as exc:
        raise CommandError(f"cannot reach the Dask scheduler {args.scheduler}: {exc}") from None
    finally:
        bar.close()
    d = report.to_dict()
    if args.json:
        print(json.dumps(d, default=str))
    else:
        print(f"{'session/take':40s} {'step':12s} {'result':9s} {'seconds':>8s}  reason", file=sys.stderr)
        for o in report.outcomes:
            res = "skipped" if o.skipped else ("ok" if o.ok else "FAILED")
            name = f"{Path(o.session).name}/{o.take}"
            print(f"{name:40s} {o.step:12s} {res:9s} {o.seconds:8.1f}  {o.reason}", file=sys.stderr)
        print(
            f"{d['succeeded']} of {d['takes']} takes succeeded ({d['skipped']} up to date, {d['failed']} failed) "
            f"in {d['seconds']:.1f} s on {d['workers']} workers",
            file=sys.stderr,
        )
    return 0 if report.ok else 1
