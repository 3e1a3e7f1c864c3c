"""``probetool crop`` end to end: files, chains, bad input, and the two-view merge."""

from __future__ import annotations

import json

import numpy as np
import pytest

from probetool import sphere
from probetool.image import HDRImage
from probetool.image_io import read_image, write_image
from test_crop_scenes import analytic_env, render_ortho_ball, render_perspective_ball, smooth_noise

BALL = (200.3, 150.6, 90.2)


@pytest.fixture
def ball_exr(tmp_path):
    rng = np.random.default_rng(0)
    img = render_ortho_ball(400, 300, *BALL, background=smooth_noise(300, 400, rng), ss=4)
    path = tmp_path / "shot.exr"
    write_image(path, img, sample_type="float")
    return path


def test_help_has_examples(run_cli):
    code, out, err = run_cli("crop", "--help")
    assert code == 0 and "Examples:" in out and "--two-view" in out


def test_crop_writes_a_mirrorball_with_alpha_and_metadata(run_cli, ball_exr, tmp_path):
    out, overlay = tmp_path / "ball.exr", tmp_path / "overlay.png"
    code, stdout, err = run_cli("--json", "crop", ball_exr, "-o", out, "--debug", overlay, "--size", "128")
    assert code == 0, err
    summary = json.loads(stdout)
    cx, cy = summary["ball"]["center"]
    assert np.hypot(cx - BALL[0], cy - BALL[1]) < 0.3 and abs(summary["ball"]["radius"] - BALL[2]) < 0.3
    assert summary["camera_reflection"]["image_px"] == pytest.approx([cx, cy])
    assert 0 < summary["ball"]["center_uncertainty_px"] < 0.5 and 0 < summary["ball"]["radius_uncertainty_px"] < 0.5
    assert summary["message"].count(" ± ") == 2
    image = read_image(out)
    assert (image.width, image.height, image.channels) == (128, 128, ("R", "G", "B", "A"))
    assert image.metadata["attributes"]["probetool:envmap"] == "mirrorball"  # what maps reads
    ball = json.loads(image.metadata["attributes"]["probetool:ball"])
    assert ball["reflectance"] == 0.65 and ball["camera"] == "ortho"
    alpha = image.pixels[..., 3]
    a, b = sphere.disc_pixel_coordinates(128, 128)
    assert set(np.unique(alpha)) <= {0.0, 1.0} and not alpha[a * a + b * b > 1].any()
    assert read_image(overlay).width == 400
    assert read_image(ball_exr).pixels.shape == (300, 400, 3)  # input untouched


def test_given_circle_and_its_errors(run_cli, ball_exr, tmp_path):
    out = tmp_path / "c.exr"
    code, stdout, err = run_cli("--json", "crop", ball_exr, "-o", out, "--circle", "201,150,92")
    assert code == 0, err
    assert json.loads(stdout)["ball"]["method"] == "given+radial-fit"
    assert json.loads(stdout)["ball"]["center_uncertainty_px"] > 0
    assert json.loads(stdout)["ball"]["radius_uncertainty_px"] > 0
    code, stdout, err = run_cli("--json", "crop", ball_exr, "-o", out, "--circle", "201,150,92", "--no-refine")
    assert json.loads(stdout)["ball"]["center"] == [201.0, 150.0]
    assert json.loads(stdout)["ball"]["center_uncertainty_px"] is None
    assert json.loads(stdout)["ball"]["radius_uncertainty_px"] is None
    code, _, err = run_cli("crop", ball_exr, "-o", out, "--circle", "900,150,50")
    assert code == 2 and "outside" in err and len(err.strip().splitlines()) == 1
    code, _, err = run_cli("crop", ball_exr, "-o", out, "--circle", "1,2")
    assert code == 2


def test_no_ball_is_a_one_line_error(run_cli, tmp_path):
    path = tmp_path / "noise.exr"
    write_image(path, smooth_noise(200, 300, np.random.default_rng(1)), sample_type="float")
    code, _, err = run_cli("crop", path, "-o", tmp_path / "x.exr")
    assert code == 1 and "--circle" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x.exr").exists()


def test_missing_output_and_missing_input(run_cli, ball_exr, tmp_path):
    code, _, err = run_cli("crop", ball_exr)
    assert code == 2 and "-o" in err
    code, _, err = run_cli("crop", tmp_path / "nope.exr", "-o", tmp_path / "o.exr")
    assert code == 2


