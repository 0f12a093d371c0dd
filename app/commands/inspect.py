"""``kinemesh inspect SESSION [--json] [--fast]``: sensors, captures, frame counts, rates, clocks and damage of a
session. Every chunk of every recording is read (CRCs, decompression) unless ``--fast`` trusts the summaries of
complete files, which the output then says."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from app.errors import CommandError


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "inspect",
        help="describe a session folder (or one .mcap recording): sensors, captures, frames, rates, clocks, damage",
    )
    p.add_argument("session", metavar="SESSION", help="session folder (with session.json) or one .mcap file")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument(
        "--fast",
        action="store_true",
        help="trust the summary of complete recordings instead of reading every chunk (no CRC check; instant)",
    )
    p.add_argument("--verify", action="store_true", help=argparse.SUPPRESS)  # the default now; kept for scripts
    p.add_argument("--strict", action="store_true", help="exit with status 1 when problems are found")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from kinemesh_core.recording import RecordingError, check_recording, open_session

    path = Path(args.session)
    if path.is_file():
        rec = check_recording(path, verify=not args.fast)
        if rec.error is not None:
            raise CommandError(rec.error)
        d = {**rec.to_dict(), "check": _check_mode(args.fast)}
        if args.json:
            print(json.dumps(d))
        else:
            _print_recording(d)
            print(_check_line(args.fast))
        return 1 if args.strict and not rec.ok else 0
    try:
        session = open_session(path)
    except RecordingError as exc:
        raise CommandError(f"{exc}; pass a session folder written by `kinemesh simulate` or a studio") from None
    report = session.report(verify=not args.fast)
    d = {**report.to_dict(), "check": _check_mode(args.fast)}
    if args.json:
        print(json.dumps(d))
    else:
        _print_session(d)
        print(_check_line(args.fast))
    return 1 if args.strict and not report.ok else 0


def _check_mode(fast: bool) -> str:
    return "fast: summaries trusted, chunk CRCs not read" if fast else "verified: every chunk read and its CRC checked"


def _check_line(fast: bool) -> str:
    if fast:
        return (
            "fast check: the recordings' summaries were trusted, their chunks not read (run without --fast to verify)"
        )
    return "verified: every chunk of every recording read and its CRC checked"


def _fmt_offset(clock: dict[str, Any] | None) -> tuple[str, str, str]:
    if clock is None:
        return "-", "-", "-"
    return (
        f"{clock['offset_ns'] / 1e9:+.6f} s",
        f"{clock['drift_ppm']:+.1f} ppm",
        f"{clock['jitter_ns'] / 1e6:.3f} ms",
    )


def _table(rows: list[list[str]], out: Any) -> None:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for r in rows:
        print("  " + "  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip(), file=out)


def _print_session(d: dict[str, Any], out: Any = None) -> None:
    out = out or sys.stdout
    print(f"session {d['session_id']}  ({d['path']})", file=out)
    print(f"created {d['created_utc']} by {d['software']}, format version {d['format_version']}", file=out)
    grid = d["marker_grid"]
    if grid:
        print(
            f"marker grid: {grid['cols']}x{grid['rows']} markers, {grid['spacing_m']} m apart, "
            f"axis markers {grid['axis_x_count']} (x) / {grid['axis_y_count']} (y)",
            file=out,
        )
    print(f"\nsensors ({len(d['sensors'])}):", file=out)
    rows = [["id", "model", "serial", "depth", "colour", "nominal"]]
    for s in d["sensors"]:
        rows.append(
            [
                s["sensor_id"],
                s["model"],
                s["serial"] or "-",
                s["depth"],
                s["color"] or "-",
                f"{s['nominal_rate_hz']:g} Hz",
            ]
        )
    _table(rows, out)
    print(f"\ncaptures ({len(d['captures'])}):", file=out)
    rows = [["capture", "kind", "sensor", "frames", "dropped", "duration", "rate", "offset", "drift", "jitter", "file"]]
    for c in d["captures"]:
        for e in c["sensors"]:
            off, drift, jit = _fmt_offset(e["clock"])
            if not e["present"]:
                status = "missing"
                rows.append([c["name"], c["kind"], e["sensor_id"], "-", "-", "-", "-", off, drift, jit, status])
                continue
            if e["error"]:
                status = "unreadable"
            elif e["truncated"]:
                status = "truncated"
            elif e["problems"]:
                status = "damaged"
            else:
                status = "ok"
            rows.append(
                [
                    c["name"],
                    c["kind"],
                    e["sensor_id"],
                    str(e["frames"]),
                    str(e["dropped_frames"]),
                    f"{e['duration_s']:.2f} s",
                    f"{e['rate_hz']:.2f} Hz",
                    off,
                    drift,
                    jit,
                    f"{status}, {e['size_bytes'] / 1e6:.1f} MB",
                ]
            )
    _table(rows, out)
    if d["problems"]:
        print(f"\nproblems ({len(d['problems'])}):", file=out)
        for p in d["problems"]:
            print(f"  - {p}", file=out)
    else:
        print("\nno problems found", file=out)


def _print_recording(d: dict[str, Any], out: Any = None) -> None:
    out = out or sys.stdout
    print(f"recording {d['path']}  ({d['size_bytes'] / 1e6:.1f} MB, {d['compression']})", file=out)
    print(f"sensor {d['sensor_id']}, capture {d['capture']}, written by {d['software']}", file=out)
    print(
        f"{d['n_frames']} frames (index {d['first_frame_index']}..{d['last_frame_index']}), "
        f"{d['dropped_frames']} dropped, {d['duration_s']:.2f} s, {d['rate_hz']:.2f} Hz, "
        f"{d['n_clock_exchanges']} clock exchanges",
        file=out,
    )
    print("complete" if d["complete"] else "INCOMPLETE (no footer)", file=out)
    for p in d["problems"]:
        print(f"  - {p}", file=out)
