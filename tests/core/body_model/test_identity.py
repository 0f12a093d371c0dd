"""Model identity (name + content-hash version), known shapes on disk, and the one resolver of a session's model."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import kinemesh_core.body_model as bm

# The default model's version: a hash of its arrays, the same on every run. It changes only with the model file
# (then every stored shape of the old model is, rightly, no longer used with it).
DEFAULT_VERSION = "1e4922fe27a6"


def test_the_default_models_version_is_stable() -> None:
    mid = bm.load_default().identity
    assert mid.version == DEFAULT_VERSION and mid.name.startswith("kinemesh-default"), mid
    assert bm.model_identity(bm.load_default()) is mid, "computed once per model"


def test_the_version_follows_the_arrays_not_the_name_or_precision(tmp_path: Path) -> None:
    m = bm.synthetic_smpl_like()
    assert m.identity == bm.synthetic_smpl_like().identity, "rebuilt: same id"
    assert m.identity.version != bm.synthetic_smpl_like(seed=1).identity.version
    assert m.identity.version != bm.synthetic_smpl_like(n_betas=4).identity.version
    p = tmp_path / "m.npz"
    bm.save_model(m, p, float_dtype=np.float32)
    back = bm.load_model(p)
    assert back.identity.version == m.identity.version, "a float32 copy of the file is the same model"
    renamed = bm.model_from_arrays({**np.load(p), "name": np.array("renamed")}, source=str(p))
    assert renamed.identity.name == "renamed" and renamed.identity.same_model(m.identity)


def test_model_id_text_and_dict_round_trip() -> None:
    mid = bm.synthetic_smpl_like().identity
    assert bm.ModelId.parse(str(mid)) == mid and bm.ModelId.from_dict(mid.to_dict()) == mid
    bare = bm.ModelId.parse("kinemesh-default (anny 0.6.2, 7000 vertices, 32 betas)")
    assert bare.version == "" and not bare.same_model(bare), "an unknown version matches no model"
    with pytest.raises(ValueError, match="12 lower-case hex"):
        bm.ModelId("m", "xyz")


def test_known_shape_usable_only_with_its_model(tmp_path: Path) -> None:
    m = bm.synthetic_smpl_like()
    shape = bm.KnownShape(np.linspace(-0.5, 0.5, m.n_betas), m.identity)
    assert shape.usable_with(m) == ""
    assert "not used" in shape.usable_with(bm.synthetic_smpl_like(seed=2))
    assert "no model version" in bm.KnownShape(shape.betas, bm.ModelId(m.name)).usable_with(m)
    assert bm.read_known_shape(tmp_path) is None
    bm.write_known_shape(tmp_path, shape, source="athlete 1")
    back = bm.read_known_shape(tmp_path)
    assert back is not None and back.model == m.identity and np.array_equal(back.betas, shape.betas)
    (tmp_path / bm.KNOWN_SHAPE_FILE).write_text("[1, 2]")
    with pytest.raises(ValueError, match="delete it"):
        bm.read_known_shape(tmp_path)


def _sim_session(root: Path, model_id: str) -> Path:
    (root / "truth").mkdir(parents=True)
    (root / "truth" / "truth.json").write_text(json.dumps({"format": "kinemesh-truth", "body_model": {"id": model_id}}))
    return root


def test_resolve_body_model(tmp_path: Path) -> None:
    assert bm.resolve_body_model()[1] == "default"
    assert bm.resolve_body_model("synthetic")[0].identity == bm.synthetic_smpl_like().identity
    p = tmp_path / "m.npz"
    bm.save_model(bm.synthetic_model(), p)
    assert bm.resolve_body_model(p)[1] == str(p)
    assert bm.resolve_body_model("auto", session_dir=tmp_path)[1] == "default", "nothing recorded: the fallback"
    assert bm.resolve_body_model(None, session_dir=tmp_path, fallback=str(p))[1] == str(p)
    syn = _sim_session(tmp_path / "syn", "synthetic-smpl-like (seed 0)")
    assert bm.resolve_body_model("auto", session_dir=syn, fallback=str(p))[1] == "synthetic"
    assert bm.resolve_body_model("default", session_dir=syn)[1] == "default", "an explicit spec wins"
    dft = _sim_session(tmp_path / "dft", "kinemesh-default (anny 0.6.2, 7000 vertices, 32 betas)")
    assert bm.resolve_body_model("auto", session_dir=dft)[1] == "default"
    odd = _sim_session(tmp_path / "odd", "my-scan-model")
    with pytest.raises(bm.ModelFileError, match="pass its model file"):
        bm.resolve_body_model("auto", session_dir=odd)
    with pytest.raises(bm.ModelFileError, match="unknown body model 'smpl'"):
        bm.resolve_body_model("smpl")
    with pytest.raises(bm.ModelFileError, match="no such model file"):
        bm.resolve_body_model(tmp_path / "missing.pkl")
