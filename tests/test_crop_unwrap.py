"""Unwrapping: the orthographic model is exactly ``sphere``'s mirror ball; the perspective model
obeys the law of reflection and beats the orthographic one on a close ball; validity masks."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from probetool import sphere, unwrap
from probetool.circle_fit import Circle
from probetool.errors import InputError, ProcessingError
from test_crop_scenes import analytic_env, render_ortho_ball, render_perspective_ball


def _random_dirs(n, seed=0):
    return sphere.normalize(np.random.default_rng(seed).normal(size=(n, 3)))


def _rel_rmse(u, truth):
    v = u.valid
    return float(np.sqrt(np.mean((u.pixels[..., :3][v] - truth[v]) ** 2)) / np.sqrt(np.mean(truth[v] ** 2)))


def test_ortho_lookup_is_the_sphere_mirrorball_map():
    g = unwrap.ortho_geometry(Circle(100.25, 80.75, 60.5), 200, 160)
    d = _random_dirs(1000)
    look = unwrap.lookup_directions(g, d, rim_mask_deg=0.0, edge_px=0.0)
    a, b = sphere.direction_to_mirrorball(d)
    assert np.allclose((look.x - 100.25) / 60.5, a, atol=1e-12)
    assert np.allclose(-(look.y - 80.75) / 60.5, b, atol=1e-12)
    assert np.allclose(look.cos_incidence, np.sqrt(1 - a * a - b * b), atol=1e-12)


def test_alhazen_inverse_round_trips_and_tends_to_ortho():
    for dd in (1.5, 3.0, 10.0, 1e4):
        a_max = np.arccos(1 / dd)
        alpha = np.linspace(0, a_max, 501)
        theta = unwrap.reflected_polar_angle(alpha, dd)
        assert np.all(np.diff(theta) > 0)  # monotone: one normal per direction
        assert theta[-1] == pytest.approx(np.pi - np.arcsin(1 / dd), abs=1e-12)  # blind cone asin(R/D)
        back = unwrap.normal_angle_for_reflection(theta[:-1], dd)
        assert np.max(np.abs(unwrap.reflected_polar_angle(back, dd) - theta[:-1])) < 1e-9
    far = unwrap.normal_angle_for_reflection(np.linspace(0, 3.0, 50), 1e6)
    assert np.allclose(far, np.linspace(0, 3.0, 50) / 2, atol=1e-5)  # orthographic limit θ = 2α


def test_perspective_lookup_obeys_the_law_of_reflection():
    """Independent forward check: the ray from the camera to the looked-up image point hits the
    sphere at a point whose mirror reflection is the requested direction."""
    f, w, h = 800.0, 640, 480
    dd = 4.0
    beta = np.arcsin(1 / dd)
    g = unwrap.perspective_geometry(Circle(w / 2, h / 2, f * np.tan(beta)), w, h, focal_px=f)
    assert g.distance_over_radius == pytest.approx(dd, rel=1e-9)
    d = _random_dirs(2000, 1)
    look = unwrap.lookup_directions(g, d, rim_mask_deg=0.0, edge_px=0.0)
    ok = np.arccos(np.clip(d[:, 2], -1, 1)) < np.pi - beta - 1e-6
    v = sphere.normalize(np.stack([(look.x - w / 2) / f, -(look.y - h / 2) / f, -np.ones_like(look.x)], -1))[ok]
    c = np.array([0, 0, -dd])
    vc = v @ c
    t = vc - np.sqrt(vc * vc - (c @ c - 1))
    n = t[:, None] * v - c
    refl = v - 2 * np.sum(v * n, 1, keepdims=True) * n
    assert np.max(np.linalg.norm(refl - d[ok], axis=1)) < 1e-6
    blind = ~ok & (np.arccos(np.clip(d[:, 2], -1, 1)) > np.pi - beta + 1e-6)
    assert not look.valid[blind].any()


OFF_AXIS = (1000.0, 1200, 800, sphere.normalize(np.array([0.3, -0.2, -1.0])), np.radians(6.0))
"""focal px, width, height, cone axis and half-angle of an off-axis ball (elliptical outline)."""


def _off_axis_outline(n: int) -> np.ndarray:
    """n image points (N×2) of the outline of the OFF_AXIS silhouette cone."""
    f, w, h, axis, beta = OFF_AXIS
    u = sphere.normalize(np.cross(axis, [0, 1, 0]))
    v = np.cross(axis, u)
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)[:, None]
    rays = np.cos(beta) * axis + np.sin(beta) * (np.cos(phi) * u + np.sin(phi) * v)
    return np.stack([w / 2 + f * rays[:, 0] / -rays[:, 2], h / 2 - f * rays[:, 1] / -rays[:, 2]], 1)


def test_silhouette_cone_fit_is_exact_off_axis():
    f, w, h, axis, beta = OFF_AXIS
    got_axis, got_beta = unwrap.fit_silhouette_cone(_off_axis_outline(90), f, (w / 2, h / 2))
    assert np.allclose(got_axis, axis, atol=1e-9) and got_beta == pytest.approx(beta, abs=1e-9)


def test_geometry_reports_the_outline_of_the_cone_it_uses():
    """An off-axis ball's outline is an ellipse. Given its rim points, the perspective geometry
    unwraps with the fitted cone and its circle is that cone's outline on the radial line: the
    outline's two extreme points on the line through the principal point lie on it (to 1e-6 px),
    and a circle with no edge points goes circle → cone → circle unchanged (to 1e-9 px)."""
    f, w, h, _, _ = OFF_AXIS
    pts = _off_axis_outline(3600)
    rough = Circle(float(pts[:, 0].mean()) + 2.0, float(pts[:, 1].mean()) - 1.0, 90.0)
    geom = unwrap.perspective_geometry(rough, w, h, focal_px=f, edge_points=pts)
    c = geom.circle
    radial = np.array([c.cx - w / 2, c.cy - h / 2]) / np.hypot(c.cx - w / 2, c.cy - h / 2)
    along = (pts - [w / 2, h / 2]) @ radial
    across = (pts - [w / 2, h / 2]) @ np.array([-radial[1], radial[0]])
    on_line = np.abs(across) < 0.5
    lo, hi = pts[on_line][np.argmin(along[on_line])], pts[on_line][np.argmax(along[on_line])]
    for p in (lo, hi):
        assert abs(np.hypot(p[0] - c.cx, p[1] - c.cy) - c.r) < 0.05  # 3600 samples: ≤ 0.05 px apart
    exact = unwrap.cone_outline_circle(-geom.ball_to_camera[:, 2], np.arcsin(geom.radius_over_distance), f,
                                       (w / 2, h / 2))
    assert np.allclose([exact.cx, exact.cy, exact.r], [c.cx, c.cy, c.r], atol=1e-6)
    plain = unwrap.perspective_geometry(Circle(700.0, 300.0, 80.0), w, h, focal_px=f)
    back = unwrap.cone_outline_circle(-plain.ball_to_camera[:, 2], np.arcsin(plain.radius_over_distance), f,
                                      (w / 2, h / 2))
    assert np.allclose([back.cx, back.cy, back.r], [700.0, 300.0, 80.0], atol=1e-9)


def test_ortho_unwrap_matches_the_environment():
    """Forward-rendered ortho ball (4×4 supersampled): relative RMSE over valid texels < 1 %."""
    w, h, cx, cy, r = 640, 480, 300.3, 250.7, 180.2
    img = render_ortho_ball(w, h, cx, cy, r)
    u = unwrap.unwrap_mirrorball(img, unwrap.ortho_geometry(Circle(cx, cy, r), w, h), 256)
    a, b = sphere.disc_pixel_coordinates(256, 256)
    d, inside = sphere.mirrorball_to_direction(a, b)
    assert _rel_rmse(u, analytic_env(d)) < 0.01
    assert u.valid[inside].mean() > 0.98 and not u.valid[~inside].any()
    assert np.array_equal(u.pixels[..., 3] > 0, u.valid)


def test_perspective_beats_ortho_on_a_close_ball():
    """Camera at 3 ball radii: the exact model is within 1 %, the orthographic one off by > 20 %."""
    w, h, f, dd = 480, 360, 400.0, 3.0
    img, truth = render_perspective_ball(w, h, f, dd, ss=2)
    circle = Circle(w / 2, h / 2, f * np.tan(truth["half_angle"]))
    a, b = sphere.disc_pixel_coordinates(200, 200)
    d, _ = sphere.mirrorball_to_direction(a, b)
    env = analytic_env(d)
    persp = unwrap.unwrap_mirrorball(img, unwrap.perspective_geometry(circle, w, h, focal_px=f), 200)
    ortho = unwrap.unwrap_mirrorball(img, unwrap.ortho_geometry(circle, w, h), 200)
    e_p, e_o = _rel_rmse(persp, env), _rel_rmse(ortho, env)
    assert e_p < 0.01 and e_o > 0.2
    # the blind cone (asin(1/3) = 19.5°) is masked: valid directions stay outside it
    theta = np.arccos(np.clip(d[..., 2], -1, 1))
    assert not persp.valid[theta > np.pi - np.arcsin(1 / dd)].any()
    # …and everything else is valid once the anti-aliased edge pixels are not masked
    exact = unwrap.unwrap_mirrorball(img, unwrap.perspective_geometry(circle, w, h, focal_px=f), 200,
                                     rim_mask_deg=0.0, edge_px=0.0)
    assert exact.valid[theta < np.pi - np.arcsin(1 / dd) - np.radians(1)].all()


def test_perspective_from_distance_and_ball_size():
    g = unwrap.perspective_geometry(Circle(320, 240, 50.0), 640, 480, distance_over_radius=20.0)
    assert g.radius_over_distance == pytest.approx(1 / 20, rel=1e-9)
    assert g.focal_px == pytest.approx(50.0 / np.tan(np.arcsin(1 / 20)), rel=1e-9)
    with pytest.raises(InputError):
        unwrap.perspective_geometry(Circle(320, 240, 50.0), 640, 480)
    with pytest.raises(InputError):
        unwrap.perspective_geometry(Circle(320, 240, 50.0), 640, 480, distance_over_radius=0.5)


def test_reflectance_and_fresnel():
    assert unwrap.reflectance_factor(np.array([1.0]), 0.65, True)[0] == pytest.approx(0.65)
    assert unwrap.reflectance_factor(np.array([0.0]), 0.65, True)[0] == pytest.approx(1.0)
    assert unwrap.reflectance_factor(np.array([0.3]), 0.65, False)[0] == pytest.approx(0.65)
    w, h, cx, cy, r = 200, 200, 100, 100, 80
    img = np.ones((h, w, 3), np.float32) * 0.65
    u = unwrap.unwrap_mirrorball(img, unwrap.ortho_geometry(Circle(cx, cy, r), w, h), 64)
    assert np.allclose(u.pixels[..., :3][u.valid], 1.0, atol=1e-5)
    with pytest.raises(InputError):
        unwrap.unwrap_mirrorball(img, unwrap.ortho_geometry(Circle(cx, cy, r), w, h), 64, reflectance=0.0)


def test_rim_mask_and_frame_cut_are_alpha_zero():
    w, h = 300, 200
    img = np.ones((h, w, 3), np.float32)
    g = unwrap.ortho_geometry(Circle(260.0, 100.0, 80.0), w, h)  # 40 px of the ball beyond the right edge
    u = unwrap.unwrap_mirrorball(img, g, 160, rim_mask_deg=10.0)
    a, b = sphere.disc_pixel_coordinates(160, 160)
    x = 260.0 + a * 80.0
    inside = a * a + b * b <= 1
    assert not u.valid[inside & (x > w - 0.5)].any()
    assert u.info["outside_frame_fraction"] > 0.1
    theta = 2 * np.arcsin(np.minimum(np.hypot(a, b), 1))
    assert not u.valid[inside & (theta > np.radians(170))].any()


def test_fill_is_smooth_and_keeps_valid_texels():
    w, h = 300, 200
    yy, xx = np.mgrid[0:h, 0:w]
    img = np.stack([0.5 + xx / w, 0.5 + yy / h, np.ones_like(xx, float)], -1).astype(np.float32)
    g = unwrap.ortho_geometry(Circle(260.0, 100.0, 80.0), w, h)
    plain = unwrap.unwrap_mirrorball(img, g, 96)
    filled = unwrap.unwrap_mirrorball(img, g, 96, fill=True)
    v = plain.valid
    assert np.array_equal(filled.pixels[..., :3][v], plain.pixels[..., :3][v])
    assert np.array_equal(filled.pixels[..., 3], plain.pixels[..., 3])  # alpha still the validity
    holes = ~v & (np.hypot(*sphere.disc_pixel_coordinates(96, 96)) <= 1)
    assert filled.info["filled_texels"] == int(holes.sum()) > 0
    vals = filled.pixels[..., :3][holes]
    lo, hi = plain.pixels[..., :3][v].min(0), plain.pixels[..., :3][v].max(0)
    assert np.all(vals >= lo - 1e-5) and np.all(vals <= hi + 1e-5)  # interpolates, never invents extremes


@settings(max_examples=25, deadline=None)
@given(scale=st.floats(1e-8, 1e8), nan_fraction=st.floats(0, 0.05))
def test_unwrap_is_finite_and_linear_in_radiance(scale, nan_fraction):
    rng = np.random.default_rng(0)
    img = (rng.random((64, 64, 3)) + 0.1).astype(np.float32)
    g = unwrap.ortho_geometry(Circle(32, 32, 28), 64, 64)
    ref = unwrap.unwrap_mirrorball(img, g, 32).pixels
    out = unwrap.unwrap_mirrorball(img * np.float32(scale), g, 32).pixels
    assert np.isfinite(out).all()
    assert np.allclose(out[..., :3], ref[..., :3] * scale, rtol=1e-4, atol=1e-30)
    bad = img.copy()
    bad[rng.random(img.shape[:2]) < nan_fraction] = np.nan
    assert np.isfinite(unwrap.unwrap_mirrorball(bad, g, 32).pixels).all()


def test_size_and_camera_reflection():
    g = unwrap.ortho_geometry(Circle(50.5, 40.5, 30.0), 100, 80)
    with pytest.raises(InputError):
        unwrap.unwrap_mirrorball(np.ones((80, 100, 3), np.float32), g, 4)
    cam = unwrap.camera_reflection(g)
    assert cam["image_px"] == [50.5, 40.5] and cam["map_uv"] == [0.5, 0.5]


def test_latlong_unwrap_matches_the_environment():
    w, h, cx, cy, r = 640, 480, 320.0, 240.0, 200.0
    img = render_ortho_ball(w, h, cx, cy, r, ss=3)
    u = unwrap.unwrap_latlong(img, unwrap.ortho_geometry(Circle(cx, cy, r), w, h), 256)
    d = sphere.latlong_texel_directions(256, 128)
    assert _rel_rmse(u, analytic_env(d)) < 0.02
    assert u.valid.mean() > 0.9


# ----------------------------------------------------------------------------- reflectance calibration


def _synth_view(env, model="perspective", width=480, height=360, radius_px=110.0, centre=(0.55, 0.45),
                reflectance=0.62, fresnel=False, focal_mm=24.0, yaw_deg=0.0, distance_m=None):
    """A radiance frame rendered by ``probetool.synth`` (no exposure, no noise) and its camera and ball."""
    from probetool import synth

    cam = synth.Camera(model=model, width=width, height=height, focal_mm=focal_mm, sensor_mm=36.0, yaw_deg=yaw_deg)
    kwargs = {"distance_m": distance_m} if distance_m is not None else {"radius_px": radius_px}
    ball = synth.make_ball(cam, (width * centre[0], height * centre[1]), reflectance=reflectance, fresnel=fresnel,
                           **kwargs)
    img, _ = synth.render_radiance(env, cam, ball, supersampling=synth.Supersampling(0, 4, 16))
    return img, cam, ball


def _truth_geometry(cam, ball, shift=(0.0, 0.0, 0.0)):
    """The exact unwrap geometry of a synth ball (perspective: the cone fitted to its true outline),
    optionally with its outline moved by ``shift`` = (dx, dy, dr) pixels."""
    from probetool import synth

    if cam.model == "ortho":
        g = unwrap.ortho_geometry(Circle(*ball.centre_px, ball.radius_px), cam.width, cam.height)
    else:
        e = synth.ball_outline(cam, ball)["ellipse"]
        (ecx, ecy), (a, b), phi = e["centre_px"], e["semi_axes_px"], np.radians(e["angle_deg"])
        t = np.linspace(0, 2 * np.pi, 180, endpoint=False)
        pts = np.stack([ecx + a * np.cos(t) * np.cos(phi) - b * np.sin(t) * np.sin(phi),
                        ecy + a * np.cos(t) * np.sin(phi) + b * np.sin(t) * np.cos(phi)], axis=1)
        g = unwrap.perspective_geometry(Circle(ecx, ecy, float(np.sqrt(a * b))), cam.width, cam.height,
                                        focal_px=cam.focal_px, edge_points=pts)
    return unwrap.shifted_geometry(g, *shift)


@pytest.fixture(scope="module")
def interior_env():
    from conftest import shared_data

    from probetool import synth

    env, _ = synth.read_environment(shared_data("equirect", "blender_studiolights", "interior.exr"))
    return env


def test_calibration_recovers_the_reflectance_of_an_independent_render():
    """Forward-traced perspective ball (D/R = 4) of a coloured chrome (0.6, 0.65, 0.7), exact
    geometry: the rim-vs-direct-view median recovers every channel within 0.3 %, and the
    mirror-ball map divided by it matches the environment within 1 % relative RMSE."""
    w, h, f, dd = 640, 480, 400.0, 4.0
    true_r = np.array([0.6, 0.65, 0.7])
    img, truth = render_perspective_ball(w, h, f, dd, reflectance=true_r, ss=3)
    g = unwrap.perspective_geometry(Circle(w / 2, h / 2, f * np.tan(truth["half_angle"])), w, h, focal_px=f)
    cal = unwrap.calibrate_reflectance(img, g, refine=False)
    assert np.allclose(cal.reflectance, true_r, rtol=3e-3), cal.to_metadata()
    assert cal.samples >= 100 and np.all(cal.spread < 0.01)
    assert 60 < cal.incidence_deg[0] <= cal.incidence_deg[1] < 90  # the rim: grazing incidence only
    u = unwrap.unwrap_mirrorball(img, g, 200, reflectance=cal.value())
    a, b = sphere.disc_pixel_coordinates(200, 200)
    assert _rel_rmse(u, analytic_env(sphere.mirrorball_to_direction(a, b)[0])) < 0.01
    meta = cal.to_metadata()
    assert meta["samples"] == cal.samples and len(meta["reflectance"]) == 3


@pytest.mark.parametrize("model,fresnel", [("ortho", False), ("ortho", True), ("perspective", False),
                                           ("perspective", True)])
def test_calibration_on_synth_with_a_misplaced_outline(interior_env, model, fresnel):
    """``probetool synth`` ball of reflectance 0.62 (Schlick Fresnel or not) in a real interior.
    The outline is deliberately off by (0.3, −0.2, 0.15) px — detector-sized errors, which
    without refinement bias R by up to 5 % and inflate the spread several-fold; the photometric
    refinement brings every channel within 0.5 % of the truth (measured ≤ 0.2 %) and finds the
    shift itself to 0.03 px (measured ≤ 0.01 px)."""
    shift = (0.3, -0.2, 0.15)
    img, cam, ball = _synth_view(interior_env, model, fresnel=fresnel)
    g = _truth_geometry(cam, ball, shift=shift)
    raw = unwrap.calibrate_reflectance(img, g, focal_px=cam.focal_px, fresnel=fresnel, refine=False,
                                       max_relative_spread=10.0)
    cal = unwrap.calibrate_reflectance(img, g, focal_px=cam.focal_px, fresnel=fresnel)
    err_raw, err = np.max(np.abs(raw.reflectance - 0.62)), np.max(np.abs(cal.reflectance - 0.62))
    assert err < 0.005 * 0.62 + 1e-12 and err < err_raw, (raw.to_metadata(), cal.to_metadata())
    assert np.all(cal.spread < 0.5 * raw.spread)
    assert np.allclose(cal.geometry_correction_px, np.negative(shift), atol=0.03)


def test_the_fresnel_model_matters_at_the_rim(interior_env):
    """The matched directions are seen at 70–85° incidence, where Schlick brightens a 0.62 metal
    toward 0.8: the constant model over-estimates F0 of a Fresnel ball, and the Fresnel model
    under-estimates the reflectance of a constant one."""
    img_f, cam, ball = _synth_view(interior_env, "ortho", fresnel=True, width=400, height=300, radius_px=90)
    g = _truth_geometry(cam, ball)
    assert np.all(unwrap.calibrate_reflectance(img_f, g, focal_px=cam.focal_px, refine=False).reflectance > 0.7)
    img_c, cam, ball = _synth_view(interior_env, "ortho", fresnel=False, width=400, height=300, radius_px=90)
    assert np.all(unwrap.calibrate_reflectance(img_c, g, focal_px=cam.focal_px, fresnel=True,
                                               refine=False).reflectance < 0.55)


def test_calibration_region_clipping_and_errors():
    w, h, f, dd = 480, 360, 300.0, 3.0
    img, truth = render_perspective_ball(w, h, f, dd, reflectance=0.7, ss=2)
    g = unwrap.perspective_geometry(Circle(w / 2, h / 2, f * np.tan(truth["half_angle"])), w, h, focal_px=f)
    whole = unwrap.calibrate_reflectance(img, g, refine=False, min_samples=10)
    left = unwrap.calibrate_reflectance(img, g, region=(0, 0, w / 2, h), refine=False, min_samples=10)
    assert left.samples < whole.samples and np.allclose(left.reflectance, 0.7, rtol=3e-3)
    assert left.region == (0.0, 0.0, w / 2, h) and whole.to_metadata()["region"].startswith("whole frame")
    # a clipped plateau (the brightest fifth of the frame) is rejected, not averaged in
    level = float(np.percentile(img, 80))
    clipped = np.minimum(img, level)
    cal = unwrap.calibrate_reflectance(clipped, g, refine=False, min_samples=10)
    assert cal.rejected["clipped_or_invalid"] > 0 and np.allclose(cal.reflectance, 0.7, rtol=3e-3)
    with pytest.raises(ProcessingError):  # a region inside the ball: nothing there is seen directly
        unwrap.calibrate_reflectance(img, g, region=(w / 2 - 20, h / 2 - 20, 40, 40), refine=False)
    with pytest.raises(InputError):
        unwrap.calibrate_reflectance(img, g, region=(w + 10, 0, 50, 50))
    with pytest.raises(InputError):
        unwrap.calibrate_reflectance(img, g, region=(0, 0, 0, 50))
    with pytest.raises(InputError):  # the orthographic model needs the direct view's focal length
        unwrap.calibrate_reflectance(img, unwrap.ortho_geometry(g.circle, w, h))
    with pytest.raises(ProcessingError):  # a wrong outline: the rim disagrees with the direct view
        unwrap.calibrate_reflectance(img, unwrap.shifted_geometry(g, 6.0, 0.0, -4.0), refine=False)


@settings(max_examples=8, deadline=None)
@given(scale=st.floats(1e-8, 1e8), nan_fraction=st.floats(0.0, 0.01))
def test_calibration_is_scale_free_and_survives_nan(scale, nan_fraction):
    """Radiance scaled by 1e-8…1e8 gives the same R (1e-4); up to 1 % NaN pixels are left out (2 %)."""
    w, h, f = 320, 240, 160.0
    img, truth = _small_calibration_scene()
    g = unwrap.perspective_geometry(Circle(w / 2, h / 2, f * np.tan(truth["half_angle"])), w, h, focal_px=f)
    ref = unwrap.calibrate_reflectance(img, g, refine=False, min_samples=5)
    scaled = unwrap.calibrate_reflectance(img * np.float32(scale), g, refine=False, min_samples=5)
    assert np.allclose(scaled.reflectance, ref.reflectance, rtol=1e-4)
    bad = img.copy()
    bad[np.random.default_rng(3).random(img.shape[:2]) < nan_fraction] = np.nan
    cal = unwrap.calibrate_reflectance(bad, g, refine=False, min_samples=5)
    assert np.all(np.isfinite(cal.reflectance)) and np.allclose(cal.reflectance, 0.7, rtol=0.02)


_SMALL = {}


def _small_calibration_scene():
    if not _SMALL:
        _SMALL["scene"] = render_perspective_ball(320, 240, 160.0, 2.5, reflectance=0.7, ss=2)
    return _SMALL["scene"]


def test_per_channel_reflectance_in_unwrap():
    w, h, cx, cy, r = 200, 200, 100, 100, 80
    img = np.ones((h, w, 3), np.float32) * np.array([0.5, 0.6, 0.7], np.float32)
    g = unwrap.ortho_geometry(Circle(cx, cy, r), w, h)
    u = unwrap.unwrap_mirrorball(img, g, 64, reflectance=(0.5, 0.6, 0.7))
    assert np.allclose(u.pixels[..., :3][u.valid], 1.0, atol=1e-5)
    assert u.info["reflectance"] == [0.5, 0.6, 0.7]
    f = unwrap.reflectance_factor(np.array([1.0, 0.0]), (0.5, 0.6, 0.7), True)
    assert f.shape == (2, 3) and np.allclose(f[0], [0.5, 0.6, 0.7]) and np.allclose(f[1], 1.0)
    with pytest.raises(InputError):
        unwrap.unwrap_mirrorball(img, g, 64, reflectance=(0.5, 1.2, 0.7))
    with pytest.raises(InputError):
        unwrap.unwrap_mirrorball(img, g, 64, reflectance=(0.5, 0.6))
