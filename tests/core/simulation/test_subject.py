"""Subjects, clothing offsets and virtual MHAD-like markers."""

from __future__ import annotations

import numpy as np
import pytest

from kinemesh_core.body_model import forward, load_default, shaped_vertices, synthetic_smpl_like
from kinemesh_core.simulation.markers import (
    MHAD_MARKER_NAMES,
    MarkerSet,
    marker_positions,
    marker_trajectories,
    markers_from_surface,
    mhad_marker_set,
)
from kinemesh_core.simulation.motion import make_motion
from kinemesh_core.simulation.subject import (
    ClothingSpec,
    Garment,
    Subject,
    clothing_offsets,
    clothing_offsets_over_time,
    subject_from_phenotype,
)
from kinemesh_core.simulation.subject import _adjacency as mesh_adjacency


@pytest.fixture(scope="module")
def model():
    return synthetic_smpl_like()


@pytest.fixture(scope="module")
def default_model():
    return load_default()


def _dominant(model):
    return np.array(model.joint_names)[np.argmax(model.weights, axis=1)]


@pytest.mark.parametrize(
    ("spec", "covered", "bare"),
    [
        (
            ClothingSpec(shirt=0.03),
            {"spine2", "spine3", "left_collar"},
            {"head", "left_knee", "left_wrist", "left_ankle"},
        ),
        (ClothingSpec(shirt=0.006), {"spine2", "spine3"}, {"head", "left_hip", "left_knee"}),
        (ClothingSpec(shorts=0.012), {"left_hip", "right_hip"}, {"spine3", "left_knee", "left_ankle", "head"}),
        (ClothingSpec(trousers=0.01), {"left_hip", "left_knee", "right_knee"}, {"spine3", "head", "left_elbow"}),
    ],
)
def test_clothing_offsets_regions_bounds_and_smoothness(model, spec, covered, bare):
    b = np.zeros(model.n_betas)
    d = clothing_offsets(model, b, spec, seed=3)
    assert d.shape == (model.n_vertices,) and np.all(np.isfinite(d))
    assert d.min() >= 0.0, f"negative offset {d.min()}"
    assert d.max() <= spec.max_offset_m() + 1e-12, f"max {d.max()} > {spec.max_offset_m()}"
    g = spec.garments[0]
    dom = _dominant(model)
    for j in covered:
        frac = float((d[dom == j] > 0).mean())
        assert frac > 0.8, f"{g.kind}: only {frac:.0%} of {j} covered"
        assert np.median(d[dom == j]) >= 0.9 * g.looseness_m, f"{g.kind}: median offset on {j} below looseness"
    for j in bare:
        assert np.all(d[dom == j] == 0.0), f"{g.kind}: bare {j} has offsets up to {d[dom == j].max()}"
    # Smooth: along any mesh edge the offset changes by less than the edge length (no cliffs at hems).
    A = mesh_adjacency(np.asarray(model.faces), model.n_vertices).tocoo()
    v = model.v_template
    slope = np.abs(d[A.row] - d[A.col]) / np.linalg.norm(v[A.row] - v[A.col], axis=1)
    assert slope.max() < 1.0, f"offset slope {slope.max():.2f} m/m along an edge (bound 1)"
    assert np.array_equal(d, clothing_offsets(model, b, spec, seed=3)), "not deterministic"


def test_bare_and_garment_validation(model):
    assert np.all(clothing_offsets(model, None, ClothingSpec()) == 0.0)
    with pytest.raises(ValueError, match="valid"):
        Garment("cape", 0.01)
    with pytest.raises(ValueError, match=r"clothing.shirt"):
        ClothingSpec(shirt=0.5)
    with pytest.raises(ValueError, match="unknown fields"):
        ClothingSpec.from_dict({"hat": 0.01})
    spec = ClothingSpec.from_dict(
        {"garments": [{"kind": "loose_shirt", "looseness_m": 0.02, "fold_amplitude_m": 0.01}]}
    )
    assert spec.garments[0].kind == "loose_shirt"
    assert ClothingSpec(shirt=0.03).garments[0].kind == "loose_shirt"
    assert ClothingSpec(shirt=0.005).garments[0].kind == "tight_shirt"


