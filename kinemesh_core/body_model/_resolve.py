"""The one choice of body model (:func:`resolve_body_model`) and a session's known shape on disk.

A model is named by a *spec*: ``"default"`` (the free model shipped with the package), ``"synthetic"`` (the tiny
test model :func:`~kinemesh_core.body_model.synthetic_smpl_like`), the path of an SMPL-format file, or ``"auto"``:
the model the session records (a simulated session's truth header), else a fallback the caller chooses (the app
passes its ``KINEMESH_BODY_MODEL`` setting; the core never reads the environment).
"""

from __future__ import annotations

import json
from pathlib import Path

from ._identity import KnownShape
from ._io import ModelFileError, load_default, load_model
from ._model import BodyModel
from ._synthetic import synthetic_smpl_like

__all__ = [
    "KNOWN_SHAPE_FILE",
    "read_known_shape",
    "resolve_body_model",
    "session_model_id",
    "spec_for_model_id",
    "write_known_shape",
]

#: The session file holding the subject's shape from an earlier session (``SESSION/athlete_shape.json``).
KNOWN_SHAPE_FILE = "athlete_shape.json"
_KNOWN_SHAPE_FORMAT = "kinemesh-known-shape"

_SPECS = "'default', 'synthetic', 'auto' or the path of an SMPL .pkl/.npz file"


def spec_for_model_id(model_id: str) -> str | None:
    """The spec that loads the model a record names (a :class:`ModelId` string or a bare model name), or None.

    ``kinemesh-default …`` → ``"default"``, ``synthetic-smpl-like …`` → ``"synthetic"``, an existing file → its
    path; None for a name that says nothing about where its file is.
    """
    name = str(model_id).strip()
    if name.startswith("kinemesh-default") or name == "default":
        return "default"
    if name.startswith("synthetic-smpl-like") or name == "synthetic":
        return "synthetic"
    if name and Path(name).expanduser().is_file():
        return str(Path(name).expanduser())
    return None


def session_model_id(session_dir: str | Path) -> str | None:
    """The body model id a session records (its simulated truth header's ``body_model.id``), or None."""
    hp = Path(session_dir) / "truth" / "truth.json"
    if not hp.is_file():
        return None
    try:
        h = json.loads(hp.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(h, dict):
        return None
    bm = h.get("body_model")
    mid = bm.get("id") if isinstance(bm, dict) else h.get("body_model_id")
    return str(mid) if mid else None


def resolve_body_model(
    spec: str | Path | None = "default", *, session_dir: str | Path | None = None, fallback: str = "default"
) -> tuple[BodyModel, str]:
    """The body model for ``spec`` and the concrete spec that loads it again (``"default"``, ``"synthetic"`` or a
    path; what a worker process is handed).

    ``spec`` ``"auto"``, ``""`` or None: the model ``session_dir`` records (:func:`session_model_id`), else
    ``fallback`` (itself any spec but ``"auto"``). A session that records a model no spec can load is an error:
    fitting it with another model would compare different bodies.

    Raises
    ------
    ModelFileError (a ``ValueError``) saying what is wrong and what to pass instead.
    """
    s = "" if spec is None else str(spec).strip()
    if s in ("", "auto"):
        recorded = session_model_id(session_dir) if session_dir is not None else None
        if recorded is not None:
            found = spec_for_model_id(recorded)
            if found is None:
                raise ModelFileError(
                    f"the session {session_dir} was simulated with the body model {recorded!r}, which is neither "
                    "the default nor the synthetic model: pass its model file explicitly (e.g. --model PATH)"
                )
            s = found
        else:
            s = str(fallback).strip() or "default"
            if s == "auto":
                raise ModelFileError(f"the fallback body model must be {_SPECS.replace(', auto', '')}, not 'auto'")
    if s == "default":
        return load_default(), "default"
    if s == "synthetic":
        return synthetic_smpl_like(), "synthetic"
    p = Path(s).expanduser()
    if not p.exists() and p.suffix.lower() not in (".pkl", ".npz"):
        raise ModelFileError(f"unknown body model {s!r}: use {_SPECS}")
    return load_model(p), str(p)


def read_known_shape(session_dir: str | Path) -> KnownShape | None:
    """The subject's shape from an earlier session (``SESSION/athlete_shape.json``), or None when there is none.

    Raises ``ValueError`` naming the file when it exists but cannot be read (delete it to start from no shape).
    """
    p = Path(session_dir) / KNOWN_SHAPE_FILE
    if not p.is_file():
        return None
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
        if d.get("format") != _KNOWN_SHAPE_FORMAT:
            raise ValueError(f"format {d.get('format')!r}, not {_KNOWN_SHAPE_FORMAT!r}")
        return KnownShape.from_dict(d)
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
        raise ValueError(f"{p}: not a readable known shape ({e}); delete it to initialize from no shape") from e


def write_known_shape(session_dir: str | Path, shape: KnownShape, *, source: str = "") -> Path:
    """Write ``SESSION/athlete_shape.json`` (``source``: who the shape is, for a person reading the file)."""
    p = Path(session_dir) / KNOWN_SHAPE_FILE
    body = {"format": _KNOWN_SHAPE_FORMAT, "version": 1, "source": source, **shape.to_dict()}
    tmp = p.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(body, indent=1) + "\n", encoding="utf-8")
    tmp.replace(p)
    return p
