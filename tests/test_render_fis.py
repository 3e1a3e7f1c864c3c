"""``fis`` against an exact quadrature of the same BRDF, and the atlas lookups against cubemap.py."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from probetool import brdf, shading, sphere
from probetool import sh as shmod
from probetool.bundle import DFGTable
from probetool.cubemap import Cubemap, CubeAtlas, build_mip_chain, cube_from_function, sample_levels

SUN = np.array([0.3, 0.5, -0.81])
SUN /= np.linalg.norm(SUN)


def sun_sky(d):
    """A dim sky gradient plus a small sun about 2000× brighter than the sky."""
    sky = 0.2 + 0.1 * d[..., 1:2]
    sun = 400.0 * (d @ SUN > np.cos(np.radians(3.0)))[..., None]
    return np.broadcast_to(sky + sun, d.shape[:-1] + (3,)) * np.array([1.0, 0.9, 0.8])


def probe_of(function, size=32):
    faces = cube_from_function(function, size).faces
    levels = build_mip_chain(faces)
    cube = Cubemap(levels=levels, roughness=list(np.linspace(0.0, 1.0, len(levels))))
    g = np.linspace(0.0, 1.0, 48)
    rr, vv = np.meshgrid(g, g, indexing="ij")
    return (shading.ProbeSampler(cube, shmod.project_cubemap(Cubemap.from_faces(faces), 2),
                                 DFGTable(brdf.dfg(vv, rr, 1024), texel_centres=False)), faces)


def exact_specular(faces, n, v, roughness, f0):
    """Σ over every cube texel of L·f(v, l)·(n·l)⁺·Ω, with the shared BRDF terms (4× supersampled texels)."""
    size = faces.shape[1]
    sub = 4
    fine = np.repeat(np.repeat(faces, sub, axis=1), sub, axis=2)
    dirs = sphere.cube_texel_directions(size * sub).reshape(-1, 3)
    omega = np.tile(sphere.cube_texel_solid_angles(size * sub).reshape(-1), 6)
    radiance = fine.reshape(-1, 3).astype(np.float64)
    alpha = float(brdf.alpha_from_roughness(roughness))
    out = []
    for ni, vi in zip(n, v):
        nl = dirs @ ni
        h = dirs + vi
        h /= np.linalg.norm(h, axis=1, keepdims=True)
        f = brdf.fresnel_schlick((h @ vi)[:, None], f0[None, :])
        w = brdf.ggx_d(h @ ni, alpha) * brdf.smith_visibility_height_correlated(ni @ vi, nl, alpha) * np.maximum(nl, 0)
        out.append(np.sum(radiance * f * (w * omega)[:, None], axis=0))
    return np.array(out)


def views(count, n_dot_v, seed=0):
    rng = np.random.default_rng(seed)
    n = rng.normal(size=(count, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    t, _ = brdf.tangent_frame(n)
    sin = np.sqrt(1.0 - n_dot_v ** 2)
    return n, n_dot_v * n + sin * t


@pytest.mark.parametrize("roughness", [0.3, 0.6])
def test_fis_matches_exact_integral_under_a_sun_and_beats_split_sum_at_grazing(roughness):
    probe, faces = probe_of(sun_sky)
    # Normals facing the sun's half-space so the sun matters; n·v = 0.15 (grazing).
    n, v = views(400, 0.15, seed=1)
    keep = n @ SUN > 0.2
    n, v = n[keep][:24], v[keep][:24]
    f0 = np.array([1.0, 1.0, 1.0])
    truth = exact_specular(faces, n, v, roughness, f0)
    r = np.full(len(n), roughness)
    nv = np.einsum("nc,nc->n", n, v)
    ab = probe.dfg(nv, r)
    albedo = (f0[None] * ab[:, :1] + ab[:, 1:2])
    fis = shading.fis_specular(n, v, r, np.tile(f0, (len(n), 1)), albedo, probe, samples=256, pixel=np.arange(len(n)))
    refl = 2.0 * nv[:, None] * n - v
    # The split sum with an exact GGX lobe at n = v = r would need the prefilter stage; its
    # dominant error here is the n = v = r assumption itself, shown by the same comparison
    # with the exact n = v = r integral (prefiltered radiance × albedo).
    split = exact_specular(faces, refl, refl, roughness, f0) / np.maximum(
        brdf.dfg(np.ones(len(n)), r, 1024).sum(-1), 1e-9)[:, None] * albedo
    lum = lambda x: x @ np.array([0.2126, 0.7152, 0.0722])  # noqa: E731
    fis_err = np.abs(lum(fis) - lum(truth)) / lum(truth)
    split_err = np.abs(lum(split) - lum(truth)) / lum(truth)
    assert np.mean(fis_err) < 0.05, np.mean(fis_err)
    assert np.mean(split_err) > 3.0 * np.mean(fis_err)


def test_point_sources_are_exact_brdf_sums():
    rng = np.random.default_rng(4)
    n = np.tile([[0.0, 0.0, 1.0]], (5, 1))
    v = np.array([[np.sin(a), 0.0, np.cos(a)] for a in np.linspace(0.1, 1.4, 5)])
    dirs = rng.normal(size=(7, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    power = rng.random((7, 3))
    r = np.full(5, 0.5)
    f0 = np.tile([0.9, 0.5, 0.2], (5, 1))
    got = shading.point_sources_specular(n, v, r, f0, dirs, power)
    alpha = 0.25
    expect = np.zeros((5, 3))
    for i in range(5):
        for j in range(7):
            l = dirs[j]
            h = (l + v[i]) / np.linalg.norm(l + v[i])
            nl = l @ n[i]
            if nl <= 0:
                continue
            f = brdf.fresnel_schlick(h @ v[i], f0[i])
            expect[i] += power[j] * f * brdf.ggx_d(h @ n[i], alpha) * \
                brdf.smith_visibility_height_correlated(n[i] @ v[i], nl, alpha) * nl
    np.testing.assert_allclose(got, expect, rtol=1e-10, atol=1e-14)


def test_cube_atlas_matches_cubemap_sampling():
    faces = cube_from_function(lambda d: np.stack([d[..., 0] ** 2, 0.5 + d[..., 1], np.abs(d[..., 2])], -1), 16).faces
    levels = build_mip_chain(faces)
    rng = np.random.default_rng(2)
    d = rng.normal(size=(5000, 3))
    lod = rng.random(5000) * (len(levels) - 1)
    ours = CubeAtlas(levels).sample_lod(d, lod)
    ref = sample_levels(levels, d, lod)
    np.testing.assert_allclose(ours, ref, atol=2e-3)  # OpenCV's 1/32-texel bilinear weights


# ----------------------------------------------------------------------------- the fast FIS path


def unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_fis_chain_trilinear_matches_cubemap_sampling():
    faces = cube_from_function(lambda d: np.stack([d[..., 0] ** 2, 0.5 + d[..., 1], np.abs(d[..., 2])], -1), 16).faces
    chain = shading.FISChain(faces)
    rng = np.random.default_rng(3)
    d = unit(rng.normal(size=(5000, 3)))
    lod = rng.random(5000) * (chain.nlevels - 1)
    ref = sample_levels(build_mip_chain(faces), d, lod)
    np.testing.assert_allclose(chain.sample(d, lod), ref, atol=2e-3)  # OpenCV's 1/32-texel bilinear weights
    np.testing.assert_allclose(chain.sample(d, np.zeros(5000)), sample_levels(build_mip_chain(faces), d, 0.0), atol=2e-3)


def constant_probe(value=1.0, size=16):
    return probe_of(lambda d: np.full(d.shape[:-1] + (3,), value), size)[0]


def test_fis_is_exact_in_a_furnace_at_any_sample_count():
    """Constant radiance c: the ratio estimator returns c × the LUT albedo exactly (float32 sums: 1e-5)."""
    probe = constant_probe(2.5)
    n, v = views(300, 0.4, seed=2)
    r = np.linspace(0.0, 1.0, 300)
    f0 = np.tile([1.0, 0.5, 0.04], (300, 1))
    albedo = np.random.default_rng(0).random((300, 3))
    for k in (1, 7, 64):
        got = shading.fis_specular(n, v, r, f0, albedo, probe, samples=k, pixel=np.arange(300))
        np.testing.assert_allclose(got, 2.5 * albedo, rtol=1e-5)


def test_fis_is_deterministic_and_independent_of_the_thread_count():
    probe, _ = probe_of(sun_sky)
    n, v = views(3000, 0.6, seed=3)
    r = np.full(3000, 0.4)
    f0 = np.full((3000, 3), 0.9)
    albedo = np.full((3000, 3), 0.8)
    ids = np.arange(3000)
    one = shading.fis_specular(n, v, r, f0, albedo, probe, samples=64, workers=1, pixel=ids)
    two = shading.fis_specular(n, v, r, f0, albedo, probe, samples=64, workers=2, pixel=ids)
    again = shading.fis_specular(n, v, r, f0, albedo, probe, samples=64, workers=2, pixel=ids)
    np.testing.assert_array_equal(one, two)
    np.testing.assert_array_equal(two, again)


def test_fis_mirror_limit_reads_the_reflection_direction():
    """r = 0: every sample is the mirror direction at lod 0, so fis = albedo · L(R) (bilinear, 2e-3)."""
    probe, _ = probe_of(lambda d: np.stack([0.5 + 0.4 * d[..., 0], 0.5 + 0.4 * d[..., 1], 1.0 + 0.0 * d[..., 2]], -1))
    n, v = views(500, 0.7, seed=4)
    nv = np.einsum("nc,nc->n", n, v)
    refl = 2.0 * nv[:, None] * n - v
    albedo = np.ones((500, 3))
    got = shading.fis_specular(n, v, np.zeros(500), np.ones((500, 3)), albedo, probe, samples=32, pixel=np.arange(500))
    chain, _ = probe.mirror_chain()
    np.testing.assert_allclose(got, chain.sample(refl, np.zeros(500)), atol=2e-3)


@settings(max_examples=12, deadline=None)
@given(scale=st.floats(1e-8, 1e8), roughness=st.floats(0.0, 1.0), n_dot_v=st.floats(1e-4, 1.0),
       samples=st.integers(1, 96))
def test_fis_is_finite_non_negative_and_linear_in_radiance(scale, roughness, n_dot_v, samples):
    probe = _SCALED_PROBES.setdefault("base", probe_of(sun_sky, 16)[0])
    n, v = views(64, min(n_dot_v, 1.0 - 1e-7), seed=6)
    r = np.full(64, roughness)
    f0 = np.full((64, 3), 0.04)
    albedo = np.full((64, 3), 0.5)
    base = shading.fis_specular(n, v, r, f0, albedo, probe, samples=samples, pixel=np.arange(64))
    scaled_probe = shading.ProbeSampler(
        Cubemap(levels=[lv * np.float32(scale) for lv in probe.specular.levels], roughness=probe.specular.roughness),
        probe.sh, probe.dfg)
    scaled = shading.fis_specular(n, v, r, f0, albedo, scaled_probe, samples=samples, pixel=np.arange(64))
    assert np.all(np.isfinite(scaled)) and np.all(scaled >= 0)
    np.testing.assert_allclose(scaled, base * scale, rtol=1e-4, atol=1e-30)


_SCALED_PROBES: dict = {}


def spots(d):
    """Twelve soft lamps (2.0 above a 0.1 floor, ~9° wide) in fixed random directions."""
    axes = unit(np.random.default_rng(1).normal(size=(12, 3)))
    value = 0.1 + sum(2.0 * np.exp(40.0 * (d @ a - 1.0)) for a in axes)
    return np.repeat(value[..., None], 3, axis=-1)


@pytest.mark.parametrize("roughness,tolerance", [(0.2, 0.012), (0.4, 0.010)])
def test_fis_source_lod_matches_the_exact_integral(roughness, tolerance):
    """Each sample's pre-blur level matters where the radiance varies: against the brute-force
    texel sum, the mean of 4 sub-pixel passes of 256 samples (strata of one sequence, as a 4-spp
    render; each pass's lod is that of 256 samples, the passes only average its noise away) is off by
    0.49% (r = 0.2) and 0.40% (r = 0.4); a lod 1.8 levels too coarse gives 2.1% and 1.2%, so the
    tolerances (1.2%, 1.0%) tell them apart. One pass alone is off by 1.2% at both roughnesses, mostly
    noise: at r = 0.4 hardly better than the coarse lod's 1.3%."""
    probe, faces = probe_of(spots, 32)
    n, v = views(60, 0.7, seed=3)
    r = np.full(60, roughness)
    f0 = np.ones((60, 3))
    truth = exact_specular(faces, n, v, roughness, np.ones(3))
    ab = probe.dfg(np.einsum("nc,nc->n", n, v), r)
    got = np.mean([shading.fis_specular(n, v, r, f0, ab[:, :1] + ab[:, 1:], probe, 256, pixel=np.arange(60),
                                        sample_pass=p) for p in range(4)], axis=0)
    lum = lambda x: x @ np.array([0.2126, 0.7152, 0.0722])  # noqa: E731
    assert np.mean(np.abs(lum(got) - lum(truth)) / lum(truth)) < tolerance


# ----------------------------------------------------------------------------- exact irradiance


def test_exact_irradiance_matches_brute_force_where_order_2_sh_cannot():
    """The sun-and-sky probe is far from band-limited: order-2 SH irradiance is off by several
    percent, the exact cube (64² source, 32² irradiance, bilinear) stays within 0.5% mean / 3% max
    of the brute-force sum over the full 64² source."""
    probe, faces = probe_of(sun_sky, size=64)
    normals = shmod.fibonacci_directions(1500)
    d, w, v = shmod.cubemap_samples(faces)
    truth = shmod.brute_force_irradiance(d, w, v, normals)
    rel = lambda e: np.abs(e - truth).mean(axis=1) / truth.mean(axis=1)  # noqa: E731
    exact, sh2 = rel(probe.exact_irradiance(normals)), rel(probe.irradiance(normals))
    assert exact.mean() < 0.005 and exact.max() < 0.03
    assert sh2.mean() > 5 * exact.mean()


def test_exact_irradiance_of_a_white_furnace_is_pi():
    probe, _ = probe_of(lambda d: np.ones(d.shape[:-1] + (3,)), size=16)
    e = probe.exact_irradiance(shmod.fibonacci_directions(200))
    np.testing.assert_allclose(e, np.pi, rtol=1e-6)  # float32 cube


def test_fis_uses_the_exact_irradiance_and_split_sum_the_sh():
    probe, faces = probe_of(sun_sky, size=32)
    n = shmod.fibonacci_directions(64)
    surface = shading.SurfaceSample(base_color=np.full((64, 3), 0.8), metallic=np.zeros(64),
                                    roughness=np.full(64, 0.5), emissive=np.zeros((64, 3)),
                                    occlusion=np.ones(64), normal=n)
    fis = shading.shade(surface, n, probe, shading.ShadingOptions(specular="fis", fis_samples=16), pixel=np.arange(64))
    split = shading.shade(surface, n, probe, shading.ShadingOptions(specular="split-sum"))
    forced = shading.shade(surface, n, probe, shading.ShadingOptions(specular="split-sum", diffuse="exact"))
    e_exact, e_sh = probe.exact_irradiance(n), probe.irradiance(n)
    # diffuse = c_diff · k_d · E/π with the same k_d in all three, so the ratios are the irradiance's.
    np.testing.assert_allclose(fis.diffuse / split.diffuse, e_exact / e_sh, rtol=1e-9)
    np.testing.assert_allclose(forced.diffuse, fis.diffuse, rtol=1e-9)
    with pytest.raises(Exception, match="diffuse mode"):
        shading.shade(surface, n, probe, shading.ShadingOptions(diffuse="nope"))


def test_a_chain_without_its_mirror_level_is_said_once(caplog):
    """bake --scene may start the chain at a rough level: fis and the exact irradiance then read a
    blurred radiance, which the user is told about (once)."""
    faces = cube_from_function(sun_sky, 16).faces
    levels = build_mip_chain(faces)[1:]
    cube = Cubemap(levels=levels, roughness=list(np.linspace(0.25, 1.0, len(levels))))
    g = np.linspace(0.0, 1.0, 16)
    rr, vv = np.meshgrid(g, g, indexing="ij")
    probe = shading.ProbeSampler(cube, shmod.project_cubemap(Cubemap.from_faces(faces), 2),
                                 DFGTable(brdf.dfg(vv, rr, 256), texel_centres=False))
    import logging

    with caplog.at_level(logging.WARNING):
        probe.exact_irradiance(shmod.fibonacci_directions(8))
        probe.mirror_chain()
    assert sum("not at the mirror level" in r.getMessage() for r in caplog.records) == 1


# ----------------------------------------------------------------------------- traced shadows (--shadows)

import functools  # noqa: E402

from probetool import raycast, scene as scenemod  # noqa: E402

SPHERE_R, SPHERE_H = 0.5, 1.0  # occluder: sphere of radius R centred at height H above the floor y = 0


def floor_and_sphere(with_sphere=True, half=20.0):
    """A large floor quad at y = 0 (normal +y), optionally with an icosphere of radius R at (0, H, 0)."""
    floor_v = np.array([[-half, 0, -half], [half, 0, -half], [half, 0, half], [-half, 0, half]], dtype=float)
    parts_v, parts_f, parts_n = [floor_v], [np.array([[0, 2, 1], [0, 3, 2]])], [np.tile([0.0, 1.0, 0.0], (4, 1))]
    if with_sphere:
        import trimesh

        ico = trimesh.creation.icosphere(subdivisions=5, radius=1.0)
        nv = np.asarray(ico.vertices, dtype=float)
        parts_v.append(nv * SPHERE_R + [0.0, SPHERE_H, 0.0])
        parts_f.append(np.asarray(ico.faces) + 4)
        parts_n.append(nv)
    faces = np.concatenate(parts_f)
    return scenemod.Scene(vertices=np.concatenate(parts_v), faces=faces, normals=np.concatenate(parts_n),
                          materials=[scenemod.Material()], face_material=np.zeros(len(faces), dtype=np.int32))


def floor_points(xs):
    position = np.stack([np.asarray(xs, dtype=float), np.zeros(len(xs)), np.zeros(len(xs))], axis=1)
    return position, np.tile([0.0, 1.0, 0.0], (len(xs), 1))


def sphere_view_factor(x):
    """Cosine-weighted fraction of the hemisphere of a floor point at x that a sphere (R, centre
    height H) covers while entirely above the horizon: (R/d)²·cos θ, d = √(x² + H²), cos θ = H/d
    (the sphere's form factor from a differential area; on axis it is sin²β of the cone β)."""
    d = np.hypot(x, SPHERE_H)
    return (SPHERE_R / d) ** 2 * (SPHERE_H / d)


@functools.lru_cache(maxsize=1)
def furnace_probe():
    return probe_of(lambda d: np.ones(d.shape[:-1] + (3,)), size=16)[0]


def test_shadowed_irradiance_under_a_sphere_in_a_furnace_is_analytic():
    # Points at x = 0 (on axis: E/π = 1 − sin²β with sin β = R/H) and off axis, where the sphere
    # stays above the horizon (θ + β < 90°). The icosphere's silhouette is within 0.1% of the
    # sphere's; 1024 rotated Sobol cosine samples resolve the visible fraction to < 0.01.
    xs = np.array([0.0, 0.3, 0.6, 1.0])
    position, ng = floor_points(xs)
    shadows = raycast.ShadowRays(raycast.RayCaster(floor_and_sphere()), position, ng)
    ids = np.arange(len(xs))
    ratio = shading.shadowed_irradiance_ratio(ng, furnace_probe(), shadows, samples=1024, seed=3, pixel=ids)
    expected = 1.0 - sphere_view_factor(xs)
    assert expected[0] == pytest.approx(1.0 - (SPHERE_R / SPHERE_H) ** 2)
    np.testing.assert_allclose(ratio, np.repeat(expected[:, None], 3, axis=1), atol=0.01)
    # Through shade(): a white dielectric's diffuse term is c_diff·k_d·E/π with E = π·ratio.
    surface = shading.SurfaceSample(base_color=np.ones((len(xs), 3)), metallic=np.zeros(len(xs)),
                                    roughness=np.full(len(xs), 0.6), emissive=np.zeros((len(xs), 3)),
                                    occlusion=np.ones(len(xs)), normal=ng)
    view = np.tile([0.0, 1.0, 0.0], (len(xs), 1))
    options = shading.ShadingOptions(specular="fis", shadows=True, shadow_diffuse_samples=1024, seed=3)
    lit = shading.shade(surface, view, furnace_probe(), shading.ShadingOptions(specular="fis", seed=3), pixel=ids)
    shadowed = shading.shade(surface, view, furnace_probe(), options, shadows=shadows, pixel=ids)
    np.testing.assert_allclose(shadowed.diffuse, lit.diffuse * expected[:, None], rtol=0.015)


def test_mirror_reflection_into_the_sphere_is_black_and_away_from_it_unchanged():
    # r = 0.05 (α = 0.0025): the whole GGX lobe lies within 1° of the mirror direction. Straight
    # up from x = 0 it is inside the sphere's 30° cone: every sample is occluded, S = 0 up to the
    # GGX tail's response to the (visible) sun, which is exact and < 1e-3 of the unshadowed value.
    # At 60° away from the sphere the lobe escapes: S equals the unshadowed value (float32 rounding).
    position, ng = floor_points([0.0, 0.0])
    view = np.array([[0.0, 1.0, 0.0], [-np.sin(np.radians(60)), np.cos(np.radians(60)), 0.0]])
    shadows = raycast.ShadowRays(raycast.RayCaster(floor_and_sphere()), position, ng)
    probe, _ = probe_of(sun_sky)
    r, f0 = np.full(2, 0.05), np.ones((2, 3))
    nv = np.einsum("nc,nc->n", ng, view)
    ab = probe.dfg(nv, r)
    albedo = f0 * ab[:, :1] + ab[:, 1:2]
    lit = shading.fis_specular(ng, view, r, f0, albedo, probe, samples=64, pixel=np.arange(2))
    shadowed = shading.fis_specular(ng, view, r, f0, albedo, probe, samples=64, shadows=shadows, pixel=np.arange(2))
    assert np.all(lit[0] > 0) and np.all(shadowed[0] < 1e-3 * lit[0])
    np.testing.assert_allclose(shadowed[1], lit[1], rtol=1e-6)


def test_sun_behind_the_sphere_is_shadowed_with_one_ray_per_source():
    # Dim constant sky (0.01) and a small sun straight up, split off as point sources: under the
    # sphere the sun is blocked, so E/E_unshadowed = sky·π·(1 − F)/E_unshadowed.
    sun_dir = np.array([0.0, 1.0, 0.0])
    sky = lambda d: 0.01 + 2000.0 * (d @ sun_dir > np.cos(np.radians(4.0)))[..., None] * np.ones(3)  # noqa: E731
    probe, _ = probe_of(lambda d: np.broadcast_to(sky(d), d.shape[:-1] + (3,)), size=32)
    _, bright = probe.mirror_chain()
    assert bright is not None
    sun_dirs, sun_power = shading._point_lights(bright)
    assert np.all(sun_dirs @ sun_dir > np.cos(np.radians(15.0)))  # every split-off texel is inside the cone
    position, ng = floor_points([0.0, 5.0])  # below the sphere, and far from it (sun visible)
    shadows = raycast.ShadowRays(raycast.RayCaster(floor_and_sphere()), position, ng)
    ratio = shading.shadowed_irradiance_ratio(ng, probe, shadows, samples=1024, seed=5, pixel=np.arange(2))
    chain, _ = probe.mirror_chain()
    smooth = float(chain.sample(np.array([[1.0, 0.0, 0.0]]), 0)[0, 0])  # the sky left in the smooth part
    # Below the sphere only the sky outside its cone is seen; the unshadowed E is the exact cosine
    # convolution of the whole radiance level (sun, and whatever of it the split left, included).
    unshadowed = probe.exact_irradiance(ng[:1])[0, 0]
    expected_below = smooth * np.pi * (1.0 - sphere_view_factor(0.0)) / unshadowed
    assert ratio[0, 0] == pytest.approx(expected_below, rel=0.02)
    assert ratio[1, 0] == pytest.approx(1.0 - sphere_view_factor(5.0), abs=0.01)
    # Specular of a rough metal seen from above: the sun's highlight vanishes below the sphere.
    view = np.tile([0.0, 1.0, 0.0], (2, 1))
    r, f0 = np.full(2, 0.3), np.ones((2, 3))
    albedo = f0 * probe.dfg(np.ones(2), r)[:, :1] + probe.dfg(np.ones(2), r)[:, 1:2]
    lit = shading.fis_specular(ng, view, r, f0, albedo, probe, samples=64, pixel=np.arange(2))
    shadowed = shading.fis_specular(ng, view, r, f0, albedo, probe, samples=64, shadows=shadows, pixel=np.arange(2))
    assert shadowed[0, 0] < 1e-3 * lit[0, 0]
    assert shadowed[1, 0] == pytest.approx(lit[1, 0], rel=1e-6)



def test_shade_traces_each_point_source_ray_once(monkeypatch):
    # shade() with shadows: the point sources' visibility is traced once and serves both the specular
    # (point_sources_specular) and the diffuse ratio, so every (hit, source) ray with n·l > 0 and
    # l·n_g > 0 reaches Embree exactly once (it was traced twice, once per term). Point-source rays are
    # recognised by their direction, bit-equal to a split-off source's; the rest are fis and cosine samples.
    probe, _ = probe_of(sun_sky)
    _, bright = probe.mirror_chain()
    sun_dirs = shading._point_lights(bright)[0]
    position, ng = floor_points(np.linspace(-1.5, 1.5, 10))
    caster = raycast.RayCaster(floor_and_sphere())
    rays = []
    real = raycast.RayCaster.occluded
    monkeypatch.setattr(raycast.RayCaster, "occluded",
                        lambda self, o, d, m=None: rays.append(np.array(d)) or real(self, o, d, m))
    surface = shading.SurfaceSample(base_color=np.full((10, 3), 0.8), metallic=np.zeros(10), roughness=np.full(10, 0.4),
                                    emissive=np.zeros((10, 3)), occlusion=np.ones(10), normal=ng)
    view = np.tile([0.0, 0.6, 0.8], (10, 1))
    options = shading.ShadingOptions(specular="fis", fis_samples=64, shadows=True, shadow_diffuse_samples=64)
    shading.shade(surface, view, probe, options, shadows=raycast.ShadowRays(caster, position, ng),
                  pixel=np.arange(10), sample_pass=0)
    traced = np.concatenate(rays)
    to_source = (traced[:, None, :] == sun_dirs[None]).all(axis=2).any(axis=1)
    pairs = int(np.count_nonzero(ng @ sun_dirs.T > 0))  # here n = n_g
    assert len(sun_dirs) >= 2 and pairs == 10 * len(sun_dirs)  # the sun is above every floor point
    assert int(to_source.sum()) == pairs
    assert len(traced) - pairs <= 10 * (64 + 64)  # fis and cosine samples: at most one ray each


def test_unoccluded_floor_with_shadows_equals_without():
    # Shading normal = geometric normal and nothing above: every ray escapes, so the specular
    # ratio estimator and the irradiance ratio reproduce the unshadowed values (float32 rounding).
    rng = np.random.default_rng(4)
    xs = rng.uniform(-3, 3, 50)
    position, ng = floor_points(xs)
    shadows = raycast.ShadowRays(raycast.RayCaster(floor_and_sphere(with_sphere=False)), position, ng)
    probe, _ = probe_of(sun_sky)
    _, view = views(50, 0.4, seed=2)
    view = np.abs(view) * [1, 0, 1] + [0, 1, 0] * np.abs(view)  # any view above the floor
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    r = rng.uniform(0.05, 1.0, 50)
    f0 = rng.uniform(0.04, 1.0, (50, 3))
    albedo = f0 * probe.dfg(view[:, 1], r)[:, :1] + probe.dfg(view[:, 1], r)[:, 1:2]
    ids = np.arange(50)
    lit = shading.fis_specular(ng, view, r, f0, albedo, probe, samples=128, pixel=ids)
    shadowed = shading.fis_specular(ng, view, r, f0, albedo, probe, samples=128, shadows=shadows, pixel=ids)
    np.testing.assert_allclose(shadowed, lit, rtol=1e-6)
    ratio = shading.shadowed_irradiance_ratio(ng, probe, shadows, samples=64, pixel=ids)
    np.testing.assert_allclose(ratio, 1.0, rtol=1e-12)


def test_unoccluded_sphere_render_with_shadows_matches_without():
    # A convex sphere casts no shadow on itself; the only difference is samples between the
    # smooth shading normal's and the flat facet's horizons, which count as occluded (as a path
    # tracer's ray would hit the surface): mean relative difference < 0.2% at 1280 faces. Their
    # visible neighbours read sharpened taps (shadow-edge rule), which may see a little more than
    # the blurred tap (measured: at most 1.8%, in 18 of 1024 pixels): no pixel brighter by > 5%.
    sc = scenemod.uv_sphere_scene(subdivisions=3, material=scenemod.Material(
        base_color=np.array([0.9, 0.6, 0.3]), metallic=0.0, roughness=0.4))
    probe, _ = probe_of(sun_sky)
    c, rad = sc.bounding_sphere
    from probetool import camera as cammod

    cam = cammod.orbit_camera(c, rad, 32, 32)
    images = [shading.render_scene(sc, cam, probe, shading.RenderSettings(shading=shading.ShadingOptions(
        specular="fis", fis_samples=64, shadows=s))) for s in (False, True)]
    mask = images[0].radiance.sum(axis=2) > 0
    rel = np.abs(images[1].radiance - images[0].radiance)[mask].sum(axis=1) / images[0].radiance[mask].sum(axis=1)
    assert rel.mean() < 2e-3
    assert np.all(images[1].radiance <= images[0].radiance * (1 + 5e-2) + 1e-9)


def test_shadows_are_deterministic_across_thread_counts():
    xs = np.linspace(-1.5, 1.5, 300)
    position, ng = floor_points(xs)
    shadows = raycast.ShadowRays(raycast.RayCaster(floor_and_sphere()), position, ng)
    probe, _ = probe_of(sun_sky)
    view = np.tile([0.3, 0.9, 0.0], (len(xs), 1)) / np.hypot(0.3, 0.9)
    r, f0 = np.full(len(xs), 0.4), np.ones((len(xs), 3))
    albedo = f0 * probe.dfg(view[:, 1], r)[:, :1] + probe.dfg(view[:, 1], r)[:, 1:2]
    ids = np.arange(len(xs))
    spec = [shading.fis_specular(ng, view, r, f0, albedo, probe, samples=1024, shadows=shadows, workers=w, pixel=ids)
            for w in (1, 2, 3)]
    ratio = [shading.shadowed_irradiance_ratio(ng, probe, shadows, samples=2048, workers=w, pixel=ids)
             for w in (1, 2, 3)]
    for other in spec[1:]:
        np.testing.assert_array_equal(other, spec[0])
    for other in ratio[1:]:
        np.testing.assert_array_equal(other, ratio[0])
    assert np.ptp(ratio[0]) > 0.05 and np.ptp(spec[0][:, 0]) > 0  # several blocks, across the shadow


def test_without_shadows_nothing_changes_and_bad_combinations_are_refused():
    sc = floor_and_sphere()
    caster = raycast.RayCaster(sc)
    position, ng = floor_points([0.0, 0.5, 2.0])
    shadows = raycast.ShadowRays(caster, position, ng)
    probe, _ = probe_of(sun_sky)
    surface = shading.SurfaceSample(base_color=np.full((3, 3), 0.8), metallic=np.zeros(3), roughness=np.full(3, 0.5),
                                    emissive=np.zeros((3, 3)), occlusion=np.ones(3), normal=ng)
    view = np.tile([0.0, 1.0, 0.0], (3, 1))
    ids = np.arange(3)
    plain = shading.shade(surface, view, probe, shading.ShadingOptions(specular="fis"), pixel=ids)
    ignored = shading.shade(surface, view, probe, shading.ShadingOptions(specular="fis"), shadows=shadows, pixel=ids)
    np.testing.assert_array_equal(ignored.radiance, plain.radiance)  # rays given but shadows off: bit-identical
    assert shading.ShadingOptions().shadows is False
    with pytest.raises(shading.InputError, match="fis"):
        shading.shade(surface, view, probe, shading.ShadingOptions(specular="split-sum", shadows=True), shadows=shadows)
    with pytest.raises(shading.InputError, match="shadow rays"):
        shading.shade(surface, view, probe, shading.ShadingOptions(specular="fis", shadows=True), pixel=ids)
    with pytest.raises(shading.InputError, match="pixel id"):
        shading.shade(surface, view, probe, shading.ShadingOptions(specular="fis"))


def test_cli_refuses_shadows_without_fis(tmp_path):
    from click.testing import CliRunner

    from probetool.cli import cli

    result = CliRunner().invoke(cli, ["render", "--spheres", "-o", str(tmp_path / "x.png"), "--shadows"])
    assert result.exit_code == 2 and "--shadows needs --specular fis" in result.output
    result = CliRunner().invoke(cli, ["render", "--spheres", "-o", str(tmp_path / "x.png"), "--specular", "fis",
                                      "--shadows", "--ao"])
    assert result.exit_code == 2 and "drop --ao" in result.output
    assert "--shadows" in CliRunner().invoke(cli, ["render", "--help"]).output


def test_cli_render_with_shadows_end_to_end(tmp_path):
    import json

    from click.testing import CliRunner
    from test_bundle import write_bundle

    from probetool.cli import cli
    from probetool.image_io import read_image

    manifest, _, _ = write_bundle(tmp_path / "b")
    outputs = {}
    for flag in ([], ["--shadows", "--shadow-samples", "16"]):
        out = tmp_path / f"r{len(flag)}.exr"
        result = CliRunner().invoke(cli, ["--json", "render", "--spheres", "--probe", str(manifest), "--specular", "fis",
                                          "--fis-samples", "32", "--size", "48x24", "--hdr", str(out), *flag])
        assert result.exit_code == 0, result.output
        summary = json.loads(result.stdout)
        assert summary["shadows"] is bool(flag)
        outputs[bool(flag)] = read_image(out).pixels
    # The grid's spheres barely shadow each other: the shadowed render is darker on average, and
    # close. Per pixel it may be brighter where a visible sample next to an occluded one reads its
    # tap sharper (shadow-edge rule) and sees detail the wide 16/32-sample footprints average away.
    lit, shadowed = outputs[False], outputs[True]
    assert np.mean(shadowed) < np.mean(lit) and np.mean(np.abs(shadowed - lit)) < 0.05 * np.mean(lit)
    assert np.all(shadowed <= 1.25 * lit + 1e-6)


@functools.lru_cache(maxsize=1)
def _scale_case():
    position, ng = floor_points(np.linspace(-1.0, 1.0, 40))
    shadows = raycast.ShadowRays(raycast.RayCaster(floor_and_sphere()), position, ng)
    return ng, shadows, shading.shadowed_irradiance_ratio(ng, probe_of(sun_sky, size=16)[0], shadows, samples=64,
                                                          pixel=np.arange(40))


@settings(max_examples=8, deadline=None)
@given(scale=st.floats(min_value=1e-8, max_value=1e8))
def test_shadow_ratio_is_scale_free_and_bounded(scale):
    # The irradiance ratio is a ratio of two sums of the same radiances: the same at any radiance
    # scale (1e-8…1e8) up to float32 rounding of the chain, finite, in [0, 1].
    ng, shadows, reference = _scale_case()
    probe, _ = probe_of(lambda d: scale * sun_sky(d), size=16)
    ratio = shading.shadowed_irradiance_ratio(ng, probe, shadows, samples=64, pixel=np.arange(40))
    assert np.all(np.isfinite(ratio)) and ratio.min() >= 0.0 and ratio.max() <= 1.0
    np.testing.assert_allclose(ratio, reference, rtol=1e-5, atol=1e-6)


# A floor point next to a tall wall (the plane x = 0) under an environment that is bright only
# behind the wall, starting WALL_GAP_DEG past its edge: every visible direction (d_x > 0) sees the
# dark part, so no unfiltered lookup can reach the bright part, but a pre-filtered tap of a visible
# sample whose footprint straddles the wall's edge does — the leak that made the bunny's concave,
# self-shadowed pixels too bright against Mitsuba.

WALL_GAP_DEG, WALL_DARK, WALL_BRIGHT = 6.0, 0.05, 1.0


def behind_the_wall_env(d):
    bright = d[..., 0:1] < -np.sin(np.radians(WALL_GAP_DEG))
    return np.broadcast_to(WALL_DARK + (WALL_BRIGHT - WALL_DARK) * bright, d.shape[:-1] + (3,)) * np.ones(3)


@functools.lru_cache(maxsize=1)
def wall_case(copies=512, size=64):
    """Probe, its faces and the shadow rays of ``copies`` copies of the floor point (0.3, 0, 0) beside a
    200-high wall at x = 0 (each copy gets its own sample rotation, so their mean is the expectation)."""
    h = 200.0
    v = np.array([[-h, 0, -h], [h, 0, -h], [h, 0, h], [-h, 0, h], [0, 0, -h], [0, h, -h], [0, h, h], [0, 0, h]], float)
    n = np.array([[0, 1, 0]] * 4 + [[1, 0, 0]] * 4, dtype=float)
    sc = scenemod.Scene(vertices=v, faces=np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7]]), normals=n,
                        materials=[scenemod.Material()], face_material=np.zeros(4, dtype=np.int32))
    probe, faces = probe_of(behind_the_wall_env, size=size)
    assert probe.mirror_chain()[1] is None  # nothing split off: every bit of light goes through the taps
    position = np.tile([0.3, 0.0, 0.0], (copies, 1))
    ng = np.tile([0.0, 1.0, 0.0], (copies, 1))
    return probe, faces, raycast.ShadowRays(raycast.RayCaster(sc), position, ng)


