"""Ball detection: circle fits against exact answers, detection against known truth, decoys, bad input."""

from __future__ import annotations

import functools
import logging

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from probetool import ball_detect as bd
from probetool import circle_fit, radial_profiles, rim_step
from probetool.circle_fit import Circle
from probetool.errors import InputError, ProcessingError
from test_crop_scenes import render_ortho_ball, smooth_noise


def _circle_points(cx, cy, r, n, rng, noise=0.0, arc=2 * np.pi):
    a = rng.uniform(0, arc, n)
    return np.stack([cx + r * np.cos(a), cy + r * np.sin(a)], axis=1) + rng.normal(0, noise, (n, 2))


# ----------------------------------------------------------------------------- fits


def test_fits_recover_an_exact_circle():
    rng = np.random.default_rng(0)
    pts = _circle_points(12.3, -4.5, 7.8, 50, rng)
    alg = circle_fit.fit_circle_algebraic(pts)
    assert np.allclose([alg.cx, alg.cy, alg.r], [12.3, -4.5, 7.8], atol=1e-9)
    geo, _ = circle_fit.fit_circle_geometric(pts, Circle(12.0, -4.0, 7.0))
    assert np.allclose([geo.cx, geo.cy, geo.r], [12.3, -4.5, 7.8], atol=1e-9)


def test_geometric_fit_rejects_outliers():
    rng = np.random.default_rng(1)
    pts = _circle_points(100.0, 80.0, 50.0, 400, rng, noise=0.1)
    bad = rng.random(len(pts)) < 0.3  # 30 % of the points 3–10 px inside: a reflected ring
    pts[bad] = 100.0 + (pts[bad] - 100.0) * (1.0 - rng.uniform(0.06, 0.2, (bad.sum(), 1)))
    start = circle_fit.fit_circle_algebraic(pts)
    assert abs(start.r - 50.0) > 0.5  # the algebraic fit alone is pulled in
    geo, w = circle_fit.fit_circle_geometric(pts, Circle(100.5, 80.5, 50.5))
    assert abs(geo.r - 50.0) < 0.05 and np.hypot(geo.cx - 100, geo.cy - 80) < 0.05
    assert w[bad].mean() < 0.05


@settings(max_examples=40, deadline=None)
@given(scale=st.floats(1e-3, 1e5), cx=st.floats(-1e3, 1e3), cy=st.floats(-1e3, 1e3), arc=st.floats(1.0, 2 * np.pi))
def test_geometric_fit_is_scale_invariant(scale, cx, cy, arc):
    rng = np.random.default_rng(2)
    pts = _circle_points(cx * scale, cy * scale, 10.0 * scale, 60, rng, arc=arc)
    start = Circle(cx * scale + 0.5 * scale, cy * scale, 10.5 * scale)
    geo, _ = circle_fit.fit_circle_geometric(pts, start, robust=False)
    assert np.allclose([geo.cx, geo.cy, geo.r], [cx * scale, cy * scale, 10.0 * scale], rtol=1e-6, atol=1e-6 * scale)


@settings(max_examples=30, deadline=None)
@given(r=st.floats(20.0, 3000.0), seed=st.integers(0, 2**16))
def test_ransac_support_counts_the_profiles_a_brute_force_distance_does(r, seed):
    """The ray form of the RANSAC score equals counting, per profile, candidates with
    |‖p − c‖ − r| < tol, except for candidates within float32 rounding of the band's edge
    (held 1e-3·tol away here)."""
    rng = np.random.default_rng(seed)
    k, m = 360, 4
    centre = Circle(rng.uniform(-1e3, 5e3), rng.uniform(-1e3, 5e3), r)
    tol = max(0.75, 0.003 * r)
    radius = r + rng.uniform(-8.0 * tol, 8.0 * tol, (k, m))
    radius[rng.random((k, m)) < 0.3] = np.nan  # absent candidates
    angles = np.linspace(0.0, 2.0 * np.pi, k, endpoint=False)
    e = {"circle": centre, "radius": radius, "angles": angles}
    hx = centre.cx + rng.uniform(-0.3, 0.3, 200) * r
    hy = centre.cy + rng.uniform(-0.3, 0.3, 200) * r
    hr = r * rng.uniform(0.7, 1.3, 200)
    px = centre.cx + radius * np.cos(angles)[:, None]
    py = centre.cy + radius * np.sin(angles)[:, None]
    dist = np.abs(np.hypot(px[None] - hx[:, None, None], py[None] - hy[:, None, None]) - hr[:, None, None])
    clear = ~(np.abs(dist - tol) < 1e-3 * tol).any(axis=(1, 2))  # no candidate on the band's edge
    brute = np.count_nonzero((dist < tol).any(axis=2), axis=1)
    assert clear.sum() > 100
    np.testing.assert_array_equal(bd._ransac_support(e, hx, hy, hr, tol)[clear], brute[clear])


def test_degenerate_points_raise():
    pts = np.stack([np.arange(10.0), np.arange(10.0)], axis=1)  # collinear
    with pytest.raises((ProcessingError, np.linalg.LinAlgError)):
        circle_fit.fit_circle_algebraic(pts)


def _radially_noisy_circle(truth, n, rng, noise, offset=None):
    a = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False) + rng.uniform(0.0, 2.0 * np.pi / n)
    radius = truth.r + noise * rng.standard_normal(n) + (0.0 if offset is None else offset(a))
    return np.stack([truth.cx + radius * np.cos(a), truth.cy + radius * np.sin(a)], axis=1)


def test_sector_jackknife_matches_the_analytic_error_of_the_fit():
    """360 points evenly round a circle with i.i.d. radial noise s = 0.3 px: the least-squares
    centre has var cx = var cy = 2s²/N, so an RMS centre error of 2s/√N = 0.032 px, and the
    radius s/√N = 0.016 px. Over 60 draws the fit's RMS errors match those within 15 %
    (measured 0.034, 0.016) and the jackknife's RMS estimates lie within 0.9–1.4× the fit's
    (measured 1.15× for the centre and 1.23× for the radius: the delete-a-group jackknife is
    conservative)."""
    rng = np.random.default_rng(0)
    truth, n, noise = Circle(200.3, 150.7, 80.0), 360, 0.3
    errors, estimates = [], []
    for _ in range(60):
        pts = _radially_noisy_circle(truth, n, rng, noise)
        fit, _ = circle_fit.fit_circle_geometric(pts, truth)
        errors.append((np.hypot(fit.cx - truth.cx, fit.cy - truth.cy), fit.r - truth.r))
        estimates.append(circle_fit.sector_jackknife(pts, fit))
    rms_error, rms_estimate = np.sqrt(np.mean(np.square(errors), axis=0)), np.sqrt(np.mean(np.square(estimates), axis=0))
    assert rms_error == pytest.approx([2 * noise / np.sqrt(n), noise / np.sqrt(n)], rel=0.15)
    assert np.all((rms_estimate >= 0.9 * rms_error) & (rms_estimate <= 1.4 * rms_error)), (rms_estimate, rms_error)