def test_perspective_needs_a_focal_length(run_cli, ball_exr, tmp_path):
    code, _, err = run_cli("crop", ball_exr, "-o", tmp_path / "p.exr", "--camera", "perspective")
    assert code == 2 and "focal" in err
    code, stdout, err = run_cli("--json", "crop", ball_exr, "-o", tmp_path / "p.exr", "--camera", "perspective",
                                "--focal-mm", "50", "--sensor-mm", "36")
    assert code == 0, err
    assert json.loads(stdout)["geometry"]["camera"] == "perspective"


def test_brackets_are_cropped_with_one_detection(run_cli, tmp_path):
    """LDR brackets on disk: one detection, every frame cropped, integer codes kept for merge."""
    rng = np.random.default_rng(2)
    hdr = render_ortho_ball(320, 240, 160.4, 120.3, 70.1, background=smooth_noise(240, 320, rng), ss=4)
    paths = []
    for k, t in enumerate((0.25, 1.0, 4.0)):
        p = tmp_path / f"f{k}.png"
        write_image(p, np.clip(hdr * t * 0.5, 0, 1) ** (1 / 2.2), exif={"exposure_time": t})
        paths.append(p)
    out = tmp_path / "crops"
    code, stdout, err = run_cli("--json", "crop", *paths, "-o", out)
    assert code == 0, err
    summary = json.loads(stdout)
    assert summary["brackets_cropped"] == 3
    crops = sorted(out.iterdir())
    assert [c.name for c in crops] == ["f0_ball.png", "f1_ball.png", "f2_ball.png"]
    first = read_image(crops[0])
    assert first.codes is not None and first.metadata.get("exposure_time") == pytest.approx(0.25)
    ball = json.loads(first.metadata["attributes"]["probetool:ball"])
    assert ball["reflectance_applied"] is False  # display-encoded: resampled, not divided


def test_a_clipped_background_is_reported_and_warned_about(run_cli, tmp_path):
    """An 8-bit PNG of a ball against a background clipped all round: the warning goes to
    stderr, the fraction to --json, detected or with --circle; the crop still succeeds."""
    hdr = render_ortho_ball(320, 240, 160.4, 120.3, 60.0, background=np.full((240, 320, 3), 4.0))
    shot = tmp_path / "bright.png"
    write_image(shot, np.clip(hdr, 0, 1) ** (1 / 2.2))
    for extra in ((), ("--circle", "160,120,60")):
        code, stdout, err = run_cli("--json", "crop", shot, "-o", tmp_path / "ball.png", *extra)
        assert code == 0, err
        assert "background beside 100% of the rim is clipped" in err
        assert json.loads(stdout)["ball"]["clipped_background_fraction"] == 1.0


def test_chain_after_synth_crops_image_and_brackets(run_cli, tmp_path):
    from conftest import shared_data

    env = shared_data("equirect", "probulator_ict_vogl_small", "uffizi.hdr")
    code, stdout, err = run_cli("--json", "synth", env, "-o", tmp_path / "shots", "--width", "256", "--height", "192",
                                "--exposures", "2", "--ball-radius", "60", "--samples", "1,2,4",
                                "crop", "-o", tmp_path / "ball.exr", "info")
    assert code == 0, err
    stages = [json.loads(line) for line in stdout.strip().splitlines()]
    crop = next(s for s in stages if s["stage"] == "crop")
    assert crop["brackets_cropped"] == 2
    truth = json.loads((tmp_path / "shots" / "truth.json").read_text())["ball"]
    assert np.hypot(crop["ball"]["center"][0] - truth["centre_px"][0], crop["ball"]["center"][1] - truth["centre_px"][1]) < 1.5
    info = stages[-1]["files"][0]
    assert info["metadata"]["envmap"] == "mirrorball" and info["width"] == crop["size"]


