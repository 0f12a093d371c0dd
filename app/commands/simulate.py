"""``kinemesh simulate SCENARIO --out SESSION``: a complete simulated session (see ``docs/simulation.md``)."""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from app.errors import CommandError
from kinemesh_core.resources import bundled_scenarios


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "simulate",
        help="render a simulated session (calibration, init, takes) from a scenario file, with ground truth",
        description=(
            "Render a complete simulated session from a scenario (a YAML file or a bundled name: "
            f"{', '.join(bundled_scenarios())}): session.json, one MCAP recording per sensor and capture "
            "(same format as real daemons), and truth/ for evaluation."
        ),
    )
    p.add_argument("scenario", nargs="?", metavar="SCENARIO", help="scenario YAML file or bundled name")
    p.add_argument("--scenario", dest="scenario_opt", metavar="SCENARIO", help="the same as the SCENARIO argument")
    p.add_argument("--out", required=True, metavar="SESSION", help="session folder to write (new or empty)")
    p.add_argument("--workers", type=int, default=2, metavar="N", help="render worker processes (default 2)")
    p.add_argument("--force", action="store_true", help="replace a non-empty session folder")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from kinemesh_core.simulation.scenario import ScenarioError, load_scenario
    from kinemesh_core.simulation.session import plan_captures, simulate_session

    if (args.scenario is None) == (args.scenario_opt is None):
        raise CommandError(
            "give one scenario, as SCENARIO or --scenario: a YAML file or a bundled name "
            f"({', '.join(bundled_scenarios())})"
        )
    name = args.scenario if args.scenario is not None else args.scenario_opt
    try:
        scenario = load_scenario(name)
    except ScenarioError as exc:
        raise CommandError(f"{name}: {exc}") from None
    if args.workers < 0:
        raise CommandError(f"--workers must be >= 0, got {args.workers}")
    out = Path(args.out)
    if out.exists():
        if not out.is_dir():
            raise CommandError(f"{out} exists and is not a folder; choose another --out")
        if any(out.iterdir()):
            if not args.force:
                raise CommandError(f"{out} is not empty; choose a new folder or pass --force to replace it")
            if not (out / "session.json").is_file():
                raise CommandError(
                    f"{out} is not empty and is not a session folder (no session.json); refusing to delete it"
                )
            shutil.rmtree(out)

    from tqdm import tqdm

    plans = plan_captures(scenario)
    bars: dict[str, tqdm] = {}

    def progress(capture: str, done: int, total: int) -> None:
        bar = bars.get(capture)
        if bar is None:
            for b in bars.values():
                b.close()
            bar = bars[capture] = tqdm(total=total, desc=capture, unit="frame", file=sys.stderr, leave=True)
        bar.update(done - bar.n)

    try:
        summary = simulate_session(scenario, out, progress=progress, workers=args.workers)
    except (ValueError, OSError) as exc:
        raise CommandError(f"simulation failed: {exc}") from None
    finally:
        for b in bars.values():
            b.close()
    if args.json:
        print(json.dumps(summary.to_dict()))
    else:
        print(
            f"wrote {out}: {len(summary.sensors)} sensors, {len(plans)} captures, {summary.frames_rendered} frames "
            f"in {summary.wall_s:.1f} s ({summary.frames_per_second:.1f} frames/s)",
            file=sys.stderr,
        )
        for c in summary.coverage:
            print(
                f"  {c.sensor_id}: {c.markers_in_view}/{c.markers_total} floor markers in view, "
                f"{100 * c.body_points_in_view:.0f} % of the standing body",
                file=sys.stderr,
            )
    return 0