def visible_texel_sum(faces, weight):
    """Σ over 2×-supersampled cube texels of L·weight(d)·Ω over the directions the wall leaves visible (d_x > 0)."""
    size = faces.shape[1]
    dirs = sphere.cube_texel_directions(2 * size).reshape(-1, 3)
    omega = np.tile(sphere.cube_texel_solid_angles(2 * size).reshape(-1), 6)
    radiance = np.repeat(np.repeat(faces, 2, axis=1), 2, axis=2).reshape(-1, 3)[:, 0].astype(np.float64)
    return float(np.sum(radiance * weight(dirs) * omega * (dirs[:, 0] > 0)))


@pytest.mark.parametrize("roughness, view_deg", [(0.35, 30.0), (0.5, 60.0)])
def test_filtered_specular_taps_do_not_leak_light_from_behind_an_occluder(roughness, view_deg, monkeypatch):
    # The view puts the mirror direction just in front of the wall, so half the lobe is occluded.
    # Truth: Σ L·f·(n·l)·Ω over visible texels. Mean of 512 rotations of 64 samples (its standard
    # error ≤ 0.3%) within 3% (measured +0.6% and +1.3%); without the shadow-edge rule the taps
    # leak +8.5% and +17% (asserted > 5%, so this test tells the two apart).
    probe, faces, shadows = wall_case()
    count = len(shadows)
    t = np.radians(view_deg)
    v1 = np.array([-0.15, np.cos(t), np.sin(t)]) / np.linalg.norm([-0.15, np.cos(t), np.sin(t)])
    n1 = np.array([0.0, 1.0, 0.0])
    alpha = float(brdf.alpha_from_roughness(roughness))

    def brdf_cos(dirs):
        nl = np.maximum(dirs @ n1, 0.0)
        h = dirs + v1
        h /= np.linalg.norm(h, axis=1, keepdims=True)
        return brdf.ggx_d(h @ n1, alpha) * brdf.smith_visibility_height_correlated(n1 @ v1, nl, alpha) * nl

    truth = visible_texel_sum(faces, brdf_cos)  # F = 1 (f0 = 1)
    n, view, r, f0 = np.tile(n1, (count, 1)), np.tile(v1, (count, 1)), np.full(count, roughness), np.ones((count, 3))
    ab = probe.dfg(view[:, 1], r)
    albedo = f0 * ab[:, :1] + ab[:, 1:2]

    def mean_relative_error():
        s = shading.fis_specular(n, view, r, f0, albedo, probe, samples=64, seed=5, shadows=shadows,
                                 pixel=np.arange(count))[:, 0]
        return s.mean() / truth - 1.0

    assert abs(mean_relative_error()) < 0.03
    monkeypatch.setattr(shading, "SHADOW_EDGE_SHARPENING", 0.0)
    assert mean_relative_error() > 0.05