def test_two_views_90_degrees_apart(tmp_path):
    """View B's camera is yawed 90° (its direction d is world R·d): the rotation is recovered and
    the merged lat-long map matches the environment everywhere, blind spots included."""
    from probetool import two_view

    rot = sphere.rotation_matrix(90.0, 0.0, 0.0)
    w, h, ball = 400, 320, (200.0, 160.0, 150.0)
    a = render_ortho_ball(w, h, *ball, ss=3)
    b = render_ortho_ball(w, h, *ball, env=lambda d: analytic_env(d @ rot.T), ss=3) * np.float32(2.0)  # other exposure
    result = two_view.merge_two_views(HDRImage(a), HDRImage(b), width=256)
    err = np.degrees(np.arccos(np.clip((np.trace(result.rotation.T @ rot) - 1) / 2, -1, 1)))
    assert err < 1.0, result.angles
    assert result.gains == pytest.approx([0.5, 0.5, 0.5], rel=0.02)
    assert result.coverage == pytest.approx(1.0, abs=1e-3)
    assert result.seam_residual < 0.05
    d = sphere.latlong_texel_directions(256, 128)
    truth = analytic_env(d)
    got = result.image.pixels[..., :3]
    rel = np.sqrt(np.mean((got - truth) ** 2)) / np.sqrt(np.mean(truth ** 2))
    assert rel < 0.05
    behind = d[..., 2] < -0.95  # view A's blind spot, filled from view B
    assert np.sqrt(np.mean((got[behind] - truth[behind]) ** 2)) / np.sqrt(np.mean(truth[behind] ** 2)) < 0.08


def test_two_view_command_writes_a_latlong(run_cli, tmp_path):
    rot = sphere.rotation_matrix(90.0, 0.0, 0.0)
    ball = (160.0, 120.0, 110.0)
    a = render_ortho_ball(320, 240, *ball, ss=2)
    b = render_ortho_ball(320, 240, *ball, env=lambda d: analytic_env(d @ rot.T), ss=2)
    pa, pb = write_image(tmp_path / "a.exr", a, sample_type="float"), write_image(tmp_path / "b.exr", b, sample_type="float")
    out = tmp_path / "probe.exr"
    code, stdout, err = run_cli("--json", "crop", pa, pb, "--two-view", "-o", out, "--width", "128")
    assert code == 0, err
    summary = json.loads(stdout)
    assert summary["rotation_deg"][0] == pytest.approx(90.0, abs=1.5) and summary["seam_residual"] < 0.1
    image = read_image(out)
    assert (image.width, image.height, image.nchannels) == (128, 64, 4)
    assert image.metadata["attributes"]["probetool:envmap"] == "latlong"
    code, _, err = run_cli("crop", pa, "--two-view", "-o", out)
    assert code == 2 and "two input" in err


# ----------------------------------------------------------------------------- perspective two-view


def _rotation_error_deg(estimated, truth):
    return float(np.degrees(np.arccos(np.clip((np.trace(estimated.T @ truth) - 1) / 2, -1, 1))))


