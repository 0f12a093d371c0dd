"""Reading and writing model files: real SMPL ``.pkl`` (no chumpy needed), SMPL-key ``.npz``, the default model.

This is the one module that knows file formats and explains what is wrong with a file.
"""

from __future__ import annotations

import functools
import io
import pickle
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse

from ._model import SMPL_JOINT_NAMES, BodyModel

__all__ = ["DEFAULT_MODEL_PATH", "ModelFileError", "load_default", "load_model", "save_model"]

#: The free default model shipped with the package (derived from anny; see ``data/NOTICE``).
DEFAULT_MODEL_PATH = Path(__file__).resolve().parent / "data" / "default_model.npz"

_REQUIRED = ("v_template", "shapedirs", "weights", "kintree_table", "f")
_FIX = (
    "Use an SMPL-format model file: the .pkl from the SMPL/SMPL-H/SMPL-X download, or an .npz with the keys "
    "v_template, shapedirs, posedirs (optional), J_regressor (or J_template + J_shapedirs), weights, kintree_table, f."
)


class ModelFileError(ValueError):
    """A model file that cannot be used; the message says what is wrong and how to fix it."""


# ---------------------------------------------------------------- pickle without chumpy


class _ChumpyStub:
    """Stands in for any chumpy class while unpickling; keeps the pickled state."""

    _chumpy_class = "chumpy object"

    def __setstate__(self, state: Any) -> None:
        self._state = state


def _chumpy_class(module: str, name: str) -> type:
    return type(name, (_ChumpyStub,), {"_chumpy_class": f"{module}.{name}"})


# Only what SMPL-family pickles need may be constructed: no arbitrary code from a file.
_ALLOWED_PREFIXES = ("numpy", "scipy.sparse")
_ALLOWED_EXACT = {
    ("copy_reg", "_reconstructor"),
    ("copyreg", "_reconstructor"),
    ("__builtin__", "object"),
    ("builtins", "object"),
    ("__builtin__", "set"),
    ("builtins", "set"),
    ("builtins", "frozenset"),
    ("builtins", "slice"),
    ("__builtin__", "slice"),
    ("collections", "OrderedDict"),
    ("_codecs", "encode"),
}
_SPARSE_LEGACY = {  # old scipy module paths found in SMPL files; map to the public classes (no warnings)
    "csc_matrix": scipy.sparse.csc_matrix,
    "csr_matrix": scipy.sparse.csr_matrix,
    "coo_matrix": scipy.sparse.coo_matrix,
}


class _SafeUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if module == "chumpy" or module.startswith("chumpy."):
            return _chumpy_class(module, name)
        if module.startswith("scipy.sparse") and name in _SPARSE_LEGACY:
            return _SPARSE_LEGACY[name]
        if (module, name) in _ALLOWED_EXACT or module.split(".")[0] in _ALLOWED_PREFIXES:
            if module.startswith("numpy.core"):  # numpy 1.x pickles; numpy 2 renamed it to numpy._core
                module = "numpy._core" + module[len("numpy.core") :]
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"the file wants to build {module}.{name}, which a model file never needs")


def _unchumpy(value: Any, key: str, path: Path) -> Any:
    if isinstance(value, _ChumpyStub):
        state = value._state if hasattr(value, "_state") else None
        if isinstance(state, dict) and "x" in state:
            return np.asarray(_unchumpy(state["x"], key, path))
        raise ModelFileError(
            f"{path}: {key!r} is a chumpy {value._chumpy_class} without stored values (a chumpy expression); "
            "load the file once with chumpy installed and re-save that key as a numpy array "
            "(e.g. np.array(model[key].r)), or convert the model to .npz."
        )
    if isinstance(value, dict):
        return {k: _unchumpy(v, f"{key}.{k}" if key else str(k), path) for k, v in value.items()}
    return value


def _read_pkl(path: Path) -> dict[str, Any]:
    try:
        with path.open("rb") as fh:
            data = _SafeUnpickler(fh, encoding="latin1").load()
    except (pickle.UnpicklingError, EOFError, AttributeError, ImportError, IndexError, TypeError, ValueError) as e:
        raise ModelFileError(f"{path}: not a readable SMPL pickle ({type(e).__name__}: {e}). {_FIX}") from e
    if not isinstance(data, dict):
        raise ModelFileError(f"{path}: the pickle holds a {type(data).__name__}, not a dict of model arrays. {_FIX}")
    return dict(_unchumpy(data, "", path))