def test_sector_jackknife_sees_a_stretch_of_the_rim_biased_one_way():
    """A 46° stretch of the rim 0.6 px inside (reflected detail on one side): the mode-seeking fit
    moves 0.14 px, which the residual-based formal error 2·rms/√N (0.038 px) misses; the
    jackknife reports 0.10 px, five times its value without the stretch (0.019 px). Stated: at
    least twice, and the error within 2×."""
    rng = np.random.default_rng(1)
    truth = Circle(200.3, 150.7, 80.0)
    def stretch(angle):
        return np.where((angle > 0.3) & (angle < 1.1), -0.6, 0.0)

    plain, biased = (_radially_noisy_circle(truth, 360, rng, 0.3, offset) for offset in (None, stretch))
    fit_plain, _ = circle_fit.fit_circle_geometric(plain, truth, max_scale=0.35)
    fit, _ = circle_fit.fit_circle_geometric(biased, truth, max_scale=0.35)
    spread_plain = circle_fit.sector_jackknife(plain, fit_plain, max_scale=0.35)[0]
    spread = circle_fit.sector_jackknife(biased, fit, max_scale=0.35)[0]
    error = np.hypot(fit.cx - truth.cx, fit.cy - truth.cy)
    assert spread >= 2.0 * spread_plain and error <= 2.0 * spread, (spread, spread_plain, error)


def test_sector_jackknife_needs_three_sectors_and_ignores_translation():
    rng = np.random.default_rng(2)
    arc = _circle_points(0.0, 0.0, 50.0, 40, rng, arc=1.2)  # two of the eight sectors
    assert np.isnan(circle_fit.sector_jackknife(arc, Circle(0.0, 0.0, 50.0))).all()
    pts = _radially_noisy_circle(Circle(0.0, 0.0, 50.0), 200, rng, 0.2)
    base = circle_fit.sector_jackknife(pts, Circle(0.0, 0.0, 50.0))
    moved = circle_fit.sector_jackknife(pts + [1234.5, -987.25], Circle(1234.5, -987.25, 50.0))
    assert np.allclose(base, moved, rtol=1e-6) and np.all(np.array(base) > 0)


# ----------------------------------------------------------------------------- detection


def _scene(seed, w=480, h=360, rmin=40, rmax=150):
    rng = np.random.default_rng(seed)
    r = rng.uniform(rmin, rmax)
    cx, cy = rng.uniform(r + 2, w - r - 2), rng.uniform(r + 2, h - r - 2)
    bg = smooth_noise(h, w, rng) * rng.uniform(0.3, 2.0)
    img = render_ortho_ball(w, h, cx, cy, r, background=bg, ss=4)
    img = img * (1 + 0.01 * rng.standard_normal(img.shape)).astype(np.float32)  # 1 % noise
    return img, (cx, cy, r)


def test_detection_on_textured_scenes_meets_the_targets():
    """Anti-aliased ball (4×4 supersampled, analytic sky) on a textured background, 1 % noise.
    Targets of the issue: median centre error ≤ 0.25 px and radius ≤ 0.2 %; p95 ≤ 1 px / 0.5 %."""
    centre, radius = [], []
    for seed in range(8):
        img, (cx, cy, r) = _scene(seed)
        d = bd.detect_ball(img)
        centre.append(np.hypot(d.circle.cx - cx, d.circle.cy - cy))
        radius.append(abs(d.circle.r - r) / r * 100)
    assert np.median(centre) <= 0.25 and np.median(radius) <= 0.2
    assert max(centre) <= 1.0 and max(radius) <= 0.5


def test_decoys_do_not_fool_the_detector():
    """A plate seen at an angle (ellipse) and a dark disc next to the ball."""
    import cv2

    rng = np.random.default_rng(5)
    w, h = 640, 400
    bg = smooth_noise(h, w, rng)
    canvas = bg.copy()
    cv2.ellipse(canvas, (130, 200), (100, 60), 0, 0, 360, (1.6, 1.5, 1.4), -1, cv2.LINE_AA)  # the plate
    cv2.circle(canvas, (520, 110), 70, (0.02, 0.02, 0.02), -1, cv2.LINE_AA)  # the dark disc
    canvas = canvas * (1 + 0.01 * rng.standard_normal(canvas.shape)).astype(np.float32)
    img = render_ortho_ball(w, h, 350.4, 260.6, 105.3, background=canvas, ss=4)
    d = bd.detect_ball(img)
    assert np.hypot(d.circle.cx - 350.4, d.circle.cy - 260.6) < 0.5 and abs(d.circle.r - 105.3) < 0.5


def test_a_faint_round_patch_does_not_outscore_the_ball():
    """A disc of the background 30 % brighter (log step 0.26: a round pool of light, a lampshade)
    fits a circle as well as the ball does; the contrast factor, full only from the chrome's own
    step |log 0.65| = 0.43, ranks it below the ball (with the former 0.15 it won, at 0.80 vs 0.72)."""
    import cv2

    rng = np.random.default_rng(8)
    w, h = 640, 400
    bg = smooth_noise(h, w, rng)
    patch = np.zeros((h, w), np.float32)
    cv2.circle(patch, (180 * 16, 200 * 16), 150 * 16, 1.0, -1, cv2.LINE_AA, 4)
    canvas = bg * (1 + 0.3 * patch[..., None])
    canvas = canvas * (1 + 0.01 * rng.standard_normal(canvas.shape)).astype(np.float32)
    img = render_ortho_ball(w, h, 480.3, 220.7, 80.2, background=canvas, ss=4)
    faint = bd.refine_circle(img, Circle(180.5, 200.5, 150.0), step_model=False)
    assert 0.2 < faint.contrast < 0.35 and faint.confidence <= faint.inlier_fraction * faint.contrast / 0.43 + 1e-9
    d = bd.detect_ball(img)
    assert np.hypot(d.circle.cx - 480.3, d.circle.cy - 220.7) < 0.5 and abs(d.circle.r - 80.2) < 0.5


def test_no_ball_is_a_clear_error():
    rng = np.random.default_rng(3)
    img = smooth_noise(300, 400, rng)
    with pytest.raises(ProcessingError, match="--circle"):
        bd.detect_ball(img)


@pytest.mark.parametrize("clipped_left_of,fraction", [(320, 1.0), (0, 0.0), (130, 1 / 3), (190, 2 / 3)])
def test_a_clipped_background_beside_the_rim_is_measured_and_warned_about(caplog, clipped_left_of, fraction):
    """An 8-bit frame of a ball (r 60 px at x = 160.4) against a flat background, clipped
    (linear 4, encoded to 1.0) left of a vertical line and well exposed right of it: all, none,
    a third or two thirds of the rim against clipped background. The fraction is measured to
    0.03 (measured 1, 0, 0.339, 0.650), a warning names it only from half, and linear pixels
    have no clip level. The circle stays within 1 px (at two thirds clipped it is off by the
    most: 0.79 px in the centre, +0.77 px in the radius)."""
    from probetool.color import srgb_encode

    background = np.full((240, 320, 3), 0.25)
    background[:, :clipped_left_of] = 4.0
    linear = render_ortho_ball(320, 240, 160.4, 120.3, 60.0, background=background)
    frame = np.clip(srgb_encode(np.clip(linear, 0.0, 1.0)), 0.0, 1.0).astype(np.float32)
    with caplog.at_level(logging.WARNING, logger="probetool"):
        d = bd.detect_ball(frame, encoding="display")
    assert np.hypot(d.circle.cx - 160.4, d.circle.cy - 120.3) < 1.0 and abs(d.circle.r - 60.0) < 1.0, d.circle
    assert d.clipped_background_fraction == pytest.approx(fraction, abs=0.03)
    assert d.summary()["clipped_background_fraction"] == round(d.clipped_background_fraction, 6)
    warned = any("of the rim is clipped" in r.getMessage() for r in caplog.records)
    assert warned == (fraction >= bd.CLIPPED_BACKGROUND_WARN)
    assert bd.note_clipped_background(d, frame, "linear").clipped_background_fraction is None


