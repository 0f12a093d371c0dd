"""Segment inertial parameters of the default body: the closed segments add up to the whole mesh, masses follow
the densities or a known total, and the proportions are those of a human body (de Leva's tables)."""

from __future__ import annotations

import numpy as np
import pytest

from kinemesh_core.biomechanics import SEGMENTS, body_segment_parameters, mesh_mass_properties, segment_mesh
from kinemesh_core.body_model import forward, load_default


@pytest.fixture(scope="module")
def model():  # type: ignore[no-untyped-def]
    return load_default()


def test_segments_sum_to_the_whole_mesh_at_rest_and_posed(model) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(3)
    betas = 0.8 * rng.normal(size=model.n_betas)
    bsip = body_segment_parameters(model, betas)
    total = sum(s.volume_m3 for s in bsip.segments)
    assert abs(total / bsip.mesh_volume_m3 - 1.0) < 0.02
    assert all(s.volume_m3 > 0 and s.mass_kg > 0 for s in bsip.segments)
    # Posed (a squat with arms raised): the same closed segments still add up to the posed mesh.
    pose = np.zeros((model.n_joints, 3))
    names = model.joint_names
    for j, v in {"left_hip": (-1.2, 0, 0), "left_knee": (1.4, 0, 0), "right_shoulder": (0, 0, 1.0)}.items():
        pose[names.index(j)] = v
    v = forward(model, betas, pose).vertices
    seg = segment_mesh(model)
    vol, _ = seg.centroids(v)
    whole = mesh_mass_properties(v, model.faces).volume_m3
    assert abs(vol.sum() / whole - 1.0) < 0.02


def test_masses_follow_the_densities_or_a_known_total(model) -> None:  # type: ignore[no-untyped-def]
    free = body_segment_parameters(model, None)
    dens = {s.name: s.density_kg_m3 for s in SEGMENTS}
    for s in free.segments:
        assert s.mass_kg == pytest.approx(s.volume_m3 * dens[s.name])
    assert free.mass_source == "densities" and free.total_mass_kg == pytest.approx(free.masses_kg.sum())
    known = body_segment_parameters(model, None, mass_kg=70.0)
    assert known.mass_source == "profile" and known.masses_kg.sum() == pytest.approx(70.0)
    np.testing.assert_allclose(known.masses_kg / 70.0, free.masses_kg / free.total_mass_kg)
    np.testing.assert_allclose(known.com_m(), free.com_m())
    with pytest.raises(ValueError, match="positive"):
        body_segment_parameters(model, None, mass_kg=-1.0)


def test_segment_proportions_are_human(model) -> None:  # type: ignore[no-untyped-def]
    bsip = body_segment_parameters(model, None)
    pct = bsip.mass_percent()
    # de Leva (male): trunk 43.5, thigh 14.2, head 6.9, shank 4.3, upper arm 2.7, forearm 1.6, foot 1.4, hand 0.6 %.
    assert 38 < pct["trunk"] < 55 and 9 < pct["femur"] < 17 and 4 < pct["head"] < 9
    assert 3 < pct["tibia"] < 6 and 1.5 < pct["humerus"] < 4 and 0.8 < pct["forearm"] < 2.5
    assert 0.8 < pct["foot"] < 2.5 and 0.3 < pct["hand"] < 1.0
    assert sum(pct.values()) + sum(pct[k] for k in pct if k not in ("head", "trunk")) == pytest.approx(100.0)
    com = bsip.com_percent_from_proximal()
    assert all(20 < v < 65 for v in com.values()), com
    for s in bsip.segments:  # a physical inertia: symmetric, positive, triangle inequality
        ev = np.linalg.eigvalsh(s.inertia_kg_m2)
        assert ev.min() > 0 and ev[0] + ev[1] >= ev[2] * (1 - 1e-9), s.name
    # The whole-body CoM of the standing A-pose sits at the hips' height or a little above, between the hips.
    z_hip = 0.5 * (bsip.segment("femur_l").origin_m + bsip.segment("femur_r").origin_m)
    c = bsip.com_m()
    assert abs(c[0] - z_hip[0]) < 0.02 and -0.02 < c[1] - z_hip[1] < 0.15


def test_offsets_add_their_volume(model) -> None:  # type: ignore[no-untyped-def]
    bare = body_segment_parameters(model, None)
    dressed = body_segment_parameters(model, None, offsets=np.full(model.n_vertices, 0.01))
    assert dressed.mesh_volume_m3 > bare.mesh_volume_m3 * 1.05
