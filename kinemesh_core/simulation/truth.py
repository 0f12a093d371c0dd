"""Ground truth of a simulated session, under ``SESSION/truth/`` (never read by the pipeline).

Layout (documented in ``docs/simulation.md``)::

    truth/truth.json        header: format, version, scenario, seed, master epoch, body model id, betas,
                            clothing, the true surface's mesh (``surface``: ``model`` or ``subdivided``, its vertex
                            count and the fitting model's), the subject's arm posture (degrees; null = the
                            model's rest arms), per-sensor true T_world_camera + clock + unit, per-capture time span
    truth/body.npz          faces (F, 3) and clothing_offsets (V,) metres along the normal of the TRUE surface mesh
                            (the rendered one: with ``surface: subdivided`` another density than the model's),
                            betas (K,)
    truth/<capture>.npz     regular-rate and per-frame truth of one capture (see :class:`CaptureTruth`)

Times: ``*_t_s`` are true seconds since the session start (= master time since ``master_epoch_ns``);
``*_t_master_ns`` int64 master-clock readings, the pipeline's time base. Vertices are float32 (sub-µm
resolution is far below any error measured), everything else float64.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from kinemesh_core.simulation.clocks import SensorClock

__all__ = [
    "TRUTH_FORMAT",
    "TRUTH_VERSION",
    "CaptureTruth",
    "FrameTruth",
    "MarkerTruth",
    "SensorTruth",
    "Truth",
    "TruthError",
    "read_truth",
    "write_capture_truth",
    "write_truth_header",
]

TRUTH_FORMAT = "kinemesh-truth"
TRUTH_VERSION = 1
F64 = NDArray[np.float64]


class TruthError(ValueError):
    """The truth folder is missing or malformed."""


@dataclass(frozen=True)
class SensorTruth:
    sensor_id: str
    T_world_camera: F64
    clock: SensorClock
    unit: dict[str, Any] = field(default_factory=dict)  # SensorModel.to_dict(): intrinsics, bias, noise


@dataclass(frozen=True)
class FrameTruth:
    """Truth at every rendered frame's true (exposure-centre) time, all sensors, in time order.

    sensor : (n,) sensor ids; frame_index : (n,) the sensor's frame counter; t_s (n,); t_master_ns (n,);
    t_sensor_ns (n,) the stamp written to the recording; poses (n, J, 3); transl (n, 3); joints (n, J, 3);
    vertices (n, V, 3) float32 or None (``truth.frame_vertices: false``).
    """

    sensor: NDArray[np.str_]
    frame_index: NDArray[np.int64]
    t_s: F64
    t_master_ns: NDArray[np.int64]
    t_sensor_ns: NDArray[np.int64]
    poses: F64
    transl: F64
    joints: F64
    vertices: NDArray[np.float32] | None


@dataclass(frozen=True)
class MarkerTruth:
    """Virtual MHAD-like markers on the true (clothed) surface: t_s (m,), positions (m, K, 3), names (K,),
    extremity (K,) True for hand/foot markers (excluded from the MHAD summary)."""

    t_s: F64
    t_master_ns: NDArray[np.int64]
    positions: F64
    names: tuple[str, ...]
    extremity: NDArray[np.bool_]


@dataclass(frozen=True)
class CaptureTruth:
    """One capture's truth. Regular-rate arrays: t_s (T,), t_master_ns (T,), poses (T, J, 3) local
    axis-angle, transl (T, 3), joints (T, J, 3) world; clothed surface ``vertices`` (U, V, 3) float32 world at
    ``vertex_t_s`` (U,) (a lower rate). A capture without a person in view has T = U = 0."""

    name: str
    kind: str
    t_start_s: float
    t_end_s: float
    t_s: F64
    t_master_ns: NDArray[np.int64]
    poses: F64
    transl: F64
    joints: F64
    vertex_t_s: F64
    vertices: NDArray[np.float32]
    frames: FrameTruth | None
    markers: MarkerTruth | None
    person_in_view: bool = True


@dataclass(frozen=True)
class Truth:
    """Header of a session's truth; :meth:`capture` loads one capture's arrays."""

    root: Path
    scenario: str
    seed: int
    master_epoch_ns: int
    body_model_id: str
    betas: F64
    clothing: dict[str, float]
    clothing_offsets: F64
    faces: NDArray[np.int64]
    joint_names: tuple[str, ...]
    sensors: dict[str, SensorTruth]
    captures: dict[str, dict[str, Any]]
    #: the true surface's mesh: ``"model"`` (the fitting model's vertices) or ``"subdivided"`` (another density:
    #: truth ``vertices`` and ``faces`` then share no vertex with the model; compare surfaces, not vertex ids).
    surface_mesh: str = "model"
    #: the subject's neutral arm posture (degrees per side), None = the model's own rest arms.
    posture: dict[str, float] | None = None

    @property
    def T_world_camera(self) -> dict[str, F64]:
        return {s: v.T_world_camera for s, v in self.sensors.items()}

    def capture(self, name: str) -> CaptureTruth:
        if name not in self.captures:
            raise TruthError(f"truth has no capture {name!r}; captures: {sorted(self.captures)}")
        info = self.captures[name]
        path = self.root / str(info["file"])
        try:
            with np.load(path, allow_pickle=False) as z:
                d = {k: z[k] for k in z.files}
        except (OSError, ValueError) as exc:
            raise TruthError(f"cannot read {path}: {exc}") from exc
        frames = None
        if "frame_t_s" in d:
            frames = FrameTruth(
                sensor=d["frame_sensor"],
                frame_index=d["frame_index"],
                t_s=d["frame_t_s"],
                t_master_ns=d["frame_t_master_ns"],
                t_sensor_ns=d["frame_t_sensor_ns"],
                poses=d["frame_poses"],
                transl=d["frame_transl"],
                joints=d["frame_joints"],
                vertices=d.get("frame_vertices"),
            )
        markers = None
        if "marker_t_s" in d:
            markers = MarkerTruth(
                t_s=d["marker_t_s"],
                t_master_ns=d["marker_t_master_ns"],
                positions=d["marker_positions"],
                names=tuple(str(x) for x in d["marker_names"]),
                extremity=d["marker_extremity"].astype(bool),
            )
        return CaptureTruth(
            name=name,
            kind=str(info["kind"]),
            t_start_s=float(info["t_start_s"]),
            t_end_s=float(info["t_end_s"]),
            t_s=d["t_s"],
            t_master_ns=d["t_master_ns"],
            poses=d["poses"],
            transl=d["transl"],
            joints=d["joints"],
            vertex_t_s=d["vertex_t_s"],
            vertices=d["vertices"],
            frames=frames,
            markers=markers,
            person_in_view=bool(info.get("person_in_view", True)),
        )

    def master_ns_to_s(self, t_master_ns: NDArray[np.int64] | int) -> F64:
        """True seconds since the session start for master-clock readings."""
        return (np.asarray(t_master_ns, dtype=np.int64) - self.master_epoch_ns).astype(np.float64) * 1e-9


def write_truth_header(
    root: Path,
    *,
    scenario: str,
    seed: int,
    master_epoch_ns: int,
    body_model_id: str,
    betas: F64,
    clothing: dict[str, float],
    clothing_offsets: F64,
    faces: NDArray[np.int64],
    joint_names: tuple[str, ...],
    sensors: dict[str, SensorTruth],
    captures: dict[str, dict[str, Any]],
    surface_mesh: str = "model",
    model_vertices: int | None = None,
    posture: dict[str, float] | None = None,
) -> None:
    """Write ``truth.json`` and ``body.npz`` (capture entries: kind, t_start_s, t_end_s, file, ...)."""
    root.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        root / "body.npz",
        faces=np.asarray(faces, dtype=np.int64),
        clothing_offsets=np.asarray(clothing_offsets, dtype=np.float64),
        betas=np.asarray(betas, dtype=np.float64),
    )
    header = {
        "format": TRUTH_FORMAT,
        "version": TRUTH_VERSION,
        "scenario": scenario,
        "seed": int(seed),
        "master_epoch_ns": int(master_epoch_ns),
        "body_model": {"id": body_model_id, "joint_names": list(joint_names), "file": "body.npz"},
        "betas": [float(b) for b in np.asarray(betas).ravel()],
        "clothing": {k: float(v) for k, v in clothing.items()},
        "surface": {
            "mesh": surface_mesh,
            "vertices": int(np.asarray(clothing_offsets).shape[0]),
            "model_vertices": int(
                model_vertices if model_vertices is not None else np.asarray(clothing_offsets).shape[0]
            ),
        },
        "posture": None if posture is None else {k: float(v) for k, v in posture.items()},
        "sensors": {
            sid: {"T_world_camera": s.T_world_camera.tolist(), "clock": s.clock.to_dict(), "unit": s.unit}
            for sid, s in sensors.items()
        },
        "captures": captures,
    }
    tmp = root / "truth.json.tmp"
    tmp.write_text(json.dumps(header, indent=1) + "\n", encoding="utf-8")
    tmp.replace(root / "truth.json")


def write_capture_truth(root: Path, filename: str, ct: CaptureTruth) -> None:
    """Write one capture's arrays to ``root/filename`` (compressed npz)."""
    arrays: dict[str, Any] = {
        "t_s": ct.t_s,
        "t_master_ns": ct.t_master_ns,
        "poses": ct.poses,
        "transl": ct.transl,
        "joints": ct.joints,
        "vertex_t_s": ct.vertex_t_s,
        "vertices": np.asarray(ct.vertices, dtype=np.float32),
    }
    if ct.frames is not None:
        f = ct.frames
        arrays.update(
            frame_sensor=np.asarray(f.sensor, dtype=np.str_),
            frame_index=f.frame_index,
            frame_t_s=f.t_s,
            frame_t_master_ns=f.t_master_ns,
            frame_t_sensor_ns=f.t_sensor_ns,
            frame_poses=f.poses,
            frame_transl=f.transl,
            frame_joints=f.joints,
        )
        if f.vertices is not None:
            arrays["frame_vertices"] = np.asarray(f.vertices, dtype=np.float32)
    if ct.markers is not None:
        m = ct.markers
        arrays.update(
            marker_t_s=m.t_s,
            marker_t_master_ns=m.t_master_ns,
            marker_positions=m.positions,
            marker_names=np.asarray(m.names, dtype=np.str_),
            marker_extremity=np.asarray(m.extremity, dtype=bool),
        )
    root.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(root / filename, **arrays)