def test_black_image_is_an_input_error():
    with pytest.raises(InputError):
        bd.detect_ball(np.zeros((100, 100, 3), np.float32))


def test_ball_cut_by_the_frame_warns_and_reports(caplog):
    rng = np.random.default_rng(4)
    bg = smooth_noise(300, 400, rng)
    img = render_ortho_ball(400, 300, 350.3, 150.2, 90.0, background=bg, ss=4)
    with caplog.at_level(logging.WARNING, logger="probetool"):
        d = bd.detect_ball(img)
    assert np.hypot(d.circle.cx - 350.3, d.circle.cy - 150.2) < 0.5 and abs(d.circle.r - 90.0) < 0.5
    assert d.frame_fraction < 0.9
    assert any("cut by the frame" in r.getMessage() for r in caplog.records)


def test_refine_from_a_rough_circle():
    img, (cx, cy, r) = _scene(11)
    d = bd.refine_circle(img, Circle(cx + 3, cy - 2, r * 1.04))
    assert np.hypot(d.circle.cx - cx, d.circle.cy - cy) < 0.3 and abs(d.circle.r - r) / r < 0.003


def test_check_circle_rejects_impossible_circles():
    with pytest.raises(InputError, match="outside"):
        bd.check_circle(Circle(500, 10, 20), 400, 300)
    with pytest.raises(InputError):
        bd.check_circle(Circle(100, 100, -5), 400, 300)


def test_extreme_radiance_and_non_finite_pixels():
    """Scaling the scene by 1e-8 or 1e8 gives the same answer (to 0.05 px: float32 rounding may
    flip which of the rim step's near-equal starts wins); NaN/Inf pixels do not break it."""
    img, (cx, cy, r) = _scene(7)
    ref = bd.detect_ball(img).circle
    for s in (1e-8, 1e8):
        c = bd.detect_ball(img * np.float32(s)).circle
        assert np.allclose([c.cx, c.cy, c.r], [ref.cx, ref.cy, ref.r], atol=0.05)
    bad = img.copy()
    bad[5:9, 5:9] = np.nan
    bad[20, 20] = np.inf
    c = bd.detect_ball(bad).circle
    assert np.hypot(c.cx - cx, c.cy - cy) < 0.5


def test_extra_channels_are_ignored():
    """Alpha and any further channels (an EXR with depth, say) do not enter the detection; six
    channels once crashed OpenCV's resize, which takes at most four."""
    img, _ = _scene(2, w=1024, h=768)  # larger than the work image: resized by 3/4
    ref = bd.detect_ball(img).circle
    for extra in (1, 3):
        more = np.concatenate([img, np.full(img.shape[:2] + (extra,), 7.0, np.float32)], axis=-1)
        assert bd.detect_ball(more).circle == ref


def test_debug_overlay_shape_and_range():
    img, _ = _scene(2)
    d = bd.detect_ball(img)
    ov = bd.debug_overlay(img, d)
    assert ov.shape == img.shape and ov.min() >= 0 and ov.max() <= 1
    # the fitted circle is drawn in green
    g = (ov[..., 1] > 0.9) & (ov[..., 0] < 0.2) & (ov[..., 2] < 0.2)
    assert g.sum() > 100


# ----------------------------------------------------------------------------- blurred-step rim model


def _step_profiles_truth(rng, k, sigma, clip=None):
    t = np.arange(-6.0, 12.0 + 1e-9, rim_step.STEP_SAMPLE_PX)
    t0 = rng.uniform(-1.0, 1.0, k)
    level = rng.uniform(0.2, 2.0, k)
    slope = rng.uniform(-0.05, 0.05, k)
    delta = rng.choice([-1.0, 1.0], k) * rng.uniform(0.2, 3.0, k) * level
    beta = rng.uniform(-0.3, 0.3, k) * level
    x = (t0[:, None] - t[None, :]) / sigma
    p = (level[:, None] + slope[:, None] * (t[None, :] - t0[:, None]) + delta[:, None] * rim_step._norm_cdf(x)
         + beta[:, None] * np.sqrt(sigma) * rim_step._blurred_sqrt(x))
    w = np.ones_like(p)
    if clip is not None:
        w[p >= clip] = 0.0
        p = np.minimum(p, clip)
    return p, w, t, t0


@pytest.mark.parametrize("sigma", [0.5, 1.0, 2.0])
def test_blurred_step_fit_recovers_the_rim_exactly(sigma):
    """Noise-free profiles that follow the model: the rim comes back to < 0.015 px at the median and
    < 0.025 px at the 95th percentile (a 0.05 px grid refined by a parabola through the likelihood
    ratio); fewer than 2 % of the profiles are off by more than 0.1 px (a weak step next to a
    strong √-ramp can be ambiguous)."""
    rng = np.random.default_rng(int(sigma * 10))
    p, w, t, t0 = _step_profiles_truth(rng, 200, sigma)
    fit = rim_step.fit_blurred_steps(p, w, t, sigma, reach=1.5)
    ok = np.isfinite(fit["offset"])
    assert ok.mean() > 0.95
    err = np.abs(fit["offset"][ok] - t0[ok])
    assert np.median(err) < 0.015 and np.percentile(err, 95) < 0.025 and np.mean(err > 0.1) < 0.02


def test_blurred_step_fit_censors_clipped_samples():
    """Profiles clipped at 1.0 (a saturated highlight) with the clipped samples weighted 0: still < 0.05 px."""
    rng = np.random.default_rng(9)
    p, w, t, t0 = _step_profiles_truth(rng, 200, 0.8, clip=1.0)
    fit = rim_step.fit_blurred_steps(p, w, t, 0.8, reach=1.5)
    ok = np.isfinite(fit["offset"])
    assert ok.mean() > 0.5
    assert np.median(np.abs(fit["offset"][ok] - t0[ok])) < 0.05


def test_rim_blur_estimate_follows_the_defocus():
    """A Gaussian blur of 1.5 px on the textured scene: σ estimate ≥ 1.15 (√(0.5² + 1.5²) = 1.58);
    no blur: ≤ 0.78."""
    import cv2

    img, (cx, cy, r) = _scene(3)
    sharp = rim_step.estimate_rim_blur(img, Circle(cx, cy, r))
    blurred = rim_step.estimate_rim_blur(cv2.GaussianBlur(img, (0, 0), 1.5), Circle(cx, cy, r))
    assert sharp <= 0.78 and blurred >= 1.15


@functools.lru_cache(maxsize=2)
def _synth_captures(n, seed=5):
    from probetool.bench import crop as bench_crop

    if not bench_crop._data_root().exists():  # the stated tolerances were measured on those maps
        pytest.skip("shared test data (lat-long environments) not found")
    envs = bench_crop.environments()
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        blur = [0.0, 0.7, 1.5][k % 3]
        cap = bench_crop.make_capture(envs[k % len(envs)][1], rng, width=480, height=360, blur_px=blur,
                                      radius=rng.uniform(40, 140))
        out.append(cap)
    return out


