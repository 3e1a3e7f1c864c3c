"""`synth` and camera response curves: geometry against analytic truth, measured ball position,
EXIF, determinism, the response family, CLI manners, and the committed sample_brackets/."""

from __future__ import annotations

import json
import shlex
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from probetool import sphere
from probetool.camera_response import (ResponseCurve, apply_forward, apply_inverse, load_response, parse_response,
                                       response_from_json, response_to_json)
from probetool.errors import InputError
from probetool.image_io import read_image, write_image
from probetool.synth import (Camera, Exposure, Sensor, Supersampling, SynthSettings, ball_outline, make_ball,
                             radiance_at, render_capture, render_radiance)

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "sample_brackets"

CURVES = ["linear", "srgb", "filmic", "gamma:2.2", "gamma:1.6", "scurve:2.0,0.2,2.2", "scurve:0.8,0.5,1.0"]


# ----------------------------------------------------------------------------- response curves


@pytest.mark.parametrize("spec", CURVES)
def test_response_is_monotone_and_inverts(spec):
    curve = parse_response(spec)
    x = np.linspace(0.0, 1.0, 200001)
    y = curve.forward(x)
    assert y[0] == 0.0 and y[-1] == pytest.approx(1.0, abs=1e-12)
    assert np.all(np.diff(y) > 0), "strictly increasing on [0, 1]"
    assert np.all(curve.forward(np.array([1.0, 1.5, 1e8])) == 1.0), "clips at 1"
    assert np.allclose(curve.inverse(y), x, rtol=1e-9, atol=1e-12)
    table = curve.code_table(8)
    assert table.shape == (256,) and table[0] == 0.0 and table[-1] == pytest.approx(1.0)
    assert np.all(np.diff(table) > 0)
    # the code table is the inverse at code/255: forward maps it back onto the codes
    assert np.allclose(curve.forward(table) * 255.0, np.arange(256), atol=1e-8)
    assert curve.code_table(16).shape == (65536,)


@settings(max_examples=200, deadline=None)
@given(spec=st.sampled_from(CURVES), x=st.floats(1e-12, 1.0))
def test_inverse_of_forward_property(spec, x):
    curve = parse_response(spec)
    back = float(curve.inverse(curve.forward(np.array([x])))[0])
    assert back == pytest.approx(x, rel=1e-7, abs=1e-14)


def test_srgb_matches_the_standard():
    curve = parse_response("srgb")
    assert float(curve.forward(np.array(0.0031308))) == pytest.approx(0.04045, abs=1e-6)
    assert float(curve.forward(np.array(0.18))) == pytest.approx(0.461356, abs=1e-6)
    assert float(curve.inverse(np.array(0.5))) == pytest.approx(0.214041, abs=1e-6)


def test_response_json_round_trips(tmp_path):
    for spec in CURVES:
        curve = parse_response(spec)
        again = ResponseCurve.from_json(json.loads(json.dumps(curve.to_json())))
        assert again == curve
    per_channel = (parse_response("srgb"), parse_response("gamma:2.0"), parse_response("filmic"))
    with_tables = json.loads(json.dumps(response_to_json(per_channel, code_table_bits=8)))
    assert len(with_tables["channels"][1]["code_table"]) == 256
    assert response_from_json(with_tables) == per_channel
    # a tabulated curve from a file, and a bare code table
    x = np.linspace(0, 1, 33) ** 2
    path = tmp_path / "curve.json"
    path.write_text(json.dumps({"kind": "table", "params": {"x": x.tolist(), "y": np.linspace(0, 1, 33).tolist()}}))
    table = parse_response(str(path))
    assert float(table.forward(np.array(0.25))) == pytest.approx(0.5)
    assert float(table.inverse(np.array(0.5))) == pytest.approx(0.25)
    codes = load_response(_write(tmp_path / "codes.json", {"code_table": parse_response("srgb").code_table(8).tolist()}))
    xs = np.linspace(0, 1, 1001)
    assert np.max(np.abs(codes.forward(xs) - parse_response("srgb").forward(xs))) < 0.01


def test_per_channel_curves_apply_per_channel():
    curves = (parse_response("linear"), parse_response("gamma:2.0"), parse_response("srgb"))
    x = np.full((2, 2, 3), 0.25)
    y = apply_forward(curves, x)
    assert y[0, 0, 0] == pytest.approx(0.25) and y[0, 0, 1] == pytest.approx(0.5)
    assert y[0, 0, 2] == pytest.approx(float(curves[2].forward(np.array(0.25))))
    assert np.allclose(apply_inverse(curves, y), x)