# ---------------------------------------------------------------- npz


def _read_npz(path: Path) -> dict[str, Any]:
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as e:
        raise ModelFileError(f"{path}: not an .npz (zip) file ({e}). {_FIX}") from e
    out: dict[str, Any] = {}
    with zf:
        for info in zf.infolist():
            if not info.filename.endswith(".npy"):
                continue
            key = info.filename[:-4]
            with zf.open(info) as fh:
                buf = io.BytesIO(fh.read())
            try:
                version = np.lib.format.read_magic(buf)
                if version == (1, 0):
                    _, _, dtype = np.lib.format.read_array_header_1_0(buf)
                else:
                    _, _, dtype = np.lib.format.read_array_header_2_0(buf)
                if dtype.hasobject:
                    # Pickled objects (e.g. a scipy.sparse J_regressor saved with np.savez): read them with the
                    # restricted unpickler, never with np.load(allow_pickle=True).
                    obj = _unchumpy(_SafeUnpickler(buf, encoding="latin1").load(), key, path)
                    if isinstance(obj, np.ndarray) and obj.dtype == object and obj.shape == ():
                        obj = obj.item()
                    out[key] = obj
                else:
                    buf.seek(0)
                    out[key] = np.lib.format.read_array(buf, allow_pickle=False)
            except (ValueError, pickle.UnpicklingError, EOFError, TypeError, AttributeError, ImportError) as e:
                raise ModelFileError(f"{path}: array {key!r} cannot be read ({e}). {_FIX}") from e
    if not out:
        raise ModelFileError(f"{path}: the archive holds no .npy arrays. {_FIX}")
    # A sparse J_regressor may also be stored as its CSR/CSC parts.
    if "J_regressor" not in out and "J_regressor_data" in out:
        fmt = str(out.pop("J_regressor_format", "csc"))
        parts = (out.pop("J_regressor_data"), out.pop("J_regressor_indices"), out.pop("J_regressor_indptr"))
        shape = tuple(int(s) for s in out.pop("J_regressor_shape"))
        cls = scipy.sparse.csr_matrix if fmt == "csr" else scipy.sparse.csc_matrix
        out["J_regressor"] = cls(parts, shape=shape)
    return out


# ---------------------------------------------------------------- dict -> BodyModel


def _as_str(value: Any) -> str:
    return str(np.asarray(value).ravel()[0])


def _as_str_tuple(value: Any) -> tuple[str, ...]:
    return tuple(str(x) for x in np.asarray(value).ravel())


def _parents_from_kintree(kt: Any, path: Path) -> np.ndarray:
    kt = np.asarray(kt)
    if kt.ndim != 2 or kt.shape[0] != 2:
        raise ModelFileError(f"{path}: kintree_table must be (2, J) (row 0 parents, row 1 joint ids), got {kt.shape}")
    ids = kt[1].astype(np.int64)
    parent_ids = kt[0].astype(np.int64)
    index = {int(j): i for i, j in enumerate(ids)}
    parents = np.array([index.get(int(p), -1) for p in parent_ids], dtype=np.int64)
    roots = np.flatnonzero(parents < 0)
    if len(roots) != 1 or roots[0] != 0:
        raise ModelFileError(
            f"{path}: kintree_table must have exactly one root, first (its parent an id not in row 1, e.g. -1 or "
            f"4294967295); found roots at columns {roots.tolist()}"
        )
    return parents


