"""CSV and JSON tables of joint angles, joint centres and their velocities."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ._common import writable


def write_joint_table_csv(
    path: str | Path,
    times_s: ArrayLike,
    columns: dict[str, ArrayLike],
    *,
    float_format: str = "{:.6f}",
) -> Path:
    """Write a CSV with a ``time_s`` column and one column per entry (each (T,)); NaN is written empty."""
    t = np.asarray(times_s, dtype=np.float64)
    cols = {k: np.asarray(v, dtype=np.float64) for k, v in columns.items()}
    for k, v in cols.items():
        if v.shape != t.shape:
            raise ValueError(f"column {k!r} has shape {v.shape}, expected {t.shape}")
    out = writable(path)
    with out.open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(["time_s", *cols])
        for i in range(t.shape[0]):
            w.writerow(
                [float_format.format(t[i])]
                + ["" if np.isnan(v[i]) else float_format.format(v[i]) for v in cols.values()]
            )
    return out


def write_take_json(path: str | Path, document: dict[str, Any]) -> Path:
    """Write a JSON document (numpy arrays become nested lists, NaN becomes null)."""

    def convert(o: Any) -> Any:
        if isinstance(o, np.ndarray):
            return convert(o.tolist())
        if isinstance(o, float) and not np.isfinite(o):
            return None
        if isinstance(o, np.floating):
            return convert(float(o))
        if isinstance(o, np.integer):
            return int(o)
        if isinstance(o, dict):
            return {str(k): convert(v) for k, v in o.items()}
        if isinstance(o, list | tuple):
            return [convert(v) for v in o]
        return o

    out = writable(path)
    out.write_text(json.dumps(convert(document), indent=1, allow_nan=False), encoding="utf-8")
    return out
