"""The app-edge choice of body model: the one place that reads ``KINEMESH_BODY_MODEL``.

``kinemesh_core`` never reads the environment; commands call :func:`app_body_model` (or pass
:func:`body_model_setting` to ``kinemesh_core.body_model.resolve_model``).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from kinemesh_core.body_model import BodyModel, resolve_model

#: Environment variable naming an SMPL-format model file (.pkl or .npz) to use instead of the default model.
BODY_MODEL_ENV = "KINEMESH_BODY_MODEL"


def body_model_setting() -> str | None:
    """The ``KINEMESH_BODY_MODEL`` value, or ``None`` when unset or empty."""
    value = os.environ.get(BODY_MODEL_ENV, "").strip()
    return value or None


def app_body_model(path: str | Path | None = None) -> BodyModel:
    """An explicit ``path`` (e.g. a ``--body-model`` option) wins, then ``KINEMESH_BODY_MODEL``, then the
    free default model. Raises ``kinemesh_core.body_model.ModelFileError`` with a fix-it message."""
    return resolve_model(path, setting=body_model_setting())


def model_for_session(session_dir: str | Path) -> BodyModel:
    """The body model ``kinemesh process`` picks for a session: the synthetic one for simulated synthetic
    subjects (the truth header says so), else the default."""
    import json

    from kinemesh_core.body_model import load_default, synthetic_smpl_like

    hp = Path(session_dir) / "truth" / "truth.json"
    try:
        mid = str(json.loads(hp.read_text()).get("body_model_id", "")) if hp.is_file() else ""
    except (OSError, ValueError):
        mid = ""
    return synthetic_smpl_like() if "synthetic" in mid else load_default()


def model_for_result(result: Any, session_dir: str | Path) -> Any:
    """The body model a processed take was fitted with (``TakeResult.body_model_id``), for exports and the viewer."""
    from kinemesh_core.body_model import load_default, load_model, synthetic_smpl_like

    mid = str(result.body_model_id)
    if mid.startswith("synthetic"):
        return synthetic_smpl_like()
    if mid.startswith("kinemesh-default") or mid in ("", "default"):
        return load_default()
    if Path(mid).expanduser().is_file():
        return load_model(Path(mid).expanduser())
    return model_for_session(session_dir)
