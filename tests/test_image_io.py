"""Image I/O: round trips per format, metadata, half clamping, atomic writes, clear errors."""

from __future__ import annotations

import os

import numpy as np
import pytest

from probetool.errors import InputError, ProcessingError
from probetool.image import HDRImage
from probetool.image_io import provenance, provenance_of, read_image, read_image_info, write_image

from conftest import shared_data


@pytest.fixture
def hdr_pixels():
    rng = np.random.default_rng(7)
    # Log-uniform radiance over 1e-3 … 1e3 — the range a probe really spans.
    return (10.0 ** rng.uniform(-3, 3, size=(17, 23, 3))).astype(np.float32)


# (extension, sample type, relative tolerance on HDR values or absolute on [0,1] values)
HDR_CASES = [(".exr", "half", 1e-3), (".exr", "float", 0.0), (".pfm", "float", 0.0),
             (".tif", "float", 0.0), (".hdr", "float", 1.0 / 128)]
LDR_CASES = [(".png", "uint8", 0.5 / 255), (".png", "uint16", 0.5 / 65535), (".tif", "uint16", 0.5 / 65535),
             (".tif", "uint8", 0.5 / 255), (".jpg", "uint8", 0.06)]


@pytest.mark.parametrize("ext,sample_type,tol", HDR_CASES)
def test_hdr_round_trip(tmp_path, hdr_pixels, ext, sample_type, tol):
    path = write_image(tmp_path / f"x{ext}", hdr_pixels, sample_type=sample_type)
    back = read_image(path)
    assert back.pixels.shape == hdr_pixels.shape and back.pixels.dtype == np.float32
    rel = np.abs(back.pixels - hdr_pixels) / hdr_pixels
    # RGBE shares one exponent per pixel: the error is relative to the pixel's largest channel.
    if ext == ".hdr":
        rel = np.abs(back.pixels - hdr_pixels) / hdr_pixels.max(axis=2, keepdims=True)
    assert rel.max() <= tol + 1e-7


@pytest.mark.parametrize("ext,sample_type,tol", LDR_CASES)
def test_ldr_round_trip_keeps_codes(tmp_path, ext, sample_type, tol):
    rng = np.random.default_rng(3)
    values = rng.uniform(0, 1, size=(16, 16, 3)).astype(np.float32)
    if ext == ".jpg":
        values = np.full((16, 16, 3), 0.5, np.float32) + 0.3 * np.sin(np.arange(16) / 3.0)[None, :, None]
    back = read_image(write_image(tmp_path / f"x{ext}", values, sample_type=sample_type))
    assert back.bits == (8 if sample_type == "uint8" else 16)
    assert back.codes is not None and back.codes.dtype == (np.uint8 if sample_type == "uint8" else np.uint16)
    assert np.abs(back.pixels - values).max() <= tol
    full = 2**back.bits - 1
    np.testing.assert_array_equal(back.codes.astype(np.float32) / full, back.pixels)


def test_single_channel_and_rgba(tmp_path):
    grey = np.linspace(0, 4, 64, dtype=np.float32).reshape(8, 8)
    back = read_image(write_image(tmp_path / "g.exr", grey, sample_type="float"))
    assert back.channels == ("Y",) and back.rgb().shape == (8, 8, 3)
    rgba = np.ones((4, 4, 4), np.float32)
    back = read_image(write_image(tmp_path / "a.exr", rgba))
    assert back.channels == ("R", "G", "B", "A") and back.alpha() is not None


def test_half_overflow_is_clamped_with_warning(tmp_path, caplog):
    pixels = np.array([[[1e5, 70000.0, 1.0]]], dtype=np.float32)
    back = read_image(write_image(tmp_path / "h.exr", pixels))
    assert np.isfinite(back.pixels).all()
    assert back.pixels.max() == pytest.approx(65504.0)
    assert "65504" in caplog.text and "2 sample(s)" in caplog.text


def test_non_finite_is_refused_on_write_and_counted_on_read(tmp_path, caplog):
    bad = np.ones((4, 4, 3), np.float32)
    bad[0, 0, 0] = np.nan
    bad[1, 1, 1] = np.inf
    with pytest.raises(ProcessingError, match="2 non-finite"):
        write_image(tmp_path / "bad.exr", bad)
    assert not list(tmp_path.iterdir())
    # A file with NaN written by another tool: reading warns with the count.
    import OpenImageIO as oiio

    spec = oiio.ImageSpec(4, 4, 3, "float")
    out = oiio.ImageOutput.create(str(tmp_path / "nan.exr"))
    out.open(str(tmp_path / "nan.exr"), spec)
    out.write_image(bad)
    out.close()
    read_image(tmp_path / "nan.exr")
    assert "2 non-finite" in caplog.text