def test_perspective_two_view_on_synth_beats_ortho_on_a_close_ball():
    """``probetool synth``: two pinhole cameras 90° apart (yaw 0 and 90) at 3.5 ball radii
    (blind cone 17°), the ball off the optical axis (its ball frames tilted by ~9°), in a
    smooth analytic environment. With the perspective model the rotation between the ball
    frames is recovered to 1° (measured 0.3°), the seam residual is < 0.05 (0.031), the
    sphere is covered and the merge matches the environment to 4 % relative RMSE over valid
    directions (2.4 %), 6 % inside view A's blind cone; the orthographic model on the same
    photos is off by > 5° (15°) and > 30 % RMSE (73 %)."""
    from probetool import synth, two_view
    from test_crop_unwrap import _synth_view, _truth_geometry

    env = analytic_env(sphere.latlong_texel_directions(512, 256)).astype(np.float32)
    views, truth_frames = [], []
    for yaw in (0.0, 90.0):
        img, cam, ball = _synth_view(env, "perspective", width=400, height=300, radius_px=80, centre=(0.6, 0.42),
                                     focal_mm=24.0, yaw_deg=yaw)
        views.append(HDRImage(img))
        truth_frames.append(_truth_geometry(cam, ball).ball_to_camera)
    dd = ball.distance_m / (ball.diameter_mm / 2000.0)
    c_a, c_b = truth_frames
    rot = c_a.T @ sphere.rotation_matrix(90.0, 0.0, 0.0) @ c_b  # ball frame B → ball frame A
    d = sphere.latlong_texel_directions(256, 128)

    def merged(camera, frame):
        res = two_view.merge_two_views(*views, width=256, camera=camera, focal_mm=24.0, sensor_mm=36.0, reflectance=0.62)
        truth = synth.sample_latlong(env, d @ frame.T).astype(np.float64)  # the map's frame → camera A = world
        got, valid = res.image.pixels[..., :3], res.image.pixels[..., 3] > 0
        rel = np.sqrt(np.mean((got[valid] - truth[valid]) ** 2)) / np.sqrt(np.mean(truth[valid] ** 2))
        behind = valid & (d[..., 2] < -np.cos(np.arcsin(1 / dd)))
        rel_behind = np.sqrt(np.mean((got[behind] - truth[behind]) ** 2)) / np.sqrt(np.mean(truth[behind] ** 2))
        return res, rel, rel_behind

    persp, rel_p, behind_p = merged("perspective", c_a)
    ortho, rel_o, _ = merged("ortho", np.eye(3))
    assert _rotation_error_deg(persp.rotation, rot) < 1.0, persp.angles
    assert persp.summary()["camera_rotation_deg"][0] == pytest.approx(90.0, abs=1.0)
    assert persp.seam_residual < 0.05 and persp.coverage > 0.999
    assert rel_p < 0.04 and behind_p < 0.06
    assert persp.gains == pytest.approx([1.0, 1.0, 1.0], rel=0.01)
    geometry = persp.summary()["geometry"]
    assert geometry[0]["camera"] == "perspective"
    assert geometry[0]["blind_cone_deg"] == pytest.approx(np.degrees(np.arcsin(1 / dd)), abs=0.1)
    assert _rotation_error_deg(ortho.rotation, sphere.rotation_matrix(90.0, 0.0, 0.0)) > 5.0
    assert rel_o > 0.3 and rel_o > 10 * rel_p


def test_two_view_command_with_the_perspective_model(run_cli, tmp_path):
    rot = sphere.rotation_matrix(90.0, 0.0, 0.0)
    w, h, f, dd = 320, 240, 240.0, 3.0
    a, _ = render_perspective_ball(w, h, f, dd, ss=2)
    b, _ = render_perspective_ball(w, h, f, dd, env=lambda d: analytic_env(d @ rot.T), ss=2)
    pa, pb = write_image(tmp_path / "a.exr", a, sample_type="float"), write_image(tmp_path / "b.exr", b, sample_type="float")
    out = tmp_path / "probe.exr"
    focal_mm = f / w * 36.0
    code, stdout, err = run_cli("--json", "crop", pa, pb, "--two-view", "-o", out, "--width", "128", "--camera",
                                "perspective", "--focal-mm", focal_mm, "--sensor-mm", "36")
    assert code == 0, err
    summary = json.loads(stdout)
    assert summary["rotation_deg"][0] == pytest.approx(90.0, abs=1.0) and summary["seam_residual"] < 0.08
    assert [g["camera"] for g in summary["geometry"]] == ["perspective", "perspective"]
    assert summary["geometry"][0]["distance_over_radius"] == pytest.approx(dd, rel=0.02)
    code, _, err = run_cli("crop", pa, pb, "--two-view", "-o", out, "--camera", "perspective")
    assert code == 2 and "focal" in err and len(err.strip().splitlines()) == 1


def test_two_view_calibrates_the_reflectance_in_both_views(run_cli, tmp_path):
    """--two-view --calibrate-reflectance auto: each view measured on its own frame, pooled, used for both."""
    rot = sphere.rotation_matrix(90.0, 0.0, 0.0)
    w, h, f, dd = 360, 270, 200.0, 2.5
    a, _ = render_perspective_ball(w, h, f, dd, reflectance=0.7, ss=2)
    b, _ = render_perspective_ball(w, h, f, dd, env=lambda d: analytic_env(d @ rot.T), reflectance=0.7, ss=2)
    pa, pb = write_image(tmp_path / "a.exr", a, sample_type="float"), write_image(tmp_path / "b.exr", b, sample_type="float")
    out = tmp_path / "probe.exr"
    camera = ("--camera", "perspective", "--focal-mm", f / w * 36.0, "--sensor-mm", "36")
    code, stdout, err = run_cli("--json", "crop", pa, pb, "--two-view", "-o", out, "--width", "128", *camera,
                                "--calibrate-reflectance", "auto")
    assert code == 0, err
    summary = json.loads(stdout)
    assert [len(c["reflectance"]) for c in summary["reflectance_calibration"]] == [3, 3]
    assert summary["reflectance"] == pytest.approx([0.7, 0.7, 0.7], rel=0.01)
    got = read_image(out).pixels
    d = sphere.latlong_texel_directions(128, 64)
    truth, valid = analytic_env(d), got[..., 3] > 0
    # a small ball (r = 87 px) on a 128-wide map: measured 5.6 % relative RMSE
    assert np.sqrt(np.mean((got[..., :3][valid] - truth[valid]) ** 2)) / np.sqrt(np.mean(truth[valid] ** 2)) < 0.08
    code, _, err = run_cli("crop", pa, pb, "--two-view", "-o", out, *camera, "--calibrate-reflectance", "0,0,10,10")
    assert code == 2 and "auto" in err


