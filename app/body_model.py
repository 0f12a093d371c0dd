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


def model_for_result(result: Any, session_dir: str | Path) -> Any:
    """The body model a processed take was fitted with (``TakeResult.body_model_id``), for exports and the viewer."""
    from app.commands.process import body_model_for_session, load_body_model

    mid = str(result.body_model_id)
    if mid.startswith("synthetic"):
        return load_body_model("synthetic")
    if mid.startswith("kinemesh-default") or mid in ("", "default"):
        return load_body_model("default")
    if Path(mid).expanduser().is_file():
        return load_body_model(mid)
    return body_model_for_session(Path(session_dir), None)[0]