@pytest.mark.parametrize("tilt_deg", [0.0, -30.0])
def test_filtered_irradiance_taps_do_not_leak_light_from_behind_an_occluder(tilt_deg, monkeypatch):
    # The shadowed fraction of E(n) beside the wall, normal up or tilted 30° toward it: truth
    # Σ_visible L (n·l)⁺ Ω / Σ L (n·l)⁺ Ω (0.054 and 0.018: almost all the light is behind the wall).
    # Mean of 512 rotations of 64 cosine samples (standard error ≤ 0.4%) within 4% (measured +1.7%,
    # +1.5%); without the shadow-edge rule +21% and +42% (asserted > 10%).
    probe, faces, shadows = wall_case()
    t = np.radians(tilt_deg)
    n1 = np.array([np.sin(t), np.cos(t), 0.0])
    n = np.tile(n1, (len(shadows), 1))
    shadows = raycast.ShadowRays(shadows.caster, shadows.position, n)
    cosine = lambda d: np.maximum(d @ n1, 0.0)  # noqa: E731
    size = faces.shape[1]
    dirs = sphere.cube_texel_directions(2 * size).reshape(-1, 3)
    omega = np.tile(sphere.cube_texel_solid_angles(2 * size).reshape(-1), 6)
    radiance = np.repeat(np.repeat(faces, 2, axis=1), 2, axis=2).reshape(-1, 3)[:, 0].astype(np.float64)
    truth = visible_texel_sum(faces, cosine) / float(np.sum(radiance * cosine(dirs) * omega))

    def mean_relative_error():
        ratio = shading.shadowed_irradiance_ratio(n, probe, shadows, samples=64, seed=5, pixel=np.arange(len(n)))
        return ratio[:, 0].mean() / truth - 1.0

    assert abs(mean_relative_error()) < 0.04
    monkeypatch.setattr(shading, "SHADOW_EDGE_SHARPENING", 0.0)
    assert mean_relative_error() > 0.10


