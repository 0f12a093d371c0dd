"""Which body model a set of betas belongs to: :class:`ModelId` and :class:`KnownShape`.

Betas mean nothing without their model: the same numbers give another body under another shape space. Every
stored shape (an initialization, a take's result, an athlete's profile) carries the :class:`ModelId` of the model
it was fitted with, and a shape is only reused under a model with the same id.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.sparse
from numpy.typing import NDArray

if TYPE_CHECKING:
    from ._model import BodyModel

__all__ = ["KnownShape", "ModelId", "model_identity"]

_VERSION_RE = re.compile(r"^[0-9a-f]{12}$")

# The arrays that decide the body a set of betas and a pose give (names, joint names and the phenotype map do not).
_HASHED = ("v_template", "shapedirs", "posedirs", "J_regressor", "J_template", "J_shapedirs", "weights", "parents",
           "faces")  # fmt: skip


@dataclass(frozen=True)
class ModelId:
    """A body model's identity: its ``name`` and ``version``, a content hash of its arrays.

    ``version`` is the first 12 hex digits of a SHA-256 over the geometry arrays rounded to float32 (a model
    read from a float32 file and the same model rebuilt in float64 agree), so the default model's version is
    the same on every run and every machine. ``""``: unknown (a record written before models had versions);
    such an id matches no model.
    """

    name: str
    version: str = ""

    def __post_init__(self) -> None:
        if self.version and not _VERSION_RE.match(self.version):
            raise ValueError(f"a model version is 12 lower-case hex digits or '', got {self.version!r}")

    def __str__(self) -> str:
        return f"{self.name}@{self.version}" if self.version else self.name

    def same_model(self, other: ModelId | None) -> bool:
        """True when ``other`` is the same model: equal, known versions (the name is a label, the arrays decide)."""
        return other is not None and bool(self.version) and self.version == other.version

    def to_dict(self) -> dict[str, str]:
        return {"name": self.name, "version": self.version}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ModelId:
        return cls(str(d.get("name", "")), str(d.get("version", "") or ""))

    @classmethod
    def parse(cls, text: str) -> ModelId:
        """Read :meth:`__str__`'s ``name@version`` (or a bare name, version unknown)."""
        name, sep, version = str(text).rpartition("@")
        if sep and _VERSION_RE.match(version):
            return cls(name, version)
        return cls(str(text), "")


def _digest(model: BodyModel) -> str:
    h = hashlib.sha256()
    for key in _HASHED:
        value = getattr(model, key)
        h.update(key.encode())
        if value is None:
            h.update(b"none")
            continue
        a: NDArray[Any] = value.toarray() if scipy.sparse.issparse(value) else np.asarray(value)
        a = a.astype(np.int64) if np.issubdtype(a.dtype, np.integer) else a.astype("<f4")
        h.update(repr(a.shape).encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:12]


def model_identity(model: BodyModel) -> ModelId:
    """The :class:`ModelId` of ``model`` (also ``model.identity``); computed once per model object."""
    cache = model._cache
    if "identity" not in cache:
        cache["identity"] = ModelId(model.name, _digest(model))
    mid: ModelId = cache["identity"]
    return mid


@dataclass(frozen=True)
class KnownShape:
    """A subject's shape from an earlier fit: ``betas`` (B,) and the :class:`ModelId` they belong to."""

    betas: NDArray[np.float64]
    model: ModelId

    def __post_init__(self) -> None:
        b = np.array(self.betas, dtype=np.float64).ravel()
        if not np.all(np.isfinite(b)):
            raise ValueError("known betas must be finite")
        b.setflags(write=False)
        object.__setattr__(self, "betas", b)

    def usable_with(self, model: BodyModel) -> str:
        """``""`` when these betas may seed a fit of ``model``; else why not (for the log and the result)."""
        mine = model_identity(model)
        if not self.model.version:
            return f"the stored shape names no model version ({self.model}); it is not used with {mine}"
        if not self.model.same_model(mine):
            return f"the stored shape belongs to {self.model}, not to {mine}; it is not used"
        if self.betas.shape[0] != model.n_betas:
            return f"the stored shape has {self.betas.shape[0]} betas, the model {model.n_betas}; it is not used"
        return ""

    def to_dict(self) -> dict[str, Any]:
        return {"betas": [float(b) for b in self.betas], "body_model": self.model.to_dict()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> KnownShape:
        return cls(np.asarray(d["betas"], dtype=np.float64), ModelId.from_dict(d.get("body_model") or {}))