def model_from_arrays(data: Mapping[str, Any], *, source: str = "<arrays>", name: str | None = None) -> BodyModel:
    """Build a :class:`BodyModel` from SMPL-key arrays (what :func:`load_model` reads from a file)."""
    path = Path(source)
    missing = [k for k in _REQUIRED if k not in data]
    if missing:
        present = sorted(data)[:12]
        raise ModelFileError(f"{source}: missing key(s) {missing} (found {present}). {_FIX}")
    has_jt = "J_template" in data and "J_shapedirs" in data
    if "J_regressor" not in data and not has_jt:
        raise ModelFileError(
            f"{source}: needs J_regressor, or J_template with J_shapedirs, to place the joints. {_FIX}"
        )
    for k in ("v_template", "shapedirs", "weights", "f", "posedirs", "J_template", "J_shapedirs"):
        if k in data and not isinstance(data[k], np.ndarray) and not np.isscalar(data[k]):
            try:
                np.asarray(data[k], dtype=np.float64)
            except (TypeError, ValueError) as e:
                raise ModelFileError(f"{source}: {k!r} is a {type(data[k]).__name__}, not an array ({e})") from e
    parents = _parents_from_kintree(data["kintree_table"], path)
    J = len(parents)
    reg = data.get("J_regressor")
    if reg is not None and not scipy.sparse.issparse(reg):
        reg = np.asarray(reg, dtype=np.float64)
    if "joint_names" in data:
        joint_names = _as_str_tuple(data["joint_names"])
    elif J == len(SMPL_JOINT_NAMES):
        joint_names = SMPL_JOINT_NAMES
    else:
        joint_names = tuple(f"joint_{k:02d}" for k in range(J))
    shapedirs = np.asarray(data["shapedirs"], dtype=np.float64)
    if shapedirs.ndim == 2 and shapedirs.shape[1] == 3:
        shapedirs = shapedirs[:, :, None]
    posedirs = data.get("posedirs")
    if posedirs is not None:
        posedirs = np.asarray(posedirs, dtype=np.float64)
        if posedirs.ndim == 2 and posedirs.shape[0] == 3 * np.asarray(data["v_template"]).shape[0]:
            posedirs = posedirs.reshape(-1, 3, posedirs.shape[1])
        if posedirs.size == 0 or not np.any(posedirs):
            posedirs = None  # an all-zero corrective block costs time and changes nothing
    kr = data.get("keypoint_regressor")
    pb = data.get("phenotype_to_betas")
    pdft = data.get("phenotype_default")
    try:
        return BodyModel(
            v_template=np.asarray(data["v_template"], dtype=np.float64),
            shapedirs=shapedirs,
            posedirs=posedirs,
            J_regressor=None if has_jt else reg,
            J_template=np.asarray(data["J_template"], dtype=np.float64) if has_jt else None,
            J_shapedirs=np.asarray(data["J_shapedirs"], dtype=np.float64) if has_jt else None,
            weights=np.asarray(data["weights"], dtype=np.float64),
            parents=parents,
            faces=np.asarray(data["f"]).astype(np.int64),
            joint_names=joint_names,
            keypoint_regressor=None if kr is None else np.asarray(kr, dtype=np.float64),
            keypoint_names=_as_str_tuple(data["keypoint_names"]) if "keypoint_names" in data else (),
            up_axis=_as_str(data["up_axis"]) if "up_axis" in data else "y",
            name=name or (_as_str(data["name"]) if "name" in data else path.stem),
            phenotype_names=_as_str_tuple(data["phenotype_names"]) if "phenotype_names" in data else (),
            phenotype_to_betas=None if pb is None else np.asarray(pb, dtype=np.float64),
            phenotype_default=None if pdft is None else np.asarray(pdft, dtype=np.float64),
        )
    except ValueError as e:
        if isinstance(e, ModelFileError):
            raise
        raise ModelFileError(f"{source}: inconsistent model arrays: {e}. {_FIX}") from e