def test_loose_shirt_has_folds_and_sways(model):
    spec = ClothingSpec((Garment("loose_shirt", 0.02, 0.015, 10.0),))
    d = clothing_offsets(model, None, spec)
    sel = d > 0
    assert np.std(d[sel]) > 0.002, "no fold pattern"
    dt = clothing_offsets_over_time(model, None, spec, np.array([0.0, 0.6, 1.2]))
    assert dt.shape == (3, model.n_vertices) and dt.min() >= 0.0
    assert np.all(dt[:, ~sel] == 0.0), "sway leaked onto bare skin"
    assert np.allclose(dt[0], d)
    change = np.abs(dt[1] - dt[0]).max()
    assert 0.0005 < change < 0.015, f"sway changes offsets by {change * 1000:.1f} mm"


def test_subject_from_phenotype(model, default_model):
    with pytest.raises(ValueError, match="no phenotype map"):
        subject_from_phenotype(model, {"height": 0.5})
    tall = subject_from_phenotype(default_model, {"gender": "male", "height": 0.9}, name="tall")
    short = subject_from_phenotype(default_model, {"gender": "female", "height": 0.1})
    assert isinstance(tall, Subject) and tall.name == "tall" and tall.betas.shape == (default_model.n_betas,)
    h_tall = np.ptp(forward(default_model, tall.betas).vertices[:, 1])
    h_short = np.ptp(forward(default_model, short.betas).vertices[:, 1])
    assert h_tall > h_short + 0.1, f"heights {h_tall:.3f} vs {h_short:.3f} m"
    # Same height setting: anny's male body (gender 0) is the taller one.
    man = subject_from_phenotype(default_model, {"gender": "male", "height": 0.5})
    woman = subject_from_phenotype(default_model, {"gender": "female", "height": 0.5})
    h_man = np.ptp(forward(default_model, man.betas).vertices[:, 1])
    h_woman = np.ptp(forward(default_model, woman.betas).vertices[:, 1])
    assert h_man > h_woman + 0.05, f"male {h_man:.3f} m should be taller than female {h_woman:.3f} m"
    with pytest.raises(ValueError, match="unknown phenotype"):
        subject_from_phenotype(default_model, {"shoe_size": 0.5})
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        subject_from_phenotype(default_model, {"height": 1.8})


def test_mhad_markers_lie_on_the_surface_at_their_offset(model):
    ms = mhad_marker_set(model, None)
    assert len(ms) == 43 and ms.names == MHAD_MARKER_NAMES
    ext = {n for n, e in zip(ms.names, ms.extremity, strict=True) if e}
    assert {"LWRA", "RFIN", "LHEE", "RTOE", "LMT5"} <= ext and "LKNE" not in ext and "C7" not in ext
    motion = make_motion("squat")
    t = np.array([0.0, 1.2, 2.0])
    poses, transl = motion.sample(model, None, t)
    fast = marker_positions(model, None, ms, poses, transl)
    for i in range(t.size):
        pb = forward(model, None, poses[i], transl[i])
        full = markers_from_surface(model.faces, pb.vertices, pb.normals, ms)
        assert np.abs(full - fast[i]).max() < 1e-9
        # Distance from the surface point (barycentric) along the normal equals the skin offset.
        tri = pb.vertices[model.faces[ms.face_ids]]
        on = np.einsum("mk,mkc->mc", ms.barycentric, tri)
        dist = np.linalg.norm(fast[i] - on, axis=1)
        assert np.allclose(dist, ms.skin_offset_m, atol=1e-12)
        # Outwards: the marker is on the outer side of its face.
        fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        assert np.all(np.einsum("mc,mc->m", fast[i] - on, fn) > 0)
    # Sided markers are mirror images on the symmetric model at rest.
    pb = forward(model, None, None)
    rest = markers_from_surface(model.faces, pb.vertices, pb.normals, ms)
    for n in ("SHO", "ELB", "KNE", "ANK", "ASI"):
        L, R = rest[ms.index("L" + n)], rest[ms.index("R" + n)]
        assert np.allclose(L * [-1, 1, 1], R, atol=2e-3), f"{n}: {L} vs {R}"


