"""Environment-map conversions: analytic truths, energy, aliasing, blur, seams, rotation, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from probetool import maps, sphere
from probetool.cubemap import Cubemap, cube_from_function
from probetool.errors import InputError
from probetool.image import HDRImage

from conftest import shared_data

# ----------------------------------------------------------------------------- analytic environments


def linear(d):
    return np.stack([1.0 + 0.5 * d[..., 0], 1.0 - 0.3 * d[..., 1], 1.0 + 0.4 * d[..., 2]], -1)


def quadratic(d):
    return (1.5 + d[..., 0] * d[..., 1] + 0.5 * d[..., 2] ** 2)[..., None]


LOBE_AXIS = sphere.normalize(np.array([0.3, 0.5, -0.8]))
LOBE_WIDTH = 0.12  # radians


def lobe(d):
    cos = np.clip(np.einsum("...k,k->...", d, LOBE_AXIS), -1.0, 1.0)
    return (0.05 + np.exp((cos - 1.0) / LOBE_WIDTH ** 2))[..., None]


def latlong_of(function, width):
    return HDRImage(function(sphere.latlong_texel_directions(width, width // 2)).astype(np.float32),
                    metadata={"envmap": "latlong"})


def disc_of(function, mapping, size):
    """A disc map of ``function``: texels crossed by the rim hold the value at their nearest rim point."""
    a, b = sphere.disc_pixel_coordinates(size, size)
    rho = np.hypot(a, b)
    scale = 1.0 / np.maximum(rho, 1.0)
    d, _ = (sphere.angular_to_direction if mapping == "angular" else sphere.mirrorball_to_direction)(a * scale, b * scale)
    touches = rho - np.sqrt(2.0) / size < 1.0
    values = function(d) * touches[..., None]
    return HDRImage(values.astype(np.float32), metadata={"envmap": mapping})


def texel_truth(function, mapping, size, k=6):
    """Box average of ``function`` over each output texel (k×k solid-angle-weighted sub-samples)."""
    sub = (np.arange(k) + 0.5) / k
    if mapping == "cube":
        out = []
        for face in range(6):
            acc = 0.0
            wsum = 0.0
            for oy in sub:
                for ox in sub:
                    x = np.arange(size) + ox
                    y = np.arange(size) + oy
                    s, t = np.meshgrid(2 * x / size - 1, 2 * y / size - 1)
                    w = (1 + s * s + t * t) ** -1.5
                    acc = acc + function(sphere.cube_to_direction(face, s, t)) * w[..., None]
                    wsum = wsum + w[..., None]
            out.append(acc / wsum)
        return np.stack(out), np.ones((6, size, size), bool)
    h = size // 2 if mapping == "latlong" else size
    acc, wsum = 0.0, 0.0
    for oy in sub:
        for ox in sub:
            x = (np.arange(size) + ox)[None, :]
            y = (np.arange(h) + oy)[:, None]
            if mapping == "latlong":
                d = sphere.latlong_to_direction(x / size + 0 * y, y / h + 0 * x)
                w = np.sin(np.pi * y / h) + 0 * x
            else:
                a, b = 2 * x / size - 1 + 0 * y, 1 - 2 * y / size + 0 * x
                d, valid = (sphere.angular_to_direction if mapping == "angular" else sphere.mirrorball_to_direction)(a, b)
                rho = np.hypot(a, b)
                w = (sphere.angular_solid_angle_density(rho) if mapping == "angular"
                     else sphere.mirrorball_solid_angle_density(rho)) * valid
            acc = acc + function(d) * w[..., None]
            wsum = wsum + w[..., None]
    inside = np.ones((h, size), bool)
    if mapping in ("angular", "mirrorball"):
        a, b = sphere.disc_pixel_coordinates(size, size)
        inside = np.hypot(a, b) < 1 - 2.0 / size  # texels fully inside the disc
        if mapping == "mirrorball":
            inside &= np.hypot(a, b) < 0.9  # the rim is ill-conditioned in a mirror ball (θ → π)
    return acc / np.where(wsum > 0, wsum, 1), inside


CASES = [
    # source mapping, source size, target, target size, function, tolerance (max abs error / peak)
    ("latlong", 512, "cube", 64, linear, 2e-3),
    ("latlong", 512, "cube", 32, quadratic, 3e-3),
    ("latlong", 1024, "cube", 64, lobe, 2e-2),
    ("cube", 128, "latlong", 256, linear, 2e-3),
    ("cube", 128, "latlong", 256, lobe, 2e-2),
    ("cube", 128, "angular", 256, quadratic, 5e-3),
    ("cube", 128, "mirrorball", 256, linear, 3e-3),
    ("angular", 512, "cube", 64, linear, 3e-3),
    ("mirrorball", 512, "cube", 32, quadratic, 5e-3),
    ("mirrorball", 512, "latlong", 128, lobe, 3e-2),
]


def make_source(mapping, size, function):
    if mapping == "latlong":
        return latlong_of(function, size)
    if mapping == "cube":
        return cube_from_function(function, size)
    return disc_of(function, mapping, size)


@pytest.mark.parametrize("src,src_size,dst,dst_size,function,tol", CASES,
                         ids=[f"{c[0]}-{c[2]}-{c[4].__name__}" for c in CASES])
def test_conversion_reproduces_analytic_environment(src, src_size, dst, dst_size, function, tol):
    source = make_source(src, src_size, function)
    out = maps.convert(source, dst, dst_size, mapping=src)
    truth, inside = texel_truth(function, dst, dst_size)
    got = out.pixels
    peak = float(truth.max())
    err = np.abs(got - truth)[inside].max() / peak
    assert err < tol, f"{src}→{dst} {function.__name__}: max error {err:.2e} of peak (tolerance {tol:.0e})"


def test_mirrorball_rim_directions_are_still_resolved():
    """Even near −Z (the mirror-ball rim) a linear environment is reproduced to 2 %."""
    mb = disc_of(linear, "mirrorball", 512)
    cube = maps.to_cubemap(mb, 32)
    truth, _ = texel_truth(linear, "cube", 32)
    assert np.abs(cube.faces[5] - truth[5]).max() < 0.02


# ----------------------------------------------------------------------------- energy


def test_energy_of_analytic_environment_is_preserved_by_every_conversion():
    truth = 4 * np.pi * np.array([1.0, 1.0, 1.0])  # ∫(1 + a·d) dω = 4π
    envs = {"latlong": latlong_of(linear, 256), "cube": cube_from_function(linear, 48),
            "angular": disc_of(linear, "angular", 256), "mirrorball": disc_of(linear, "mirrorball", 256)}
    for src, env in envs.items():
        assert np.allclose(maps.integrate(env, src), truth, rtol=2e-4), src
        for dst, size in (("cube", 32), ("latlong", 128), ("angular", 128), ("mirrorball", 128)):
            if dst == src:
                continue
            out = maps.convert(env, dst, size, mapping=src)
            assert np.allclose(maps.integrate(out), truth, rtol=1e-3), f"{src}→{dst}"


@pytest.mark.parametrize("name", ["city.exr", "forest.exr"])
def test_energy_of_real_probes_within_a_tenth_of_a_percent(name):
    from probetool.image_io import read_image

    image = read_image(shared_data("equirect", "blender_studiolights", name))
    image = image.with_pixels(np.maximum(image.pixels, 0.0), envmap="latlong")  # DWAB leaves tiny negatives
    e0 = maps.integrate(image)
    cube = maps.to_cubemap(image, 64)
    assert np.abs(maps.integrate(cube) / e0 - 1).max() < 1e-3
    for target, size in (("latlong", 256), ("angular", 256), ("mirrorball", 256)):
        out = maps.convert(cube, target, size)
        assert np.abs(maps.integrate(out) / e0 - 1).max() < 1e-3, f"cube→{target}"
    ball = maps.to_mirrorball(image, 384)
    assert np.abs(maps.integrate(ball) / e0 - 1).max() < 1e-3
    back = maps.to_cubemap(ball, 64)
    assert np.abs(maps.integrate(back) / maps.integrate(ball) - 1).max() < 1e-3, "mirrorball→cube"


def test_energy_through_the_mirror_ball_of_an_interior_probe():
    """The probe whose −Z window sits in the mirror ball's last 10° (1.3e-3 before the rim kernels)."""
    from probetool.image_io import read_image

    image = read_image(shared_data("equirect", "blender_studiolights", "interior.exr"))
    image = image.with_pixels(np.maximum(image.rgb(), 0.0), envmap="latlong")
    ball = maps.to_mirrorball(image, 512)
    assert np.abs(maps.integrate(ball) / maps.integrate(image) - 1).max() < 1e-3
    e0 = maps.integrate(ball)
    for target, size in (("cube", 128), ("latlong", 512)):
        out = maps.convert(ball, target, size)
        assert np.abs(maps.integrate(out) / e0 - 1).max() < 1e-3, f"mirrorball→{target}"


