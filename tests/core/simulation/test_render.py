"""Simulated sensor rendering: geometry against analytic depth, noise statistics, markers, colour, pool."""

from __future__ import annotations

import numpy as np
import pytest

from kinemesh_core.marker_grid import MarkerGrid
from kinemesh_core.simulation.render import (
    Box,
    FrameRenderer,
    RendererSpec,
    RenderJob,
    RenderOptions,
    RenderPool,
    StaticScene,
    render_job,
)
from kinemesh_core.simulation.sensor import axial_sigma_m, look_at, make_sensor, noise_model
from kinemesh_core.transforms import apply_transform, invert_transform

EMPTY = StaticScene(floor_size_m=30.0, floor_center_xy=(0.0, 0.0))


def analytic_floor_depth(sensor, T_world_camera):
    """z-depth (H, W) of the plane z = 0 per pixel, and the incidence angle; NaN where the ray misses."""
    rays = sensor.depth.pixel_grid_rays()
    d_w = rays @ T_world_camera[:3, :3].T
    o_z = T_world_camera[2, 3]
    with np.errstate(divide="ignore"):
        s = -o_z / d_w[..., 2]
    s = np.where(s > 0, s, np.nan)
    cos = np.abs(d_w[..., 2]) / np.linalg.norm(d_w, axis=-1)
    return s, np.arccos(cos)


def sphere(center, radius, subdivisions=3):
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(m.vertices) + np.asarray(center), np.asarray(m.faces)


def test_axial_sigma_matches_design_table():
    n2 = noise_model("kinect_v2")
    got = axial_sigma_m(n2, [1.0, 2.0, 3.0, 4.0]) * 1e3
    np.testing.assert_allclose(got, [1.3, 1.7, 2.7, 4.3], atol=1e-9)
    assert axial_sigma_m(n2, 2.0, np.radians(70)) > 3 * axial_sigma_m(n2, 2.0, 0.0), "grazing angle is noisier"
    n1 = noise_model("kinect_v1")
    np.testing.assert_allclose(axial_sigma_m(n1, 2.4) * 1e3, 1.2 + 1.9 * 4.0, rtol=1e-12)
    assert np.all(axial_sigma_m(noise_model("ideal"), [1.0, 3.0], 0.3) == 0)


def test_make_sensor_varies_per_unit_and_is_reproducible():
    a, b, a2 = make_sensor("kinect_v2", seed=1), make_sensor("kinect_v2", seed=2), make_sensor("kinect_v2", seed=1)
    assert a.depth == a2.depth and a.bias_mm == a2.bias_mm and np.array_equal(a.T_depth_color, a2.T_depth_color)
    assert a.depth != b.depth
    for s in (a, b):
        assert abs(s.depth.fx / 365.0 - 1) <= 0.02 + 1e-12, f"fx {s.depth.fx} within 2 % of 365"
        assert abs(s.color.fx / 1081.37 - 1) <= 0.02 + 1e-12
        assert (s.depth.width, s.depth.height, s.color.width, s.color.height) == (512, 424, 1920, 1080)
        assert 0.04 < s.T_depth_color[0, 3] < 0.065, f"colour camera ~5 cm along x, got {s.T_depth_color[:3, 3]}"
        assert abs(s.bias_mm) <= 6.0
    ideal = make_sensor("ideal", seed=3)
    assert ideal.depth.fx == 365.0 and not ideal.depth.has_distortion and ideal.bias_mm == 0.0
    v1 = make_sensor("kinect_v1", seed=3)
    assert (v1.depth.width, v1.depth.height) == (640, 480) and v1.noise.n_sub_exposures == 1
    with pytest.raises(ValueError, match="sensor kind"):
        make_sensor("kinect_v3", seed=0)


def test_ideal_tilted_floor_matches_analytic_depth():
    sensor = make_sensor("ideal", seed=0)
    T = look_at([0.0, -2.0, 1.8], [0.0, 0.5, 0.0])
    fr = FrameRenderer(sensor, T, EMPTY).render(None, None, rng=np.random.default_rng(0), with_color=False)
    s, _ = analytic_floor_depth(sensor, T)
    expect_valid = np.isfinite(s) & (s >= 0.5) & (s <= 4.5)
    got = fr.depth_mm.astype(np.float64) / 1000.0
    ok = expect_valid & (fr.depth_mm > 0)
    # the exact range boundary can flip by quantisation: tolerate a thin band of disagreement
    assert np.mean(ok == expect_valid) > 0.998, "validity follows the 0.5-4.5 m range"
    err = np.abs(got[ok] - s[ok])
    assert err.max() < 0.5e-3 + 1e-6, f"ideal depth within quantisation, max error {err.max() * 1e3:.3f} mm"
    np.testing.assert_allclose(fr.depth_true_m[ok], s[ok], atol=2e-5)


