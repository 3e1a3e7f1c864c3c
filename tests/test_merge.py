"""merge library: response recovery, exposures, weights, saturation rules, tiling, variance, RAW, alignment.

Brackets are made here from a known radiance field and a known monotone response (small
and fast); tolerances are stated next to each assertion.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from probetool import merge as mg
from probetool import response_recovery as rr
from probetool.errors import InputError, ProcessingError

from conftest import REPO, shared_data


# ----------------------------------------------------------------------------- helpers


def gamma_curve(x, gamma=2.2):
    return np.clip(x, 0, 1) ** (1 / gamma)


def true_log_inverse(curve, bits=8):
    """ln f⁻¹(z / max) for every code, by inverting the curve on a fine grid."""
    xs = np.exp(np.linspace(math.log(1e-9), 0, 400_000))
    ys = curve(xs) * (2 ** bits - 1)
    return np.log(np.interp(np.arange(2 ** bits), ys, xs))


def radiance_field(h=96, w=128, lo=-11.0, hi=1.0, seed=0):
    """A smooth field of radiances spanning 2^lo … 2^hi (a ramp plus smooth blobs), 3 channels."""
    rng = np.random.default_rng(seed)
    import cv2

    blobs = cv2.resize(rng.uniform(lo, hi, (h // 8, w // 8, 3)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    ramp = np.linspace(lo, hi, w)[None, :, None]
    return np.exp2(np.clip(0.5 * blobs + 0.5 * ramp, lo, hi)).astype(np.float64)


def shoot(radiance, times, curve=gamma_curve, read=0.0005, gain=3e-5, bits=8, seed=1):
    rng = np.random.default_rng(seed)
    top = 2 ** bits - 1
    frames = []
    for t in times:
        x = radiance * t
        if read or gain:
            x = x + rng.normal(0.0, 1.0, x.shape) * np.sqrt(gain * np.maximum(x, 0) + read ** 2)
        z = np.clip(np.rint(curve(x) * top), 0, top)
        frames.append(z.astype(np.uint8 if bits == 8 else np.uint16))
    return frames


def stops_error(curve: rr.ResponseCurve, truth: np.ndarray, lo: int, hi: int) -> np.ndarray:
    g = curve.log_inverse / math.log(2)
    t = truth / math.log(2)
    err = g - t[None]
    err -= err[:, 30:226].mean(axis=1, keepdims=True)
    return np.abs(err[:, lo:hi + 1])


TIMES = [2.0 ** k for k in range(7)]


# ----------------------------------------------------------------------------- response recovery


def test_debevec_recovers_gamma_curve():
    frames = shoot(radiance_field(), TIMES)
    curve = rr.recover_debevec(frames, TIMES)
    truth = true_log_inverse(gamma_curve)
    mid = stops_error(curve, truth, 30, 225)
    assert mid.mean() < 0.02 and mid.max() < 0.06, (mid.mean(), mid.max())  # stops
    assert np.all(np.diff(curve.log_inverse, axis=1) > 0)
    assert np.isfinite(curve.log_inverse).all()
    assert abs(curve.log_inverse[:, -1].mean()) < 1e-12  # normalised: mean top code = exposure 1


def test_debevec_monotone_and_finite_for_codes_that_never_occur():
    # Radiance limited so that codes above ~150 never occur, and heavy noise to make the raw solve wiggle.
    field = radiance_field(lo=-9, hi=-4)
    frames = shoot(field, [1, 2, 4], read=0.004)
    assert max(int(f.max()) for f in frames) < 200
    curve = rr.recover_debevec(frames, [1, 2, 4], smoothness=0.01, samples=300)
    assert np.isfinite(curve.log_inverse).all()
    assert np.all(np.diff(curve.log_inverse, axis=1) > 0)


def test_monotone_qp_satisfies_kkt():
    rng = np.random.default_rng(3)
    n = 40
    a = rng.normal(size=(60, n))
    s = a.T @ a + 0.1 * np.eye(n)
    r = rng.normal(size=n) * 5
    eps = 1e-3
    g = rr._monotone_qp(s, r, eps)
    assert np.all(np.diff(g) >= eps - 1e-9)
    # Optimality: no feasible direction (small monotone-preserving perturbation) lowers the objective.
    f = lambda x: 0.5 * x @ s @ x - r @ x
    for _ in range(200):
        step = rng.normal(size=n) * 1e-3
        trial = g + step
        if np.all(np.diff(trial) >= eps):
            assert f(trial) >= f(g) - 1e-9


def test_robertson_no_nan_for_unobserved_codes():
    field = radiance_field(lo=-9, hi=-3)
    frames = shoot(field, [1, 2, 4, 8])
    curve = rr.recover_robertson(frames, [1, 2, 4, 8])
    assert np.isfinite(curve.log_inverse).all()
    assert np.all(np.diff(curve.log_inverse, axis=1) > 0)
    truth = true_log_inverse(gamma_curve)
    err = stops_error(curve, truth, 40, 200)
    assert np.median(err) < 0.1  # stops; Robertson is less accurate than Debevec-Malik here


def test_linear_response_and_json_round_trip(tmp_path):
    lin = rr.linear_response(8)
    assert np.allclose(lin.linear()[0, 1:], np.arange(1, 256) / 255)
    path = lin.save(tmp_path / "lin.json")
    back = rr.ResponseCurve.load(path)
    assert np.allclose(back.log_inverse, lin.log_inverse, atol=1e-8)
    frames = shoot(radiance_field(), TIMES[:4], bits=16)
    curve16 = rr.recover_debevec(frames, TIMES[:4], bits=16, samples=800)
    assert curve16.log_inverse.shape == (3, 65536) and curve16.nodes is not None
    back16 = rr.ResponseCurve.load(curve16.save(tmp_path / "c16.json"))
    assert np.abs(back16.log_inverse - curve16.log_inverse).max() < 1e-4  # ln units: node interpolation
    assert (tmp_path / "c16.json").stat().st_size < 200_000


def test_response_file_errors(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        rr.ResponseCurve.load(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(InputError, match="cannot read"):
        rr.ResponseCurve.load(bad)
    bad.write_text('{"format": "something-else"}')
    with pytest.raises(InputError, match="not a probetool response"):
        rr.ResponseCurve.load(bad)


def test_debevec_16bit_binned():
    curve = lambda x: gamma_curve(x, 1.8)
    frames = shoot(radiance_field(), TIMES[:5], curve=curve, bits=16)
    got = rr.recover_debevec(frames, TIMES[:5], bits=16)
    truth = true_log_inverse(curve, 16)
    g = got.log_inverse[:, ::257] / math.log(2)
    t = truth[::257] / math.log(2)
    err = g - t
    err -= err[:, 30:226].mean(axis=1, keepdims=True)
    assert np.abs(err[:, 30:226]).mean() < 0.02  # stops, 8-bit-equivalent mid codes


# ----------------------------------------------------------------------------- exposures


def test_exposure_from_metadata_and_exact_times():
    assert mg.exposure_from_metadata({"exposure_time": 1 / 30, "iso": 200, "f_number": 4}) == pytest.approx(1 / 30 * 2 / 16)
    assert mg.exposure_from_metadata({}) is None
    assert mg.exposure_from_metadata({"exposure_time": "junk"}) is None
    snapped = mg.snap_to_third_stops([1 / 30, 1 / 60, 1 / 125, 1 / 250, 15.0, 1 / 3])
    assert snapped[:5] == pytest.approx([2 ** -5, 2 ** -6, 2 ** -7, 2 ** -8, 16.0])
    assert snapped[5] == pytest.approx(2 ** (-5 / 3))
    assert mg.snap_to_third_stops([0.29])[0] == pytest.approx(0.29)  # 0.12 stop from the series: kept
    assert mg.parse_times("1/30, 0.5,2") == pytest.approx([1 / 30, 0.5, 2.0])
    with pytest.raises(InputError):
        mg.parse_times("1/30,abc")
    with pytest.raises(InputError):
        mg.parse_times("-1")


def test_exposure_list_formats(tmp_path):
    from probetool.image_io import write_image

    for name in ("a.png", "b.png"):
        write_image(tmp_path / name, np.zeros((4, 4, 3), np.float32))
    listing = tmp_path / "list.txt"
    listing.write_text("# Number of Images\r\n2\r\n# Filename 1/shutter\r\na.ppm 0.5 8 0 0\r\nb.png 0.25\r\n")
    entries = mg.read_exposure_list(listing, reciprocal=True)
    assert [p.name for p, _ in entries] == ["a.png", "b.png"]
    assert [t for _, t in entries] == pytest.approx([2.0, 4.0])
    entries = mg.read_exposure_list(listing)
    assert [t for _, t in entries] == pytest.approx([0.5, 0.25])
    listing.write_text("c.png 1\n")
    with pytest.raises(InputError, match="no such file"):
        mg.read_exposure_list(listing)
    listing.write_text("a.png zero\n")
    with pytest.raises(InputError, match="not a number"):
        mg.read_exposure_list(listing)


def test_missing_exposure_is_an_error_naming_the_file():
    frames = shoot(radiance_field(), TIMES[:2])
    br = mg.Brackets(frames, 8, ["one.png", "two.png"], [{"exposure_time": 0.01}, {}])
    with pytest.raises(InputError, match="two.png"):
        mg.resolve_exposures(br)
    exposures, source = mg.resolve_exposures(br, [1 / 60, 1 / 30])
    assert exposures == pytest.approx([1.0, 2.0]) and source.startswith("given")


def test_fit_exposures_recovers_ratios():
    field = radiance_field()
    frames = shoot(field, [1, 2, 4, 8])
    truth = rr.ResponseCurve(np.tile(true_log_inverse(gamma_curve), (3, 1)), 8, "truth")
    fitted = mg.fit_exposures(frames, [1, 1.5, 5, 6], truth)  # wrong metadata, right order
    assert np.log2(fitted) == pytest.approx([0, 1, 2, 3], abs=0.03)  # stops


# ----------------------------------------------------------------------------- merging


def _truth_curve(curve=gamma_curve):
    g = true_log_inverse(curve)
    g = np.maximum(g, g[1] - 1.0)
    return rr.ResponseCurve(np.tile(g - g[-1], (3, 1)), 8, "truth")


def _well_exposed(frames):
    ok = np.zeros(frames[0].shape[:2], bool)
    for f in frames:
        ok |= np.all((f > 25) & (f < 230), axis=2)
    return ok


@pytest.mark.parametrize("weights", ["noise", "hat", "gaussian"])
def test_merge_with_true_curve_is_accurate(weights):
    field = radiance_field()
    frames = shoot(field, TIMES, read=0.0, gain=0.0)  # quantisation only
    result = mg.merge_frames(frames, TIMES, _truth_curve(), weights=weights)
    ok = _well_exposed(frames)
    err = np.abs(np.log2(result.radiance[ok] / field[ok]))
    assert np.median(err) < 0.01 and np.percentile(err, 99) < 0.05  # stops
    assert np.isfinite(result.radiance).all()


def test_merge_end_to_end_beats_single_frame_noise():
    field = radiance_field(h=128, w=160)
    frames = shoot(field, TIMES, read=0.001, gain=5e-5)
    curve = rr.recover_debevec(frames, TIMES)
    result = mg.merge_frames(frames, TIMES, curve)
    ok = _well_exposed(frames)
    err = np.log2(result.radiance[ok] / field[ok])
    err -= np.median(err)  # one global scale
    assert np.median(np.abs(err)) < 0.03 and np.percentile(np.abs(err), 95) < 0.12  # stops


def test_worst_channel_rule_keeps_highlight_colour():
    # One pixel: red is clipped in the long frame only, green/blue are not. The long
    # frame must be dropped for all channels, so the colour comes from the short frames.
    field = np.array([[[0.9, 0.3, 0.1]]]) * np.ones((8, 8, 3))
    times = [0.25, 0.5, 2.0]
    frames = shoot(field, times, read=0.0, gain=0.0)
    assert frames[2][0, 0, 0] == 255 and frames[2][0, 0, 1] < 250
    curve = _truth_curve()
    result = mg.merge_frames(frames, times, curve)
    rgb = result.radiance[0, 0] * times[0]
    ratio = rgb / rgb[1]
    assert ratio == pytest.approx([3.0, 1.0, 1 / 3], rel=0.02)
    assert not result.clipped.any()


def test_pixels_clipped_or_black_everywhere_are_flagged():
    field = radiance_field(h=32, w=40, lo=-6, hi=-2)
    field[:4, :4] = 1e4  # a "sun": clipped in every frame
    field[-4:, -4:] = 1e-9  # black in every frame
    times = [1.0, 2.0, 4.0]
    frames = shoot(field, times, read=0.0, gain=0.0)
    result = mg.merge_frames(frames, times, _truth_curve())
    assert result.clipped[:4, :4].all() and result.clipped.sum() == 16
    assert result.black[-4:, -4:].all() and result.black.sum() == 16
    # clipped pixels take the shortest exposure's value: full scale / shortest time
    assert result.radiance[:4, :4] == pytest.approx(1.0 / times[0], rel=1e-3)
    assert result.stats["clipped_fraction"] == pytest.approx(16 / (32 * 40))
    assert np.isfinite(result.radiance).all()


def test_tiles_and_threads_do_not_change_the_result():
    field = radiance_field(h=100, w=64)
    frames = shoot(field, TIMES[:4])
    curve = _truth_curve()
    one = mg.merge_frames(frames, TIMES[:4], curve, threads=1, variance=True)
    many = mg.merge_frames(frames, TIMES[:4], curve, threads=2, tile_bytes=1, variance=True)
    assert many.stats["tiles"] > 5
    assert np.array_equal(one.radiance, many.radiance) and np.array_equal(one.variance, many.variance)


def test_variance_predicts_the_scatter():
    # A flat field at several levels: the empirical variance over pixels matches the model's.
    levels = np.array([0.003, 0.02, 0.1])
    field = np.repeat(levels, 3)[None, :, None] * np.ones((400, 9, 3))
    times = [1.0, 2.0, 4.0]
    noise = mg.NoiseModel(gain=5e-5, read=0.002)
    frames = shoot(field, times, read=noise.read, gain=noise.gain, seed=5)
    result = mg.merge_frames(frames, times, _truth_curve(), noise=noise, variance=True)
    for col in (0, 3, 6):
        empirical = result.radiance[:, col, 1].var()
        predicted = result.variance[:, col, 1].mean()
        assert 0.6 < empirical / predicted < 1.6, (col, empirical, predicted)


def test_merge_rejects_bad_frames():
    frames = shoot(radiance_field(), TIMES[:2])
    with pytest.raises(InputError, match="differ in size"):
        mg.merge_frames([frames[0], frames[1][:-1]], TIMES[:2], _truth_curve())
    with pytest.raises(InputError):
        mg.merge_frames(frames, [1.0, -1.0], _truth_curve())
    with pytest.raises(InputError):
        mg.merge_frames(frames, TIMES[:2], _truth_curve(), weights="nope")


def test_all_frames_saturated_is_a_clear_error():
    frames = [np.full((16, 16, 3), 255, np.uint8) for _ in range(3)]
    with pytest.raises(ProcessingError, match="well exposed"):
        rr.recover_debevec(frames, [1, 2, 4])
    result = mg.merge_frames(frames, [1, 2, 4], _truth_curve())
    assert result.clipped.all()


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), log_range=st.floats(math.log2(1e-4) + 0.01, math.log2(1e6)),
       steps=st.lists(st.floats(0.2, 3.0), min_size=6, max_size=6))
def test_property_random_monotone_response(seed, log_range, steps):
    """Random monotone response + scene range 1e-4 … 1e6: finite output, accurate where well exposed."""
    knots_y = np.concatenate([[0.0], np.cumsum(steps)])
    knots_y /= knots_y[-1]
    knots_x = np.linspace(0, 1, knots_y.size) ** 2.0
    curve = lambda x: np.interp(np.clip(x, 0, 1), knots_x, knots_y)
    span = max(abs(log_range), 1.0)
    n = int(min(12, max(3, math.ceil(span) + 2)))
    times = [2.0 ** k for k in range(n)]
    field = radiance_field(h=48, w=64, lo=-span - 1, hi=-1, seed=seed)
    frames = shoot(field, times, curve=curve, read=0.0005, gain=1e-5, seed=seed + 1)
    table = true_log_inverse(curve)
    table = np.maximum(table, table[1] - 1)
    truth_curve = rr.ResponseCurve(np.tile(table - table[-1], (3, 1)), 8, "truth")
    result = mg.merge_frames(frames, times, truth_curve)
    assert np.isfinite(result.radiance).all() and (result.radiance >= 0).all()
    ok = _well_exposed(frames) & (field.min(axis=2) > 0)
    if ok.sum() > 50:
        err = np.abs(np.log2(np.maximum(result.radiance[ok], 1e-30) / field[ok]))
        assert np.median(err) < 0.05  # stops
    recovered = rr.recover_debevec(frames, times, samples=500)
    assert np.isfinite(recovered.log_inverse).all()
    assert np.all(np.diff(recovered.log_inverse, axis=1) > 0)
    assert np.isfinite(mg.merge_frames(frames, times, recovered).radiance).all()


@settings(max_examples=15, deadline=None)
@given(level=st.floats(1e-8, 1e8), n=st.integers(1, 5))
def test_property_extreme_radiance_never_nan(level, n):
    times = [2.0 ** k for k in range(n)]
    frames = shoot(np.full((6, 6, 3), level), times, read=0.0, gain=0.0)
    result = mg.merge_frames(frames, times, _truth_curve())
    assert np.isfinite(result.radiance).all()
    # The JPEG chroma path and the code-noise term keep every value finite too.
    frames[0][::2, ::3] = 255 - frames[0][::2, ::3]  # some colour edges
    jpeg = mg.merge_frames(frames, times, _truth_curve(), chroma=[(2, 2)] * n, noise=mg.NoiseModel(code=1.5))
    assert np.isfinite(jpeg.radiance).all() and (jpeg.radiance > 0).all()


# ----------------------------------------------------------------------------- pipeline, RAW, alignment


def test_single_frame_uses_inverse_response_with_warning(caplog):
    frames = shoot(radiance_field(), [1.0])
    br = mg.Brackets(frames, 8, ["only.png"], [{}])
    with caplog.at_level("WARNING", logger="probetool"):
        result, curve, summary = mg.merge_brackets(br, [1.0])
    assert "single frame" in caplog.text
    assert summary["response"] == "srgb" and np.isfinite(result.radiance).all()


def test_pipeline_sorts_and_tolerates_duplicates():
    field = radiance_field()
    times = [4.0, 1.0, 2.0, 2.0]
    frames = shoot(field, times)
    br = mg.Brackets(frames, 8, [f"f{i}" for i in range(4)], [{}] * 4)
    result, curve, summary = mg.merge_brackets(br, times)
    assert summary["sorted"] and summary["duplicate_exposures"] == 1
    ok = _well_exposed(frames)
    err = np.log2(result.radiance[ok] / field[ok] * times[0])  # exposure 1 = first frame given
    assert np.median(np.abs(err - np.median(err))) < 0.03


def test_alignment_recovers_translation():
    """AlignMTB on a natural image (the repository's sample capture), frames shifted by known amounts."""
    from probetool.align import align_frames, apply_shift
    from probetool.image_io import read_image

    folder = REPO / "sample_brackets"
    if not (folder / "frame_03.jpg").exists():
        pytest.skip("sample_brackets not present")
    frames = [read_image(folder / f"frame_0{k}.jpg").codes for k in (3, 4, 5)]
    moved = [apply_shift(frames[0], (4, -3)), frames[1], apply_shift(frames[2], (-2, 5))]
    _, shifts = align_frames(moved, 1)
    assert shifts == [(-4, 3), (0, 0), (2, -5)]


def test_raw_decoding_is_linear_16bit():
    from probetool.raw import is_raw, read_raw

    path = shared_data("raw", "RAW_KODAK_DC50.KDC")
    assert is_raw(path) and not is_raw("a.jpg")
    image = read_raw(path)
    assert image.codes.dtype == np.uint16 and image.codes.shape[2] == 3 and image.bits == 16
    assert image.metadata["encoding"] == "linear"
    assert image.metadata["exposure_time"] == pytest.approx(0.00435, rel=1e-3)
    levels = image.metadata["raw"]
    assert levels["white_level"] == 16383 and levels["data_max"] <= 16383
    br = mg.load_brackets([path])
    result, curve, summary = mg.merge_brackets(br, [1.0])
    assert summary["response"] == "linear" and np.isfinite(result.radiance).all()


def test_raw_level_check_finds_a_saturation_plateau():
    from probetool.raw import check_levels

    data = np.arange(10_000, dtype=np.uint16) % 4000
    data[:500] = 4095
    found = check_levels(data, [256, 256, 256, 256], 16383)
    assert found["saturation"] == 4095


def test_raw_and_jpeg_mixed_is_an_error(tmp_path):
    with pytest.raises(InputError, match="cannot mix RAW and LDR"):
        mg.load_brackets([tmp_path / "a.CR2", tmp_path / "b.jpg"])


# ----------------------------------------------------------------------------- JPEG chroma and code noise


def _jpeg420(codes: np.ndarray, quality: int = 95) -> np.ndarray:
    """Encode and decode with libjpeg (through OpenCV): 4:2:0 chroma, as cameras and synth write."""
    import cv2

    params = [cv2.IMWRITE_JPEG_QUALITY, quality, cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420]
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(codes[..., ::-1]), params)
    assert ok
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].copy()