# ----------------------------------------------------------------------------- the rim of a disc source


def test_disc_rectangle_area_is_exact():
    g = (np.arange(1500) + 0.5) / 1500
    for x0, x1, y0, y1 in ((0.3, 0.95, -0.2, 0.6), (-1.3, -0.7, -0.4, 0.1), (-0.1, 0.2, 0.9, 1.2),
                           (0.6, 0.8, 0.6, 0.8), (-2.0, 2.0, -2.0, 2.0), (1.0, 1.5, 0.0, 0.5)):
        x, y = x0 + (x1 - x0) * g[None, :], y0 + (y1 - y0) * g[:, None]
        brute = np.mean(x * x + y * y <= 1.0) * (x1 - x0) * (y1 - y0)
        assert abs(float(maps.disc_rectangle_area(x0, x1, y0, y1)) - brute) < 2e-5 * (x1 - x0 + y1 - y0)


@pytest.mark.parametrize("size", [7, 64, 513])
def test_mirrorball_texel_solid_angles_sum_to_the_sphere(size):
    omega = maps.texel_solid_angles("mirrorball", size)
    assert abs(float(omega.sum()) - 4.0 * np.pi) < 1e-11
    assert np.allclose(omega, omega[::-1], rtol=0, atol=1e-13) and np.allclose(omega, omega.T, rtol=0, atol=1e-13)