def test_point_set_neighbours_are_the_nearest_on_the_torus_and_shift_invariant():
    # Brute force over all pairs (toroidal distance) for a Hammersley set; a Cranley–Patterson shift
    # keeps every neighbour distance (the table is valid for every pixel's rotation).
    u = brdf.hammersley(64)
    table = shading.point_set_neighbours(u, 6)
    d = np.abs(u[:, None] - u[None])
    dist = np.sqrt((np.minimum(d, 1 - d) ** 2).sum(-1))
    np.fill_diagonal(dist, np.inf)
    np.testing.assert_allclose(np.sort(dist[np.arange(64)[:, None], table], axis=1), np.sort(dist, axis=1)[:, :6])
    shifted = np.mod(u + [0.37, 0.81], 1.0)
    ds = np.abs(shifted[:, None] - shifted[None])
    ds = np.sqrt((np.minimum(ds, 1 - ds) ** 2).sum(-1))
    np.testing.assert_allclose(ds[np.arange(64)[:, None], table], dist[np.arange(64)[:, None], table], atol=1e-12)
    assert shading.point_set_neighbours(u[:1]).shape == (1, 0) and shading.point_set_neighbours(u[:3]).shape == (3, 2)
    # Edge samples: visible with a traced, occluded neighbour; untraced neighbours do not count.
    visible = np.array([[True, True, False, True]])
    traced = np.array([[True, True, True, False]])
    nbrs = np.array([[1], [2], [0], [2]])
    np.testing.assert_array_equal(shading.shadow_edge_samples(visible, traced, nbrs), [[False, True, False, True]])