def test_ideal_box_face_matches_analytic_depth():
    sensor = make_sensor("ideal", seed=0)
    box = Box((3.0, 0.0, 1.0), (1.0, 1.2, 2.0))  # face toward the camera at x = 2.5
    scene = StaticScene(floor_size_m=30.0, floor_center_xy=(0.0, 0.0), boxes=(box,))
    T = look_at([0.0, 0.0, 1.0], [3.0, 0.0, 1.0])  # optical axis along +x, face-on, 2.5 m away
    fr = FrameRenderer(sensor, T, scene).render(None, None, rng=np.random.default_rng(0), with_color=False)
    K = sensor.depth
    # pixels that see the face: |y| < 0.6, |z - 1| < 1 on the plane x = 2.5 -> |u - cx| < fx * 0.6 / 2.5
    u_half, v_half = K.fx * 0.6 / 2.5, K.fy * 1.0 / 2.5
    uu, vv = np.meshgrid(np.arange(K.width), np.arange(K.height))
    inner = (np.abs(uu - K.cx) < u_half - 2) & (np.abs(vv - K.cy) < v_half - 2)
    assert inner.sum() > 10000
    d = fr.depth_mm[inner].astype(np.float64)
    assert np.abs(d - 2500.0).max() <= 0.5, f"box face at 2.5 m, got {d.min()}..{d.max()} mm"
    outside = (np.abs(uu - K.cx) > u_half + 2) & (vv < K.cy)  # beside the box, above the horizon: nothing
    assert np.all(fr.depth_mm[outside] == 0)


def test_kinect_v2_box_face_within_modelled_noise():
    yaw = np.radians(25)
    sensor = make_sensor("kinect_v2", seed=6, distortion=False)
    box = Box((3.0, 0.0, 1.0), (1.0, 1.2, 2.0), yaw_rad=yaw)  # front face turned 25 deg from the axis
    scene = StaticScene(floor_size_m=30.0, floor_center_xy=(0.0, 0.0), boxes=(box,))
    T = look_at([0.0, 0.0, 1.0], [3.0, 0.0, 1.0])
    out = FrameRenderer(sensor, T, scene).render(None, None, rng=np.random.default_rng(4), with_color=False)
    # analytic depth of the front face's plane along every pixel ray (camera frame, rays with z = 1)
    R = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    T_cw = invert_transform(T)
    n_cam = T_cw[:3, :3] @ (R @ [-1.0, 0.0, 0.0])
    p_cam = apply_transform(T_cw, (np.array([3.0, 0.0, 1.0]) + R @ [-0.5, 0.0, 0.0])[None])[0]
    rays = sensor.depth.pixel_grid_rays()
    plane = (n_cam @ p_cam) / (rays @ n_cam)
    true = out.depth_true_m.astype(np.float64)
    face = np.abs(true - plane) < 1e-4  # pixels that see the front face
    import cv2

    face = cv2.erode(face.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)  # away from its edges
    assert face.sum() > 5000, f"the front face covers {face.sum()} pixels"
    theta = np.arccos(np.abs(rays @ n_cam) / np.linalg.norm(rays, axis=-1))
    sig = np.sqrt(axial_sigma_m(sensor.noise, plane, theta) ** 2 + (1e-3) ** 2 / 12)  # + mm quantisation
    d = out.depth_mm.astype(np.float64) / 1000.0
    assert np.all(d[face] > 0), "a 25-degree face well inside the range is valid"
    z = (d[face] - plane[face] - 1e-3 * sensor.bias_mm) / sig[face]
    assert abs(z.mean()) < 0.1 and abs(z.std() - 1) < 0.2, f"normalised residuals {z.mean():.3f} +- {z.std():.3f}"
    assert np.mean(np.abs(z) > 5) < 1e-3, "no gross outliers away from edges"