@pytest.mark.parametrize("target,size", [("cube", 64), ("latlong", 256), ("angular", 192)])
def test_every_rim_texel_keeps_its_solid_angle(target, size):
    """Rings of rim texels as separate channels: each keeps its own ∫L dω (5e-3 of the ring).

    Channel 0 holds the texels crossed by the rim whose centre lies outside the disc: the
    mean over a thin sliver on their far side. Bilinear taps renormalised by the
    interpolated coverage gave them about half their weight (−47 %) and the ring inside
    them (channel 1) 4 % too much; on a mirror ball those rings span the last 10° around
    −Z, which is how a real probe's mirror ball lost 1.3e-3 of its energy.
    """
    n = 256
    a, b = sphere.disc_pixel_coordinates(n, n)
    rho = np.hypot(a, b)
    pixels = np.stack([rho >= 1.0, (rho < 1.0) & (rho >= 1.0 - 4.0 / n), np.ones_like(rho, bool)], -1)
    source = HDRImage(pixels.astype(np.float32), metadata={"envmap": "mirrorball"})
    out = maps.convert(source, target, size, mapping="mirrorball")
    change = maps.integrate(out) / maps.integrate(source, "mirrorball") - 1
    assert np.all(np.abs(change) < 5e-3), change


@pytest.mark.parametrize("target,size", [("cube", 16), ("cube", 64), ("latlong", 128)])
def test_constant_mirror_ball_stays_constant_at_its_rim(target, size):
    """The rim kernels are a partition of unity: a constant ball converts to the same constant,
    also in the directions around −Z that only the rim band covers."""
    ball = disc_of(lambda d: np.full(d.shape[:-1] + (1,), 2.0), "mirrorball", 256)
    out = maps.convert(ball, target, size, mapping="mirrorball").pixels
    assert np.abs(out / 2.0 - 1.0).max() < 1e-4


@settings(max_examples=12, deadline=None)
@given(scale=st.floats(1e-8, 1e8), azimuth=st.floats(-180, 180), tilt=st.floats(0, 30),
       size=st.sampled_from([64, 97, 128]))
def test_mirror_ball_energy_at_any_scale_and_light_position(scale, azimuth, tilt, size):
    """A light within 30° of −Z (the rim band and the rings inside it), at radiance 1e-8…1e8.

    Balls of 64 px and more: on a 32–48 px ball the band spans the last 40° and a light
    centred behind it changes by up to 1.3e-3 (the kernels' quadrature floor there)."""
    centre = sphere.rotation_matrix(0.0, 0.0, azimuth) @ sphere.rotation_matrix(0.0, tilt, 0.0) @ np.array([0.0, 0.0, -1.0])

    def scene(d):
        return scale * (1.0 + 0.5 * d[..., 0:1] + 20.0 * np.exp((d @ centre - 1.0) / 0.05)[..., None])

    ball = disc_of(scene, "mirrorball", size)
    e0 = maps.integrate(ball)
    for target, n in (("cube", 16), ("latlong", 64)):
        out = maps.convert(ball, target, n)
        assert np.all(np.isfinite(out.pixels))
        assert np.abs(maps.integrate(out) / e0 - 1).max() < 1e-3, target  # 1.7e-4 worst of 60 draws