def test_rim_step_model_on_synth_captures():
    """``synth`` captures (480×360, r 40…140 px, blur σ 0 / 0.7 / 1.5 px, noise), detection on the
    unclipped HDR frame. Stated tolerances (measured 0.12 px and 0.19 %, with the blur taken
    from the sharpest quarter of the profiles; 0.21 px and 0.24 % from their median; edge
    points alone 0.44 px): median centre error ≤ 0.25 px and no worse than the edge points
    alone (the previous method); median radius error ≤ 0.45 %."""
    centre, centre_edges, radius = [], [], []
    for cap in _synth_captures(9):
        cx, cy, r = cap["truth"]
        d = bd.detect_ball(cap["hdr"])
        e = bd.detect_ball(cap["hdr"], step_model=False)
        assert "rim-step" in d.method and "rim-step" not in e.method and d.rim_sigma_px > 0
        centre.append(np.hypot(d.circle.cx - cx, d.circle.cy - cy))
        centre_edges.append(np.hypot(e.circle.cx - cx, e.circle.cy - cy))
        radius.append(abs(d.circle.r - r) / r * 100)
    assert np.median(centre) <= 0.25, centre
    assert np.median(centre) <= np.median(centre_edges), (centre, centre_edges)
    assert np.median(radius) <= 0.45, radius


def test_detections_report_uncertainties_that_cover_their_errors():
    """The nine ``synth`` captures above (HDR): every detection reports a finite, positive
    ``center_uncertainty_px`` and ``radius_uncertainty_px`` that survive strict JSON, and each
    error lies within twice its uncertainty on at least eight of them, the median error /
    uncertainty at most 1 (measured: all nine for both; medians 0.56 and 0.41)."""
    import json

    centre_ratios, radius_ratios = [], []
    for cap in _synth_captures(9):
        cx, cy, r = cap["truth"]
        d = bd.detect_ball(cap["hdr"])
        summary = json.loads(json.dumps(d.summary(), allow_nan=False))
        for key, value, of in (("center_uncertainty_px", d.center_uncertainty_px, "center"),
                               ("radius_uncertainty_px", d.radius_uncertainty_px, "radius")):
            assert value is not None and 0 < value < 5 and summary[key] > 0
            assert d.uncertainty_text(of) == f" ± {value:.2f}"
        centre_ratios.append(np.hypot(d.circle.cx - cx, d.circle.cy - cy) / d.center_uncertainty_px)
        radius_ratios.append(abs(d.circle.r - r) / d.radius_uncertainty_px)
    for ratios in (centre_ratios, radius_ratios):
        assert np.count_nonzero(np.array(ratios) <= 2.0) >= 8 and np.median(ratios) <= 1.0, ratios


def test_a_wrong_blur_width_moves_a_uniform_rim_outward_or_inward_alike():
    """A ball reflecting a uniform environment in front of a textured background: the rim is the
    same all round, so refitting it with a blur width 20 % off moves the radius, more the more
    blurred the rim, and not the centre. Stated tolerances (measured: radius 0.20, 0.34 and
    0.74 px at defocus 0, 0.7 and 1.5 px; centre ≤ 0.01 px): radius shift 0.1 … 1.2 px and
    increasing with the blur, centre shift below 0.05 px."""
    import cv2

    background = smooth_noise(200, 240, np.random.default_rng(3)) * 0.6
    truth = Circle(117.3, 96.6, 60.0)
    image = render_ortho_ball(240, 200, truth.cx, truth.cy, truth.r, env=lambda d: np.ones(d.shape[:-1] + (3,)),
                              background=background).astype(np.float32)
    radius_shifts = []
    for blur in (0.0, 0.7, 1.5):
        blurred = cv2.GaussianBlur(image, (0, 0), blur) if blur else image
        centre, radius = rim_step.blur_sensitivity(blurred, truth, float(np.hypot(blur, 0.5)))
        assert centre < 0.05 and 0.1 < radius < 1.2, (blur, centre, radius)
        radius_shifts.append(radius)
    assert np.all(np.diff(radius_shifts) > 0), radius_shifts


def test_a_sharp_rim_takes_its_radius_from_the_lower_blur_quantile(monkeypatch):
    """Twelve HDR ``synth`` captures at 0.7 px defocus (480×360, r 50…140 px): the quarter quantile
    of the profile widths overstates σ on a sharp rim, which puts every profile's rim inward.
    Stated tolerances (measured: signed median radius error −0.116 % with the radius from
    BLUR_RADIUS_QUANTILE, −0.234 % from the quarter quantile; the first eight captures alone
    −0.186 and −0.267 %): within ±0.2 % with it, below −0.2 % without, and the same centres."""
    from probetool.bench import crop as bench_crop

    if not bench_crop._data_root().exists():
        pytest.skip("shared test data (lat-long environments) not found")
    envs = bench_crop.environments()
    rng = np.random.default_rng(11)
    caps = [bench_crop.make_capture(envs[k % len(envs)][1], rng, width=480, height=360, blur_px=0.7,
                                    radius=rng.uniform(50, 140)) for k in range(12)]

    def errors():
        out = [bd.detect_ball(cap["hdr"]) for cap in caps]
        radius = [100.0 * (d.circle.r - cap["truth"][2]) / cap["truth"][2] for d, cap in zip(out, caps)]
        return float(np.median(radius)), [(d.circle.cx, d.circle.cy) for d in out]

    with_lower, centres = errors()
    monkeypatch.setattr(rim_step, "BLUR_RADIUS_QUANTILE", rim_step.BLUR_QUANTILE)
    without, centres_without = errors()
    assert abs(with_lower) <= 0.2 and without < -0.2, (with_lower, without)
    np.testing.assert_allclose(centres, centres_without, atol=1e-9)


def test_display_encoded_frames_and_bad_encoding():
    """The same captures as 8-bit sRGB frames (14–21 % of the pixels clipped), decoded before the
    step fit with the clipped samples censored. Stated tolerances (measured 0.23 px and 0.47 %;
    0.23 px and 0.33 % with the blur from the median profile; edge points alone 1.42 px and
    0.92 %): median centre error ≤ 0.7 px and no worse than the edge points alone, median
    radius error ≤ 0.5 %. (Nine small frames: on three other seeds of 12 captures the medians
    were 0.8–1.7 px and 0.95–1.01 % with the median-profile blur.) Unknown encodings are refused."""
    centre, centre_edges, radius = [], [], []
    caps = _synth_captures(9)
    for cap in caps:
        cx, cy, r = cap["truth"]
        d = bd.detect_ball(cap["frame"], encoding="display")
        e = bd.detect_ball(cap["frame"], encoding="display", step_model=False)
        centre.append(np.hypot(d.circle.cx - cx, d.circle.cy - cy))
        centre_edges.append(np.hypot(e.circle.cx - cx, e.circle.cy - cy))
        radius.append(abs(d.circle.r - r) / r * 100)
    assert np.median(centre) <= 0.7 and np.median(centre) <= np.median(centre_edges), (centre, centre_edges)
    assert np.median(radius) <= 0.5, radius
    with pytest.raises(InputError, match="encoding"):
        bd.detect_ball(caps[0]["frame"], encoding="gamma")