def test_a_marker_whose_ray_misses_goes_on_the_nearest_skin(model):
    # A fitted shape of the synthetic model (beta_1 = -1) leaves the left heel's anchor outside the foot: its ray
    # meets no face. The marker goes on the foot's vertex nearest the anchor, so exports of such a take work.
    betas = np.zeros(model.n_betas)
    betas[1] = -1.0
    ms = mhad_marker_set(model, betas)
    i = ms.index("LHEE")
    assert np.count_nonzero(ms.barycentric[i]) == 1, "this test can fail: the heel's ray hit a face"
    v = shaped_vertices(model, betas)[model.faces[ms.face_ids[i]][np.argmax(ms.barycentric[i])]]
    left_foot = [model.joint_names.index(n) for n in ("left_ankle", "left_foot")]
    assert model.weights[model.faces[ms.face_ids[i]]][:, left_foot].sum(axis=1).mean() >= 0.25
    ankle = forward(model, betas).joints[model.joint_names.index("left_ankle")]
    assert np.linalg.norm(v - ankle) < 0.15, f"the heel marker {np.linalg.norm(v - ankle):.3f} m from the ankle"
    assert len(ms) == 43 and np.all(np.isfinite(ms.barycentric))


def test_marker_trajectories_at_480_hz(model):
    ms = mhad_marker_set(model, None)
    t, pos = marker_trajectories(model, None, ms, make_motion("kick"), rate_hz=480.0)
    assert np.allclose(np.diff(t), 1 / 480) and pos.shape == (t.size, 43, 3)
    assert np.all(np.isfinite(pos))
    speed = np.linalg.norm(np.diff(pos, axis=0), axis=-1) * 480
    assert speed[:, ms.index("RANK")].max() > 9.0 and speed[:, ms.index("C7")].max() < 3.0
    with pytest.raises(ValueError, match="MarkerSet"):
        MarkerSet(("A",), np.array([0]), np.array([[0.5, 0.5]]), np.array([0.0]), np.array([False]))


def test_default_model_markers_and_clothing(default_model):
    m = default_model
    ms = mhad_marker_set(m, None)
    pb = forward(m, None, make_motion("static_a_pose").sample(m, None, np.array([0.0]))[0][0])
    pos = markers_from_surface(m.faces, pb.vertices, pb.normals, ms)
    z = {n: p[2] for n, p in zip(ms.names, pos, strict=True)}  # world z up (root rotation applied)
    assert z["LFHD"] > z["C7"] > z["STRN"] > z["LASI"] > z["LKNE"] > z["LANK"] > z["LHEE"] - 0.05
    d = clothing_offsets(m, None, ClothingSpec(shirt=0.03, shorts=0.01))
    dom = _dominant(m)
    assert np.all(d[dom == "head"] == 0) and np.all(d[dom == "left_ankle"] == 0)
    assert (d[dom == "spine2"] > 0).mean() > 0.9 and (d[dom == "left_hip"] > 0).mean() > 0.3
    A = mesh_adjacency(np.asarray(m.faces), m.n_vertices).tocoo()
    slope = np.abs(d[A.row] - d[A.col]) / np.linalg.norm(m.v_template[A.row] - m.v_template[A.col], axis=1)
    # A 3 cm loose shirt (4.9 cm at most) ramps to 0 over its hems: steepest edge measured 1.34 m/m.
    assert slope.max() < 1.5, f"offset slope {slope.max():.2f} m/m along an edge (bound 1.5)"
