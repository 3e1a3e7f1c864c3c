"""prefilter: analytic truths, FIS against the brute-force reference, bright sources, I/O and CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from probetool import brdf, cubemap, prefilter as pf, sphere
from probetool.errors import InputError


def _sky(d):
    """A smooth, coloured, strictly positive sky."""
    y = d[..., 1:2]
    return (1.2 + 0.8 * y + 0.4 * np.maximum(d[..., 0:1], 0) ** 2) * np.array([1.0, 0.9, 0.7])


def _energy(faces):
    return cubemap.integrate(faces)


def _weights(n):
    return sphere.cube_texel_solid_angles(n)[None]


SUN = sphere.normalize(np.array([0.35, 0.7, -0.6]))


def _sun_faces(n, ratio=3e4):
    """Sky plus a sun of a few texels ``ratio`` × brighter than the sky."""
    faces = cubemap.cube_from_function(_sky, n).faces.copy()
    f, s, t = sphere.direction_to_cube(SUN)
    j, i = int((s + 1) / 2 * n), int((t + 1) / 2 * n)
    faces[int(f), i:i + 2, j:j + 2] = ratio * faces.mean()
    return faces


# ----------------------------------------------------------------------------- kernel


@pytest.mark.parametrize("r", [0.1, 0.4, 0.8, 1.0])
def test_lobe_normalisation_matches_direct_integral(r):
    a = r * r
    # ∫ w(c) dω = 2π ∫₀¹ w(c) dc, midpoint rule in s = √(1 − c) (tolerance 1e-5 relative).
    n = 200000
    s = (np.arange(n) + 0.5) / n
    c = 1 - s * s
    direct = 2 * np.pi * np.sum(pf.lobe_weight(c, a) * 2 * s) / n
    assert pf.lobe_normalisation(a) == pytest.approx(direct, rel=1e-5)


def test_sh_factors_of_roughness_one_match_brute_force():
    # r = 1: D = 1/π, so K(c) = c⁺/π — the clamped cosine normalised: λ_l = Â_l/π.
    from probetool import sh

    lam = pf.lobe_sh_factors(1.0, 8)
    np.testing.assert_allclose(lam, sh.cosine_lobe_factors(8) / np.pi, atol=1e-6)


# ----------------------------------------------------------------------------- analytic truths


@pytest.mark.parametrize("method", ["fis", "reference", "sh"])
def test_constant_environment_gives_constant_levels(method):
    faces = np.full((6, 16, 16, 3), 2.5, np.float32)
    res = pf.prefilter(faces, method=method)
    for level in res.cubemap.levels:
        np.testing.assert_allclose(level, 2.5, rtol=1e-5)
    assert res.cubemap.roughness == [k / 4 for k in range(5)]


def test_mirror_level_is_the_source_and_sizes_halve():
    faces = cubemap.cube_from_function(_sky, 32).faces
    res = pf.prefilter(faces, levels=4)
    np.testing.assert_array_equal(res.cubemap.levels[0], faces)
    assert [lv.shape[1] for lv in res.cubemap.levels] == [32, 16, 8, 4]
    assert res.cubemap.metadata["roughness_formula"] == brdf.ROUGHNESS_FORMULA


@pytest.mark.parametrize("r", [0.25, 0.5, 1.0])
def test_single_texel_lobe_power_and_shape(r):
    n = 16
    faces = np.zeros((6, n, n, 1), np.float32)
    faces[4, 7, 8] = 1.0
    omega = sphere.cube_texel_solid_angles(n)[7, 8]
    l0 = sphere.cube_texel_directions(n)[4, 7, 8]
    out = pf.reference_level(faces, 16, r)
    # Power: ∫ P dω = L Ω of the texel (the zonal kernel is normalised in n as well), 1%.
    assert _energy(out)[0] == pytest.approx(omega, rel=1e-2)
    # Shape: P(n) = L ∫_texel w(n·l) dω / W(α), the analytic lobe integrated over the texel
    # with 32×32 exact sub-texels (3% where the lobe is above 1e-3 of its peak, away from the
    # horizon kink n·l = 0 that the reference's s×s midpoint rule resolves only to O(texel)).
    m = 32 * n
    sub = sphere.cube_texel_directions(m)[4, 7 * 32:8 * 32, 8 * 32:9 * 32].reshape(-1, 3)
    sub_omega = sphere.cube_texel_solid_angles(m)[7 * 32:8 * 32, 8 * 32:9 * 32].reshape(-1)
    dirs = sphere.cube_texel_directions(16).reshape(-1, 3)
    expected = pf.lobe_weight(dirs @ sub.T, r * r) @ sub_omega / pf.lobe_normalisation(r * r)
    mask = (expected > 1e-3 * expected.max()) & (dirs @ l0 > 0.15)
    np.testing.assert_allclose(out.reshape(-1)[mask], expected[mask], rtol=3e-2)


def test_reference_roughness_zero_is_a_copy():
    faces = cubemap.cube_from_function(_sky, 8).faces
    np.testing.assert_array_equal(pf.reference_level(faces, 8, 0.0), faces)


# ----------------------------------------------------------------------------- FIS against the reference


@pytest.fixture(scope="module")
def sky_case():
    faces = cubemap.cube_from_function(_sky, 32).faces
    res = pf.prefilter(faces, levels=6)
    refs = [pf.reference_level(faces, lv.shape[1], r) for lv, r in zip(res.cubemap.levels, res.cubemap.roughness)]
    return faces, res, refs


def test_fis_matches_reference_on_a_smooth_sky(sky_case):
    _, res, refs = sky_case
    for lv, ref in zip(res.cubemap.levels, refs):
        n = lv.shape[1]
        err = pf.relative_rmse(lv, ref, _weights(n))
        assert err < 0.01, (n, err)  # the default-quality bound
        rel = np.abs(lv / ref - 1)
        assert np.quantile(rel, 0.95) < 0.03


def test_levels_conserve_energy(sky_case):
    # Texel values are point samples of P, so ∫ P dω is only resolved on levels of 4² and up.
    faces, res, _ = sky_case
    e0 = _energy(faces)
    for lv in res.cubemap.levels:
        if lv.shape[1] >= 4:
            np.testing.assert_allclose(_energy(lv), e0, rtol=0.01)


def test_sun_no_fireflies_and_energy_kept():
    faces = _sun_faces(64)
    e0 = _energy(faces)
    res = pf.prefilter(faces, levels=4)
    assert res.bright_texels >= 4
    for lv, r in zip(res.cubemap.levels[1:], res.cubemap.roughness[1:]):
        n = lv.shape[1]
        np.testing.assert_allclose(_energy(lv), e0, rtol=0.01)
        ref = pf.reference_level(faces, n, r)
        # Firefly test: no texel more than 1.1× its reference (nor below 0.9×).
        ratio = lv[..., 1] / ref[..., 1]
        assert ratio.max() < 1.1 and ratio.min() > 0.9, (n, ratio.max(), ratio.min())
        assert pf.relative_rmse(lv, ref, _weights(n)) < 0.01


def test_without_the_bright_split_the_sun_sparkles():
    # The failure the split fixes (Filament #1387): plain FIS on the same sun.
    faces = _sun_faces(64, ratio=1e5)
    r = 0.5
    plain = pf.fis_directions(pf.SourceChain(faces), sphere.cube_texel_directions(16).reshape(-1, 3), r, 16)
    ref = pf.reference_level(faces, 16, r).reshape(-1, 3)
    assert (plain[:, 1] / ref[:, 1]).max() > 1.1


def test_sh_method_for_wide_lobes():
    faces = cubemap.cube_from_function(_sky, 32).faces
    res = pf.prefilter(faces, levels=5, method="sh")
    for lv, r in list(zip(res.cubemap.levels, res.cubemap.roughness))[2:]:
        ref = pf.reference_level(faces, lv.shape[1], r)
        assert pf.relative_rmse(lv, ref, _weights(lv.shape[1])) < 0.005


def test_target_error_is_met_and_reported():
    faces = cubemap.cube_from_function(_sky, 32).faces
    res = pf.prefilter(faces, levels=5, target_error=0.01, method="auto")
    for rep, lv in zip(res.levels[1:], res.cubemap.levels[1:]):
        assert rep.estimated_rmse is not None and rep.estimated_rmse <= 0.01
        ref = pf.reference_level(faces, lv.shape[1], rep.roughness)
        assert pf.relative_rmse(lv, ref, _weights(lv.shape[1])) < 0.02


# ----------------------------------------------------------------------------- input checks and properties


def test_sizes_and_levels():
    assert pf.chain_sizes(1, None) == [1]
    assert pf.chain_sizes(256, None) == [256 >> k for k in range(9)]
    assert pf.chain_sizes(24, 3) == [24, 12, 6]
    for size, levels in [(0, None), (5000, None), (16, 6)]:
        with pytest.raises(InputError):
            pf.chain_sizes(size, levels)
    res = pf.prefilter(np.ones((6, 1, 1, 3), np.float32))
    assert res.cubemap.nlevels == 1 and res.cubemap.roughness == [0.0]
    res = pf.prefilter(np.ones((6, 2, 2, 3), np.float32))
    assert res.cubemap.roughness == [0.0, 1.0]
    np.testing.assert_allclose(res.cubemap.levels[1], 1.0, rtol=1e-5)


def test_non_finite_input_is_an_error():
    faces = np.ones((6, 8, 8, 3), np.float32)
    faces[0, 0, 0, 0] = np.nan
    with pytest.raises(InputError, match="NaN"):
        pf.prefilter(faces)
    faces[0, 0, 0, 0] = np.inf
    with pytest.raises(InputError):
        pf.prefilter(faces)


@given(st.floats(-8, 8), st.sampled_from(["fis", "reference"]))
@settings(max_examples=12, deadline=None)
def test_linear_in_radiance_over_16_decades(exponent, method):
    faces = _sun_faces(16)
    scale = 10.0 ** exponent
    base = pf.prefilter(faces, levels=3, method=method)
    scaled = pf.prefilter(faces * np.float32(scale), levels=3, method=method)
    for a, b in zip(base.cubemap.levels, scaled.cubemap.levels):
        assert np.all(np.isfinite(b))
        np.testing.assert_allclose(b / scale, a, rtol=2e-4, atol=1e-30)


# ----------------------------------------------------------------------------- files and CLI


def test_ktx2_output_reads_back(tmp_path, run_cli):
    from probetool import ktx2, maps

    env = maps.as_environment(cubemap.cube_from_function(_sky, 16))
    src = tmp_path / "sky.exr"
    from probetool.cube_io import write_cubemap

    write_cubemap(src, env.cubemap, layout="envmap", sample_type="float")
    out = tmp_path / "spec.ktx2"
    code, stdout, stderr = run_cli("--json", "prefilter", str(src), "-o", str(out))
    assert code == 0, stderr
    summary = json.loads(stdout)
    cube = ktx2.read_ktx2(out)
    assert cube.roughness == pytest.approx(summary["roughness"])
    side = json.loads((tmp_path / "spec.json").read_text())
    assert side["roughness_formula"] == brdf.ROUGHNESS_FORMULA and len(side["per_level"]) == cube.nlevels
    direct = pf.prefilter(maps.read_environment(src).cubemap.faces[..., :3])
    for a, b in zip(cube.levels, direct.cubemap.levels):
        np.testing.assert_array_equal(a[..., :3], b.astype(np.float16).astype(np.float32))
    import shutil
    import subprocess

    if shutil.which("ktx"):
        assert subprocess.run(["ktx", "validate", str(out)], capture_output=True).returncode == 0


def test_exr_output_per_level_and_half_overflow_warning(tmp_path, run_cli):
    from probetool import image_io
    from probetool.cube_io import write_cubemap

    faces = _sun_faces(16, ratio=1e6)
    src = tmp_path / "sun.exr"
    write_cubemap(src, cubemap.Cubemap.from_faces(faces), layout="envmap", sample_type="float")
    out = tmp_path / "spec.exr"
    code, _, stderr = run_cli("prefilter", str(src), "-o", str(out), "--levels", "3")
    assert code == 0, stderr
    assert "65504" in stderr or "clamp" in stderr
    for k, name in enumerate(["spec.exr", "spec_mip1.exr", "spec_mip2.exr"]):
        img = image_io.read_image(tmp_path / name)
        assert float(img.metadata["attributes"]["probetool:level_roughness"]) == pytest.approx(k / 2)


def test_cli_errors_and_chain(tmp_path, run_cli):
    code, _, err = run_cli("prefilter", str(tmp_path / "missing.exr"), "-o", str(tmp_path / "x.ktx2"))
    assert code == 2 and "no such file" in err and "Traceback" not in err
    code, _, err = run_cli("prefilter", str(tmp_path / "missing.exr"))
    assert code == 2
    code, out, _ = run_cli("prefilter", "--help")
    assert code == 0 and "Examples" in out
    from probetool.cube_io import write_cubemap

    src = tmp_path / "sky.exr"
    write_cubemap(src, cubemap.cube_from_function(_sky, 8), layout="envmap", sample_type="float")
    code, out, err = run_cli("--json", "prefilter", str(src), "-o", str(tmp_path / "s.ktx2"),
                             "--diffuse", str(tmp_path / "irr.exr"), "lut", "--size", "8", "-o", str(tmp_path / "l.exr"))
    assert code == 0, err
    assert (tmp_path / "irr.exr").exists() and (tmp_path / "l.exr").exists()


@pytest.mark.parametrize("method", ["fis", "reference", "sh", "auto"])
def test_black_and_single_channel_environments(method):
    res = pf.prefilter(np.zeros((6, 8, 8, 1), np.float32), method=method)
    assert res.bright_texels == 0
    for level in res.cubemap.levels:
        assert level.shape[-1] == 1 and np.all(level == 0)
    grey = cubemap.cube_from_function(lambda d: 1.0 + 0.5 * d[..., 1:2], 8).faces
    res = pf.prefilter(grey, method=method)
    assert all(np.all(np.isfinite(lv)) and lv.shape[-1] == 1 for lv in res.cubemap.levels)


def test_largest_chain_is_planned_without_error():
    assert pf.chain_sizes(1024, None)[-1] == 1 and len(pf.chain_sizes(1024, None)) == 11
    assert pf.chain_sizes(4096, 13)[-1] == 1


def test_level_range_computes_only_those_levels_with_their_roughness():
    from probetool import brdf
    from probetool.cubemap import cube_from_function
    from probetool.prefilter import prefilter

    cube = cube_from_function(lambda d: 1.0 + 0.5 * d[..., 1:2] + 0.25 * d[..., 0:1] ** 2, 32)
    full = prefilter(cube, 32, 6, quality="draft").cubemap
    part = prefilter(cube, 32, 6, quality="draft", level_range=(2, 4)).cubemap
    assert [lv.shape[1] for lv in part.levels] == [8, 4, 2]
    assert part.roughness == [float(brdf.roughness_for_level(k, 6)) for k in (2, 3, 4)]
    for k in range(3):  # the same numbers as the full chain's levels 2…4
        np.testing.assert_allclose(part.levels[k], full.levels[k + 2], rtol=1e-5, atol=1e-6)
    with pytest.raises(InputError, match="outside"):
        prefilter(cube, 32, 6, level_range=(3, 6))


# ----------------------------------------------------------------------------- exact windowed core (narrow lobes)


def _contrast_faces(n=32):
    """Dark sky (0.02) with a bright block, a one-texel checker and a bright strip at a face edge."""
    faces = np.full((6, n, n, 3), 0.02, np.float32)
    faces[4, 10:16, 12:18] = 1.0
    faces[0, ::2, ::2] = 0.5
    faces[0, 1::2, 1::2] = 0.5
    faces[2, 0:3, :] = 2.0
    return faces


def test_cube_symmetries_permute_texel_centres():
    rot = np.concatenate([pf.cube_symmetries(), pf.face_symmetries()])
    assert np.allclose(pf.cube_symmetries()[:, :, 0], sphere.FACE_MAJOR)
    for n in (1, 3, 8):
        idx = pf.symmetry_index(n, rot)
        d = sphere.cube_texel_directions(n).reshape(-1, 3)
        for r, m in enumerate(rot):
            assert sorted(idx[r]) == list(range(6 * n * n))
            np.testing.assert_allclose(d[idx[r]], d @ m.T, atol=1e-12)


@pytest.mark.parametrize("r, core", [(0.2, pf.CORE_MASS), (0.5, pf.CORE_MASS), (0.3, None)])
def test_exact_core_equals_brute_force_sum(r, core):
    # Σ_l w(n·l) g(n·l) Ω_l L_l over every source texel, float64, against the tiled,
    # symmetry-shared float32 core: 1e-4 relative (float32 accumulation).
    faces = _contrast_faces(16)
    a = r * r
    num, den = pf.exact_core(faces, 8, a, core)
    dirs = sphere.cube_texel_directions(8).reshape(-1, 3)
    src = sphere.cube_texel_directions(16).reshape(-1, 3)
    omega = np.broadcast_to(sphere.cube_texel_solid_angles(16), (6, 16, 16)).reshape(-1)
    c = dirs @ src.T
    g = pf.core_ramp(c, pf.core_cosines(a, core)) if core is not None else 1.0
    w = pf.lobe_weight(c, a) * g * omega
    np.testing.assert_allclose(den, w.sum(1), rtol=1e-4)
    np.testing.assert_allclose(num, w @ faces.reshape(-1, 3).astype(np.float64), rtol=1e-4)


@pytest.mark.parametrize("r", [0.125, 0.3, 0.7])
def test_core_and_tail_masses_add_up_to_the_lobe(r):
    # W_core (brute force over a fine 256² cube) + W_tail (quadrature) = W(α), 2e-3.
    a = r * r
    d = sphere.cube_texel_directions(256).reshape(-1, 3)
    omega = np.broadcast_to(sphere.cube_texel_solid_angles(256), (6, 256, 256)).reshape(-1)
    c = d @ np.array([0.0, 0.0, 1.0])
    core = float(np.sum(pf.lobe_weight(c, a) * pf.core_ramp(c, pf.core_cosines(a, pf.CORE_MASS)) * omega))
    assert core + pf.tail_weight(a, pf.CORE_MASS) == pytest.approx(pf.lobe_normalisation(a), rel=2e-3)


@pytest.mark.parametrize("levels", [5, 6])
def test_narrow_lobes_per_texel_within_3_percent_of_the_reference(levels):
    # The per-texel target on a high-contrast cube (100:1 block, one-texel checker,
    # a bright strip along a face edge): at levels 1–3 at least 99% of the texels within
    # ±3% of the brute-force reference and none beyond 5%. Plain FIS (the previous
    # method) fails the same check at level 1 (66–75% within, up to 23% off).
    faces = _contrast_faces(32)
    res = pf.prefilter(faces, levels=levels)
    plain = pf.prefilter(faces, levels=levels, exact_core=False)
    for k in (1, 2, 3):
        n, r = res.cubemap.levels[k].shape[1], res.cubemap.roughness[k]
        ref = pf.luminance(pf.reference_level(faces, n, r))
        rel = np.abs(pf.luminance(res.cubemap.levels[k]) / ref - 1)
        assert np.mean(rel <= 0.03) >= 0.99 and rel.max() < 0.05, (k, np.mean(rel <= 0.03), rel.max())
        if k == 1:
            rel_plain = np.abs(pf.luminance(plain.cubemap.levels[k]) / ref - 1)
            assert np.mean(rel_plain <= 0.03) < 0.9


def test_single_bright_texel_next_to_dark_per_texel():
    # One texel 10⁶× a dark sky (split off and convolved exactly) and, without the split,
    # 10²× (through the exact core): level 1, every texel within ±3% of the reference.
    for ratio, split in ((1e6, True), (1e2, False)):
        faces = np.full((6, 32, 32, 1), 1e-3, np.float32)
        faces[4, 15, 16] = 1e-3 * ratio
        res = pf.prefilter(faces, levels=6, split_bright_sources=split)
        assert (res.bright_texels > 0) == split
        ref = pf.reference_level(faces, 16, res.cubemap.roughness[1])
        rel = np.abs(res.cubemap.levels[1] / ref - 1)
        assert rel.max() < 0.03, (ratio, rel.max())


def test_hybrid_constant_and_energy_at_every_level():
    # A constant is reproduced to 1e-5 (the normalisation is discrete core + analytic tail);
    # the contrast cube's energy is kept within 0.1% on levels of 4² and up.
    res = pf.prefilter(np.full((6, 32, 32, 3), 3.0, np.float32))
    for lv in res.cubemap.levels:
        np.testing.assert_allclose(lv, 3.0, rtol=1e-5)
    faces = _contrast_faces(32)
    e0 = _energy(faces)
    res = pf.prefilter(faces)
    assert res.levels[1].core_source and res.levels[1].tail_share < 0.1
    for lv in res.cubemap.levels:
        if lv.shape[1] >= 4:
            np.testing.assert_allclose(_energy(lv), e0, rtol=1e-3)


def test_core_over_budget_falls_back_to_plain_fis(monkeypatch):
    # A core above CORE_MAX_PAIRS (level 1 of a 512² source) is not attempted: the level is
    # plain FIS, bit for bit, and its report has no core.
    assert pf.core_pairs(128, 256, (1 / 8) ** 2, pf.CORE_MASS) < pf.CORE_MAX_PAIRS < \
        pf.core_pairs(256, 512, (1 / 9) ** 2, pf.CORE_MASS)
    faces = _contrast_faces(16)
    plain = pf.prefilter(faces, levels=5, exact_core=False)
    monkeypatch.setattr(pf, "CORE_MAX_PAIRS", 0.0)
    res = pf.prefilter(faces, levels=5)
    for rep, a, b in zip(res.levels[1:], res.cubemap.levels[1:], plain.cubemap.levels[1:]):
        assert rep.core_source is None and rep.samples == pf.samples_for_level(pf.QUALITY_SAMPLES["default"], rep.level)
        np.testing.assert_array_equal(a, b)
