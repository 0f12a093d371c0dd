"""The processed result of one take on disk: ``SESSION/results/<take>/`` (documented in ``docs/tracking.md``).

Files:

* ``result.json`` — format name and version, take, body model id and version (``body_model_version``, the
  :class:`~kinemesh_core.body_model.ModelId` content hash; absent in older files, read as unknown), joint names, output rate, counts, timing
  and quality summary (what a person or a dashboard reads first). The summary's ``T_level_world`` (4 × 4, only
  where the calibration's world is not level with the floor at z = 0) takes the results' world into a level one
  (:func:`moved_result`; the exports apply it).
* ``motion.npz`` — the resampled sequence and everything needed to rebuild the meshes:

  =====================  ==================  ==========================================================
  key                    shape / dtype       meaning
  =====================  ==================  ==========================================================
  ``t_master_ns``        (T,) int64          output times on the master clock (regular grid)
  ``poses``              (T, J, 3) float64   local rotation vectors (``pose[0]`` the root incl. the y-up→z-up turn)
  ``transl``             (T, 3) float64      root translation, metres, world frame
  ``joints``             (T, J, 3) float64   posed joint positions, world frame
  ``nearest_fit``        (T,) int64          index into the ``fit_*`` arrays of the nearest fitted frame
  ``gap_s``              (T,) float64        seconds from the output time to that fitted frame
  ``betas``              (B,) float64        the subject's shape (frozen during the take)
  ``offsets``            (V,) float64        smoothed deformation per vertex along the normal, metres
  ``fit_t_master_ns``    (K,) int64          every integrated depth frame's time
  ``fit_sensor``         (K,) str            its sensor id
  ``fit_status``         (K,) str            ok / poor / lost / reinit
  ``fit_rms_mm``         (K,) float64        point-to-plane rms residual
  ``fit_inlier_fraction`` (K,) float64       share of visible vertices matched
  ``fit_poses``          (K, J, 3) float64   the fitted (not resampled) poses
  ``fit_transl``         (K, 3) float64
  =====================  ==================  ==========================================================

* ``init.json`` — the initialization the take started from: init capture, status and reason, per-limb verdicts,
  heading, betas, pose, translation and the posed joints (J, 3) in the world frame (absent in older results).

Deformed mesh at output frame k: ``v = forward(model, betas, poses[k], transl[k])`` then ``v + offsets · n``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from kinemesh_core.body_model import ModelId
from kinemesh_core.transforms import matrix_to_rotvec, rotvec_to_matrix
from kinemesh_core.typed import Array

__all__ = [
    "RESULT_FORMAT",
    "RESULT_VERSION",
    "TakeResult",
    "moved_body",
    "moved_result",
    "read_init_record",
    "read_result",
    "result_dir",
    "write_init_record",
    "write_result",
]

RESULT_FORMAT = "kinemesh-take-result"
RESULT_VERSION = 1


@dataclass(frozen=True)
class TakeResult:
    """A processed take (see the module docstring for every array's meaning)."""

    take: str
    body_model_id: str
    joint_names: tuple[str, ...]
    rate_hz: float
    t_master_ns: NDArray[np.int64]
    poses: Array
    transl: Array
    joints: Array
    nearest_fit: NDArray[np.int64]
    gap_s: Array
    betas: Array
    offsets: Array
    fit_t_master_ns: NDArray[np.int64]
    fit_sensor: NDArray[np.str_]
    fit_status: NDArray[np.str_]
    fit_rms_mm: Array
    fit_inlier_fraction: Array
    fit_poses: Array
    fit_transl: Array
    summary: dict[str, Any] = field(default_factory=dict)
    body_model_version: str = ""  # ModelId.version of the model fitted; "" in results written before versions

    @property
    def model_id(self) -> ModelId:
        """The model the betas belong to (version ``""`` when the result predates model versions)."""
        return ModelId(self.body_model_id, self.body_model_version)

    @property
    def n_frames(self) -> int:
        return int(self.t_master_ns.shape[0])


def moved_body(poses: Array, transl: Array, j0: Array, T: Array) -> tuple[Array, Array]:
    """Poses (..., J, 3) and root translations (..., 3) of a body moved rigidly by ``T`` (4, 4): the root turns
    by ``T``'s rotation about the rest root joint ``j0`` (the kinematics put a point at ``R0 (x − j0) + j0 +
    transl``), every other joint's local rotation stays."""
    R, t = np.asarray(T)[:3, :3], np.asarray(T)[:3, 3]
    out = np.array(poses, dtype=np.float64, copy=True)
    out[..., 0, :] = matrix_to_rotvec(R @ rotvec_to_matrix(out[..., 0, :]))
    return out, (np.asarray(transl) + j0) @ R.T + t - j0


def moved_result(result: TakeResult, T: Array, j0: Array) -> TakeResult:
    """``result`` in another world, ``T`` (4, 4, rigid) from its own: the resampled and the fitted poses' roots
    and translations (:func:`moved_body`, ``j0`` the rest root joint of ``result.betas``) and the joints."""
    poses, transl = moved_body(result.poses, result.transl, j0, T)
    fit_poses, fit_transl = moved_body(result.fit_poses, result.fit_transl, j0, T)
    R, t = np.asarray(T)[:3, :3], np.asarray(T)[:3, 3]
    return replace(
        result, poses=poses, transl=transl, joints=result.joints @ R.T + t, fit_poses=fit_poses, fit_transl=fit_transl
    )


def result_dir(session_dir: str | Path, take: str) -> Path:
    return Path(session_dir) / "results" / take


_ARRAYS = (
    "t_master_ns", "poses", "transl", "joints", "nearest_fit", "gap_s", "betas", "offsets", "fit_t_master_ns",
    "fit_sensor", "fit_status", "fit_rms_mm", "fit_inlier_fraction", "fit_poses", "fit_transl",
)  # fmt: skip


def write_result(session_dir: str | Path, result: TakeResult) -> Path:
    """Write ``results/<take>/motion.npz`` and ``result.json``; returns the folder."""
    d = result_dir(session_dir, result.take)
    d.mkdir(parents=True, exist_ok=True)
    arrays = {k: np.asarray(getattr(result, k)) for k in _ARRAYS}
    tmp = d / "motion.npz.tmp"
    with open(tmp, "wb") as fh:
        np.savez_compressed(fh, **arrays)  # type: ignore[arg-type]
    tmp.replace(d / "motion.npz")
    header = {
        "format": RESULT_FORMAT,
        "version": RESULT_VERSION,
        "take": result.take,
        "body_model_id": result.body_model_id,
        "body_model_version": result.body_model_version,
        "joint_names": list(result.joint_names),
        "rate_hz": result.rate_hz,
        "n_frames": result.n_frames,
        "n_fitted": int(result.fit_t_master_ns.shape[0]),
        "summary": result.summary,
    }
    (d / "result.json").write_text(json.dumps(header, indent=2, default=float) + "\n")
    return d


def read_result(session_dir: str | Path, take: str) -> TakeResult:
    """Read a take's result; ``ValueError`` with what to do when it is missing or of another format."""
    d = result_dir(session_dir, take)
    hp = d / "result.json"
    if not hp.is_file():
        raise ValueError(f"no result for take {take!r} at {d}; run `kinemesh process SESSION --take {take}` first")
    h = json.loads(hp.read_text())
    if h.get("format") != RESULT_FORMAT or int(h.get("version", -1)) != RESULT_VERSION:
        raise ValueError(
            f"{hp}: not a {RESULT_FORMAT} v{RESULT_VERSION} result (got {h.get('format')} v{h.get('version')})"
        )
    with np.load(d / "motion.npz", allow_pickle=False) as z:
        arrays = {k: z[k] for k in _ARRAYS}
    return TakeResult(
        take=str(h["take"]),
        body_model_id=str(h["body_model_id"]),
        body_model_version=str(h.get("body_model_version", "") or ""),
        joint_names=tuple(h["joint_names"]),
        rate_hz=float(h["rate_hz"]),
        summary=dict(h.get("summary", {})),
        **arrays,
    )


def write_init_record(result_folder: str | Path, record: dict[str, Any]) -> Path:
    """Write ``init.json`` (the initialization a take started from) into a take's result folder, atomically."""
    path = Path(result_folder) / "init.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(record, indent=2, default=float) + "\n")
    tmp.replace(path)
    return path


def read_init_record(session_dir: str | Path, take: str) -> dict[str, Any] | None:
    """``results/<take>/init.json`` as written by :func:`write_init_record`; None when absent (older results)."""
    path = result_dir(session_dir, take) / "init.json"
    if not path.is_file():
        return None
    data = json.loads(path.read_text())
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object")
    return data