def load_model(path: str | Path) -> BodyModel:
    """Read an SMPL-format model file.

    Accepts the SMPL/SMPL-H/SMPL-X ``.pkl`` files as downloaded (latin-1 pickles; chumpy need not be
    installed: its arrays are read from the pickled state) and ``.npz`` files with the SMPL keys
    (``v_template, shapedirs, posedirs, J_regressor`` dense or scipy-sparse, ``weights, kintree_table, f``),
    optionally ``J_template`` + ``J_shapedirs`` (then used instead of the regressor), any joint count.

    Raises
    ------
    ModelFileError (a ``ValueError``) naming the file, what is wrong and how to fix it.
    """
    p = Path(path)
    if not p.exists():
        raise ModelFileError(f"{p}: no such model file; pass the path of an SMPL .pkl/.npz file")
    if p.is_dir():
        raise ModelFileError(f"{p}: is a directory; pass the model file itself (e.g. SMPL_NEUTRAL.pkl)")
    with p.open("rb") as fh:
        head = fh.read(4)
    if head.startswith(b"PK"):
        data = _read_npz(p)
    elif head[:1] == b"\x80" or (p.suffix.lower() == ".pkl" and head[:1] in (b"(", b"}", b"]")):
        data = _read_pkl(p)
    else:
        raise ModelFileError(f"{p}: neither a pickle (.pkl) nor an .npz archive. {_FIX}")
    return model_from_arrays(data, source=str(p))


@functools.cache
def load_default() -> BodyModel:
    """The free default model (derived from anny; ~7k vertices, 24 SMPL-named joints, y-up). Cached."""
    if not DEFAULT_MODEL_PATH.exists():
        raise ModelFileError(
            f"{DEFAULT_MODEL_PATH}: the default body model is missing from the installation; reinstall kinemesh "
            "or regenerate it with scripts/build_body_model.py"
        )
    return load_model(DEFAULT_MODEL_PATH)


# ---------------------------------------------------------------- writing (deterministic bytes)


def save_model(model: BodyModel, path: str | Path, *, float_dtype: type = np.float64) -> None:
    """Write ``model`` as an SMPL-key ``.npz`` that :func:`load_model` reads back.

    The bytes are a function of the arrays only (fixed member order and timestamps, deflate level 9),
    so regenerating a model gives an identical file. ``float_dtype=np.float32`` halves the size.
    """
    arrays: dict[str, np.ndarray] = {
        "v_template": model.v_template.astype(float_dtype),
        "shapedirs": model.shapedirs.astype(float_dtype),
        "weights": model.weights.astype(float_dtype),
        "kintree_table": np.stack([model.parents, np.arange(model.n_joints)]).astype(np.int64),
        "f": model.faces.astype(np.int32 if model.n_vertices < 2**31 else np.int64),
        "joint_names": np.array(model.joint_names),
        "up_axis": np.array(model.up_axis),
        "name": np.array(model.name),
    }
    if model.posedirs is not None:
        arrays["posedirs"] = model.posedirs.astype(float_dtype)
    if model.J_template is not None and model.J_shapedirs is not None:
        arrays["J_template"] = model.J_template.astype(float_dtype)
        arrays["J_shapedirs"] = model.J_shapedirs.astype(float_dtype)
    if model.J_regressor is not None:
        if scipy.sparse.issparse(model.J_regressor):
            csr = scipy.sparse.csr_matrix(model.J_regressor)
            arrays["J_regressor_data"] = csr.data.astype(float_dtype)
            arrays["J_regressor_indices"] = csr.indices.astype(np.int64)
            arrays["J_regressor_indptr"] = csr.indptr.astype(np.int64)
            arrays["J_regressor_shape"] = np.array(csr.shape, dtype=np.int64)
            arrays["J_regressor_format"] = np.array("csr")
        else:
            arrays["J_regressor"] = np.asarray(model.J_regressor).astype(float_dtype)
    if model.keypoint_regressor is not None:
        arrays["keypoint_regressor"] = model.keypoint_regressor.astype(float_dtype)
        arrays["keypoint_names"] = np.array(model.keypoint_names)
    if model.phenotype_to_betas is not None:
        arrays["phenotype_to_betas"] = model.phenotype_to_betas.astype(np.float64)
        arrays["phenotype_names"] = np.array(model.phenotype_names)
    if model.phenotype_default is not None:
        arrays["phenotype_default"] = model.phenotype_default.astype(np.float64)
    write_npz_deterministic(path, arrays)


def write_npz_deterministic(path: str | Path, arrays: Mapping[str, np.ndarray]) -> None:
    """``np.savez_compressed`` with reproducible bytes (sorted keys, fixed zip timestamps)."""
    with zipfile.ZipFile(Path(path), "w") as zf:
        for key in sorted(arrays):
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.require(arrays[key], requirements="C"), allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, buf.getvalue(), compresslevel=9)