# ----------------------------------------------------------------------------- sub-pixel passes as strata


def is_02_net(points, m=None):
    """Whether 2^m points (m = log2 of their count unless given) form a (0, m, 2)-net in base 2: every
    elementary interval [a/2^p, (a+1)/2^p) × [b/2^q, (b+1)/2^q) with p + q = m holds exactly one point.
    (Shared with tests/test_render.py.)"""
    m = int(np.log2(len(points))) if m is None else m
    for p in range(m + 1):
        cells = np.floor(points[:, 0] * 2 ** p).astype(np.int64) * 2 ** (m - p) + np.floor(points[:, 1] * 2 ** (m - p))
        if len(np.unique(cells)) != len(points):
            return False
    return True


def test_pass_sample_sets_are_nets_that_together_form_a_bigger_net():
    blocks = [shading.pass_sample_set(64, k) for k in range(4)]
    assert all(is_02_net(b, 6) for b in blocks)
    union = np.concatenate(blocks)
    np.testing.assert_array_equal(union, shading.pass_sample_set(256, 0))
    assert is_02_net(union, 8)
    assert not is_02_net(np.random.default_rng(0).random((256, 2)), 8)  # the checker can fail
    assert not shading.pass_sample_set(64, 0).flags.writeable


def test_pixel_shifts_depend_only_on_the_pixel_seed_and_stream():
    ids = np.array([5, 17, 123456789, 0])
    a = brdf.pixel_shifts(ids, 7)
    np.testing.assert_array_equal(brdf.pixel_shifts(ids[::-1], 7), a[::-1])  # no dependence on order or company
    np.testing.assert_array_equal(brdf.pixel_shifts(ids[1:2], 7), a[1:2])
    assert a.shape == (4, 2) and a.min() >= 0.0 and a.max() < 1.0
    assert not np.any(brdf.pixel_shifts(ids, 8) == a) and not np.any(brdf.pixel_shifts(ids, 7, 1) == a)
    many = brdf.pixel_shifts(np.arange(20000), 3)
    assert abs(many.mean() - 0.5) < 0.01 and abs(np.corrcoef(many.T)[0, 1]) < 0.03  # uniform-looking, uncorrelated


