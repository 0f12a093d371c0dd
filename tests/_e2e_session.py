"""One simulated session shared by the end-to-end tests (simulated and calibrated once per test run).

The default studio (4 Kinect v2 with their noise and clocks, a clothed athlete), a 1.2 s init and one 4.4 s take:
a deep squat with the arms coming forward, then a counter-movement jump (knees and hips 5-105 degrees). It is
made the way a user makes one, with the real command line in a subprocess: ``kinemesh simulate`` then
``kinemesh calibrate --json``. Tests read it and may add results (``kinemesh process``); none may change what
the fixture wrote.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml

from kinemesh_core.resources import scenario_path

TAKE = "take-001"
TAKE_S = 4.4


@dataclass(frozen=True)
class E2ESession:
    """The shared session: its folder, what ``kinemesh simulate --json`` and ``kinemesh calibrate --json`` said."""

    path: Path
    simulated: dict[str, object]
    calibrated: dict[str, object]
    take: str = TAKE
    take_s: float = TAKE_S


def kinemesh(*args: str) -> subprocess.CompletedProcess[str]:
    """The real command line in a subprocess."""
    return subprocess.run([sys.executable, "-m", "app.cli", *args], capture_output=True, text=True, check=False)


def scenario() -> dict[str, object]:
    d = yaml.safe_load(scenario_path("default").read_text(encoding="utf-8"))
    d["captures"]["init"]["duration_s"] = 1.2
    d["captures"]["takes"] = [
        {
            "name": TAKE,
            "duration_s": TAKE_S,
            "motions": [
                {"name": "squat", "duration_s": 1.8, "params": {"repetitions": 1, "depth": 0.8}},
                {"name": "countermovement_jump", "duration_s": 2.6},
            ],
        }
    ]
    return d


@pytest.fixture(scope="session")
def e2e_session(tmp_path_factory: pytest.TempPathFactory) -> Iterator[E2ESession]:
    root = tmp_path_factory.mktemp("e2e")
    path = root / "scenario.yaml"
    path.write_text(yaml.safe_dump(scenario()), encoding="utf-8")
    out = root / "session"
    sim = kinemesh("simulate", str(path), "--out", str(out), "--json")
    assert sim.returncode == 0, sim.stderr[-3000:]
    cal = kinemesh("calibrate", str(out), "--json")
    assert cal.returncode == 0, cal.stderr[-3000:]
    yield E2ESession(out, json.loads(sim.stdout), json.loads(cal.stdout))