def _subsample_420_exactly(codes: np.ndarray) -> np.ndarray:
    """The JPEG chroma path without DCT quantisation: JFIF YCbCr, 2×2 box means of the chroma,
    bilinear ("fancy") upsampling back, RGB rounded to codes."""
    import cv2

    m = mg.JFIF_RGB_TO_YCC.astype(np.float64)
    ycc = codes.astype(np.float64) @ m.T
    h, w = codes.shape[:2]
    chroma = cv2.resize(ycc[..., 1:].astype(np.float32), (w // 2, h // 2), interpolation=cv2.INTER_AREA)
    chroma = cv2.resize(chroma, (w, h), interpolation=cv2.INTER_LINEAR)
    rgb = np.concatenate([ycc[..., :1], chroma], axis=2) @ np.linalg.inv(m).T
    return np.clip(np.rint(rgb), 0, 255).astype(np.uint8)


def _two_colour_edge(h=64, w=96, a=(230, 200, 60), b=(20, 40, 120), angle=0.3):
    """Codes of a slanted edge between colours a and b, antialiased over one pixel."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    d = (xx - w * 0.43) * math.cos(angle) + (yy - h / 2) * math.sin(angle)
    alpha = np.clip(0.5 - d, 0, 1)[..., None]
    return alpha * np.asarray(a, float) + (1 - alpha) * np.asarray(b, float)


def test_chroma_reconstruction_is_exact_for_a_two_colour_edge():
    # Codes that mix two colours are on one colour line (C = a·Y + b exactly), the model the
    # reconstruction inverts: the chroma smear of 4:2:0 (up to 76 codes here) must vanish,
    # leaving only rounding (≤ 2 codes; RMS 0.1).
    source = _two_colour_edge()
    decoded = _subsample_420_exactly(np.rint(source).astype(np.uint8))
    assert np.abs(decoded - source).max() > 50
    fixed = mg.reconstruct_chroma(decoded)
    err = np.abs(fixed.astype(float) - source)
    assert err.max() <= 2.0 and np.sqrt(np.mean(err ** 2)) < 0.15, (err.max(), np.sqrt(np.mean(err ** 2)))
    # Luma is not touched (to the rounding of the RGB codes).
    y = lambda z: z.astype(float) @ mg.JFIF_RGB_TO_YCC[0].astype(float)
    assert np.abs(y(fixed) - y(decoded)).max() <= 1.0


def test_chroma_reconstruction_on_real_jpeg_edges():
    # Coloured discs through libjpeg at quality 95, 4:2:0: the RGB error on edge pixels must
    # fall by more than half (measured 18.3 → 5.4 codes RMS), flat regions must not get worse
    # (JPEG noise there, 1.9 codes RMS, ± 0.1).
    import cv2

    rng = np.random.default_rng(3)
    h, w = 128, 160
    img = np.zeros((h, w, 3)) + rng.uniform(20, 235, 3)
    yy, xx = np.mgrid[0:h, 0:w]
    for _ in range(12):
        cy, cx, r = rng.uniform(0, h), rng.uniform(0, w), rng.uniform(6, 30)
        m = np.clip(r - np.hypot(yy - cy, xx - cx) + 0.5, 0, 1)[..., None]
        img = m * rng.uniform(20, 235, 3) + (1 - m) * img
    source = np.rint(img).astype(np.uint8)
    decoded = _jpeg420(source)
    fixed = mg.reconstruct_chroma(decoded)
    edge = cv2.dilate(cv2.Canny(source, 20, 60), np.ones((3, 3), np.uint8)) > 0
    rms = lambda z, m: float(np.sqrt(np.mean((z.astype(float) - source)[m] ** 2)))
    assert rms(fixed, edge) < 0.5 * rms(decoded, edge), (rms(fixed, edge), rms(decoded, edge))
    assert rms(fixed, ~edge) < rms(decoded, ~edge) + 0.1


def test_chroma_reconstruction_rows_strips_and_odd_sizes():
    rng = np.random.default_rng(0)
    import cv2

    base = cv2.resize(rng.integers(0, 256, (12, 16, 3)).astype(np.uint8), (97, 75), interpolation=cv2.INTER_NEAREST)
    decoded = _jpeg420(base)
    whole = mg.reconstruct_chroma(decoded, strip_rows=1000)
    assert whole.shape == decoded.shape and whole.dtype == np.uint8
    assert (whole != decoded).any()
    for rows in (7, 16, 33):  # any split, also odd, gives the same values
        assert np.array_equal(mg.reconstruct_chroma(decoded, strip_rows=rows), whole)
    assert np.array_equal(mg.reconstruct_chroma_rows(decoded, 11, 40), whole[11:40])
    flat = np.full((20, 30, 3), (200, 40, 90), np.uint8)
    assert np.array_equal(mg.reconstruct_chroma(flat), flat)  # nothing to restore
    assert np.array_equal(mg.reconstruct_chroma(decoded, (1, 1)), decoded)
    with pytest.raises(InputError):
        mg.reconstruct_chroma(decoded.astype(np.uint16))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), h=st.integers(1, 40), w=st.integers(1, 40),
       kind=st.sampled_from(["noise", "extremes", "blocks"]))
def test_property_chroma_reconstruction_total(seed, h, w, kind):
    # Any frame (1×1 up, saturated, random): uint8 of the same shape, luma kept to rounding
    # where no channel saturates in the result, and deterministic.
    rng = np.random.default_rng(seed)
    if kind == "noise":
        z = rng.integers(0, 256, (h, w, 3)).astype(np.uint8)
    elif kind == "extremes":
        z = (rng.integers(0, 2, (h, w, 3)) * 255).astype(np.uint8)
    else:
        z = np.repeat(np.repeat(rng.integers(0, 256, (h // 4 + 1, w // 4 + 1, 3)), 4, 0), 4, 1)[:h, :w].astype(np.uint8)
    out = mg.reconstruct_chroma(z)
    assert out.shape == z.shape and out.dtype == np.uint8
    assert np.array_equal(out, mg.reconstruct_chroma(z, strip_rows=5))
    y = lambda x: x.astype(float) @ mg.JFIF_RGB_TO_YCC[0].astype(float)
    inside = np.all((out > 0) & (out < 255), axis=2)
    assert np.all(np.abs(y(out) - y(z))[inside] <= 1.0)


def _colour_discs(h=160, w=192, n=40, seed=4):
    """A linear radiance field of 40 coloured discs over 7+ stops (every pixel near a colour edge)."""
    rng = np.random.default_rng(seed)
    img = np.ones((h, w, 3)) * np.exp2(rng.uniform(-6, -1, 3))
    yy, xx = np.mgrid[0:h, 0:w] + 0.5
    for _ in range(n):
        cy, cx, r = rng.uniform(0, h), rng.uniform(0, w), rng.uniform(4, 24)
        m = np.clip(r - np.hypot(yy - cy, xx - cx) + 0.5, 0, 1)[..., None]
        img = m * np.exp2(rng.uniform(-8, -1) + rng.uniform(-1.5, 1.5, 3)) + (1 - m) * img
    return img


def test_merge_undoes_jpeg_chroma_subsampling():
    # A bracket of JPEG (4:2:0, q95) frames of coloured discs, merged with the true curve:
    # with the chroma reconstructed per tile the 95th percentile of |log2(est/true)| over
    # well-exposed pixels drops by more than 30 % (measured 0.43 → 0.23 stop), the median
    # does not get worse (±2 %), and tiles/threads do not change the result.
    field = _colour_discs()
    times = [2.0 ** k for k in range(5)]
    frames = [_jpeg420(z) for z in shoot(field, times, read=0.0005, gain=3e-5)]
    curve = _truth_curve()
    ok = _well_exposed(frames)
    err = lambda r: np.abs(np.log2(r.radiance[ok] / field[ok]))
    plain = mg.merge_frames(frames, times, curve)
    fixed = mg.merge_frames(frames, times, curve, chroma=[(2, 2)] * len(frames), threads=1)
    assert np.percentile(err(fixed), 95) < 0.7 * np.percentile(err(plain), 95)
    assert np.median(err(fixed)) < 1.02 * np.median(err(plain))
    assert fixed.stats["chroma_reconstructed_frames"] == len(frames)
    tiled = mg.merge_frames(frames, times, curve, chroma=[(2, 2)] * len(frames), threads=2, tile_bytes=1)
    assert tiled.stats["tiles"] > 5 and np.array_equal(tiled.radiance, fixed.radiance)


def test_code_noise_enters_the_variance_through_the_slope():
    # Var[h(Z)] = gain·h + read² + h'(z)²·(1/12 + σ_code²): check the table at a few codes.
    curve = _truth_curve()
    noise = mg.NoiseModel(gain=5e-5, read=0.001, code=1.5)
    tab = mg.frame_tables(curve, [1.0, 4.0], noise=noise)
    lin, dlin = curve.linear(), curve.linear_derivative()
    for z in (20, 100, 200):
        expected = noise.gain * lin[0, z] + noise.read ** 2 + dlin[0, z] ** 2 * (1 / 12 + 1.5 ** 2)
        assert tab["variance"][0, 0, z] == pytest.approx(expected, rel=1e-5)
        assert tab["variance"][1, 0, z] == pytest.approx(expected / 16, rel=1e-5)
    # The code term adds (h'/h)²·σ² to the relative variance: most in the dark codes.
    plain = mg.frame_tables(curve, [1.0], noise=mg.NoiseModel(gain=5e-5, read=0.001, code=0.0))
    coded = mg.frame_tables(curve, [1.0], noise=noise)
    rel2 = lambda t, z: t["variance"][0, 0, z] / t["value"][0, 0, z] ** 2
    for z in (30, 200):
        added = (dlin[0, z] / lin[0, z]) ** 2 * 1.5 ** 2
        assert rel2(coded, z) - rel2(plain, z) == pytest.approx(added, rel=1e-4)


def test_merge_brackets_detects_jpeg_chroma_from_metadata():
    field = _colour_discs(h=64, w=80)
    times = [1.0, 2.0, 4.0]
    frames = [_jpeg420(z) for z in shoot(field, times)]
    meta = [{"attributes": {"jpeg:subsampling": "4:2:0"}} for _ in frames]
    jpeg = mg.Brackets(frames, 8, [f"f{k}.jpg" for k in range(3)], meta)
    result, _, summary = mg.merge_brackets(jpeg, times, mg.MergeSettings(response_curve=_truth_curve()))
    assert summary["jpeg_chroma"] == {"frames": 3, "subsampling": ["2x2"]}
    assert result.stats["noise"]["code"] == mg.JPEG_CODE_NOISE
    off, _, summary_off = mg.merge_brackets(jpeg, times, mg.MergeSettings(response_curve=_truth_curve(), chroma="off"))
    assert "jpeg_chroma" not in summary_off and not np.array_equal(off.radiance, result.radiance)
    png = mg.Brackets(frames, 8, [f"f{k}.png" for k in range(3)], [{} for _ in frames])
    res_png, _, summary_png = mg.merge_brackets(png, times, mg.MergeSettings(response_curve=_truth_curve()))
    assert "jpeg_chroma" not in summary_png and res_png.stats["noise"]["code"] == 0.0
    assert mg.jpeg_subsampling({"attributes": {"jpeg:subsampling": "4:2:2"}}) == (2, 1)
    assert mg.jpeg_subsampling({"attributes": {"jpeg:subsampling": "4:4:4"}}) is None
    assert mg.jpeg_subsampling({}) is None
    with pytest.raises(InputError, match="chroma"):
        mg.merge_brackets(jpeg, times, mg.MergeSettings(response_curve=_truth_curve(), chroma="maybe"))


def test_chroma_chunk_selection():
    # Only the chunks marked are restored; the rest keep the decoded codes (a view when none is marked).
    import cv2

    rng = np.random.default_rng(5)
    base = cv2.resize(rng.integers(0, 256, (8, 8, 3)).astype(np.uint8), (256, 128), interpolation=cv2.INTER_NEAREST)
    decoded = _jpeg420(base)
    full = mg.reconstruct_chroma_rows(decoded, 0, 128)
    c0, c1 = mg.chroma_chunk_rows(0, 128, 128)
    ch, cw = mg.CHROMA_CHUNK
    marks = np.zeros((-(-(c1 - c0) // ch), -(-256 // cw)), bool)
    none = mg.reconstruct_chroma_rows(decoded, 0, 128, chunks=marks)
    assert np.array_equal(none, decoded) and not none.flags.writeable
    marks[0, 1] = True
    some = mg.reconstruct_chroma_rows(decoded, 0, 128, chunks=marks)
    inside = (slice(0, ch), slice(cw, 2 * cw))
    assert np.array_equal(some[inside], full[inside])
    outside = np.ones(decoded.shape[:2], bool)
    outside[inside] = False
    assert np.array_equal(some[outside], decoded[outside]) and (full[outside] != decoded[outside]).any()
    present = np.zeros((c1 - c0, 256), np.int64)
    present[3, 200] = 1 << 4
    assert mg.chunk_reduce(present, np.bitwise_or)[0, 1] == 16 and mg.chunk_reduce(present, np.bitwise_or).sum() == 16
    with pytest.raises(ValueError):
        mg.reconstruct_chroma_rows(decoded, 0, 128, chunks=np.ones((3, 3), bool))