@pytest.mark.parametrize(
    ("kind", "height"), [("kinect_v2", 1.0), ("kinect_v2", 2.0), ("kinect_v2", 3.0), ("kinect_v1", 2.0)]
)
def test_noise_sigma_matches_model(kind, height):
    sensor = make_sensor(kind, seed=5, distortion=False)
    T = look_at([0.0, 0.0, height], [0.0, 0.0, 0.0], up_world=(0.0, 1.0, 0.0))  # face-on floor
    fr = FrameRenderer(sensor, T, EMPTY)
    K = sensor.depth
    rng = np.random.default_rng(1)
    resid, sig2 = [], []
    s, theta = analytic_floor_depth(sensor, T)
    win = (slice(int(K.cy) - 60, int(K.cy) + 60), slice(int(K.cx) - 60, int(K.cx) + 60))
    for _ in range(3):
        out = fr.render(None, None, rng=rng, with_color=False)
        d = out.depth_mm[win].astype(np.float64) / 1000.0
        assert np.all(d > 0)
        resid.append(d - s[win])
        sig2.append(axial_sigma_m(sensor.noise, s[win], theta[win]) ** 2)
    r = np.concatenate([x.ravel() for x in resid])
    assert abs(r.mean() * 1e3 - sensor.bias_mm) < 0.2, f"mean offset {r.mean() * 1e3:.2f} mm = bias {sensor.bias_mm}"
    measured = r.std()
    model = np.sqrt(np.mean(np.concatenate([x.ravel() for x in sig2])) + (1e-3) ** 2 / 12)  # + mm quantisation
    assert abs(measured / model - 1) < 0.2, (
        f"sigma at {height} m: measured {measured * 1e3:.3f}, model {model * 1e3:.3f} mm"
    )


def test_grazing_and_out_of_range_pixels_are_invalid():
    sensor = make_sensor("kinect_v2", seed=2)
    T = look_at([0.0, 0.0, 0.45], [0.0, 5.0, 0.2])  # low camera: the floor recedes to grazing incidence
    out = FrameRenderer(sensor, T, EMPTY).render(None, None, rng=np.random.default_rng(0), with_color=False)
    s, theta = analytic_floor_depth(sensor, T)
    grazing = np.isfinite(s) & (np.degrees(theta) > 80.5)
    far = np.isfinite(s) & (s > 4.6)
    assert grazing.sum() > 1000 and far.sum() > 1000
    for name, m in (("grazing", grazing), ("far", far)):
        assert np.all(out.depth_mm[m] == 0), f"{name} pixels must be invalid, {np.sum(out.depth_mm[m] > 0)} are not"
    good = np.isfinite(s) & (np.degrees(theta) < 70) & (s > 0.55) & (s < 4.4)
    assert good.sum() > 1000
    assert np.mean(out.depth_mm[good] > 0) > 0.97, "ordinary floor pixels are valid"
    T_near = look_at([0.0, 0.0, 0.42], [0.0, 0.0, 0.0], up_world=(0.0, 1.0, 0.0))  # floor closer than 0.5 m
    near = FrameRenderer(sensor, T_near, EMPTY).render(None, None, rng=np.random.default_rng(0), with_color=False)
    assert np.all(near.depth_mm == 0), f"{np.count_nonzero(near.depth_mm)} pixels closer than 0.5 m are valid"


def _marker_setup(kind):
    grid = MarkerGrid(spacing_m=0.5, rows=5, cols=5, marker_diameter_m=0.04)
    scene = StaticScene.from_marker_grid(grid)
    sensor = make_sensor(kind, seed=4)
    T = look_at([1.0, -0.6, 2.2], [1.0, 1.0, 0.0])
    return grid, scene, sensor, T


