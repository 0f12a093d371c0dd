"""The built wheel is complete: installed outside the checkout, it serves the console and finds its bundled data.

The wheel is built from a copy of the sources (the build writes ``build/`` and ``*.egg-info`` next to them) and
installed into a fresh virtual environment. That environment borrows this one's site-packages for the
dependencies (a ``.pth`` line: the folders are appended after its own, and their ``.pth`` files, such as an
editable install's, are not run), so ``app`` and ``kinemesh_core`` can only come from the wheel.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from tests._paths import ROOT
from tests._studio_fixtures import running_studio

pytestmark = pytest.mark.slow

SOURCES = ("pyproject.toml", "README.md", "kinemesh_core", "app")
# In the installed package, with nothing of the checkout importable: where the modules and the bundled data are.
PROBE = """
import json, sys
import app, kinemesh_core
from kinemesh_core.calibration.grids import load_grid
from kinemesh_core.resources import bundled_scenarios
from kinemesh_core.simulation.bvh import load_joint_map
from kinemesh_core.simulation.scenario import load_scenario

sc = load_scenario("default")
print(json.dumps({
    "app": app.__file__, "core": kinemesh_core.__file__, "path": sys.path, "scenarios": bundled_scenarios(),
    "default": str(sc.source), "sensors": sc.sensors.count, "grid_rows": load_grid("large-9x9").rows,
    "cmu": len(load_joint_map("cmu")),
}))
"""


def _build_and_install(tmp: Path) -> Path:
    """The wheel of this checkout, installed into a fresh venv under ``tmp``; returns the venv."""
    import setuptools

    major = int(setuptools.__version__.split(".")[0])
    assert major >= 77, f"setuptools {setuptools.__version__} cannot build this wheel: run scripts/setup.sh --dev"
    src = tmp / "src"
    src.mkdir()
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for name in SOURCES:
        s = ROOT / name
        shutil.copytree(s, src / name, ignore=ignore) if s.is_dir() else shutil.copy2(s, src / name)
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "--no-input"]
    subprocess.run(
        [*pip, "wheel", "-q", "--no-deps", "--no-build-isolation", str(src), "-w", str(tmp / "wheels")],
        check=True,
        timeout=180,
    )
    (wheel,) = (tmp / "wheels").glob("kinemesh-*.whl")
    venv = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=60)
    (site,) = (venv / "lib").glob("python3*/site-packages")
    deps = [p for p in sys.path if p.endswith("site-packages") and Path(p).is_dir()]
    assert deps, sys.path
    (site / "_kinemesh_test_deps.pth").write_text("\n".join(deps) + "\n", encoding="utf-8")
    subprocess.run(
        [*pip, "--python", str(venv / "bin" / "python"), "install", "-q", "--no-deps", "--no-index", str(wheel)],
        check=True,
        timeout=120,
    )
    return venv


def test_installed_wheel_serves_the_console_and_finds_bundled_data(tmp_path: Path) -> None:
    venv = _build_and_install(tmp_path)
    (site,) = (venv / "lib").glob("python3*/site-packages")
    cwd = tmp_path / "elsewhere"  # an empty folder: no checkout, no configs beside it
    cwd.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}

    r = subprocess.run(
        [str(venv / "bin" / "python"), "-c", PROBE], cwd=cwd, env=env, capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0, r.stderr
    probe = json.loads(r.stdout)
    assert Path(probe["app"]).is_relative_to(site) and Path(probe["core"]).is_relative_to(site), probe
    assert str(ROOT) not in probe["path"], probe["path"]
    assert Path(probe["default"]) == site / "kinemesh_core" / "data" / "scenarios" / "default.yaml"
    assert {"default", "sports-mix", "ideal-debug"} <= set(probe["scenarios"])
    assert (probe["sensors"], probe["grid_rows"], probe["cmu"]) == (4, 9, 22), probe
    assert (site / "kinemesh_core" / "body_model" / "data" / "default_model.npz").is_file()

    kinemesh = str(venv / "bin" / "kinemesh")
    r = subprocess.run([kinemesh, "simulate", "--help"], cwd=cwd, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "sports-mix" in r.stdout, r.stdout + r.stderr

    static = site / "app" / "static"
    for f in (ROOT / "app" / "static").iterdir():  # the wheel carries the console unchanged
        assert (static / f.name).read_bytes() == f.read_bytes(), f.name
    # One simulated sensor rendering the bundled default scenario, small and slow: the cheapest real studio.
    args = ("--sim", "1", "--sim-fps", "1", "--sim-resolution-scale", "0.25")
    with running_studio(
        cwd / "kinemesh-data", *args, program=(kinemesh,), cwd=cwd, base_env=env, timeout_s=90
    ) as studio:
        page = httpx.get(f"{studio.url}/", timeout=10)
        assert page.status_code == 200 and page.content == (static / "index.html").read_bytes()
        links = set(re.findall(r'(?:src|href)="([^"]*)"', page.text))
        assets = sorted(u for u in links if not u.startswith("#"))  # in-page views (#sessions) are no files
        assert {"/static/app.js", "/static/style.css"} <= set(assets), assets
        assert all(u.startswith("/static/") for u in assets), assets
        for url in assets:
            got = httpx.get(f"{studio.url}{url}", timeout=10)
            assert got.status_code == 200, (url, got.status_code)
            assert got.content == (static / url.removeprefix("/static/")).read_bytes(), url
    assert any("rendering default.yaml" in line for line in studio.lines), studio.lines[-10:]