def test_exif_and_provenance_round_trip(tmp_path):
    exif = {"exposure_time": 1 / 30, "f_number": 8.0, "iso": 200, "focal_length_mm": 50.0,
            "make": "Test", "model": "Cam"}
    attrs = provenance("synth", {"seed": 3, "size": [64, 48]})
    for ext in (".jpg", ".tif", ".png"):
        back = read_image(write_image(tmp_path / f"e{ext}", np.full((8, 8, 3), 0.5, np.float32),
                                      exif=exif, attributes=attrs))
        # EXIF stores rationals; OpenImageIO keeps about 5 significant digits.
        assert back.metadata["exposure_time"] == pytest.approx(1 / 30, rel=2e-5)
        assert back.metadata["f_number"] == pytest.approx(8.0)
        if ext != ".tif":  # TIFF keeps EXIF times but not every EXIF tag through OIIO
            assert int(back.metadata["iso"]) == 200
        prov = provenance_of(back)
        assert prov["probetool:stage"] == "synth"
        assert prov["probetool:parameters"] == {"seed": 3, "size": [64, 48]}
    back = read_image(write_image(tmp_path / "p.exr", np.ones((4, 4, 3), np.float32), attributes=attrs))
    assert provenance_of(back)["probetool:version"]


@pytest.mark.parametrize("compression", ["zip", "piz", "dwaa", "none"])
def test_exr_compressions(tmp_path, hdr_pixels, compression):
    path = write_image(tmp_path / "c.exr", hdr_pixels, compression=compression)
    info = read_image_info(path)
    assert info["attributes"]["compression"].startswith(compression)
    tol = 0.05 if compression == "dwaa" else 1e-3
    assert np.allclose(read_image(path).pixels, hdr_pixels, rtol=tol)


def test_atomic_write_failure_leaves_target_and_no_temp(tmp_path, monkeypatch, hdr_pixels):
    target = tmp_path / "out.exr"
    write_image(target, hdr_pixels)
    before = target.read_bytes()

    import OpenImageIO as oiio

    real_create = oiio.ImageOutput.create

    class Failing:
        def __init__(self, inner):
            self.inner = inner

        def open(self, *a):
            return self.inner.open(*a)

        def write_image(self, *a):
            raise OSError("disk full (simulated)")

        def close(self):
            return self.inner.close()

        def geterror(self):
            return ""

    monkeypatch.setattr(oiio.ImageOutput, "create", lambda p: Failing(real_create(p)))
    with pytest.raises(OSError, match="simulated"):
        write_image(target, hdr_pixels * 2)
    assert target.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.exr"]


def test_existing_output_replaced_only_by_rename(tmp_path, hdr_pixels):
    target = tmp_path / "o.pfm"
    write_image(target, hdr_pixels)
    inode = os.stat(target).st_ino
    write_image(target, hdr_pixels * 3)
    assert os.stat(target).st_ino != inode  # a new file was renamed over the old one
    assert np.allclose(read_image(target).pixels, hdr_pixels * 3)


def test_read_errors_are_clear(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        read_image(tmp_path / "missing.exr")
    garbage = tmp_path / "garbage.exr"
    garbage.write_bytes(b"not an image at all" * 10)
    with pytest.raises(InputError, match="cannot read image"):
        read_image(garbage)
    with pytest.raises(InputError, match="is a directory"):
        read_image(tmp_path)
    with pytest.raises(InputError, match="cannot write"):
        write_image(tmp_path / "x.bmpx", np.ones((2, 2, 3), np.float32))
    with pytest.raises(InputError, match="cannot hold"):
        write_image(tmp_path / "x.png", np.ones((2, 2, 3), np.float32), sample_type="float")


def test_truncated_file_is_an_input_error(tmp_path):
    src = shared_data("equirect", "blender_studiolights", "city.exr")
    data = src.read_bytes()
    cut = tmp_path / "cut.exr"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="truncated|cannot read"):
        read_image(cut)
    assert src.read_bytes() == data  # inputs are never touched


def test_reads_real_exif_bracket():
    img = read_image(shared_data("ldr_brackets", "frobisher_001_colour_hdri", "IMG_2601.jpg"))
    assert img.bits == 8 and img.codes.shape == (426, 640, 3)
    assert img.metadata["exposure_time"] == pytest.approx(1.0)
    assert img.metadata["f_number"] == pytest.approx(8.0)
    assert int(img.metadata["iso"]) == 100
    assert img.metadata["make"] == "Canon"


def test_hdrimage_with_pixels_keeps_metadata():
    img = HDRImage(np.ones((2, 3, 3), np.float32), metadata={"envmap": "latlong"}, path="a.exr")
    out = img.with_pixels(np.zeros((2, 3, 4), np.float32), stage="x")
    assert out.channels == ("R", "G", "B", "A") and out.metadata == {"envmap": "latlong", "stage": "x"}