@pytest.mark.parametrize("bad", [
    "nosuchcurve", "gamma:-1", "gamma:abc", "scurve:1,2,3,4",
    {"kind": "table", "params": {"x": [0, 0.5, 0.4, 1], "y": [0, 0.2, 0.5, 1]}},
    {"kind": "table", "params": {"x": [0, 1], "y": [0, 0.9]}},
    {"kind": "gamma", "params": {"gama": 2}},
])
def test_bad_responses_are_input_errors(tmp_path, bad):
    with pytest.raises(InputError):
        if isinstance(bad, str):
            parse_response(bad)
        else:
            parse_response(str(_write(tmp_path / "bad.json", bad)))


def _write(path: Path, obj) -> Path:
    path.write_text(json.dumps(obj))
    return path


# ----------------------------------------------------------------------------- geometry


def _direction_env(width: int = 512) -> np.ndarray:
    """An environment whose radiance encodes its direction: L(d) = 1 + d (smooth, positive)."""
    return (1.0 + sphere.latlong_texel_directions(width, width // 2)).astype(np.float32)


def test_ortho_ball_shows_the_mirrorball_mapping_and_plus_z_at_its_centre():
    cam = Camera(model="ortho", width=160, height=160)
    ball = make_ball(cam, (80.0, 80.0), 64.0)
    radiance, _ = render_radiance(_direction_env(), cam, ball)
    centre = radiance[79:81, 79:81].mean(axis=(0, 1)) / 0.65
    assert np.allclose(centre, [1.0, 1.0, 2.0], atol=2e-3), "the ball's centre reflects +Z"
    a, b = sphere.disc_pixel_coordinates(128, 128)
    inner = np.hypot(a, b) < 0.9
    expected, _ = sphere.mirrorball_to_direction(a, b)
    seen = radiance[16:144, 16:144] / 0.65 - 1.0
    # pixel-averaged vs point value of a smooth map: tolerance 0.01 inside ρ < 0.9
    assert np.max(np.abs(seen[inner] - expected[inner])) < 0.01
    # single rays through the pixel centres: exactly the mapping, up to the env's interpolation (2e-4)
    disc = np.hypot(a, b) < 0.999
    yy, xx = np.mgrid[16:144, 16:144] + 0.5
    exact = radiance_at(_direction_env(), cam, ball, xx, yy) / 0.65 - 1.0
    assert np.max(np.abs(exact[disc] - expected[disc])) < 2e-4


def test_camera_yaw_turns_the_view():
    cam = Camera(model="ortho", width=96, height=96, yaw_deg=90.0)
    ball = make_ball(cam, (48.0, 48.0), 40.0)
    radiance, _ = render_radiance(_direction_env(), cam, ball)
    centre = radiance[47:49, 47:49].mean(axis=(0, 1)) / 0.65 - 1.0
    assert np.allclose(centre, [1.0, 0.0, 0.0], atol=3e-3), "yaw 90°: the camera looks along −X, the ball shows +X"
    background = radiance[2, 48] - 1.0  # top centre: looking forward (−X) and a little up
    assert background[0] < -0.9


def test_perspective_far_away_converges_to_ortho():
    env = _direction_env()
    ortho = Camera(model="ortho", width=128, height=128)
    persp = Camera(model="perspective", width=128, height=128, focal_mm=20000.0)
    a, _ = render_radiance(env, ortho, make_ball(ortho, (64.0, 64.0), 50.0))
    ball = make_ball(persp, (64.0, 64.0), 50.0)
    assert ball.distance_m > 10.0
    b, _ = render_radiance(env, persp, ball)
    yy, xx = np.mgrid[0:128, 0:128] + 0.5
    inner = np.hypot(xx - 64, yy - 64) < 45
    assert np.max(np.abs(a[inner] - b[inner])) < 3e-3


def test_perspective_close_ball_matches_a_brute_force_intersection():
    """Independent check of single rays: the first crossing of the sphere found by bisection along
    the ray, the reflection about that normal, looked up in L(d) = 1 + d (measured error 4e-5: the
    environment's bilinear interpolation; tolerance 2e-4)."""
    cam = Camera(model="perspective", width=200, height=150, focal_mm=24.0, yaw_deg=30.0, pitch_deg=-10.0)
    ball = make_ball(cam, (130.0, 60.0), 40.0, diameter_mm=100.0)
    env = _direction_env()
    c = cam.rays(np.array(130.0), np.array(60.0)) * ball.distance_m
    r = ball.diameter_mm / 2000.0
    rng = np.random.default_rng(0)
    points = [(130.0, 60.0), (100.0, 100.0), *zip(rng.uniform(85, 175, 200), rng.uniform(15, 105, 200))]
    got = radiance_at(env, cam, ball, np.array([p[0] for p in points]), np.array([p[1] for p in points]))
    for (x, y), value in zip(points, got):
        d = cam.rays(np.array(x), np.array(y))
        closest = d @ c
        if np.linalg.norm(closest * d - c) >= r:  # a miss: the background ray itself
            expected = cam.rotation @ d
            factor = 1.0
        else:
            lo, hi = 0.0, closest  # |t·d − c| decreases from outside the ball to the closest point
            for _ in range(80):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if np.linalg.norm(mid * d - c) > r else (lo, mid)
            n = (hi * d - c) / r
            expected = cam.rotation @ (d - 2 * (d @ n) * n)
            factor = 0.65
        assert np.allclose(value / factor - 1.0, expected, atol=2e-4), (x, y)
    assert got[1] == pytest.approx(1.0 + cam.rotation @ cam.rays(np.array(100.0), np.array(100.0)), abs=2e-4)


# ----------------------------------------------------------------------------- the ball where truth.json says


def _coverage_moments(coverage: np.ndarray) -> tuple[float, float, float, np.ndarray]:
    yy, xx = np.mgrid[0:coverage.shape[0], 0:coverage.shape[1]] + 0.5
    area = coverage.sum()
    cx, cy = (coverage * xx).sum() / area, (coverage * yy).sum() / area
    cov = np.array([[(coverage * (xx - cx) ** 2).sum(), (coverage * (xx - cx) * (yy - cy)).sum()],
                    [(coverage * (xx - cx) * (yy - cy)).sum(), (coverage * (yy - cy) ** 2).sum()]]) / area
    return cx, cy, area, 2.0 * np.sqrt(np.linalg.eigvalsh(cov)[::-1])


@pytest.mark.parametrize("camera,fmt", [("ortho", "png16"), ("perspective", "tif16"), ("perspective", "jpg")])
def test_ball_is_where_truth_json_says(tmp_path, run_cli, camera, fmt):
    """Measured from the written frames: in a uniform environment the ball is a disc of 0.65 × the
    background, so the linearised frame gives each pixel's coverage; its area, centroid and second
    moments are the outline's. Tolerances: 0.01 px (16-bit, noiseless), 0.1 px (JPEG with noise)."""
    env = tmp_path / "uniform.exr"
    write_image(env, np.ones((32, 64, 3), np.float32), sample_type="float")
    noise = ["--read-noise", "0", "--full-well", "0"] if fmt != "jpg" else []
    code, out, err = run_cli("synth", env, "-o", tmp_path / "shots", "--width", 240, "--height", 180,
                             "--camera", camera, "--focal-mm", 24, "--ball-center", "150.3,70.8", "--ball-radius", 45,
                             "--exposures", 3, "--jitter", 0.8, "--format", fmt, "--seed", 3, *noise)
    assert code == 0, err
    truth = json.loads((tmp_path / "shots" / "truth.json").read_text())
    table = np.asarray(truth["response"]["code_table"])
    tol = 0.01 if fmt != "jpg" else 0.1
    for frame in truth["frames"]:
        image = read_image(tmp_path / "shots" / frame["file"])
        x = table[image.codes.astype(np.int64)].mean(axis=2)
        ellipse = frame["ball"]["ellipse"]
        yy, xx = np.mgrid[0:180, 0:240] + 0.5
        distance = np.hypot(xx - ellipse["centre_px"][0], yy - ellipse["centre_px"][1])
        background = x[distance > 1.5 * 45].mean()
        coverage = (1.0 - x / background) / (1.0 - 0.65) * (distance < 1.4 * 45)  # a window 1.4 r around truth
        cx, cy, area, axes = _coverage_moments(coverage)
        assert cx == pytest.approx(ellipse["centre_px"][0], abs=tol)
        assert cy == pytest.approx(ellipse["centre_px"][1], abs=tol)
        assert area == pytest.approx(frame["ball"]["area_px"], rel=4 * tol / 45)
        assert axes == pytest.approx(ellipse["semi_axes_px"], abs=3 * tol)
        assert frame["ball"]["centre_px"][0] == pytest.approx(150.3 + frame["jitter_px"][0])
    offsets = np.array([f["jitter_px"] for f in truth["frames"]])
    assert np.all(offsets[0] == 0) and np.all(np.abs(offsets) <= 0.8) and np.any(offsets[1:] != 0)
    if camera == "perspective":  # off-axis: an ellipse whose centre is not the projected sphere centre
        first = truth["frames"][0]["ball"]
        assert first["ellipse"]["semi_axes_px"][0] > first["ellipse"]["semi_axes_px"][1] + 0.5
        assert abs(first["ellipse"]["centre_px"][0] - first["centre_px"][0]) > 0.3


def test_truth_exr_is_the_radiance_of_an_ideal_merge(tmp_path, run_cli):
    """Noiseless 16-bit frames, linearised with the code table and divided by their relative exposure,
    reproduce truth.exr wherever they are well exposed (quantisation-limited: 0.2%)."""
    env = shared_env()
    code, _, err = run_cli("synth", env, "-o", tmp_path / "s", "--width", 128, "--height", 96, "--format", "png16",
                           "--exposures", 5, "--ev-step", 2, "--response", "filmic", "--read-noise", 0,
                           "--full-well", 0, "--vignetting", 0.3, "--fresnel")
    assert code == 0, err
    truth = json.loads((tmp_path / "s" / "truth.json").read_text())
    ideal = read_image(tmp_path / "s" / "truth.exr").pixels.astype(np.float64)
    table = np.asarray(truth["response"]["code_table"])
    for frame in truth["frames"]:
        codes = read_image(tmp_path / "s" / frame["file"]).codes.astype(np.int64)
        x = table[codes] / frame["relative_exposure"]
        good = (codes > 2000) & (codes < 60000)
        assert good.mean() > 0.05
        assert np.max(np.abs(x[good] / ideal[good] - 1.0)) < 2e-3  # half-float truth + 16-bit codes


def shared_env() -> Path:
    path = REPO.parent / "shared" / "data" / "equirect" / "blender_studiolights" / "courtyard.exr"
    if not path.exists():
        path = SAMPLE / "sunrise.exr"
    if not path.exists():
        pytest.skip("no environment map available")
    return path


# ----------------------------------------------------------------------------- EXIF, determinism


def test_exif_exposures_match_truth(tmp_path, run_cli):
    env = tmp_path / "uniform.exr"
    write_image(env, np.full((16, 32, 3), 2.0, np.float32), sample_type="float")
    for nominal in (False, True):
        out = tmp_path / f"n{int(nominal)}"
        code, _, err = run_cli("synth", env, "-o", out, "--width", 64, "--height", 48, "--exposures", 4,
                               "--base-time", "1/1024", "--iso", 200, "--f-number", 5.6, *(["--nominal-times"] * nominal))
        assert code == 0, err
        truth = json.loads((out / "truth.json").read_text())
        assert truth["exposure"]["times"] == pytest.approx([1 / 1024, 1 / 512, 1 / 256, 1 / 128], rel=1e-12)
        expected = [1 / 1000, 1 / 500, 1 / 250, 1 / 125] if nominal else truth["exposure"]["times"]
        for frame, t in zip(truth["frames"], expected):
            meta = read_image(out / frame["file"]).metadata
            assert meta["exposure_time"] == pytest.approx(t, rel=1e-4)
            assert meta["f_number"] == pytest.approx(5.6, rel=1e-4)
            assert meta["iso"] == 200
            assert meta["focal_length_mm"] == pytest.approx(50.0)


def test_same_seed_gives_identical_bytes(tmp_path, run_cli):
    env = shared_env()
    args = ["--width", 96, "--height", 64, "--exposures", 3, "--jitter", 0.5, "--camera", "perspective",
            "--ball-center", "60,30", "--ball-radius", 20, "--format"]
    digests = {}
    for name, seed, fmt in [("a", 5, "jpg"), ("b", 5, "jpg"), ("c", 6, "jpg"), ("d", 5, "tif16"), ("e", 5, "tif16")]:
        code, _, err = run_cli("synth", env, "-o", tmp_path / name, *args, fmt, "--seed", seed)
        assert code == 0, err
        digests[name] = {p.name: p.read_bytes() for p in sorted((tmp_path / name).iterdir())}
    assert digests["a"] == digests["b"] and digests["d"] == digests["e"]
    assert not any(name.startswith(".") for name in digests["a"]), "no temporary files left behind"
    assert digests["a"]["frame_01.jpg"] != digests["c"]["frame_01.jpg"], "another seed, other noise"


@settings(max_examples=12, deadline=None)
@given(scale=st.floats(-8.0, 8.0), seed=st.integers(0, 2**32 - 1))
def test_any_radiance_scale_gives_the_same_frames(scale, seed):
    """Automatic gain makes the frames independent of the environment's units (1e-8 … 1e8), with no NaN."""
    rng = np.random.default_rng(seed)
    env = (rng.random((16, 32, 3)) ** 4 + 1e-3).astype(np.float32)
    cam = Camera(model="perspective", width=40, height=30)
    s = SynthSettings(camera=cam, ball=make_ball(cam, (22.0, 14.0), 9.0), exposure=Exposure(count=3),
                      sensor=Sensor(read_noise=0.0, full_well=0.0), supersampling=Supersampling(1, 2, 4), seed=1)
    reference = render_capture(env, s)
    scaled = render_capture(env * np.float32(10.0 ** scale), s)
    for a, b in zip(reference.frames, scaled.frames):
        assert np.abs(a.astype(int) - b.astype(int)).max() <= 1
        assert np.mean(a != b) < 0.01
    assert np.all(np.isfinite(scaled.truth_radiance))
    back = scaled.truth_radiance * scaled.truth["radiance"]["scale_to_environment"]
    want = reference.truth_radiance * reference.truth["radiance"]["scale_to_environment"] * 10.0 ** scale
    assert np.allclose(back, want, rtol=1e-4, atol=0)


def test_render_capture_refuses_bad_environments():
    cam = Camera(width=16, height=16)
    s = SynthSettings(camera=cam, ball=make_ball(cam))
    with pytest.raises(InputError):
        render_capture(np.full((8, 16, 3), np.nan, np.float32), s)
    with pytest.raises(InputError):
        render_capture(np.zeros((8, 16, 3), np.float32) - 1.0, s)
    with pytest.raises(InputError):
        make_ball(cam, (100.0, 5.0), 4.0)
    with pytest.raises(InputError):
        make_ball(Camera(model="perspective"), None, None, distance_m=0.01)


def test_outline_of_an_on_axis_perspective_ball_is_a_circle():
    cam = Camera(model="perspective", width=400, height=300, focal_mm=35.0)
    ball = make_ball(cam, cam.principal_point, 80.0)
    outline = ball_outline(cam, ball)
    assert outline["ellipse"]["semi_axes_px"] == pytest.approx([80.0, 80.0], abs=1e-9)
    assert outline["ellipse"]["centre_px"] == pytest.approx([200.0, 150.0], abs=1e-9)


# ----------------------------------------------------------------------------- CLI


def test_help_has_examples(run_cli):
    code, out, _ = run_cli("synth", "--help")
    assert code == 0 and "Examples:" in out and "--ball-center" in out


@pytest.mark.parametrize("extra,message", [
    (["--ball-center", "10"], "--ball-center"),
    (["--ball-center", "5000,10"], "outside"),
    (["--response", "nosuch"], "unknown response"),
    (["--base-time", "1/0"], "--base-time"),
    (["--ball-radius", "10", "--distance-m", "2"], "not both"),
])
def test_bad_options_are_one_line_errors(tmp_path, run_cli, extra, message):
    env = tmp_path / "e.exr"
    write_image(env, np.ones((8, 16, 3), np.float32))
    code, out, err = run_cli("synth", env, "-o", tmp_path / "o", "--width", 32, "--height", 24, *extra)
    assert code == 2, err
    assert err.count("\n") == 1 and message in err and "Traceback" not in err and out == ""
    assert not (tmp_path / "o").exists()


def test_bad_environments_are_one_line_errors(tmp_path, run_cli):
    garbage = tmp_path / "garbage.exr"
    garbage.write_bytes(b"not an image at all")
    ldr = tmp_path / "ldr.png"
    write_image(ldr, np.ones((8, 16, 3), np.float32))
    square = tmp_path / "square.exr"
    write_image(square, np.ones((16, 16, 3), np.float32))
    for path, message in [(tmp_path / "missing.exr", "no such file"), (garbage, "cannot read"),
                          (ldr, "not a linear HDR"), (square, "2:1")]:
        code, out, err = run_cli("synth", path, "-o", tmp_path / "o")
        assert code == 2 and err.count("\n") == 1 and message in err, err


def test_chain_hands_brackets_and_truth_on(tmp_path, run_cli):
    from probetool.cli.commands.synth import command
    from probetool.cli.common import ChainState, RunContext, Settings

    env = tmp_path / "e.exr"
    write_image(env, np.ones((8, 16, 3), np.float32))
    code, out, err = run_cli("--json", "synth", env, "-o", tmp_path / "o", "--width", 32, "--height", 24, "info")
    assert code == 0, err
    summaries = [json.loads(line) for line in out.splitlines()]
    assert [s["stage"] for s in summaries] == ["synth", "info"]
    assert summaries[0]["frames"] == 7 and summaries[0]["seconds_per_megapixel_frame"] > 0
    ctx = command.make_context("synth", [str(env), "-o", str(tmp_path / "p"), "--width", "32", "--height", "24",
                                         "--exposures", "2"])
    with ctx:
        result = ctx.invoke(command.callback, **ctx.params)
    process = result[1] if isinstance(result, tuple) else result  # the chain wraps it as (name, processor)
    alone = ChainState()
    process(alone, RunContext(settings=Settings(), stage="synth", index=0, count=1))
    assert "brackets" not in alone.artifacts and alone.artifacts["synth_truth"]["frames"][1]["file"] == "frame_01.jpg"
    state = ChainState()  # followed by another stage: the frames are read back for it
    process(state, RunContext(settings=Settings(), stage="synth", index=0, count=2))
    assert len(state.artifacts["brackets"]) == 2 and state.artifacts["brackets"][1].codes is not None
    assert state.artifacts["brackets"][1].metadata["exposure_time"] == pytest.approx(2 / 1024, rel=1e-4)
    assert state.artifacts["synth_truth"]["frames"][1]["file"] == "frame_01.jpg"
    assert state.image.pixels.shape == (24, 32, 3)


# ----------------------------------------------------------------------------- sample_brackets/


def _assert_same_numbers(a, b, path="truth.json", rel=1e-12):
    """``a`` and ``b`` (decoded JSON) are equal, floats to ``rel`` relative error."""
    if isinstance(a, dict) and isinstance(b, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            _assert_same_numbers(a[k], b[k], f"{path}.{k}", rel)
    elif isinstance(a, list) and isinstance(b, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_same_numbers(x, y, f"{path}[{i}]", rel)
    elif isinstance(a, float) or isinstance(b, float):
        assert abs(a - b) <= rel * max(abs(a), abs(b)), f"{path}: {a!r} != {b!r}"
    else:
        assert a == b, f"{path}: {a!r} != {b!r}"


def test_sample_brackets_regenerate_byte_identically(tmp_path, monkeypatch, run_cli):
    readme = SAMPLE / "README"
    if not readme.exists():
        pytest.skip("sample_brackets/ not present")
    lines = [line.strip() for line in readme.read_text().splitlines() if line.strip().startswith("probetool synth ")]
    assert len(lines) == 1, "README names exactly one regenerating command"
    args = shlex.split(lines[0])[1:]
    out = args.index("-o") + 1
    args[out] = str(tmp_path / "regen")
    monkeypatch.chdir(REPO)
    code, _, err = run_cli(*args)
    assert code == 0, err
    committed = sorted(p.name for p in SAMPLE.iterdir() if p.name.startswith("frame_") or p.name.startswith("truth"))
    regenerated = sorted(p.name for p in (tmp_path / "regen").iterdir())
    assert committed == regenerated
    recorded = json.loads((SAMPLE / "truth.json").read_text())["generator"]
    current = json.loads((tmp_path / "regen" / "truth.json").read_text())["generator"]
    # truth.json: the same numbers to rounding (its ellipse comes from LAPACK, whose last digits
    # depend on the CPU's vector units), and the generator's versions aside.
    a, b = (json.loads((d / "truth.json").read_text()) for d in (SAMPLE, tmp_path / "regen"))
    _assert_same_numbers({**a, "generator": None}, {**b, "generator": None})
    images = [name for name in committed if not name.endswith(".json")]
    if recorded != current:  # other encoders may write other bytes: then the decoded content must agree
        for name in images:
            a, b = (read_image(d / name) for d in (SAMPLE, tmp_path / "regen"))
            assert np.array_equal(a.pixels, b.pixels), f"{name} differs (made by {recorded}, now {current})"
        pytest.skip(f"sample made by {recorded}, now {current}: content identical, bytes not compared")
    for name in images:
        assert (SAMPLE / name).read_bytes() == (tmp_path / "regen" / name).read_bytes(), f"{name} differs"
    total = sum(p.stat().st_size for p in SAMPLE.iterdir())
    assert total < 3_000_000


def test_a_failed_capture_leaves_the_folder_as_it_was(tmp_path, monkeypatch, run_cli):
    import probetool.synth as synth_module
    from probetool.errors import ProcessingError

    env = tmp_path / "e.exr"
    write_image(env, np.ones((8, 16, 3), np.float32))
    out = tmp_path / "o"
    out.mkdir()
    (out / "truth.json").write_text("old")

    def fail(*args, **kwargs):
        raise ProcessingError("disk full (simulated)")

    monkeypatch.setattr(synth_module, "_write_truth", fail)
    code, _, err = run_cli("synth", env, "-o", out, "--width", 32, "--height", 24, "--exposures", 3)
    assert code == 1 and "disk full" in err
    assert sorted(p.name for p in out.iterdir()) == ["truth.json"] and (out / "truth.json").read_text() == "old"


@pytest.mark.parametrize("camera,centre,radius,count,strata", [
    ("ortho", (0.0, 0.0), 1.0, 1, (1, 1, 1)),           # a one-pixel ball in the corner, one frame
    ("perspective", (32.0, 24.0), 2000.0, 2, (1, 1, 2)),  # a ball far larger than the frame
    ("perspective", (63.9, 47.9), 30.0, 3, (3, 5, 7)),    # centre on the last pixel, odd strata
])
def test_parameter_extremes_render_finite_frames(camera, centre, radius, count, strata):
    cam = Camera(model=camera, width=64, height=48, focal_mm=18.0)
    ball = make_ball(cam, centre, radius)
    s = SynthSettings(camera=cam, ball=ball, exposure=Exposure(count=count, ev_step=0.1),
                      supersampling=Supersampling(*strata), jitter_px=2.0, file_format="png16")
    capture = render_capture(_direction_env(64), s)
    assert len(capture.frames) == count and np.all(np.isfinite(capture.truth_radiance))
    assert all(f.dtype == np.uint16 and f.shape == (48, 64, 3) for f in capture.frames)
    outline = capture.truth["frames"][0]["ball"]
    assert outline["inside_frame"] is False
    assert outline["ellipse"] is None or np.isfinite(outline["area_px"])


def _uniform_coverage(capture, frame: int = 0) -> np.ndarray:
    """Per-pixel ball coverage from the truth radiance of a capture in a uniform environment."""
    x = capture.truth_radiance.astype(np.float64).mean(axis=2)
    background = np.median(x)
    return (1.0 - x / background) / (1.0 - 0.65)


def test_camera_body_is_reflected_at_the_projected_sphere_centre():
    """The ball point whose normal faces the camera lies on the ray through the sphere's centre, so a
    small camera's reflection is centred on ``centre_px`` — not on the outline's centre when off-axis.
    (The spot's centroid drifts outward with the square of its size: 0.02 px at 15 mm here, 1.4 px at 150 mm.)"""
    cam = Camera(model="perspective", width=240, height=180, focal_mm=20.0)
    ball = make_ball(cam, (180.0, 50.0), 50.0, diameter_mm=100.0, camera_body_mm=15.0)
    s = SynthSettings(camera=cam, ball=ball, exposure=Exposure(count=1), sensor=Sensor(read_noise=0, full_well=0),
                      supersampling=Supersampling(1, 16, 16))
    capture = render_capture(np.ones((32, 64, 3), np.float32), s)
    body = np.clip((0.65 - capture.truth_radiance.mean(axis=2) / np.median(capture.truth_radiance)) / 0.65, 0, 1)
    yy, xx = np.mgrid[0:180, 0:240] + 0.5
    near = np.hypot(xx - 180, yy - 50) < 40  # the ball's own rim (coverage < 1) is farther out
    body = body * near
    centre = [(body * xx).sum() / body.sum(), (body * yy).sum() / body.sum()]
    outline = capture.truth["frames"][0]["ball"]
    assert body.sum() > 5
    assert centre == pytest.approx(outline["centre_px"], abs=0.04)
    assert np.hypot(*np.subtract(outline["ellipse"]["centre_px"], outline["centre_px"])) > 0.3
    assert capture.truth["ball"]["camera_body"]["angular_radius_deg"] > 0


def test_blur_is_a_gaussian_of_sigma_pixels():
    """A disc of radius r has per-axis variance r²/4; a Gaussian PSF of σ adds σ² (and keeps the centre)."""
    cam = Camera(model="ortho", width=200, height=160)
    sigma, radius = 2.5, 40.0
    s = SynthSettings(camera=cam, ball=make_ball(cam, (90.3, 80.6), radius), exposure=Exposure(count=1),
                      sensor=Sensor(read_noise=0, full_well=0), blur_px=sigma)
    cx, cy, area, axes = _coverage_moments(_uniform_coverage(render_capture(np.ones((32, 64, 3), np.float32), s)))
    assert (cx, cy) == pytest.approx((90.3, 80.6), abs=0.01)
    assert area == pytest.approx(np.pi * radius ** 2, rel=2e-3)
    variance = (axes / 2.0) ** 2
    assert variance == pytest.approx([radius ** 2 / 4 + sigma ** 2] * 2, rel=2e-3)


def test_noise_has_the_stated_variance():
    """Flat field, linear response, 16 bits: the measured variance is x/N_e + σ_r² (N_e = full well·100/ISO)
    within 5% (about 10k pixels per frame: sampling error of a variance ≈ 1.4%)."""
    cam = Camera(width=128, height=96)
    sensor = Sensor(full_well=5000.0, read_noise=0.004)
    s = SynthSettings(camera=cam, ball=make_ball(cam, (4.0, 4.0), 1.0), exposure=Exposure(count=3, iso=400),
                      sensor=sensor, response=parse_response("linear"), file_format="png16", seed=9)
    capture = render_capture(np.ones((16, 32, 3), np.float32), s)
    electrons = 5000.0 * 100 / 400
    for frame, codes in zip(capture.truth["frames"], capture.frames):
        x = codes[20:, 20:].astype(np.float64) / 65535.0
        mean = float(capture.truth_radiance[50, 60, 0]) * frame["relative_exposure"]
        assert x.mean() == pytest.approx(mean, rel=2e-3)
        assert x.var() == pytest.approx(mean / electrons + 0.004 ** 2, rel=0.05)


def test_vignetting_follows_its_formula(tmp_path, run_cli):
    env = tmp_path / "uniform.exr"
    write_image(env, np.ones((16, 32, 3), np.float32), sample_type="float")
    code, _, err = run_cli("synth", env, "-o", tmp_path / "v", "--width", 64, "--height", 48, "--exposures", 1,
                           "--ball-center", "2,2", "--ball-radius", 1, "--vignetting", 0.4, "--truth-type", "float")
    assert code == 0, err
    truth = read_image(tmp_path / "v" / "truth.exr").pixels[..., 0].astype(np.float64)
    centre = truth[23:25, 31:33].mean()
    r2 = (0.5 - 32) ** 2 + (47.5 - 24) ** 2  # the bottom-left pixel centre
    assert truth[47, 0] / centre == pytest.approx((1 - 0.4 * r2 / (32 ** 2 + 24 ** 2)) / (1 - 0.4 * 0.5 / (32 ** 2 + 24 ** 2)),
                                                  rel=1e-5)


def test_per_channel_response_file_in_the_cli(tmp_path, run_cli):
    curves = {"channels": [{"kind": "gamma", "params": {"gamma": 1.8}}, {"kind": "srgb"},
                           {"kind": "scurve", "params": {"contrast": 1.5, "pivot": 0.3, "gamma": 2.0}}]}
    response = _write(tmp_path / "camera.json", curves)
    env = tmp_path / "uniform.exr"
    write_image(env, np.ones((16, 32, 3), np.float32), sample_type="float")
    code, _, err = run_cli("synth", env, "-o", tmp_path / "c", "--width", 32, "--height", 24, "--exposures", 1,
                           "--response", response, "--read-noise", 0, "--full-well", 0, "--format", "png16")
    assert code == 0, err
    truth = json.loads((tmp_path / "c" / "truth.json").read_text())
    tables = [np.asarray(c["code_table"]) for c in truth["response"]["channels"]]
    assert [t.size for t in tables] == [65536] * 3
    codes = read_image(tmp_path / "c" / "frame_00.png").codes[12, 0].astype(int)  # background pixel
    x = [tables[c][codes[c]] for c in range(3)]
    assert x == pytest.approx([x[1]] * 3, rel=2e-3), "each channel linearised by its own table gives one exposure"
    assert len(set(codes.tolist())) == 3, "three different curves give three different codes"


def test_rendering_does_not_depend_on_the_thread_count():
    cam = Camera(model="perspective", width=80, height=100, yaw_deg=-40.0)
    ball = make_ball(cam, (30.0, 60.0), 25.0, camera_body_mm=40.0)
    env = _direction_env(128)
    one, counts_one = render_radiance(env, cam, ball, seed_key=(4,), jobs=1)
    two, counts_two = render_radiance(env, cam, ball, seed_key=(4,), jobs=2)
    assert np.array_equal(one, two) and counts_one == counts_two
    other, _ = render_radiance(env, cam, ball, seed_key=(5,), jobs=2)
    assert not np.array_equal(one, other), "the seed drives the sub-pixel samples"