@pytest.mark.parametrize(("kind", "tol_px"), [("ideal", 0.5), ("kinect_v2", 0.6)])
def test_markers_are_bright_blobs_at_their_projections(kind, tol_px):
    """Blob centroids sit at the projected marker centres (with lens distortion and IR noise on Kinect v2)."""
    grid, scene, sensor, T = _marker_setup(kind)
    out = FrameRenderer(sensor, T, scene).render(None, None, rng=np.random.default_rng(0), with_color=False)
    ir = out.ir.astype(np.float64)
    pts_cam = apply_transform(invert_transform(T), grid.all_points_world())
    uv = sensor.depth.project(pts_cam)
    inside = (uv[:, 0] > 8) & (uv[:, 0] < 503) & (uv[:, 1] > 8) & (uv[:, 1] < 415)
    assert inside.sum() >= 20
    errs = []
    for u, v in uv[inside]:
        iu, iv = round(u), round(v)
        w = ir[iv - 7 : iv + 8, iu - 7 : iu + 8]
        bg = np.median(np.concatenate([w[0], w[-1], w[:, 0], w[:, -1]]))
        assert w.max() >= sensor.noise.ir_saturation, "retro-reflective markers saturate the IR"
        assert w.max() > 20 * bg
        excess = np.clip(w - bg, 0, None)
        excess[excess < 0.02 * excess.max()] = 0
        yy, xx = np.mgrid[iv - 7 : iv + 8, iu - 7 : iu + 8]
        cu, cv = (excess * xx).sum() / excess.sum(), (excess * yy).sum() / excess.sum()
        errs.append(np.hypot(cu - u, cv - v))
    assert max(errs) < tol_px, f"IR blob centroid within {tol_px} px of the projected centre, worst {max(errs):.3f} px"


def test_marker_depth_is_unreliable_on_kinect_v2():
    grid, scene, sensor, T = _marker_setup("kinect_v2")
    out = FrameRenderer(sensor, T, scene).render(None, None, rng=np.random.default_rng(0), with_color=False)
    uv = sensor.depth.project(apply_transform(invert_transform(T), grid.all_points_world()))
    px = np.rint(uv).astype(int)
    ok = (px[:, 0] >= 0) & (px[:, 0] < 512) & (px[:, 1] >= 0) & (px[:, 1] < 424)
    centre_depth = out.depth_mm[px[ok, 1], px[ok, 0]]
    assert np.mean(centre_depth == 0) > 0.4, "most marker centres carry no depth"
    s, _ = analytic_floor_depth(sensor, T)
    valid = centre_depth > 0
    bias = centre_depth[valid] - 1000 * s[px[ok, 1], px[ok, 0]][valid]
    assert np.all(bias > 0), "the remaining marker depths are biased away from the sensor"


