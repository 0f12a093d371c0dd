"""Live streaming cost of the 3D viewer: server-side time per frame, frames delivered per second per browser.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_viewer.py [--seconds 4] [--rate 60] [--json]

For each scene (skeleton only; skinned mesh + skeleton; mesh + skeleton + 4 point clouds of
``points_per_cloud`` points) and 1 or 3 clients, a pusher offers live poses of the default body model at
``--rate`` Hz through ``ViewerServer.push_live`` (the viewer forwards at most ``live_max_hz`` = the same rate).
The clients are separate processes speaking viser's websocket protocol; each decodes every message and counts
the skeleton updates it receives (one per delivered frame: replaced updates are never sent).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _client(port: int, seconds: float, version: str) -> None:
    """Child process: count '/live/skeleton' updates received for ``seconds`` after the first one."""
    import msgspec
    import zstandard
    from websockets.sync.client import connect

    dec = zstandard.ZstdDecompressor()
    frames, nbytes, t_first = 0, 0, None
    with connect(f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{version}"], max_size=None) as ws:  # type: ignore[list-item]
        ws.recv(timeout=10.0)  # the initial scene
        print("ready", flush=True)
        deadline = time.monotonic() + seconds + 10.0
        while time.monotonic() < deadline:
            try:
                data = ws.recv(timeout=1.0)
            except TimeoutError:
                continue
            if not isinstance(data, bytes | bytearray):
                continue
            inner_len = int.from_bytes(data[0:8], "little")
            comp_len = int.from_bytes(data[8:16], "little")
            inner = msgspec.msgpack.decode(dec.decompress(data[16 : 16 + comp_len], max_output_size=inner_len))
            hit = sum(1 for m in inner["messages"] if m.get("name") == "/live/skeleton" and "updates" in m)
            if hit and t_first is None:
                t_first = time.monotonic()
                deadline = t_first + seconds
                continue
            if t_first is not None:
                frames += hit
                nbytes += len(data)
    elapsed = time.monotonic() - t_first if t_first is not None else float("nan")
    print(json.dumps({"frames": frames, "bytes": nbytes, "seconds": elapsed}), flush=True)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def run_case(model: object, scene: str, n_clients: int, seconds: float, rate: float) -> dict[str, float | int | str]:
    import viser

    from app.viewer import ViewerServer, ViewerSettings

    settings = ViewerSettings(live_max_hz=rate, mesh_update_hz=5.0)
    v = ViewerServer("127.0.0.1", _free_port(), settings)
    try:
        v.start_live(model)  # type: ignore[arg-type]
        v.gui.mesh.value = scene != "skeleton"
        v.apply_layers()
        J = model.n_joints  # type: ignore[attr-defined]
        rng = np.random.default_rng(0)
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        procs = [
            subprocess.Popen(
                [sys.executable, __file__, "--client", str(v.get_port()), str(seconds), viser.__version__],
                stdout=subprocess.PIPE,
                env=env,
                cwd=ROOT,
            )
            for _ in range(n_clients)
        ]
        for p in procs:  # each client has its initial scene (a Python client never registers a camera, so
            assert p.stdout is not None  # viser's client list stays empty: wait on the clients themselves)
            p.stdout.readline()
        time.sleep(0.3)
        raw = [rng.normal(size=(20_000, 3)) + np.array([2.0, 2.0, 1.0]) for _ in range(4)]
        sent0, cost0 = v.stats.live_sent, v.stats.live_send_s
        cpu0, t0 = time.process_time(), time.monotonic()
        k = 0
        # Push until every client has counted its window (plus slack), at the wanted rate.
        while any(p.poll() is None for p in procs) and time.monotonic() - t0 < seconds + 12:
            poses = 0.3 * np.sin(0.05 * k + np.arange(J * 3).reshape(J, 3))
            # New depth frames each time (viser sends nothing for an unchanged array).
            clouds = {f"k{i + 1}": raw[i] + 1e-4 * k for i in range(4)} if scene == "mesh+4clouds" else None
            v.push_live(poses, np.array([2.0, 2.0, 0.9]), offsets=None, clouds=clouds)
            k += 1
            time.sleep(max(0.0, t0 + k / rate - time.monotonic()))
        wall, cpu = time.monotonic() - t0, time.process_time() - cpu0
        outs = [json.loads((p.communicate(timeout=20)[0] or b"{}").decode() or "{}") for p in procs]
        sent = v.stats.live_sent - sent0
        fps = [o["frames"] / o["seconds"] for o in outs if o.get("seconds")]
        return {
            "scene": scene,
            "clients": n_clients,
            "pushed_hz": round(k / wall, 1),
            "sent_hz": round(sent / wall, 1),
            "server_ms_per_frame": round(1e3 * (v.stats.live_send_s - cost0) / max(sent, 1), 3),
            "process_cpu_ms_per_frame": round(1e3 * cpu / max(sent, 1), 3),
            "delivered_fps_min": round(min(fps), 1) if fps else float("nan"),
            "delivered_fps_mean": round(float(np.mean(fps)), 1) if fps else float("nan"),
            "kB_per_frame": round(np.mean([o["bytes"] / max(o["frames"], 1) for o in outs]) / 1e3, 1),
        }
    finally:
        v.close()


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--client":
        _client(int(sys.argv[2]), float(sys.argv[3]), sys.argv[4])
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--rate", type=float, default=60.0, help="live poses offered per second")
    ap.add_argument("--model", choices=("default", "synthetic"), default="default")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    from kinemesh_core.body_model import load_default, synthetic_smpl_like

    model = load_default() if args.model == "default" else synthetic_smpl_like()
    rows = []
    for scene in ("skeleton", "mesh", "mesh+4clouds"):
        for n in (1, 3):
            row = run_case(model, scene, n, args.seconds, args.rate)
            rows.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)
    if args.json:
        print(json.dumps({"model_vertices": model.n_vertices, "rate_hz": args.rate, "cases": rows}))
    else:
        print(f"model: {model.n_vertices} vertices; offered {args.rate:g} Hz; load {os.getloadavg()[0]:.1f}")
        keys = list(rows[0])
        print(" | ".join(keys))
        for r in rows:
            print(" | ".join(str(r[k]) for k in keys))


if __name__ == "__main__":
    main()