@pytest.mark.parametrize("roughness, n_dot_v", [(0.3, 0.7), (0.6, 0.4)])
def test_sub_pixel_passes_average_as_strata_of_one_sequence(roughness, n_dot_v):
    # 256 pixels that all see the same point (flat n, fixed v) under the spot lamps: 16 passes of 16
    # samples each. As strata of one sequence under the pixel's own rotation the passes' mean has an
    # rms error against the brute-force texel sum of 0.69% / 1.22%; as 16 independently rotated sets
    # (pass 0's block under a new seed per pass, as the previous renderer drew them) 3.74% / 4.62%.
    # Asserted: less than half, and under 1% / 1.6%.
    probe, faces = probe_of(spots, size=32)
    count, passes, k = 256, 16, 16
    n1, v1 = np.array([0.0, 1.0, 0.0]), np.array([np.sqrt(1.0 - n_dot_v ** 2), n_dot_v, 0.0])
    truth = exact_specular(faces, n1[None], v1[None], roughness, np.ones(3))[0, 0]
    n, v, r, f0 = np.tile(n1, (count, 1)), np.tile(v1, (count, 1)), np.full(count, roughness), np.ones((count, 3))
    ab = probe.dfg(v[:, 1], r)
    albedo = f0 * ab[:, :1] + ab[:, 1:2]
    ids = np.arange(count) * 7 + 3
    strata = np.mean([shading.fis_specular(n, v, r, f0, albedo, probe, k, pixel=ids, sample_pass=p)[:, 0]
                      for p in range(passes)], axis=0)
    independent = np.mean([shading.fis_specular(n, v, r, f0, albedo, probe, k, seed=7 + 7919 * p, pixel=ids)[:, 0]
                           for p in range(passes)], axis=0)
    rms = lambda x: float(np.sqrt(np.mean((x / truth - 1.0) ** 2)))  # noqa: E731
    assert rms(strata) < 0.5 * rms(independent)
    assert rms(strata) < (0.01 if roughness < 0.5 else 0.016)


def test_render_scene_shades_each_sub_pixel_pass_with_its_own_block_and_the_pixel_ids(monkeypatch):
    calls = []
    real = shading.fis_specular

    def spy(*args, **kwargs):
        calls.append((kwargs["sample_pass"], np.array(kwargs["pixel"])))
        return real(*args, **kwargs)

    monkeypatch.setattr(shading, "fis_specular", spy)
    sc = scenemod.uv_sphere_scene(subdivisions=2)
    from probetool import camera as cammod

    c, rad = sc.bounding_sphere
    cam = cammod.orbit_camera(c, rad, 12, 10)
    shading.render_scene(sc, cam, furnace_probe(), shading.RenderSettings(
        spp=4, shading=shading.ShadingOptions(specular="fis", fis_samples=16)))
    assert [p for p, _ in calls] == [0, 1, 2, 3]
    for _, ids in calls:  # pixel ids of the hits: within the image and distinct
        assert ids.min() >= 0 and ids.max() < 120 and len(np.unique(ids)) == len(ids) > 20