def test_colour_frame_decodes_and_shows_body_where_it_projects():
    import cv2

    sensor = make_sensor("kinect_v2", seed=7)
    T = look_at([0.0, -2.5, 1.5], [0.0, 0.0, 0.9])
    v, f = sphere([0.0, 0.0, 1.0], 0.3)
    red = np.tile([[0.9, 0.1, 0.1]], (v.shape[0], 1))
    fr = FrameRenderer(sensor, T, StaticScene.from_marker_grid(MarkerGrid()), RenderOptions(color_scale=0.25))
    out = fr.render(v, f, rng=np.random.default_rng(0), vertex_colors=red)
    assert out.color_jpeg is not None
    img = cv2.imdecode(np.frombuffer(out.color_jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (1080, 1920, 3)
    T_color_world = invert_transform(T @ sensor.T_depth_color)
    u, vv = sensor.color.project(apply_transform(T_color_world, np.array([[0.0, 0.0, 1.0]])))[0]
    b, g, r = img[round(vv) - 5 : round(vv) + 6, round(u) - 5 : round(u) + 6].reshape(-1, 3).mean(axis=0)
    assert r > 2 * g and r > 2 * b and r > 80, f"red body at its projection, got BGR {b:.0f} {g:.0f} {r:.0f}"
    # 0.35 m beside the sphere (at its depth): no red
    u2, v2 = sensor.color.project(apply_transform(T_color_world, np.array([[0.45, 0.0, 1.0]])))[0]
    b, g, r = img[round(v2) - 3 : round(v2) + 4, round(u2) - 3 : round(u2) + 4].reshape(-1, 3).mean(axis=0)
    assert r < 1.6 * g, f"no body beside it, got BGR {b:.0f} {g:.0f} {r:.0f}"
    # the depth camera sees the body too
    assert out.body_mask is not None and out.body_mask.sum() > 1000


def test_motion_blur_smears_edges_with_intermediate_depths():
    sensor = make_sensor("kinect_v2", seed=8)
    T = look_at([0.0, -2.0, 1.0], [0.0, 0.0, 1.0])
    box = Box((0.0, 2.0, 1.5), (6.0, 0.2, 3.0))  # a wall 3.9 m from the camera behind the body
    scene = StaticScene(floor_size_m=30.0, floor_center_xy=(0.0, 0.0), boxes=(box,))
    v, f = sphere([0.0, 0.0, 1.0], 0.25)
    fr = FrameRenderer(sensor, T, scene)
    still = fr.render(np.stack([v, v, v]), f, rng=np.random.default_rng(0), with_color=False)
    moving = fr.render(
        np.stack([v - np.array([0.06, 0, 0]), v, v + np.array([0.06, 0, 0])]),
        f,
        rng=np.random.default_rng(0),
        with_color=False,
    )

    def intermediate(out):
        cy = int(sensor.depth.cy)
        d = out.depth_mm[cy - 60 : cy + 60].astype(np.float64)  # rows where the wall hides the floor
        return int(np.sum((d > 2000 + 300) & (d < 3900 - 300)))

    assert intermediate(moving) > 3 * max(intermediate(still), 10), (
        f"fast motion adds intermediate depths: moving {intermediate(moving)}, still {intermediate(still)}"
    )


def test_render_validates_inputs():
    fr = FrameRenderer(make_sensor("ideal", seed=0), look_at([0, 0, 2.0], [0, 1.0, 0]), EMPTY)
    v, f = sphere([0, 1, 1], 0.2, subdivisions=1)
    with pytest.raises(ValueError, match="body_vertices_world"):
        fr.render(v[:, :2], f, rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="faces"):
        fr.render(v, f + 1000, rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="T_world_camera"):
        FrameRenderer(make_sensor("ideal", seed=0), np.eye(3), EMPTY)


def test_render_pool_matches_in_process_rendering():
    grid = MarkerGrid()
    scene = StaticScene.from_marker_grid(grid)
    specs = [
        RendererSpec(make_sensor("kinect_v2", seed=i), look_at([-1.0 + 3 * i, -1.5, 2.0], [1.5, 1.5, 0.8]), scene,
                     RenderOptions(color_scale=0.25))
        for i in range(2)
    ]  # fmt: skip
    v, f = sphere([1.5, 1.5, 1.0], 0.3)
    verts = np.stack([v, v + 0.01, v + 0.02]).astype(np.float32)
    jobs = [
        RenderJob(0, verts, seed=11),
        RenderJob(1, verts, seed=12, with_color=False),
        RenderJob(0, None, seed=13),
        RenderJob(1, verts[1], seed=14, with_color=False, keep_truth=False),
    ]
    with RenderPool(specs, faces=f, processes=2, prepare_color=False) as pool:
        got = pool.render_many(jobs)
    renderers = [s.build() for s in specs]
    for job, g in zip(jobs, got, strict=True):
        want = render_job(renderers[job.renderer], job, f)
        assert np.array_equal(g.depth_mm, want.depth_mm) and np.array_equal(g.ir, want.ir)
        assert g.color_jpeg == want.color_jpeg
        if not job.keep_truth:
            assert g.depth_true_m is None and g.body_mask is None
            continue
        assert g.depth_true_m is not None and want.depth_true_m is not None
        assert np.array_equal(g.depth_true_m, want.depth_true_m)
    assert got[0].color_jpeg is not None and got[1].color_jpeg is None
    assert np.count_nonzero(got[0].depth_mm) > 10000


def test_flying_pixels_appear_only_along_depth_edges():
    sensor = make_sensor("kinect_v2", seed=9)
    box = Box((0.0, 2.0, 0.75), (0.8, 0.8, 1.5))  # front face at y = 1.6 m, floor behind it
    wall = Box((0.0, 3.5, 1.5), (8.0, 0.2, 3.0))
    scene = StaticScene(floor_size_m=30.0, floor_center_xy=(0.0, 0.0), boxes=(box, wall))
    T = look_at([0.0, 0.0, 0.75], [0.0, 2.0, 0.75])
    fr = FrameRenderer(sensor, T, scene)
    out = fr.render(None, None, rng=np.random.default_rng(3), with_color=False)
    d = out.depth_mm.astype(np.float64) / 1000.0
    true = out.depth_true_m.astype(np.float64)
    err = np.abs(d - true)
    outlier = (d > 0) & (err > 0.05)
    outlier[int(sensor.depth.cy) - 3 :] = False  # below the horizon the grazing floor is legitimately noisy
    import cv2

    zmax = cv2.dilate(true.astype(np.float32), np.ones((3, 3), np.uint8))
    zmin = cv2.erode(true.astype(np.float32), np.ones((3, 3), np.uint8))
    edge = (zmax - zmin) > 0.05
    assert outlier.sum() > 50, f"flying pixels exist on the box's silhouette, got {outlier.sum()}"
    assert np.all(edge[outlier]), "every gross outlier lies on a depth edge"
    between = outlier & (d > zmin - 0.01) & (d < zmax + 0.01)
    assert np.mean(between[outlier]) > 0.95, "flying pixels lie between foreground and background depth"
    # noise-free Kinect v1 frame renders at its own resolution
    v1 = FrameRenderer(make_sensor("kinect_v1", seed=1), T, scene).render(None, None, rng=np.random.default_rng(0))
    assert v1.depth_mm.shape == (480, 640) and v1.color_jpeg is not None


def test_ir_follows_active_illumination_falloff():
    """IR amplitude of a face-on floor ~ albedo * cos / range^2: 4x darker at twice the distance."""
    sensor = make_sensor("ideal", seed=0)
    K = sensor.depth
    means = {}
    for h in (1.0, 2.0):
        T = look_at([0.0, 0.0, h], [0.0, 0.0, 0.0], up_world=(0.0, 1.0, 0.0))
        out = FrameRenderer(sensor, T, EMPTY).render(None, None, rng=np.random.default_rng(0), with_color=False)
        assert out.ir.dtype == np.uint16 and out.depth_mm.dtype == np.uint16 and out.ir.shape == (K.height, K.width)
        c = out.ir[int(K.cy) - 5 : int(K.cy) + 6, int(K.cx) - 5 : int(K.cx) + 6].astype(np.float64)
        means[h] = c.mean()
    expect = sensor.noise.ir_gain * EMPTY.floor_ir_albedo
    assert abs(means[1.0] / expect - 1) < 0.01, f"face-on floor at 1 m: {means[1.0]:.0f}, model {expect:.0f}"
    assert abs(means[1.0] / means[2.0] - 4.0) < 0.05, f"1 m / 2 m IR ratio {means[1.0] / means[2.0]:.3f}, expected 4"


def test_single_vertex_set_and_body_mask():
    sensor = make_sensor("kinect_v2", seed=10)
    T = look_at([0.0, -2.5, 1.2], [0.0, 0.0, 1.0])
    v, f = sphere([0.0, 0.0, 1.0], 0.3)
    fr = FrameRenderer(sensor, T, EMPTY)
    out = fr.render(v, f, rng=np.random.default_rng(0), with_color=False)  # (V, 3): one sub-exposure
    assert out.color_jpeg is None and out.body_mask is not None and out.depth_true_m is not None
    K = sensor.depth
    # body mask = the sphere's projected disc (radius fx * r / sqrt(d^2 - r^2)), within a pixel at its rim
    T_cw = invert_transform(T)
    c = apply_transform(T_cw, np.array([[0.0, 0.0, 1.0]]))[0]
    dist = np.linalg.norm(c)
    r_px = K.fx * 0.3 / np.sqrt(dist**2 - 0.3**2)
    area = out.body_mask.sum()
    assert abs(area / (np.pi * r_px**2) - 1) < 0.1, f"mask area {area} vs disc {np.pi * r_px**2:.0f} px"
    z_front = dist - 0.3
    d = out.depth_true_m[out.body_mask]
    assert d.min() > z_front - 0.01 and d.max() < dist + 0.01


@pytest.mark.parametrize("scale", [0.5, 0.25])
def test_windowed_colour_upscale_equals_full_upscale(scale):
    """The cached-background fast path (integer scale) encodes exactly the image a full upscale gives."""
    sensor = make_sensor("kinect_v2", seed=11)
    T = look_at([0.0, -2.5, 1.5], [0.0, 0.0, 0.9])
    v, f = sphere([0.1, 0.0, 1.0], 0.3)
    fr = FrameRenderer(sensor, T, StaticScene.from_marker_grid(MarkerGrid()), RenderOptions(color_scale=scale))
    fast = fr.render(v, f, rng=np.random.default_rng(5)).color_jpeg
    assert fr._color_static is not None and fr._color_static["k"] == round(1 / scale)
    fr._color_static["k"] = None  # force the general path: compose the small image, upscale all of it
    slow = fr.render(v, f, rng=np.random.default_rng(5)).color_jpeg
    assert fast == slow
    fr._color_static["k"] = round(1 / scale)
    assert fr.render(v, f, rng=np.random.default_rng(5)).color_jpeg == fast, "the cached background was restored"