# ----------------------------------------------------------------------------- truth convention, speed, restarts


def _uniform_capture(radius, blur, noise=False, seed=1):
    """A ``synth`` capture of a ball in a uniform environment: a pure 0.65 step at the silhouette."""
    from probetool.bench import crop as bench_crop

    env = np.ones((64, 128, 3), np.float32)
    return bench_crop.make_capture(env, np.random.default_rng(seed), width=480, height=360, radius=radius,
                                   blur_px=blur, noise=noise)


@pytest.mark.parametrize("radius,blur,noise,tol", [(50.0, 0.0, False, 0.03), (150.0, 0.0, False, 0.03),
                                                   (50.0, 0.7, False, 0.03), (150.0, 1.5, False, 0.03),
                                                   (50.0, 0.7, True, 0.1), (150.0, 1.5, True, 0.1)])
def test_synth_truth_and_detector_share_the_pixel_centre_convention(radius, blur, noise, tol):
    """In a uniform environment the rim is a pure step (ball 0.65, background 1), so an unbiased
    edge locator must land on ``synth``'s truth circle: the edge points (centroid of the linear
    derivative) do, to 0.03 px noise-free (measured ≤ 0.021 px) and 0.1 px with the benchmark's
    shot/read noise (measured ≤ 0.05 px) — both sides put pixel (i, j)'s centre at (j + ½, i + ½).
    The inward radius bias on the benchmark's textured environments is therefore not a
    convention offset (see docs/benchmarks/crop.md)."""
    cap = _uniform_capture(radius, blur, noise)
    cx, cy, r = cap["truth"]
    d = bd.refine_circle(cap["hdr"], Circle(cx + 0.4, cy - 0.3, r + 0.5), step_model=False)
    assert abs(d.circle.r - r) < tol and np.hypot(d.circle.cx - cx, d.circle.cy - cy) < tol


@pytest.mark.parametrize("radius,blur", [(80.0, 0.7), (50.0, 0.0)])
def test_display_frames_start_the_rim_step_from_several_circles(radius, blur):
    """An 8-bit frame (uniform environment, noise, background unclipped) whose edge-point
    circle sits 3 px inside the rim: the rim-step model, started from that circle grown by
    each of ``RIM_STARTS``, reaches the rim to within 1 px (measured 0.47 and 0.53 px inside;
    from one start it stays 3.0–3.8 px inside, beyond its ±1.5 px search)."""
    cap = _uniform_capture(radius, blur, noise=True)
    cx, cy, r = cap["truth"]
    start = bd.Detection(circle=Circle(cx, cy, r - 3.0), confidence=1.0, residual_rms=0.0, inlier_fraction=1.0,
                         contrast=1.0, structure=1.0, frame_fraction=1.0, polarity=0, edge_points=np.zeros((0, 2)),
                         inliers=np.zeros(0, bool))
    d = rim_step.apply_rim_step(cap["frame"], start, "display")
    assert "rim-step" in d.method
    assert abs(d.circle.r - r) < 1.0 and np.hypot(d.circle.cx - cx, d.circle.cy - cy) < 0.3, d.circle


@pytest.mark.parametrize("blur,sigma_max", [(0.0, 0.8), (1.5, 1.45)])
def test_noise_does_not_widen_the_rim_blur_estimate(blur, sigma_max):
    """A pure step (uniform environment) with the benchmark's shot/read noise, r 50 and 150 px:
    noise widens some profiles' best-fitting edge, and the rim's fitted position moves inward
    about a pixel per pixel of excess σ. From the sharpest quarter of the profiles σ stays
    ≤ 0.8 px unblurred (zero-bias value 0.5; measured 0.65–0.76, the median profile gave
    0.78–0.95) and ≤ 1.45 px at a 1.5 px blur (zero-bias 1.45; measured 1.16–1.38, the median
    gave 2.05–2.5); refined from a circle 0.8 px inside, the radius lands within 0.5 px
    (measured −0.11…−0.44 px; −0.43…−1.75 px before)."""
    for seed, radius in ((1, 50.0), (2, 150.0)):
        cap = _uniform_capture(radius, blur, noise=True, seed=seed)
        cx, cy, r = cap["truth"]
        assert rim_step.estimate_rim_blur(cap["hdr"], Circle(cx, cy, r - 0.4)) <= sigma_max
        d = bd.refine_circle(cap["hdr"], Circle(cx + 0.4, cy - 0.3, r - 0.8))
        assert abs(d.circle.r - r) < 0.5 and np.hypot(d.circle.cx - cx, d.circle.cy - cy) < 0.2