def read_truth(session_dir: str | Path) -> Truth:
    """Read ``SESSION/truth/truth.json`` and ``body.npz``.

    Raises
    ------
    TruthError
        when the folder or files are missing, or the format/version is not this one.
    """
    root = Path(session_dir) / "truth"
    hp = root / "truth.json"
    try:
        h = json.loads(hp.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise TruthError(f"{hp} not found: this session has no ground truth (only simulated sessions do)") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise TruthError(f"cannot read {hp}: {exc}") from exc
    if h.get("format") != TRUTH_FORMAT or h.get("version") != TRUTH_VERSION:
        raise TruthError(
            f"{hp}: expected format {TRUTH_FORMAT!r} version {TRUTH_VERSION}, "
            f"got {h.get('format')!r} version {h.get('version')!r}"
        )
    try:
        with np.load(root / h["body_model"]["file"], allow_pickle=False) as z:
            faces = z["faces"]
            offs = z["clothing_offsets"]
            betas = z["betas"]
        sensors = {
            sid: SensorTruth(
                sensor_id=sid,
                T_world_camera=np.asarray(s["T_world_camera"], dtype=np.float64),
                clock=SensorClock.from_dict(s["clock"]),
                unit=dict(s.get("unit", {})),
            )
            for sid, s in h["sensors"].items()
        }
        return Truth(
            root=root,
            scenario=str(h["scenario"]),
            seed=int(h["seed"]),
            master_epoch_ns=int(h["master_epoch_ns"]),
            body_model_id=str(h["body_model"]["id"]),
            betas=betas,
            clothing={k: float(v) for k, v in h["clothing"].items()},
            clothing_offsets=offs,
            faces=faces,
            joint_names=tuple(h["body_model"]["joint_names"]),
            sensors=sensors,
            captures=dict(h["captures"]),
            surface_mesh=str(h.get("surface", {}).get("mesh", "model")),
            posture=None if h.get("posture") is None else {k: float(v) for k, v in h["posture"].items()},
        )
    except (KeyError, OSError, ValueError, TypeError) as exc:
        raise TruthError(f"{root} is malformed: {exc!r}") from exc