# ----------------------------------------------------------------------------- --calibrate-reflectance


@pytest.fixture(scope="module")
def perspective_shot(tmp_path_factory):
    """A forward-traced perspective photo (camera at 4 ball radii, reflectance 0.7) as EXR, and its focal length in mm."""
    w, h, f = 640, 480, 400.0
    img, _ = render_perspective_ball(w, h, f, 4.0, reflectance=0.7, ss=2)
    path = write_image(tmp_path_factory.mktemp("calib") / "shot.exr", img, sample_type="float")
    return path, f / w * 36.0


def test_calibrate_reflectance_command(run_cli, perspective_shot, tmp_path):
    """Detection, refinement and calibration from the CLI: R within 1 % per channel, recorded in the
    summary and in the output's metadata, and used for the division."""
    path, focal_mm = perspective_shot
    out = tmp_path / "ball.exr"
    camera = ("--camera", "perspective", "--focal-mm", focal_mm, "--sensor-mm", "36")
    code, stdout, err = run_cli("--json", "crop", path, "-o", out, *camera, "--calibrate-reflectance", "auto")
    assert code == 0, err
    summary = json.loads(stdout)
    cal = summary["reflectance_calibration"]
    assert cal["reflectance"] == pytest.approx([0.7, 0.7, 0.7], rel=0.01) and cal["samples"] >= 100
    assert all(s < 0.02 for s in cal["spread"]) and summary["reflectance"] == cal["reflectance"]
    ball = json.loads(read_image(out).metadata["attributes"]["probetool:ball"])
    assert ball["reflectance"] == cal["reflectance"] and ball["reflectance_calibration"]["samples"] == cal["samples"]
    code, stdout, err = run_cli("--json", "crop", path, "-o", out, *camera, "--calibrate-reflectance", "0,0,320,480")
    assert code == 0, err
    left = json.loads(stdout)["reflectance_calibration"]
    assert left["region"] == [0, 0, 320, 480] and left["samples"] < cal["samples"]
    assert left["reflectance"] == pytest.approx([0.7, 0.7, 0.7], rel=0.01)


def test_calibration_outline_correction_is_used_for_the_unwrap(run_cli, perspective_shot, tmp_path):
    """A given outline 0.4 px off (--no-refine keeps it): the calibration's photometric fit moves
    it back, and the unwrap uses the moved outline (the written geometry is the corrected one)."""
    path, focal_mm = perspective_shot
    camera = ("--camera", "perspective", "--focal-mm", focal_mm, "--sensor-mm", "36")
    code, stdout, err = run_cli("--json", "crop", path, "-o", tmp_path / "a.exr", *camera)
    assert code == 0, err
    detected = json.loads(stdout)["ball"]

    def corrected(offset):
        cx, cy, r = (detected["center"][0] + offset[0], detected["center"][1] + offset[1],
                     detected["radius"] + offset[2])
        code, stdout, err = run_cli("--json", "crop", path, "-o", tmp_path / "b.exr", *camera, "--no-refine",
                                    "--circle", f"{cx},{cy},{r}", "--calibrate-reflectance", "auto")
        assert code == 0, err
        summary = json.loads(stdout)
        correction = summary["reflectance_calibration"]["geometry_correction_px"]
        assert summary["geometry"]["corrected_by_calibration_px"] == pytest.approx(correction, abs=1e-3)
        return np.add(offset, correction), summary

    settled, _ = corrected((0.0, 0.0, 0.0))
    moved, summary = corrected((0.4, -0.3, 0.2))
    np.testing.assert_allclose(moved, settled, atol=0.1)  # both starts end on the same outline
    written = json.loads(read_image(tmp_path / "b.exr").metadata["attributes"]["probetool:ball"])
    assert written["center"] == pytest.approx(summary["geometry"]["center"], abs=1e-3)