def test_work_image_downscales_large_frames_by_an_exact_integer_factor():
    """A frame ≥ INTEGER_FACTOR_FROM × work size goes down by k = ⌈side / work size⌉: each work
    pixel is the mean of its k×k block (to float32 rounding), the remainder rows/columns are
    dropped and the scale is exactly 1/k; smaller frames keep the fractional area resize."""
    rng = np.random.default_rng(0)
    img = rng.uniform(0.1, 2.0, (263, 331)).astype(np.float32)  # 331 / 64 → k = 6
    lum, log_lum, scale, floor = bd.work_image(img, 64)
    k = 6
    assert scale == 1.0 / k and lum.shape == (263 // k, 331 // k)
    blocks = img[:lum.shape[0] * k, :lum.shape[1] * k].reshape(lum.shape[0], k, lum.shape[1], k).mean(axis=(1, 3))
    assert np.allclose(lum, blocks, rtol=1e-5)
    _, _, scale_small, _ = bd.work_image(img, 200)  # factor 2 < 4: fractional resize
    assert scale_small == round(331 * 200 / 331) / 331


@settings(max_examples=6, deadline=None)
@given(seed=st.integers(0, 10_000), dx=st.floats(-0.06, 0.06), dr=st.floats(0.9, 1.1))
def test_restarts_keep_the_ball_and_never_lower_the_confidence(seed, dx, dr):
    """Restarting a fit (from a rough start) may only replace it by a more confident fit of the
    same ball (centre and radius within 15 % r), by at least RESTART_MARGIN."""
    img, (cx, cy, r) = _scene(seed, rmin=40, rmax=110)
    fit = bd.refine_circle(img, Circle(cx + dx * r, cy, r * dr), step_model=False)
    best = bd._best_of_restarts(img, fit)
    assert best.confidence >= fit.confidence
    if best is not fit:
        assert best.confidence >= fit.confidence + bd.RESTART_MARGIN
        assert np.hypot(best.circle.cx - fit.circle.cx, best.circle.cy - fit.circle.cy) <= 0.15 * fit.circle.r


def test_a_weak_fit_far_off_the_ball_is_restarted_from_wider_shifts(monkeypatch):
    """A fit started 12 % of r off a textured ball (r 117 px) locks onto a wrong circle 13.8 px
    off with 24 % inliers, and the 4 % restarts keep it there; the restarts shifted 8 % in
    eight directions (``WIDE_RESTARTS``, for fits below ``WIDE_BELOW`` inliers) find the ball
    (0.25 px measured)."""
    img, (cx, cy, r) = _scene(4, rmin=60, rmax=120)
    fit = bd.refine_circle(img, Circle(cx + 0.12 * r, cy, 1.03 * r), search=max(3.0, 0.06 * r), step_model=False)
    assert np.hypot(fit.circle.cx - cx, fit.circle.cy - cy) > 5.0 and fit.inlier_fraction < bd.WIDE_BELOW
    best = bd._best_of_restarts(img, fit)
    assert np.hypot(best.circle.cx - cx, best.circle.cy - cy) < 1.0 and abs(best.circle.r - r) < 1.0
    monkeypatch.setattr(bd, "WIDE_RESTARTS", ())
    narrow = bd._best_of_restarts(img, fit)
    assert np.hypot(narrow.circle.cx - cx, narrow.circle.cy - cy) > 5.0


def test_bright_reach_finds_a_blurred_high_contrast_rim_on_linear_luminance():
    """A dark disc (r 120 px) in front of a background 100× brighter, blurred by σ = 1.5 px:
    the steepest log-luminance point lies toward the dark side, beyond the ±1 px linear
    search (its edge points end 1.07 px inside, measured); reaching toward the bright side
    (``bright_reach``) puts them on the rim (0.01 px, measured). Tolerances: 0.8 and 0.1 px."""
    import cv2

    w, h, cx, cy, r = 400, 360, 200.3, 180.6, 120.2
    disc = render_ortho_ball(w, h, cx, cy, r, env=lambda d: np.full(d.shape, 0.03), background=np.full((h, w, 3), 3.0),
                             reflectance=1.0)
    img = cv2.GaussianBlur(disc, (0, 0), 1.5)
    start = Circle(cx + 0.7, cy - 0.4, r - 1.5)

    def rim_residual(bright_reach):
        e = bd.edge_candidates(img, start, 12.0, 180, 1e-4, bright_reach=bright_reach)
        radius = e["radius"][np.arange(180), np.argmax(e["strength"], axis=1)]
        x, y = start.cx + radius * np.cos(e["angles"]), start.cy + radius * np.sin(e["angles"])
        return float(np.median(np.hypot(x - cx, y - cy) - r))

    assert rim_residual(False) < -0.8
    assert abs(rim_residual(True)) < 0.1


@pytest.mark.parametrize("seed", [0, 2])
def test_a_ball_before_a_bright_window_is_refitted_with_the_bright_reach(seed, monkeypatch):
    """The ``ortho`` benchmark capture that ended 7.4 px off: r 141 px, 1.5 px defocus, in a
    real interior whose window behind the ball is 12× brighter than its rim, and a dark
    curtain on the other side. The edge fit ends about 5 px off, and the rim-step model from
    there 7 px off; the edge search redone with the bright reach ends on far more rim-step
    inlier profiles (333 against 205 on the benchmark capture) and within 0.5 px (measured
    0.34 and 0.47 px off, radius +0.75 and +1.29 px, for seeds 0 and 2). Tolerances: 1 px and
    1 % of r, and more than 5 px without the alternative."""
    from probetool.bench import crop as bench_crop

    if not bench_crop._data_root().exists():
        pytest.skip("shared test data (lat-long environments) not found")
    env = dict(bench_crop.environments())["interior"]
    cap = bench_crop.make_capture(env, np.random.default_rng(seed), radius=140.66, centre=(592.73, 594.88), blur_px=1.5)
    cx, cy, r = cap["truth"]
    d = bd.detect_ball(cap["hdr"])
    assert np.hypot(d.circle.cx - cx, d.circle.cy - cy) < 1.0 and abs(d.circle.r - r) < 0.01 * r, d.circle
    monkeypatch.setattr(bd, "BRIGHT_SUPPORT", np.inf)
    d = bd.detect_ball(cap["hdr"])
    assert np.hypot(d.circle.cx - cx, d.circle.cy - cy) > 5.0


def _rim_band_environment(width_px: float, r: float, band: float, room: float):
    """An environment whose reflection fills the outermost ``width_px`` of an orthographic ball of
    radius r with a flat grey ``band`` (the directions within acos(1 − 4w/r) of −Z), and the
    rest with a structured room of mean level ``room`` plus a bright lamp overhead."""
    cap = -1.0 + 4.0 * width_px / r

    def env(d):
        x, y, z = d[..., 0], d[..., 1], d[..., 2]
        lit = room * (1.0 + 0.6 * np.sin(5 * x + 1.0) * np.cos(4 * y)) + 1.5 * np.exp(-(1 - y) * 20)
        return np.where(z < cap, band, lit)[..., None] * np.ones(3)

    return env


def test_a_strong_ring_just_inside_a_faint_rim_is_not_taken_for_the_ball():
    """The ball's outer 6 px reflect a grey 20 % darker than the background (log step −0.22),
    the room inside them is 25× darker. Every stage sees the ring 6 px inside the rim as the
    better circle (confidence 1.0 against 0.5: its step is far stronger); the outer probe
    (:func:`_outer_circle`) finds the rim enclosing it. Without the probe the radius is 6.3 px short."""
    rng = np.random.default_rng(3)
    w, h, cx, cy, r = 640, 480, 300.4, 250.7, 150.3
    bg = 0.3 * (0.9 + 0.2 * smooth_noise(h, w, rng))
    env = _rim_band_environment(6.0, r, band=0.37, room=0.06)  # the band reflected (0.24) 20 % below the background
    img = render_ortho_ball(w, h, cx, cy, r, env=env, background=bg, ss=4).astype(np.float32)
    d = bd.detect_ball(img)
    assert np.hypot(d.circle.cx - cx, d.circle.cy - cy) < 0.25 and abs(d.circle.r - r) < 0.25, d.circle
    assert bd.MIN_CONFIDENCE <= d.confidence < 0.8  # the faint rim's contrast is reported, not hidden


def test_a_hough_circle_near_one_whose_refinement_wandered_off_is_refined(monkeypatch):
    """Two Hough circles 4 px and 3 px of radius apart (duplicates by position and size): the
    first one's refinement goes to an inner edge, far from its start, so the second is still
    refined, and it finds the ball. Skipping it (as a duplicate of the raw first circle) lost
    the ball on real 8-bit captures whose first Hough circle sat 12 px off."""
    rng = np.random.default_rng(5)
    cx, cy, r = 170.3, 118.6, 62.4
    img = render_ortho_ball(320, 240, cx, cy, r, background=0.6 * smooth_noise(240, 320, rng)).astype(np.float32)
    lum_small, log_small, scale, floor = bd.work_image(img, bd.WORK_SIZE)
    assert scale == 1.0
    wanders, near = Circle(168.3, 118.6, 49.9), Circle(172.3, 118.6, 53.0)
    assert bd._near(near, wanders)

    def on_ball(d):
        return np.hypot(d.circle.cx - cx, d.circle.cy - cy) < 2.0 and abs(d.circle.r - r) < 2.0

    def hough(*circles):  # the first Hough stage finds these, the later ones nothing
        return lambda log_small, lo, hi, stage=0, **kw: list(circles) if stage == 0 else []

    monkeypatch.setattr(bd, "hough_candidates", hough(wanders))
    alone = bd.rank_candidates(lum_small, log_small, floor, 8.0, 130.0)
    assert len(alone) == 1 and not on_ball(alone[0]) and not bd._near(alone[0].circle, wanders)
    monkeypatch.setattr(bd, "hough_candidates", hough(wanders, near))
    ranked = bd.rank_candidates(lum_small, log_small, floor, 8.0, 130.0)
    assert len(ranked) == 2 and on_ball(ranked[1]) and ranked[1].confidence > 0.9
    # One whose refinement stays put still hides its duplicates (no refinement twice over).
    ball, twin = Circle(cx, cy, r), Circle(cx + 2.0, cy, r + 2.0)
    monkeypatch.setattr(bd, "hough_candidates", hough(ball, twin))
    assert len(bd.rank_candidates(lum_small, log_small, floor, 8.0, 130.0)) == 1


def test_the_outer_probe_keeps_a_ball_with_nothing_round_outside_it():
    """On the textured scenes the probe finds no well-supported enclosing circle: the fit is kept as is."""
    for seed in range(3):
        img, (cx, cy, r) = _scene(seed)
        fit = bd.refine_circle(img, Circle(cx, cy, r), step_model=False)
        assert bd._outer_circle(img, fit) is fit


def test_local_steps_give_each_edge_of_a_thin_ring_its_own_step():
    """A 2 px ring 0.7 (log) brighter than both the ball inside it and the background outside:
    over a fixed ±3 px window the ring's two edges cancel (step 0), between the neighbouring
    edges each has its own (±0.7). Samples 0.5 px apart; edges at samples 20 and 24."""
    prof = np.zeros((1, 48))
    prof[0, 20:24] = 0.7
    peak = np.zeros((1, 48), bool)
    peak[0, [20, 24]] = True
    order = np.array([[20, 24]])
    local = bd._local_steps(prof, peak, order, span=6)
    assert np.allclose(local, [[0.7, -0.7]])
    fixed = prof[0, order + 6] - prof[0, order - 6]
    assert np.allclose(fixed, 0.0)
    step = np.where(np.arange(48) >= 20, 0.7, 0.0)[None]  # one edge, no neighbour: the whole ±span window
    assert np.allclose(bd._local_steps(step, np.eye(1, 48, 20, dtype=bool), order[:, :1], span=6), 0.7)


def test_a_blurred_bright_rim_is_not_taken_for_a_rim_enclosing_it():
    """Blurred by 1 px, a bright rim's edge still falls away 1–2 px outside it, where the outer
    probe's band starts. With peaks taken only where the derivative rises above its real
    neighbours (``STRICT_PEAKS``) the probe finds nothing there; counting the band's first
    samples as peaks it took that tail for an enclosing rim, and the radius came out 1.3 px
    large (measured)."""
    import cv2

    rng = np.random.default_rng(3)
    w, h, cx, cy, r = 640, 480, 300.4, 250.7, 150.3
    bg = 0.3 * (0.9 + 0.2 * smooth_noise(h, w, rng))
    env = _rim_band_environment(3.0, r, band=1.5, room=0.46)  # the band reflected (0.98) about 3× the background
    img = render_ortho_ball(w, h, cx, cy, r, env=env, background=bg, ss=4)
    d = bd.detect_ball(cv2.GaussianBlur(img.astype(np.float32), (0, 0), 1.0))
    assert np.hypot(d.circle.cx - cx, d.circle.cy - cy) < 0.1 and abs(d.circle.r - r) < 0.2, d.circle


@pytest.mark.bench
def test_24_megapixel_detection_time():
    """A 6000×4000 frame (ball r = 812 px, textured background): detection ≤ 0.5 s of CPU time
    (median of 3, after one warm-up), centre within 0.5 px, radius within 0.2 %."""
    import time

    rng = np.random.default_rng(24)
    h, w, cx, cy, r = 4000, 6000, 3210.3, 1890.6, 812.4
    import cv2

    img = cv2.resize(smooth_noise(400, 600, rng), (w, h), interpolation=cv2.INTER_LINEAR)
    x0, y0 = 2300, 980  # render only around the ball (a 24 MP float64 frame would take 0.6 GB)
    crop = img[y0:y0 + 1820, x0:x0 + 1820]
    img[y0:y0 + 1820, x0:x0 + 1820] = render_ortho_ball(1820, 1820, cx - x0, cy - y0, r, background=crop, ss=2)
    bd.detect_ball(img)
    cpu = []
    for _ in range(3):
        t = time.process_time()
        d = bd.detect_ball(img)
        cpu.append(time.process_time() - t)
    assert np.median(cpu) <= 0.5, cpu
    assert np.hypot(d.circle.cx - cx, d.circle.cy - cy) < 0.5 and abs(d.circle.r - r) / r < 0.002


def test_full_resolution_stages_read_a_luminance_region_only():
    """Frames larger than the work size are refined on the luminance of a region around each
    candidate (``luminance_region``): the answer is the same as on the luminance frame itself
    (profiles are linear in the pixels, so luminance commutes with sampling; 0.05 px, since
    float32 rounding may flip which of the rim step's near-equal starts wins), and in the
    frame's own coordinates (within 0.3 px of the truth)."""
    rng = np.random.default_rng(12)
    w, h, cx, cy, r = 1600, 1200, 1012.6, 530.3, 210.4
    img = render_ortho_ball(w, h, cx, cy, r, background=smooth_noise(h, w, rng), ss=4)
    rgb = bd.detect_ball(img)
    grey = bd.detect_ball(radial_profiles.luminance(img))
    assert np.allclose(rgb.circle.as_list(), grey.circle.as_list(), atol=0.05)
    assert np.hypot(rgb.circle.cx - cx, rgb.circle.cy - cy) < 0.3 and abs(rgb.circle.r - r) < 0.3
    region, x0, y0 = bd.luminance_region(img, Circle(cx, cy, r))
    assert region.ndim == 2 and x0 > 0 and y0 > 0 and region.shape[0] < h
    np.testing.assert_allclose(region[5, 7], radial_profiles.luminance(img[y0 + 5:y0 + 6, x0 + 7:x0 + 8])[0, 0], rtol=1e-6)


# ----------------------------------------------------------------------------- rim line, frame border


@pytest.mark.parametrize("alpha,offset", [(0.65, 0.0), (0.0, 0.4), (0.3, 0.2)])
def test_rim_line_recovers_both_camera_limits(alpha, offset):
    """rim = α·background + g₀: perspective (α = R, g₀ = 0), orthographic (α = 0, g₀ = R·L(−view))
    and in between, from 200 noisy pairs of which 25 % are reflected features (outliers):
    α and g₀ to 0.01. Too few or constant backgrounds: undetermined (None)."""
    rng = np.random.default_rng(int(alpha * 100 + offset * 10))
    bg = rng.uniform(0.05, 2.0, 200)
    rim = alpha * bg + offset + rng.normal(0.0, 0.003, 200)
    bad = rng.random(200) < 0.25
    rim[bad] = rng.uniform(0.0, 3.0, bad.sum())
    fitted = rim_step.fit_rim_line(bg, rim)
    assert fitted is not None
    assert abs(fitted[0] - alpha) < 0.01 and abs(fitted[1] - offset) < 0.01, fitted
    assert rim_step.fit_rim_line(bg[:8], rim[:8]) is None
    assert rim_step.fit_rim_line(np.ones(50), rim[:50]) is None


@settings(max_examples=60, deadline=None)
@given(alpha=st.floats(-1.0, 3.0), offset=st.floats(-0.5, 0.5), n=st.integers(20, 2500),
       outliers=st.floats(0.0, 0.4), seed=st.integers(0, 2**32 - 1))
def test_rim_line_start_resists_outliers_at_any_size(alpha, offset, n, outliers, seed):
    """The repeated-median start: exact inliers (some sharing a background value) and up to
    40 % outliers far off the line, 20 to 2500 points (above RIM_LINE_START_POINTS the start
    reads every k-th), at least 12 inliers (fewer: undetermined by rule): α and g₀ recovered
    to 1e-6 of the data's scale."""
    rng = np.random.default_rng(seed)
    bg = np.round(rng.uniform(0.05, 2.0, n), 2)  # rounded: ties in the background
    rim = alpha * bg + offset
    bad = rng.permutation(n)[: int(outliers * n)]
    rim[bad] += rng.choice([-1.0, 1.0], bad.size) * rng.uniform(5.0, 50.0, bad.size)
    if np.ptp(bg[np.setdiff1d(np.arange(n), bad)]) == 0:
        return  # the inliers alone do not determine a line
    fitted = rim_step.fit_rim_line(bg, rim)
    assert fitted is not None
    scale = 1.0 + abs(alpha) + abs(offset)
    assert abs(fitted[0] - alpha) <= 1e-6 * scale and abs(fitted[1] - offset) <= 1e-6 * scale, fitted


def test_rim_line_resolves_the_step_against_a_steep_reflection():
    """Profiles whose rim value obeys one line (rim = 0.65·background) but whose reflection just
    inside climbs steeply (√-ramp up to 3× the step) under noise and 1.5 px blur: a free step
    per profile trades its position against the ramp, the rim line cannot. Stated tolerance:
    the line's median error ≤ 0.5 × the free fit's and ≤ 0.15 px (measured 0.10 vs 0.44 px)."""
    rng = np.random.default_rng(12)
    k, sigma = 300, 1.5
    t = np.arange(-6.0, 12.0 + 1e-9, rim_step.STEP_SAMPLE_PX)
    t0 = rng.uniform(-1.0, 1.0, k)
    level = rng.uniform(0.2, 2.0, k)
    delta = (0.65 - 1.0) * level
    beta = rng.uniform(-3.0, 3.0, k) * np.abs(delta)
    x = (t0[:, None] - t[None, :]) / sigma
    p = level[:, None] + delta[:, None] * rim_step._norm_cdf(x) + beta[:, None] * np.sqrt(sigma) * rim_step._blurred_sqrt(x)
    p = p + rng.normal(0.0, 0.01, p.shape) * level[:, None]
    w = np.ones_like(p)
    free = rim_step.fit_blurred_steps(p, w, t, sigma, reach=2.0)
    line = rim_step.fit_blurred_steps(p, w, t, sigma, reach=2.0, rim_line=(0.65, 0.0))
    err_free = np.nanmedian(np.abs(free["offset"] - t0))
    err_line = np.nanmedian(np.abs(line["offset"] - t0))
    assert np.isfinite(line["offset"]).mean() > 0.9
    assert err_line <= 0.5 * err_free and err_line <= 0.15, (err_line, err_free)
    assert np.allclose(line["delta"], -0.35 * line["level"], rtol=1e-9, atol=1e-12)


def test_rim_line_on_8bit_frames_whose_background_is_clipped_on_one_side():
    """An 8-bit frame (blur 1 px, 1 % noise) of a ball (r 90 px) whose background is a clipped
    white wall on the left half and dark texture on the right, refined from 0.6 px off: the rim
    line, now used on display frames too, puts the radius within 0.8 px on every seed and closer
    than free steps per profile (measured |dr| 0.04–0.74 against 0.82–1.07 px), and the centre
    closer at the median (0.60 against 0.76 px)."""
    import cv2

    from probetool.color import srgb_encode

    w, h, r, cx, cy = 360, 300, 90.0, 181.3, 148.6
    start = Circle(cx + 0.3, cy - 0.2, r - 0.5)
    errors = {True: [], False: []}
    for seed in range(4):
        rng = np.random.default_rng(seed)
        bg = smooth_noise(h, w, rng) * 0.6 + 0.1
        bg[:, :int(cx)] = 4.0
        img = cv2.GaussianBlur(render_ortho_ball(w, h, cx, cy, r, background=bg, ss=4), (0, 0), 1.0)
        img = img * (1 + 0.01 * rng.standard_normal(img.shape)).astype(np.float32)
        frame = (np.rint(srgb_encode(np.clip(img, 0, 1)) * 255) / 255).astype(np.float32)
        for line in (True, False):
            c, _, _, facts = rim_step.refine_rim_step(frame, start, encoding="display", rim_line=None if line else False)
            assert (facts["rim_line"] is not None) == line
            errors[line].append((abs(c.r - r), np.hypot(c.cx - cx, c.cy - cy)))
    with_line, free = np.array(errors[True]), np.array(errors[False])
    assert np.all(with_line[:, 0] < 0.8) and np.all(with_line[:, 0] < free[:, 0]), (with_line, free)
    assert np.median(with_line[:, 1]) < np.median(free[:, 1]), (with_line, free)


def test_edge_profiles_that_leave_the_frame_are_searched_inside_it():
    """A ball 3 px from the bottom edge, searched ±20 px: the profiles pointing at the edge leave
    the frame, yet they still give their rim point (to 0.3 px), so the arc near the border
    constrains the fit; the frame fraction still counts whole in-frame profiles only."""
    rng = np.random.default_rng(2)
    w, h, r = 400, 300, 120.0
    cx, cy = 200.3, h - r - 3.0
    img = render_ortho_ball(w, h, cx, cy, r, background=smooth_noise(h, w, rng), ss=4)
    lum = radial_profiles.luminance(img)
    e = bd.edge_candidates(lum, Circle(cx, cy, r), 20.0, 720, bd._log_floor(lum))
    down = np.sin(e["angles"]) > 0.99  # within 8° of straight down, toward the edge
    assert down.sum() >= 10
    best = np.nanmin(np.abs(e["radius"][down] - r), axis=1)
    assert np.nanmedian(best) < 0.3
    assert e["in_frame"] < e["total"] - down.sum() + 1


def test_large_blurred_ball_next_to_the_frame_edge():
    """A 870 px ball 5 px from the frame's edge with 1.5 px of defocus in a real environment
    (the ``sizes`` benchmark capture that the whole-profile rule lost: 40 px off): centre
    within 1 px and radius within 0.5 % (measured 0.24 px, 0.12 %)."""
    from probetool.bench import crop as bench_crop

    if not bench_crop._data_root().exists():
        pytest.skip("shared test data (lat-long environments) not found")
    env = dict(bench_crop.environments())["studio"]
    r = 434.6
    cap = bench_crop.make_capture(env, np.random.default_rng(4), width=1512, height=1136, radius=r, blur_px=1.5,
                                  centre=(1074.5, 1136 - r - 5.0))
    cx, cy, r = cap["truth"]
    d = bd.detect_ball(cap["hdr"])
    assert np.hypot(d.circle.cx - cx, d.circle.cy - cy) < 1.0 and abs(d.circle.r - r) / r < 0.005
