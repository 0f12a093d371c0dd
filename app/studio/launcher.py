"""``kinemesh studio``: start simulated daemons (or use a real rig), the master server and the console.

The daemons run as child processes in their own process group with a parent-death signal, so neither
Ctrl-C nor a killed studio leaves orphans behind; on shutdown they get SIGTERM, then SIGKILL after a
grace period, and their ports are free again when this returns.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import logging
import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

from app.master.rig import DaemonEndpoint, RigConfig, load_rig
from app.studio.settings import StudioSettings, is_loopback
from kinemesh_core.resources import scenario_path

log = logging.getLogger(__name__)

DEFAULT_SCENARIO = scenario_path("default")  # the bundled scenario


# What four live-rendering simulated sensors sustain on a small (2-core) machine next to the studio and a
# processing job: the full Kinect v2 depth resolution (512 x 424: calibration must see 4 cm markers 4 m away)
# at a third of its frame rate, 10 fps. See docs/studio.md.
SIM_FPS = 10.0
SIM_RESOLUTION_SCALE = 1.0
# Niceness added to the simulated sensors (``KINEMESH_SIM_NICE``, 0-19, default SIM_NICE): on a real rig each
# daemon runs on its own board; on one small machine the four renderers would otherwise take the cores the
# studio needs (the init worker, the live tracker, the jobs), so they go last and drop the frames they cannot
# render in time (counted, never re-stamped). 0 runs them at the studio's own priority.
SIM_NICE_ENV = "KINEMESH_SIM_NICE"
SIM_NICE = 10


def sim_nice_from_env() -> int:
    """``KINEMESH_SIM_NICE`` as an int in [0, 19] (:data:`SIM_NICE` when unset)."""
    raw = os.environ.get(SIM_NICE_ENV, "").strip()
    if not raw:
        return SIM_NICE
    try:
        n = int(raw)
    except ValueError:
        raise ValueError(f"{SIM_NICE_ENV} must be an integer in [0, 19], got {raw!r}") from None
    if not 0 <= n <= 19:
        raise ValueError(f"{SIM_NICE_ENV} must be an integer in [0, 19], got {n}")
    return n


def _scenario_marker_grid(scenario: Path, sim: int) -> dict[str, Any]:
    """The floor markers the scenario's sensors render (what calibration must look for)."""
    from kinemesh_core.simulation.scenario import load_scenario

    sc = load_scenario(scenario)
    if sim > sc.sensors.count:
        raise ValueError(f"the scenario {scenario} places {sc.sensors.count} sensors; --sim {sim} is more")
    return dict(sc.marker_grid.to_dict())


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def _die_with_parent() -> None:
    """Child-side: get SIGTERM when the studio process dies, however it dies (Linux prctl)."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


@dataclass
class SimulatedRig:
    """N ``kinemesh daemon --backend sim`` children on loopback."""

    count: int
    data_dir: Path
    scenario: Path | None = None
    fps: float = 30.0
    resolution_scale: float = 1.0
    nice: int = 0  # added to the children's niceness (see SIM_NICE_ENV)
    supervise: bool = True
    procs: list[subprocess.Popen[bytes]] = field(default_factory=list)
    endpoints: list[DaemonEndpoint] = field(default_factory=list)
    cmds: list[list[str]] = field(default_factory=list)
    restarts: list[int] = field(default_factory=list)
    _env: dict[str, str] = field(default_factory=dict)
    _stopping: threading.Event = field(default_factory=threading.Event)
    _supervisor: threading.Thread | None = None

    @property
    def rig_file(self) -> Path:
        """``DATA_DIR/rig.json``: each simulated sensor's endpoint (no token), process id and restart count."""
        return self.data_dir / "rig.json"

    def _spawn(self, i: int) -> subprocess.Popen[bytes]:
        sid = self.endpoints[i].sensor_id
        log_path = self.data_dir / "logs" / f"daemon-{sid}.log"
        log_path.parent.mkdir(parents=True, exist_ok=True)
        with log_path.open("ab") as logf:
            return subprocess.Popen(
                self.cmds[i],
                stdout=logf,
                stderr=subprocess.STDOUT,
                env=self._env,
                preexec_fn=_die_with_parent if not self.nice else self._child_setup,  # prctl (+ nice) only
                start_new_session=True,
            )

    def _child_setup(self) -> None:
        """Child-side, between fork and exec: die with the parent, then lower the priority."""
        _die_with_parent()
        os.nice(self.nice)

    def _write_rig_file(self) -> None:
        data = {
            "sensors": [
                {"sensor_id": ep.sensor_id, "host": ep.host, "port": ep.port, "pid": p.pid, "restarts": n}
                for ep, p, n in zip(self.endpoints, self.procs, self.restarts, strict=True)
            ]
        }
        tmp = self.rig_file.with_suffix(".tmp")
        tmp.write_text(json.dumps(data, indent=1))
        tmp.replace(self.rig_file)

    def _supervise(self, poll_s: float = 0.5, backoff_s: float = 2.0) -> None:
        """Restart a simulated sensor that died (same port, token and settings), as a real unit's watchdog
        would reboot it; the studio sees it offline meanwhile and raises the alert."""
        while not self._stopping.wait(poll_s):
            for i, proc in enumerate(self.procs):
                if proc.poll() is None or self._stopping.is_set():
                    continue
                sid = self.endpoints[i].sensor_id
                log.warning("simulated sensor %s exited (status %s); restarting it", sid, proc.returncode)
                if self._stopping.wait(backoff_s):
                    return
                self.procs[i] = self._spawn(i)
                self.restarts[i] += 1
                self._write_rig_file()

    def start(self, *, timeout_s: float = 90.0) -> RigConfig:
        token = secrets.token_urlsafe(24)
        rng = secrets.SystemRandom()
        for i in range(self.count):
            sid = f"k{i + 1}"
            port = free_port()
            cmd = [
                sys.executable,
                "-m",
                "app.cli",
                "daemon",
                "--backend",
                "sim",
                "--id",
                sid,
                "--port",
                str(port),
                "--data-dir",
                str(self.data_dir / "daemons" / sid),
                "--sim-index",
                str(i),
                "--sim-count",
                str(self.count),
                "--fps",
                str(self.fps),
                "--resolution-scale",
                str(self.resolution_scale),
                # Free-running clocks, as real units: seconds apart and drifting.
                "--clock-offset-s",
                f"{rng.uniform(-3.0, 3.0):.6f}",
                "--clock-drift-ppm",
                f"{rng.uniform(-60.0, 60.0):.3f}",
                "--seed",
                str(i),
            ]
            if self.scenario is not None:
                cmd += ["--scenario", str(self.scenario)]
            self._env = {**os.environ, "KINEMESH_DAEMON_TOKEN": token, "OMP_NUM_THREADS": "1"}
            self.cmds.append(cmd)
            self.endpoints.append(DaemonEndpoint(sensor_id=sid, host="127.0.0.1", port=port, token=token))
            self.restarts.append(0)
            self.procs.append(self._spawn(i))
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self._write_rig_file()
        self._wait_healthy(timeout_s)
        if self.supervise:
            self._supervisor = threading.Thread(target=self._supervise, name="sim-rig-supervisor", daemon=True)
            self._supervisor.start()
        return RigConfig(sensors=tuple(self.endpoints))

    def _wait_healthy(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        pending = {ep.sensor_id: ep for ep in self.endpoints}
        while pending and time.monotonic() < deadline:
            for i, proc in enumerate(self.procs):
                if proc.poll() is not None:
                    sid = self.endpoints[i].sensor_id
                    raise RuntimeError(
                        f"simulated sensor {sid} exited at start (status {proc.returncode}); "
                        f"see {self.data_dir / 'logs' / f'daemon-{sid}.log'}"
                    )
            for sid, ep in list(pending.items()):
                with contextlib.suppress(httpx.HTTPError):
                    if httpx.get(f"{ep.base_url}/api/v1/health", timeout=1.0).status_code == 200:
                        del pending[sid]
            time.sleep(0.2)
        if pending:
            raise RuntimeError(f"simulated sensors {sorted(pending)} did not come up within {timeout_s:.0f} s")

    def stop(self, grace_s: float = 5.0) -> None:
        self._stopping.set()
        if self._supervisor is not None:
            self._supervisor.join(timeout=5.0)
        for p in self.procs:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for p in self.procs:
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        self.procs.clear()


def run_studio(
    *,
    host: str,
    port: int,
    data_dir: Path,
    sim: int,
    config: Path | None,
    scenario: Path | None,
    sim_fps: float = SIM_FPS,
    sim_resolution_scale: float = SIM_RESOLUTION_SCALE,
    grid: str = "default",
) -> int:
    import uvicorn

    from app.studio.server import create_app
    from app.studio.store import Store

    rig_sim: SimulatedRig | None = None
    marker_grid: dict[str, Any] | None = None
    try:
        if config is not None:
            rig = load_rig(config)
        else:
            if sim < 1:
                raise ValueError("--sim needs at least one simulated sensor (or give --config for a real rig)")
            if scenario is not None:
                marker_grid = _scenario_marker_grid(scenario, sim)
            where = f"rendering {scenario.name}" if scenario is not None else "synthetic scene"
            print(
                f"kinemesh studio: starting {sim} simulated sensors ({where}, {sim_fps:g} fps, "
                f"resolution x{sim_resolution_scale:g}) …",
                file=sys.stderr,
                flush=True,
            )
            nice = sim_nice_from_env()
            if nice:
                print(f"kinemesh studio: simulated sensors at niceness +{nice} ({SIM_NICE_ENV})", file=sys.stderr)
            rig_sim = SimulatedRig(
                sim, data_dir, scenario, fps=sim_fps, resolution_scale=sim_resolution_scale, nice=nice
            )
            rig = rig_sim.start()
        settings = StudioSettings(data_dir=data_dir, host=host, port=port, rig=rig, grid=grid, marker_grid=marker_grid)
        if not is_loopback(host) and not settings.cookie_secure:
            log.warning(
                "the studio listens on %s, beyond this machine: put HTTPS in front and set KINEMESH_COOKIE_SECURE=true",
                host,
            )
        setup_token = secrets.token_urlsafe(18) if Store(settings.database_path).user_count() == 0 else None
        app = create_app(settings, setup_token=setup_token, viewer=True)
        from app.studio.reconcile import install as reconcile_on_start

        reconcile_on_start(app)  # captures a killed studio left recording/transferring: stopped, resumed, cleaned
        server = uvicorn.Server(uvicorn.Config(app, host=host, port=port, log_level="warning", lifespan="on"))
        url = f"http://{'127.0.0.1' if host in ('0.0.0.0', '::') else host}:{port}/"
        print(f"kinemesh studio: open {url}", file=sys.stderr, flush=True)
        if setup_token:
            print(
                f"kinemesh studio: first run — create the administrator at {url}#setup with the one-time token "
                f"{setup_token}",
                file=sys.stderr,
                flush=True,
            )
        server.run()
        return 0
    finally:
        if rig_sim is not None:
            rig_sim.stop()
