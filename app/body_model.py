"""The app-edge choice of body model: the one place that reads ``KINEMESH_BODY_MODEL``.

``kinemesh_core`` never reads the environment: every command, the studio and the viewer call
:func:`app_body_model`, which hands the setting to ``kinemesh_core.body_model.resolve_body_model`` as the
fallback of ``"auto"``.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

from kinemesh_core.body_model import BodyModel, ModelId, resolve_body_model, spec_for_model_id

log = logging.getLogger(__name__)

#: Environment variable naming the body model of sessions that record none: ``default``, ``synthetic`` or an
#: SMPL-format model file (.pkl or .npz).
BODY_MODEL_ENV = "KINEMESH_BODY_MODEL"


def body_model_setting() -> str | None:
    """The ``KINEMESH_BODY_MODEL`` value, or ``None`` when unset or empty."""
    value = os.environ.get(BODY_MODEL_ENV, "").strip()
    return value or None


def app_body_model(spec: str | Path | None = None, session_dir: str | Path | None = None) -> tuple[BodyModel, str]:
    """The body model and its concrete spec (what a worker process is handed to load it again).

    An explicit ``spec`` (a ``--model`` option: ``default``, ``synthetic`` or a file) wins; ``None`` or ``"auto"``
    takes the model the session records (a simulated session's truth), else ``KINEMESH_BODY_MODEL``, else the
    default model. Raises ``kinemesh_core.body_model.ModelFileError`` with a fix-it message.
    """
    return resolve_body_model(spec, session_dir=session_dir, fallback=body_model_setting() or "default")


def command_body_model(spec: str | Path | None = None, session_dir: str | Path | None = None) -> tuple[BodyModel, str]:
    """:func:`app_body_model` for the command line: a model that cannot be loaded is a :class:`CommandError`."""
    from app.errors import CommandError
    from kinemesh_core.body_model import ModelFileError

    try:
        return app_body_model(spec, session_dir)
    except (ModelFileError, ValueError, OSError) as exc:
        raise CommandError(f"cannot load the body model {str(spec or 'auto')!r}: {exc}") from None


def model_for_session(session_dir: str | Path) -> BodyModel:
    """The body model ``kinemesh process`` picks for a session (:func:`app_body_model` with no spec)."""
    return app_body_model(None, session_dir)[0]


def model_for_result(result: Any, session_dir: str | Path) -> BodyModel:
    """The body model a processed take was fitted with (``TakeResult.model_id``), for exports and the viewer.

    A result whose model id carries a version is checked against the model found: a different version is logged
    (the meshes are then drawn with another model than the one fitted).
    """
    mid: ModelId = result.model_id if hasattr(result, "model_id") else ModelId.parse(str(result.body_model_id))
    spec = spec_for_model_id(mid.name)
    model, _ = app_body_model(spec, session_dir) if spec is not None else app_body_model(None, session_dir)
    if mid.version and not mid.same_model(model.identity):
        log.warning("the take was fitted with %s; drawing it with %s", mid, model.identity)
    return model