@pytest.mark.parametrize("target,size", [("cube", 16), ("latlong", 64), ("angular", 96)])
def test_sun_in_the_rim_band_of_a_mirror_ball_keeps_its_power(target, size):
    """A 1e6 texel among the rim band's kernels: its excess is split off and splatted with them."""
    n = 128
    pixels = np.ones((n, n, 3), np.float32)
    rows, cols = np.nonzero(maps._disc_rim_band(n) & (maps.texel_solid_angles("mirrorball", n) > 0))
    pixels[rows[len(rows) // 3], cols[len(rows) // 3]] = 1e6
    ball = HDRImage(pixels, metadata={"envmap": "mirrorball"})
    out = maps.convert(ball, target, size)
    assert np.all(np.isfinite(out.pixels))
    assert np.abs(maps.integrate(out) / maps.integrate(ball) - 1).max() < 1e-5


def test_mirror_ball_source_is_thread_and_cache_invariant():
    """The rim channels (sliced for OpenCV, cut once per level) give bit-identical results."""
    ball = HDRImage(maps.to_mirrorball(_sunny_latlong(256), 96).pixels, metadata={"envmap": "mirrorball"})
    maps.clear_plan_cache()
    for target, size in (("cube", 24), ("latlong", 64)):
        one = maps.convert(ball, target, size, threads=1).pixels
        assert np.array_equal(one, maps.convert(ball, target, size, threads=4).pixels)
        assert np.array_equal(one, maps.convert(ball, target, size, threads=1).pixels)


@pytest.mark.parametrize("target, size", [("cube", 24), ("latlong", 64)])
def test_plan_without_rim_channels_is_not_reused_with_them(target, size):
    """A mirror ball's plan depends on ``conserve`` (its rim band takes denser taps): a plan cached
    by a conserve=False conversion must not serve a conserve=True one."""
    ball = maps.as_environment(HDRImage(maps.to_mirrorball(_sunny_latlong(256), 96).pixels,
                                        metadata={"envmap": "mirrorball"}))
    maps.clear_plan_cache()
    alone = maps.resample(ball, target, size, conserve=True, threads=1)
    maps.clear_plan_cache()
    maps.resample(ball, target, size, conserve=False, threads=1)
    assert np.array_equal(maps.resample(ball, target, size, conserve=True, threads=1), alone)


def test_narrow_light_behind_the_mirror_ball_keeps_its_power():
    """A 4° lobe at −Z lives entirely in the rim band of the ball: its energy survives every conversion."""
    def behind(d):
        return (0.01 + np.exp((-d[..., 2] - 1.0) / np.radians(4.0) ** 2))[..., None]

    ball = disc_of(behind, "mirrorball", 256)
    e0 = maps.integrate(ball)
    for target, size in (("cube", 32), ("latlong", 256), ("angular", 128)):
        out = maps.convert(ball, target, size)
        assert np.abs(maps.integrate(out) / e0 - 1).max() < 1e-3, target


@pytest.mark.parametrize("target,size", [("cube", 16), ("cube", 64), ("latlong", 64), ("angular", 96),
                                         ("mirrorball", 96)])
def test_single_bright_texel_keeps_its_power(target, size):
    pixels = np.ones((64, 128, 3), np.float32)
    pixels[20, 37] = 1e6  # a sun: 1e6 × its texel's solid angle
    image = HDRImage(pixels, metadata={"envmap": "latlong"})
    e0 = maps.integrate(image)
    out = maps.convert(image, target, size)
    assert np.abs(maps.integrate(out) / e0 - 1).max() < 1e-4
    # the power stays where the sun is
    sun_dir = sphere.latlong_to_direction((37 + 0.5) / 128, (20 + 0.5) / 64)
    if target == "cube":
        faces = out.cubemap.faces[..., 0]
        peak = np.unravel_index(np.argmax(faces), faces.shape)
        d = sphere.cube_to_direction(peak[0], (2 * peak[2] + 1) / size - 1, (2 * peak[1] + 1) / size - 1)
        assert float(np.dot(d, sun_dir)) > np.cos(np.radians(8))


@settings(max_examples=25, deadline=None)
@given(scale=st.floats(1e-8, 1e8), size=st.sampled_from([8, 16, 24]), yaw=st.floats(-180, 180))
def test_constant_environment_stays_constant_at_any_scale(scale, size, yaw):
    image = HDRImage(np.full((32, 64, 3), scale, np.float32), metadata={"envmap": "latlong"})
    cube = maps.to_cubemap(image, size, rotation=(yaw, 0, 0))
    assert np.all(np.isfinite(cube.faces))
    assert np.allclose(cube.faces, scale, rtol=1e-5)


# ----------------------------------------------------------------------------- aliasing, blur, seams


def test_shrinking_does_not_alias():
    """A one-texel checkerboard (lat-long 1024×512) shrunk to a 16² cube averages to 0.5 everywhere."""
    y, x = np.mgrid[0:512, 0:1024]
    pixels = ((x + y) % 2).astype(np.float32)[..., None]
    cube = maps.to_cubemap(HDRImage(pixels, metadata={"envmap": "latlong"}), 16)
    assert np.abs(cube.faces - 0.5).max() < 0.02
    naive = maps.sample(HDRImage(pixels, metadata={"envmap": "latlong"}),
                        sphere.cube_texel_directions(16) * 1.0)  # point sampling aliases
    assert np.abs(naive - 0.5).max() > 0.1


def test_enlarging_blurs_at_most_one_source_texel():
    """A single bright texel of a 16² cube, enlarged ×8, spreads over ≤ 2 source texels wide."""
    faces = np.zeros((6, 16, 16, 1), np.float32)
    faces[4, 7, 7] = 1.0
    out = maps.to_cubemap(Cubemap.from_faces(faces), 128)
    lit = out.faces[4, ..., 0] > 1e-6
    rows, cols = np.nonzero(lit)
    assert np.all(out.faces[[0, 1, 2, 3, 5]] < 1e-6)
    assert rows.max() - rows.min() + 1 <= 2 * 8 + 1 and cols.max() - cols.min() + 1 <= 2 * 8 + 1
    assert rows.min() >= 6 * 8 - 1 and rows.max() <= 9 * 8  # centred on the source texel 7


def _edge_pairs(n):
    """(face, row, col) pairs of texels that touch across each cube edge, from the face table."""
    c = sphere.texel_centres(n)
    pairs = []
    for face in range(6):
        for side in range(4):
            k = np.arange(n)
            if side == 0:
                rows, cols = k, np.zeros(n, int)
            elif side == 1:
                rows, cols = k, np.full(n, n - 1)
            elif side == 2:
                rows, cols = np.zeros(n, int), k
            else:
                rows, cols = np.full(n, n - 1), k
            s, t = c[cols], c[rows]
            step = 2.0 / n
            s2 = s + (-step if side == 0 else step if side == 1 else 0)
            t2 = t + (-step if side == 2 else step if side == 3 else 0)
            d = sphere.cube_to_direction(face, s2, t2)
            f2, ss, tt = sphere.direction_to_cube(d)
            cols2 = np.clip(np.floor((ss + 1) / 2 * n), 0, n - 1).astype(int)
            rows2 = np.clip(np.floor((tt + 1) / 2 * n), 0, n - 1).astype(int)
            pairs.append((np.full(n, face), rows, cols, f2, rows2, cols2))
    return [np.concatenate(p) for p in zip(*pairs)]


def test_faces_are_seamless():
    """Across every cube edge, neighbouring texels differ no more than neighbours inside a face."""
    image = latlong_of(lambda d: np.exp(2 * d[..., :1]) + d[..., 1:2], 512)
    faces = maps.to_cubemap(image, 32).faces[..., 0]
    f, r, c, f2, r2, c2 = _edge_pairs(32)
    across = np.abs(faces[f, r, c] - faces[f2, r2, c2])
    inside = np.abs(np.diff(faces, axis=2)).max()
    assert f2.min() >= 0 and np.all(f2 != f)
    assert across.max() < 1.5 * inside


def test_latlong_output_wraps_in_longitude():
    cube = cube_from_function(lambda d: np.exp(2 * d[..., 2:3]), 32)  # brightest at +Z: the lat-long seam
    ll = maps.to_latlong(cube, 256).pixels[..., 0]
    seam = np.abs(ll[:, 0] - ll[:, -1])
    inside = np.abs(np.diff(ll, axis=1)).max()
    assert seam.max() < 1.5 * inside


# ----------------------------------------------------------------------------- rotation


def test_rotate_90_yaw_is_a_permutation_of_faces():
    rng = np.random.default_rng(3)
    faces = rng.random((6, 8, 8, 3)).astype(np.float32)
    cube = Cubemap.from_faces(faces)
    out = maps.to_cubemap(cube, 8, rotation=(90, 0, 0)).faces
    # Every output texel is exactly one input texel: the one its rotated direction falls in.
    r = sphere.rotation_matrix(90, 0, 0)
    d = sphere.cube_texel_directions(8) @ r  # Rᵀd as row vectors
    f, s, t = sphere.direction_to_cube(d)
    j = np.floor((s + 1) / 2 * 8).astype(int)
    i = np.floor((t + 1) / 2 * 8).astype(int)
    assert np.abs(out - faces[f, i, j]).max() < 1e-6
    # +Y stays +Y (turned a quarter), the four side faces cycle: +X shows what +Z showed.
    assert np.all(f[2] == 2) and np.all(f[0] == 4) and np.all(f[4] == 1) and np.all(f[1] == 5) and np.all(f[5] == 0)
    assert np.allclose(out[2], np.rot90(faces[2], k=1), atol=1e-6) or np.allclose(out[2], np.rot90(faces[2], k=-1), atol=1e-6)


def test_rotation_moves_light_from_d_to_R_d():
    r = sphere.rotation_matrix(30, -20, 10)
    image = latlong_of(lobe, 512)
    rotated = maps.to_cubemap(image, 32, rotation=(30, -20, 10))
    faces = rotated.faces[..., 0]
    peak = np.unravel_index(np.argmax(faces), faces.shape)
    d = sphere.cube_to_direction(peak[0], (2 * peak[2] + 1) / 32 - 1, (2 * peak[1] + 1) / 32 - 1)
    assert float(np.dot(d, r @ LOBE_AXIS)) > np.cos(np.radians(4))


def test_rotation_text_parsing():
    assert np.allclose(maps.rotation_from_text("90"), sphere.rotation_matrix(90, 0, 0))
    assert np.allclose(maps.rotation_from_text("10,20,30"), sphere.rotation_matrix(10, 20, 30))
    for bad in ("x", "1,2,3,4", "nan"):
        with pytest.raises(InputError):
            maps.rotation_from_text(bad)


# ----------------------------------------------------------------------------- alpha, detection, bad input


def test_alpha_is_kept_as_validity_mask():
    pixels = disc_of(linear, "mirrorball", 128).pixels
    alpha = np.ones(pixels.shape[:2] + (1,), np.float32)
    alpha[:, :40] = 0.0  # left part of the ball invalid (e.g. the photographer)
    rgba = HDRImage(np.concatenate([pixels * alpha, alpha], -1), metadata={"envmap": "mirrorball"})
    cube = maps.to_cubemap(rgba, 16)
    assert cube.nchannels == 4
    a = cube.faces[..., 3]
    assert a.min() < 0.05 and a.max() > 0.95
    valid = a > 0.99
    truth, _ = texel_truth(linear, "cube", 16)
    assert np.abs(cube.faces[..., :3][valid] - truth[valid]).max() < 0.02  # invalid samples never leak in


def test_detection_by_tag_and_shape():
    assert maps.detect_mapping(HDRImage(np.zeros((8, 16, 3), np.float32)))[0] == "latlong"
    assert maps.detect_mapping(HDRImage(np.zeros((48, 8, 3), np.float32))) == ("cube", "envmap")
    assert maps.detect_mapping(HDRImage(np.zeros((8, 48, 3), np.float32))) == ("cube", "hstrip")
    assert maps.detect_mapping(HDRImage(np.zeros((24, 32, 3), np.float32))) == ("cube", "hcross")
    assert maps.detect_mapping(HDRImage(np.zeros((32, 24, 3), np.float32))) == ("cube", "vcross")
    ball = HDRImage(np.zeros((16, 16, 3), np.float32), metadata={"envmap": "mirrorball"})
    assert maps.detect_mapping(ball)[0] == "mirrorball"
    with pytest.raises(InputError, match="--from"):
        maps.detect_mapping(HDRImage(np.zeros((16, 16, 3), np.float32)))
    with pytest.raises(InputError, match="2:1"):
        maps.detect_mapping(HDRImage(np.zeros((16, 20, 3), np.float32)), "latlong")
    with pytest.raises(InputError, match="square"):
        maps.detect_mapping(HDRImage(np.zeros((16, 32, 3), np.float32)), "angular")
    with pytest.raises(InputError, match="cube layout"):
        maps.detect_mapping(HDRImage(np.zeros((16, 20, 3), np.float32)), "cube")


def test_nonfinite_pixels_are_refused_or_fixed():
    pixels = np.ones((16, 32, 3), np.float32)
    pixels[3, 4, 1] = np.nan
    pixels[5, 6, 0] = np.inf
    image = HDRImage(pixels, metadata={"envmap": "latlong"})
    with pytest.raises(InputError, match="2 non-finite"):
        maps.to_cubemap(image, 8)
    cube = maps.to_cubemap(image, 8, fix_nonfinite=True)
    assert np.all(np.isfinite(cube.faces))


def test_degenerate_sizes():
    image = latlong_of(linear, 8)
    assert maps.to_cubemap(image, 1).faces.shape == (6, 1, 1, 3)
    assert maps.to_latlong(image, 2).pixels.shape == (1, 2, 3)
    with pytest.raises(InputError):
        maps.to_latlong(image, 10, 4)


def test_sample_latlong_handles_more_than_32767_directions():
    """OpenCV remap limits map sides to 32767; lookups are laid out in rows (a regression test)."""
    from probetool.sampling import sample_latlong

    pixels = linear(sphere.latlong_texel_directions(256, 128)).astype(np.float32)
    d = sphere.normalize(np.random.default_rng(5).normal(size=(40000, 3)))
    assert np.abs(sample_latlong(pixels, d) - linear(d)).max() < 0.02


# ----------------------------------------------------------------------------- speed machinery: same numbers


def _sunny_latlong(width, seed=0):
    d = sphere.latlong_texel_directions(width, width // 2)
    rng = np.random.default_rng(seed)
    sky = (1.0 + 0.5 * d[..., 1:2] + 0.2 * rng.random(d.shape[:2] + (3,))).astype(np.float32)
    sky[width // 8, width // 3] = 5e4  # a one-texel sun: exercises the hot-texel split
    return HDRImage(sky, metadata={"envmap": "latlong"})


@pytest.mark.parametrize("target, size", [("cube", 48), ("latlong", 96), ("angular", 64), ("mirrorball", 64)])
def test_thread_count_and_plan_cache_do_not_change_a_single_bit(target, size):
    """Row bands on several threads and a cached tap plan give exactly the single-threaded, cold result."""
    image = _sunny_latlong(128)
    rotation = (20.0, -10.0, 5.0)
    maps.clear_plan_cache()
    cold = maps.convert(image, target, size, rotation=rotation, threads=1).pixels
    warm = maps.convert(image, target, size, rotation=rotation, threads=1).pixels
    threaded = maps.convert(image, target, size, rotation=rotation, threads=3).pixels
    assert np.array_equal(cold, warm)
    assert np.array_equal(cold, threaded)
    # A cached plan is geometry only: another image of the same size gets its own pixels.
    other = _sunny_latlong(128, seed=1)
    maps.clear_plan_cache()
    fresh = maps.convert(other, target, size, rotation=rotation, threads=1).pixels
    _ = maps.convert(image, target, size, rotation=rotation, threads=1)
    assert np.array_equal(maps.convert(other, target, size, rotation=rotation, threads=1).pixels, fresh)


def test_cube_source_with_alpha_is_thread_and_cache_invariant():
    cube = cube_from_function(lambda d: np.concatenate([lobe(d), (d[..., :1] > -0.3).astype(float)], -1), 24)
    maps.clear_plan_cache()
    one = maps.to_latlong(cube, 80, threads=1).pixels
    assert np.array_equal(one, maps.to_latlong(cube, 80, threads=2).pixels)
    assert np.array_equal(one, maps.to_latlong(cube, 80, threads=1).pixels)


@pytest.mark.parametrize("planes, height, width, workers", [(6, 512, 512, 2), (1, 7, 14, 4), (6, 1, 1, 8),
                                                            (1, 4096, 8192, 1), (1, 3, 6, 1)])
def test_row_bands_cover_every_row_once(planes, height, width, workers):
    from probetool.maps import BAND_TEXELS, _row_bands

    bands = _row_bands(planes, height, workers, width)
    assert len(bands) == planes
    for plane_bands in bands:
        rows = np.concatenate([np.arange(a, b) for a, b in plane_bands])
        assert np.array_equal(rows, np.arange(height))
        assert all((b - a) * width <= max(BAND_TEXELS, width) for a, b in plane_bands)


@pytest.mark.parametrize("channels", [1, 3, 4, 5, 9])
@pytest.mark.parametrize("count", [0, 1, 4095, 4096, 4097, 9000])
def test_remap_points_is_bilinear_for_any_count_and_channels(channels, count):
    """The copy-free row layout of ``remap_points`` against a numpy bilinear reference."""
    import cv2

    from probetool.sampling import remap_points

    rng = np.random.default_rng(channels * 10007 + count)
    image = rng.random((9, 13, channels)).astype(np.float32)
    x = rng.uniform(0.0, 12.0, count)
    y = rng.uniform(0.0, 8.0, count)
    got = remap_points(image, x, y, cv2.BORDER_REPLICATE)
    x0, y0 = np.minimum(np.floor(x).astype(int), 11), np.minimum(np.floor(y).astype(int), 7)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    want = ((image[y0, x0] * (1 - fx) + image[y0, x0 + 1] * fx) * (1 - fy)
            + (image[y0 + 1, x0] * (1 - fx) + image[y0 + 1, x0 + 1] * fx) * fy)
    assert got.shape == (count, channels)
    assert np.abs(got - want).max(initial=0.0) < 2e-2  # OpenCV interpolates at 1/32 texel


@pytest.mark.parametrize("channels", [1, 3, 5, 9])
@pytest.mark.parametrize("shape,size", [((257, 257), (48, 48)), ((100, 64), (20, 37)), ((256, 128), (64, 32))])
def test_resize_area_takes_any_number_of_channels(channels, shape, size):
    """OpenCV's INTER_AREA refuses more than four channels unless the factor is an integer:
    ``resize_area`` gives, channel for channel, what a one-channel resize gives."""
    import cv2

    from probetool.sampling import resize_area

    image = np.random.default_rng(channels).random(shape + (channels,)).astype(np.float32)
    got = resize_area(image, *size)
    want = np.stack([cv2.resize(np.ascontiguousarray(image[..., c]), size, interpolation=cv2.INTER_AREA)
                     for c in range(channels)], axis=-1)
    assert got.shape == (size[1], size[0], channels)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("channels", [3, 7])
def test_mirror_ball_to_a_much_smaller_map_by_a_fractional_factor(channels):
    """A 257² ball (three colour channels and its rim-band channels: more than four) to a 48²
    angular map area-resizes its levels by 257/48: this crashed inside OpenCV. A constant stays constant."""
    ball = disc_of(lambda d: np.full(d.shape[:-1] + (channels,), 2.0), "mirrorball", 257)
    out = maps.convert(ball, "angular", 48, mapping="mirrorball").pixels
    a, b = sphere.disc_pixel_coordinates(48, 48)
    inside = np.hypot(a, b) < 1.0 - 2.0 / 48
    assert out.shape == (48, 48, channels)
    assert np.abs(out[inside] / 2.0 - 1.0).max() < 1e-4


def test_cube_source_projection_matches_the_face_table():
    """The gather's gnomonic projection (index/sign form of the face table) against sphere.direction_to_cube."""
    from probetool.maps import _CubeSource

    n = 16
    source = _CubeSource(np.zeros((6, n, n, 3), np.float32), alpha=False)
    d = sphere.normalize(np.random.default_rng(3).normal(size=(5000, 3)))
    face, s, t = sphere.direction_to_cube(d)
    x, y = source.project(d, face.astype(np.int8))
    assert np.allclose(x, (s + 1) * 0.5 * n - 0.5, atol=1e-12)
    assert np.allclose(y, (t + 1) * 0.5 * n - 0.5, atol=1e-12)
    behind = source.project(d, ((face.astype(np.int8) ^ 1)))  # the opposite face: behind its plane
    assert np.all(np.isnan(behind[0]))


@pytest.mark.bench
def test_latlong_2048_to_cube_512_takes_well_under_a_second():
    """The issue's speed target, cold (tap plan built), single-threaded, in CPU time."""
    import time

    image = _sunny_latlong(2048)
    maps.to_cubemap(_sunny_latlong(64), 8)
    maps.clear_plan_cache()
    start = time.process_time()
    maps.to_cubemap(image, 512, threads=1)
    assert time.process_time() - start < 0.8  # 0.63 s measured on a busy 2-CPU machine


def test_cube_source_lookup_per_face_when_the_face_stack_is_too_tall(monkeypatch):
    """Faces above 5459² cannot be stacked for one OpenCV remap; the per-face fallback gives the same texels."""
    from probetool import maps as maps_module

    cube = cube_from_function(lobe, 20)
    maps.clear_plan_cache()
    stacked = maps.to_latlong(cube, 64, threads=1).pixels
    monkeypatch.setattr(maps_module, "_REMAP_MAX_SIDE", 10)
    assert np.array_equal(maps.to_latlong(cube, 64, threads=1).pixels, stacked)


@pytest.mark.parametrize("width", [30, 50])
def test_odd_sizes_are_thread_invariant(width):
    """Non-power-of-two sources and outputs (odd rip-level sizes, uneven bands)."""
    image = latlong_of(lobe, width)
    maps.clear_plan_cache()
    for target, size in (("cube", 7), ("latlong", 22), ("angular", 13)):
        one = maps.convert(image, target, size, threads=1).pixels
        assert np.array_equal(one, maps.convert(image, target, size, threads=4).pixels)
