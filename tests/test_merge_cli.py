"""`probetool merge` on the command line: the sample capture against its truth, chains, real brackets, bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from probetool.image_io import read_image, write_image

from conftest import REPO, shared_data

SAMPLE = REPO / "sample_brackets"


def _sample_frames():
    frames = sorted(SAMPLE.glob("frame_*.jpg"))
    if not frames or not (SAMPLE / "truth.exr").exists():
        pytest.skip("sample_brackets not present")
    return frames


def _radiance_error(merged: np.ndarray, truth: np.ndarray, codes: list[np.ndarray]):
    well = np.zeros(truth.shape[:2], bool)
    for z in codes:
        well |= np.all((z > 25) & (z < 230), axis=2)
    l = np.log2(np.maximum(merged[well], 1e-30) / np.maximum(truth[well], 1e-30))
    scale = float(np.median(l))
    a = np.abs(l - scale)
    return scale, float(np.median(a)), float(np.percentile(a, 95))


def test_merge_sample_brackets_matches_truth(run_cli, tmp_path):
    frames = _sample_frames()
    out, curve, mask = tmp_path / "probe.exr", tmp_path / "curve.json", tmp_path / "mask.exr"
    code, stdout, err = run_cli("--json", "merge", *frames, "-o", out, "--save-response", curve, "--mask", mask)
    assert code == 0, err
    summary = json.loads(stdout)
    assert summary["frames"] == [str(f) for f in frames] and summary["response"] == "debevec"
    assert summary["exposures"] == pytest.approx([2.0 ** k for k in range(9)])
    merged = read_image(out)
    assert merged.pixels.shape[2] == 3 and merged.metadata["attributes"].get("probetool:stage") == "merge"
    truth = read_image(SAMPLE / "truth.exr").pixels[:, :, :3]
    codes = [read_image(f).codes for f in frames]
    scale, median, p95 = _radiance_error(merged.pixels, truth, codes)
    # Units: relative to the first frame's full scale, like synth's truth (to 0.1 stop);
    # shape: median 0.03 stop and 95th percentile 0.1 stop over well-exposed pixels.
    assert abs(scale) < 0.1 and median < 0.03 and p95 < 0.1, (scale, median, p95)
    # The saved curve is reusable and gives the same merge.
    out2 = tmp_path / "again.exr"
    code, _, err = run_cli("merge", *frames, "-o", out2, "--response-file", curve)
    assert code == 0, err
    assert np.allclose(read_image(out2).pixels, merged.pixels, rtol=2e-3, atol=0)  # half precision
    m = read_image(mask)
    assert set(m.channels) == {"clipped", "black"}  # EXR stores channels sorted by name
    assert int(m.pixels[:, :, m.channels.index("clipped")].sum()) == summary["clipped_pixels"]


def test_chain_synth_then_merge(run_cli, tmp_path):
    env = REPO / "sample_brackets" / "sunrise.exr"
    if not env.exists():
        pytest.skip("sample environment not present")
    code, stdout, err = run_cli("--json", "synth", env, "-o", tmp_path / "shots", "--width", "160", "--height", "120",
                                "--exposures", "5", "--seed", "2", "merge", "-o", tmp_path / "hdr.exr", "--float")
    assert code == 0, err
    stages = [json.loads(line) for line in stdout.splitlines()]
    assert [s["stage"] for s in stages] == ["synth", "merge"]
    truth = read_image(tmp_path / "shots" / "truth.exr").pixels[:, :, :3]
    merged = read_image(tmp_path / "hdr.exr").pixels
    codes = [read_image(p).codes for p in sorted((tmp_path / "shots").glob("frame_*.jpg"))]
    scale, median, _ = _radiance_error(merged, truth, codes)
    assert abs(scale) < 0.15 and median < 0.06, (scale, median)


def test_memorial_with_list_file(run_cli, tmp_path):
    folder = shared_data("ldr_brackets", "memorial_debevec")
    out = tmp_path / "memorial.exr"
    code, stdout, err = run_cli("--json", "merge", "--list", folder / "memorial.hdr_image_list.txt", "--list-reciprocal",
                                "-o", out, "--variance", tmp_path / "var.exr")
    assert code == 0, err
    summary = json.loads(stdout)
    assert summary["frames"][0].endswith("memorial0061.png") and summary.get("sorted")
    assert summary["exposures"][1] == pytest.approx(0.5)  # 32 s then 16 s
    var = read_image(tmp_path / "var.exr").pixels
    assert np.isfinite(var).all() and (var >= 0).all()


def test_frobisher_exif_exposures(run_cli, tmp_path):
    folder = shared_data("ldr_brackets", "frobisher_001_colour_hdri")
    code, stdout, err = run_cli("--json", "merge", *sorted(folder.glob("*.jpg")), "-o", tmp_path / "f.exr", "--align")
    assert code == 0, err
    summary = json.loads(stdout)
    assert summary["exposure_source"].startswith("exif")
    assert summary["exposures"] == pytest.approx([1.0, 8.0, 64.0])
    assert len(summary["shifts"]) == 3


def _write_brackets(folder, count=3, bits=8, size=(24, 32), exif=True):
    rng = np.random.default_rng(0)
    field = np.exp2(rng.uniform(-6, 0, (*size, 3)))
    paths = []
    for k in range(count):
        t = 2.0 ** k / 64
        x = np.clip(field * 2.0 ** k / 2, 0, 1) ** (1 / 2.2)
        ext = "png"
        path = folder / f"f{k}.{ext}"
        write_image(path, x.astype(np.float32), sample_type="uint16" if bits == 16 else "uint8",
                    exif={"exposure_time": t} if exif else None)
        paths.append(path)
    return paths


def test_16bit_png_and_times_option(run_cli, tmp_path):
    paths = _write_brackets(tmp_path, bits=16, exif=False)
    code, stdout, err = run_cli("--json", "merge", *paths, "--times", "1/64,1/32,1/16", "-o", tmp_path / "o.exr")
    assert code == 0, err
    summary = json.loads(stdout)
    assert summary["exposures"] == pytest.approx([1.0, 2.0, 4.0])
    assert np.isfinite(read_image(tmp_path / "o.exr").pixels).all()


def test_missing_exposure_is_exit_2(run_cli, tmp_path):
    paths = _write_brackets(tmp_path, exif=False)
    code, out, err = run_cli("merge", *paths, "-o", tmp_path / "o.exr")
    assert code == 2 and "no exposure time" in err and err.count("\n") == 1 and out == ""
    assert not (tmp_path / "o.exr").exists()


def test_fit_exposures_without_metadata(run_cli, tmp_path):
    paths = _write_brackets(tmp_path, exif=False, size=(48, 64))
    code, stdout, err = run_cli("--json", "merge", *paths, "--fit-exposures", "--response", "debevec", "-o", tmp_path / "o.exr")
    assert code == 0, err
    fitted = json.loads(stdout)["fitted_exposures"]
    assert np.log2(fitted) == pytest.approx([0.0, 1.0, 2.0], abs=0.25)  # stops (exponential ambiguity)


def test_frames_of_different_sizes_name_the_files(run_cli, tmp_path):
    a, b = _write_brackets(tmp_path, count=2)
    write_image(b, np.zeros((10, 12, 3), np.float32), exif={"exposure_time": 0.1})
    code, _, err = run_cli("merge", a, b, "-o", tmp_path / "o.exr")
    assert code == 2 and "f0.png" in err and "f1.png" in err and err.count("\n") == 1


def test_frames_of_different_sizes_merge_with_align(run_cli, tmp_path):
    a, b, c = _write_brackets(tmp_path, count=3, size=(48, 64))
    image = read_image(b)
    write_image(b, np.ascontiguousarray(image.pixels[2:-2, 3:-3]), sample_type="uint8", exif={"exposure_time": image.metadata["exposure_time"]})
    code, stdout, err = run_cli("--json", "merge", a, b, c, "--align", "-o", tmp_path / "o.exr")
    assert code == 0, err
    summary = json.loads(stdout)
    assert (summary["width"], summary["height"]) == (58, 44) and len(summary["shifts"]) == 3


def test_single_frame_warns(run_cli, tmp_path):
    (path,) = _write_brackets(tmp_path, count=1)
    code, _, err = run_cli("merge", path, "-o", tmp_path / "o.exr")
    assert code == 0 and "single frame" in err


def test_all_saturated_is_exit_1(run_cli, tmp_path):
    paths = []
    for k in range(3):
        p = tmp_path / f"s{k}.png"
        write_image(p, np.ones((8, 8, 3), np.float32), exif={"exposure_time": 2.0 ** k})
        paths.append(p)
    code, _, err = run_cli("merge", *paths, "-o", tmp_path / "o.exr")
    assert code == 1 and "well exposed" in err and err.count("\n") == 1


def test_mixed_raw_and_jpeg_is_exit_2(run_cli, tmp_path):
    raw = shared_data("raw", "RAW_KODAK_DC50.KDC")
    (jpg,) = _write_brackets(tmp_path, count=1)
    code, _, err = run_cli("merge", raw, jpg, "-o", tmp_path / "o.exr")
    assert code == 2 and "cannot mix RAW and LDR" in err


def test_no_output_and_no_input_are_usage_errors(run_cli, tmp_path):
    code, _, err = run_cli("merge")
    assert code == 2 and err.count("\n") == 1
    paths = _write_brackets(tmp_path, count=2)
    code, _, err = run_cli("merge", *paths)
    assert code == 2 and "-o/--output" in err


def test_nominal_exif_times_are_made_exact(run_cli, tmp_path):
    env = REPO / "sample_brackets" / "sunrise.exr"
    if not env.exists():
        pytest.skip("sample environment not present")
    code, _, err = run_cli("synth", env, "-o", tmp_path / "s", "--width", "96", "--height", "64", "--exposures", "5",
                           "--nominal-times", "--base-time", "1/1024")
    assert code == 0, err
    frames = sorted((tmp_path / "s").glob("frame_*.jpg"))
    assert read_image(frames[0]).metadata["exposure_time"] == pytest.approx(1 / 1000, rel=1e-3)
    code, stdout, err = run_cli("--json", "merge", *frames, "-o", tmp_path / "e.exr")
    assert code == 0, err
    assert json.loads(stdout)["exposures"] == pytest.approx([1, 2, 4, 8, 16], rel=1e-9)
    code, stdout, err = run_cli("--json", "merge", *frames, "--no-exact-times", "-o", tmp_path / "n.exr")
    assert json.loads(stdout)["exposures"][1] == pytest.approx(2.0, rel=1e-3)  # 1/500 ÷ 1/1000


def test_jpeg_chroma_and_code_noise_options(run_cli, tmp_path):
    frames = _sample_frames()[2:5]
    code, stdout, err = run_cli("--json", "merge", *frames, "-o", tmp_path / "a.exr")
    assert code == 0, err
    summary = json.loads(stdout)
    assert summary["jpeg_chroma"] == {"frames": 3, "subsampling": ["2x2"]}
    assert summary["noise"]["code"] == 1.5 and summary["chroma_reconstructed_frames"] == 3
    code, stdout, err = run_cli("--json", "merge", *frames, "-o", tmp_path / "b.exr", "--jpeg-chroma", "off",
                                "--code-noise", "0")
    assert code == 0, err
    summary = json.loads(stdout)
    assert "jpeg_chroma" not in summary and summary["noise"]["code"] == 0.0
    code, _, err = run_cli("merge", *frames, "-o", tmp_path / "c.exr", "--jpeg-chroma", "maybe")
    assert code == 2 and "maybe" in err


def test_camera_facts_the_frames_share_are_kept_for_crop(run_cli, tmp_path):
    """Focal length (and its 35 mm equivalent), make and model survive the merge, so that
    `crop --camera perspective` needs no --focal-mm after `merge`; a disagreement is dropped."""
    rng = np.random.default_rng(0)
    field = np.exp2(rng.uniform(-6, 0, (24, 32, 3)))
    paths = []
    for k in range(3):
        path = tmp_path / f"f{k}.jpg"
        x = np.clip(field * 2.0 ** k / 2, 0, 1) ** (1 / 2.2)
        write_image(path, x.astype(np.float32), sample_type="uint8",
                    exif={"exposure_time": 2.0 ** k / 64, "focal_length_mm": 50.0, "focal_length_35mm": 75,
                          "make": "Probe", "model": "Cam A" if k < 2 else "Cam B"})
        paths.append(path)
    code, _, err = run_cli("merge", *paths, "-o", tmp_path / "o.exr")
    assert code == 0, err
    assert "disagree on model" in err
    meta = read_image(tmp_path / "o.exr").metadata
    assert meta["focal_length_mm"] == pytest.approx(50.0) and int(meta["focal_length_35mm"]) == 75
    assert meta["make"] == "Probe" and "model" not in meta
    from probetool.unwrap import focal_px_from_metadata

    focal_px, how = focal_px_from_metadata(meta, 32)
    assert how.startswith("EXIF") and focal_px == pytest.approx(50.0 / (36.0 * 50.0 / 75.0) * 32)
