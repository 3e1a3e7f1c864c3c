"""Conventions: every mapping inverts its partner; faces, solid angles and orientations are as documented."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from probetool import sphere

ANGLE_TOL = 1e-5  # radians, the round-trip tolerance


def random_directions(n=20000, seed=0):
    return sphere.normalize(np.random.default_rng(seed).normal(size=(n, 3)))


def angle_between(a, b):
    return np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0))


def test_cube_round_trip():
    d = random_directions()
    face, s, t = sphere.direction_to_cube(d)
    assert np.all((-1 <= s) & (s <= 1) & (-1 <= t) & (t <= 1))
    assert angle_between(sphere.cube_to_direction(face, s, t), d).max() < ANGLE_TOL


def test_cube_texel_round_trip():
    n = 16
    dirs = sphere.cube_texel_directions(n)
    face, s, t = sphere.direction_to_cube(dirs)
    cols = np.floor((s + 1) / 2 * n).astype(int)
    rows = np.floor((t + 1) / 2 * n).astype(int)
    f_idx, r_idx, c_idx = np.meshgrid(np.arange(6), np.arange(n), np.arange(n), indexing="ij")
    np.testing.assert_array_equal(face, f_idx)
    np.testing.assert_array_equal(rows, r_idx)
    np.testing.assert_array_equal(cols, c_idx)


def test_face_centres_are_the_axes_in_gl_order():
    centres = sphere.cube_to_direction(np.arange(6), np.zeros(6), np.zeros(6))
    np.testing.assert_allclose(centres, [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], atol=1e-15)


@pytest.mark.parametrize("face,s_dir,t_dir", [
    (0, [0, 0, -1], [0, -1, 0]),  # +X: +s toward −Z, +t toward −Y (OpenGL table)
    (1, [0, 0, 1], [0, -1, 0]),
    (2, [1, 0, 0], [0, 0, 1]),
    (3, [1, 0, 0], [0, 0, -1]),
    (4, [1, 0, 0], [0, -1, 0]),
    (5, [-1, 0, 0], [0, -1, 0]),
])
def test_face_orientation_matches_opengl(face, s_dir, t_dir):
    centre = sphere.cube_to_direction(face, 0.0, 0.0)
    ds = sphere.cube_to_direction(face, 0.1, 0.0) - centre
    dt = sphere.cube_to_direction(face, 0.0, 0.1) - centre
    assert np.dot(sphere.normalize(ds), s_dir) > 0.99
    assert np.dot(sphere.normalize(dt), t_dir) > 0.99


@pytest.mark.parametrize("n", [1, 2, 3, 16, 255, 512])
def test_cube_solid_angles_sum_to_four_pi(n):
    assert abs(6 * sphere.cube_texel_solid_angles(n).sum() - 4 * np.pi) < 1e-6


def test_cube_solid_angle_matches_numeric_integration():
    # A texel's solid angle is ∫∫ (1 + s² + t²)^(-3/2) ds dt over its square.
    n, k = 8, 400
    omega = sphere.cube_texel_solid_angles(n)
    edges = np.linspace(-1, 1, n + 1)
    i, j = 2, 5
    s = np.linspace(edges[j], edges[j + 1], k + 1)
    t = np.linspace(edges[i], edges[i + 1], k + 1)
    sc, tc = (s[1:] + s[:-1]) / 2, (t[1:] + t[:-1]) / 2
    S, T = np.meshgrid(sc, tc)
    numeric = np.sum((1 + S**2 + T**2) ** -1.5) * (s[1] - s[0]) * (t[1] - t[0])
    assert omega[i, j] == pytest.approx(numeric, rel=1e-6)


def test_latlong_round_trip_and_orientation():
    d = random_directions()
    u, v = sphere.direction_to_latlong(d)
    assert angle_between(sphere.latlong_to_direction(u, v), d).max() < ANGLE_TOL
    # Image centre looks forward (−Z), +X at u = 3/4, top row is +Y.
    np.testing.assert_allclose(sphere.latlong_to_direction(0.5, 0.5), [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(sphere.latlong_to_direction(0.75, 0.5), [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(sphere.latlong_to_direction(0.25, 0.5), [-1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(sphere.latlong_to_direction(0.3, 0.0), [0, 1, 0], atol=1e-12)
    assert abs(sphere.latlong_texel_solid_angles(64, 32).sum() * 64 - 4 * np.pi) < 1e-9


@pytest.mark.parametrize("forward,inverse", [
    (sphere.direction_to_angular, sphere.angular_to_direction),
    (sphere.direction_to_mirrorball, sphere.mirrorball_to_direction),
])
def test_disc_maps_round_trip(forward, inverse):
    d = random_directions()
    a, b = forward(d)
    assert np.all(np.hypot(a, b) <= 1 + 1e-12)
    back, valid = inverse(a, b)
    assert valid.all()
    assert angle_between(back, d).max() < ANGLE_TOL
    np.testing.assert_allclose(inverse(0.0, 0.0)[0], [0, 0, 1], atol=1e-12)  # centre shows +Z
    np.testing.assert_allclose(inverse(0.5, 0.0)[0][0] > 0, True)  # right is +X
    assert inverse(0.0, 0.5)[0][1] > 0  # up is +Y


def test_angular_matches_seed_formula():
    # getSphericalUVs: r = acos(dz)/(2π·sqrt(dx²+dy²)), u = ½ + dx·r, v = ½ + dy·r (v up).
    d = random_directions(500, seed=4)
    r = np.arccos(d[:, 2]) / (2 * np.pi * np.hypot(d[:, 0], d[:, 1]))
    a, b = sphere.direction_to_angular(d)
    np.testing.assert_allclose((a + 1) / 2, 0.5 + d[:, 0] * r, atol=1e-12)
    np.testing.assert_allclose((b + 1) / 2, 0.5 + d[:, 1] * r, atol=1e-12)


def test_mirrorball_is_a_reflection():
    rng = np.random.default_rng(2)
    a, b = rng.uniform(-0.7, 0.7, (2, 1000))
    n = np.stack([a, b, np.sqrt(1 - a**2 - b**2)], axis=-1)
    view = np.array([0.0, 0.0, -1.0])
    reflected = view - 2 * (n @ view)[:, None] * n
    np.testing.assert_allclose(sphere.mirrorball_to_direction(a, b)[0], reflected, atol=1e-12)


def test_disc_solid_angle_densities_integrate_to_four_pi():
    n = 2048
    c = sphere.texel_centres(n)
    aa, bb = np.meshgrid(c, c)
    rho = np.hypot(aa, bb)
    area = (2 / n) ** 2
    assert sphere.mirrorball_solid_angle_density(rho).sum() * area == pytest.approx(4 * np.pi, rel=2e-3)
    assert sphere.angular_solid_angle_density(rho).sum() * area == pytest.approx(4 * np.pi, rel=2e-3)


def test_rotation_yaw_convention():
    r = sphere.rotation_matrix(90, 0, 0)
    np.testing.assert_allclose(r @ [0, 0, -1], [-1, 0, 0], atol=1e-12)  # −Z → −X: counter-clockwise from above
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(sphere.rotation_matrix(10, 20, 30)) == pytest.approx(1.0)


@settings(max_examples=200, deadline=None)
@given(st.tuples(*[st.floats(-1e8, 1e8, allow_nan=False) for _ in range(3)]).filter(
    lambda v: np.linalg.norm(v) > 1e-6))
@example((0.0, 2.225073858507203e-309, -1.0))  # subnormal off-axis part next to −Z (ρ/r_xy overflows)
@example((1.1e-308, 1.1e-308, -1.5e7))  # ... and too few digits for the azimuth at the mirror ball's rim
def test_mappings_stable_for_any_direction(v):
    d = sphere.normalize(np.array(v, dtype=np.float64))
    for forward, inverse in ((sphere.direction_to_angular, sphere.angular_to_direction),
                             (sphere.direction_to_mirrorball, sphere.mirrorball_to_direction)):
        a, b = forward(d)
        back, _ = inverse(a, b)
        assert np.all(np.isfinite(back))
        assert angle_between(back, d) < 1e-4
    face, s, t = sphere.direction_to_cube(d)
    assert angle_between(sphere.cube_to_direction(face, s, t), d) < ANGLE_TOL
    u, w = sphere.direction_to_latlong(d)
    assert angle_between(sphere.latlong_to_direction(u, w), d) < ANGLE_TOL


def test_openexr_latlong_orientation_is_ours_rolled_by_half_a_turn():
    """ImfEnvmap.h: column x of a W-wide map has longitude π(1 − 2(x+½)/W); latitude 0 and
    longitude 0 is +Z, longitude π/2 is +X. After latlong_from_openexr, every texel must show the
    direction our own latlong_to_direction gives it."""
    width, height = 16, 8
    lon = np.pi * (1 - 2 * (np.arange(width) + 0.5) / width)
    lat = np.pi / 2 - np.pi * (np.arange(height) + 0.5) / height
    la, lo = np.meshgrid(lat, lon, indexing="ij")
    exr = np.stack([np.sin(lo) * np.cos(la), np.sin(la), np.cos(lo) * np.cos(la)], -1)
    ours = sphere.latlong_from_openexr(exr)
    np.testing.assert_allclose(ours, sphere.latlong_texel_directions(width, height), atol=1e-12)


def test_typed_openexr_latlong_is_flagged_on_read(tmp_path):
    OpenEXR = pytest.importorskip("OpenEXR")
    from probetool.image_io import read_image

    pixels = np.zeros((8, 16, 3), np.float32)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage,
              "envmap": OpenEXR.ENVMAP_LATLONG}
    with OpenEXR.File(header, {"RGB": pixels}) as f:
        f.write(str(tmp_path / "typed.exr"))
    image = read_image(tmp_path / "typed.exr")
    assert image.metadata["envmap"] == "latlong" and image.metadata["envmap_orientation"] == "openexr"


def test_float32_cube_lookup_is_the_same_table():
    """sphere.direction_to_cube_components (the FIS hot path, both FIS chains' face lookup) agrees with
    direction_to_cube on the same float32 directions: the same face, ties at cube edges and corners
    included, (s, t) to float32 rounding; float32 out, elementwise on any shape."""
    rng = np.random.default_rng(3)
    axes = np.concatenate([np.eye(3), -np.eye(3)])
    cube = np.array(list(itertools.product((-1.0, 0.0, 1.0), repeat=3)))
    cube = cube[np.abs(cube).sum(axis=1) > 0]  # the 6 axes, 12 edge and 8 corner directions
    d = np.concatenate([rng.normal(size=(20000, 3)), sphere.normalize(rng.normal(size=(20000, 3))),
                        cube, sphere.normalize(cube), 1e-3 * axes + 0.3])  # last: just off a corner
    f32 = d.astype(np.float32)
    face, s, t = sphere.direction_to_cube(f32.astype(np.float64))
    face32, s32, t32 = sphere.direction_to_cube_components(f32[:, 0], f32[:, 1], f32[:, 2])
    assert face32.dtype == s32.dtype == t32.dtype == np.float32
    assert np.array_equal(face32.astype(int), face)
    np.testing.assert_allclose(s32, s, atol=1e-6)
    np.testing.assert_allclose(t32, t, atol=1e-6)
    grid = f32[:40000].reshape(200, 200, 3)
    for out, flat in zip(sphere.direction_to_cube_components(grid[..., 0], grid[..., 1], grid[..., 2]),
                         (face32, s32, t32)):
        assert out.shape == (200, 200) and np.array_equal(out, flat[:40000].reshape(200, 200))
    from probetool import prefilter, shading

    assert prefilter.SourceChain.face_coordinates is sphere.direction_to_cube_components
    assert shading.FISChain.face_coordinates is sphere.direction_to_cube_components