def test_calibrate_reflectance_bad_input(run_cli, perspective_shot, ball_exr, tmp_path):
    path, focal_mm = perspective_shot
    out = tmp_path / "x.exr"
    camera = ("--camera", "perspective", "--focal-mm", focal_mm, "--sensor-mm", "36")
    for args, words in ((("--calibrate-reflectance", "auto", "--reflectance", "0.5"), "exclude"),
                        (("--calibrate-reflectance", "1,2,3"), "4 comma-separated"),
                        (("--calibrate-reflectance", "0,0,0,10"), "positive width"),
                        (("--calibrate-reflectance", "0,0,100,100", "--two-view"), "two-view")):
        code, _, err = run_cli("crop", path, "-o", out, *camera, *args)
        assert code == 2 and words in err, err
    code, _, err = run_cli("crop", ball_exr, "-o", out, "--calibrate-reflectance", "auto")  # ortho, no focal length
    assert code == 2 and "focal" in err and len(err.strip().splitlines()) == 1
    png = write_image(tmp_path / "shot.png", np.clip(read_image(path).pixels, 0, 1) ** (1 / 2.2))
    code, _, err = run_cli("crop", png, "-o", out, *camera, "--calibrate-reflectance", "auto")
    assert code == 2 and "linear" in err
    assert not out.exists()


def test_reflectance_option_takes_one_value_per_channel(run_cli, ball_exr, tmp_path):
    out = tmp_path / "rgb.exr"
    code, stdout, err = run_cli("--json", "crop", ball_exr, "-o", out, "--reflectance", "0.6,0.65,0.7")
    assert code == 0, err
    assert json.loads(stdout)["reflectance"] == [0.6, 0.65, 0.7]
    assert json.loads(read_image(out).metadata["attributes"]["probetool:ball"])["reflectance"] == [0.6, 0.65, 0.7]
    code, _, err = run_cli("crop", ball_exr, "-o", out, "--reflectance", "0.6,0.7")
    assert code == 2 and "--reflectance" in err


def test_chain_synth_merge_crop_calibrates_a_fresnel_ball(run_cli, tmp_path):
    """The whole pipeline: ``synth`` brackets (sRGB response, noise, 16-bit) of a Fresnel chrome
    ball (F0 = 0.62) in a real interior → ``merge`` (response recovered) → ``crop
    --calibrate-reflectance auto --fresnel``: F0 within 1 % per channel (measured 0.3 %); the
    photometric outline correction moves the detected circle onto the true one (0.3 px)."""
    from conftest import shared_data

    env = shared_data("equirect", "blender_studiolights", "interior.exr")
    code, stdout, err = run_cli("--json", "synth", env, "-o", tmp_path / "shots", "--width", "320", "--height", "240",
                                "--focal-mm", "24", "--ball-radius", "75", "--exposures", "4", "--ev-step", "2",
                                "--reflectance", "0.62", "--fresnel", "--format", "png16", "--seed", "3",
                                "merge", "crop", "-o", tmp_path / "ball.exr", "--focal-mm", "24", "--sensor-mm", "36",
                                "--fresnel", "--calibrate-reflectance", "auto")
    assert code == 0, err
    crop = next(s for s in map(json.loads, stdout.strip().splitlines()) if s["stage"] == "crop")
    cal = crop["reflectance_calibration"]
    assert cal["reflectance"] == pytest.approx([0.62] * 3, rel=0.01) and cal["model"].startswith("Schlick")
    truth = json.loads((tmp_path / "shots" / "truth.json").read_text())["ball"]
    dx, dy, dr = cal["geometry_correction_px"]
    (cx, cy), r = crop["ball"]["center"], crop["ball"]["radius"]
    assert np.hypot(cx + dx - truth["centre_px"][0], cy + dy - truth["centre_px"][1]) < 0.3
    assert abs(r + dr - truth["radius_px"]) < 0.3
