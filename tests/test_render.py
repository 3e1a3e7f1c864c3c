"""Render: G-buffer, shading against closed forms (white furnace), orientation, occlusion, bad input."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from probetool import brdf, camera, raycast, scene, shading
from probetool import sh as shmod
from probetool.bundle import DFGTable
from probetool.cubemap import Cubemap, build_mip_chain, cube_from_function
from probetool.errors import InputError
from test_render_fis import is_02_net

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def make_probe(function, size: int = 32, lut_size: int = 32) -> shading.ProbeSampler:
    """Probe assets built in-test: a box-filtered chain (exact for a constant), SH order 2, a DFG table."""
    faces = cube_from_function(function, size).faces
    levels = build_mip_chain(faces)
    cube = Cubemap(levels=levels, roughness=list(np.linspace(0.0, 1.0, len(levels))))
    sh = shmod.project_cubemap(Cubemap.from_faces(faces), order=2)
    g = np.linspace(0.0, 1.0, lut_size)
    rr, vv = np.meshgrid(g, g, indexing="ij")
    return shading.ProbeSampler(cube, sh, DFGTable(brdf.dfg(vv, rr, samples=512), texel_centres=False))


def constant(value=1.0):
    return lambda d: np.full(d.shape[:-1] + (3,), value)


def sphere_scene(metallic, roughness, base=(1.0, 1.0, 1.0), subdivisions=4):
    return scene.uv_sphere_scene(material=scene.Material(base_color=np.asarray(base, dtype=float),
                                                         metallic=metallic, roughness=roughness),
                                 subdivisions=subdivisions)


def render(sc, probe, size=48, mode="split-sum", background="transparent", multiscatter=False, spp=1, **cam):
    centre, radius = sc.bounding_sphere
    cam = camera.orbit_camera(centre, radius, size, size, elevation=cam.pop("elevation", 0.0), **cam)
    settings = shading.RenderSettings(spp=spp, background=background,
                                      shading=shading.ShadingOptions(specular=mode, multiscatter=multiscatter))
    return shading.render_scene(sc, cam, probe, settings)


FURNACE = make_probe(constant(1.0))


# ----------------------------------------------------------------------------- white furnace


@pytest.mark.parametrize("mode", ["split-sum", "fis"])
@pytest.mark.parametrize("roughness", [0.0, 0.3, 0.8])
def test_white_dielectric_in_white_furnace_is_one(mode, roughness):
    # c_diff·(1 − (F0·A + B))·E/π + 1·(F0·A + B) with E = π exactly (SH of a constant) → 1.
    res = render(sphere_scene(0.0, roughness), FURNACE, mode=mode)
    inside = res.alpha == 1.0
    assert inside.sum() > 500
    np.testing.assert_allclose(res.radiance[inside], 1.0, atol=2e-6)


@pytest.mark.parametrize("mode", ["split-sum", "fis"])
@pytest.mark.parametrize("roughness", [0.2, 0.6, 1.0])
def test_white_metal_in_white_furnace_is_directional_albedo(mode, roughness):
    # F0 = 1: S = A(n·v) + B(n·v) = E_ss(n·v, r); checked per pixel against the brute-force
    # integral at that pixel's n·v (4096 samples). Tolerance: bilinear interpolation of a 32² LUT.
    sc = sphere_scene(1.0, roughness)
    c, r = sc.bounding_sphere
    cam = camera.orbit_camera(c, r, 40, 40, elevation=0.0)
    caster = raycast.RayCaster(sc)
    gb = raycast.trace_gbuffer(caster, cam.position, camera.primary_rays(cam)[1].reshape(-1, 3))
    surf = shading.evaluate_materials(sc, gb)
    out = shading.shade(surf, gb.view, FURNACE, shading.ShadingOptions(specular=mode), pixel=gb.index)
    nv = np.clip(np.einsum("nc,nc->n", surf.normal, gb.view), 1e-4, 1.0)
    keep = nv > 0.05
    truth = brdf.dfg(nv[keep], np.full(keep.sum(), roughness), samples=4096).sum(axis=-1)
    np.testing.assert_allclose(out.radiance[keep, 0], truth, atol=6e-3)
    # With multiple-scattering compensation the white conductor conserves energy: 1.
    comp = shading.shade(surf, gb.view, FURNACE, shading.ShadingOptions(specular=mode, multiscatter=True),
                         pixel=gb.index)
    np.testing.assert_allclose(comp.radiance[keep], 1.0, atol=1e-9)


def test_grey_diffuse_in_furnace_is_albedo_times_kd():
    res = render(sphere_scene(0.0, 1.0, base=(0.5, 0.25, 0.125)), FURNACE)
    inside = res.alpha == 1.0
    # Every channel: albedo·(1 − S) + S with S = 0.04·A + B ∈ [0.04, 1): strictly between albedo and 1.
    px = res.radiance[inside]
    assert np.all(px[:, 0] > 0.5) and np.all(px[:, 2] > 0.125) and np.all(px < 1.0)


# ----------------------------------------------------------------------------- orientation


def lobe(axis, sharpness=20.0, peak=50.0):
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    return lambda d: np.repeat((peak * np.exp(sharpness * (d @ axis - 1.0)))[..., None], 3, axis=-1)


@pytest.mark.parametrize("axis,side", [((1, 0, 0), "right"), ((-1, 0, 0), "left"), ((0, 1, 0), "top"),
                                       ((0, -1, 0), "bottom")])
def test_bright_direction_lights_the_matching_side_of_a_sphere(axis, side):
    # Camera on +Z looking along −Z: image right is +X, image top is +Y (docs/conventions.md).
    res = render(sphere_scene(0.0, 1.0, base=(0.8, 0.8, 0.8)), make_probe(lobe(axis), size=16), size=41)
    lum = res.radiance[..., 1] * (res.alpha == 1)
    halves = {"right": lum[:, 21:], "left": lum[:, :20], "top": lum[:20], "bottom": lum[21:]}
    opposite = {"right": "left", "left": "right", "top": "bottom", "bottom": "top"}[side]
    assert halves[side].sum() > 5.0 * halves[opposite].sum()


def test_mirror_sphere_reflects_what_is_behind_the_camera_at_its_centre():
    # The centre of a mirror ball seen from +Z reflects +Z; its right rim reflects toward −Z.
    probe = make_probe(lobe((0, 0, 1), sharpness=50.0), size=32)
    res = render(sphere_scene(1.0, 0.0), probe, size=41, distance=20.0, fov=8.0)
    lum = res.radiance[..., 1]
    assert lum[20, 20] > 10.0 * max(lum[20, 4:8].max(), 1e-6)


def test_background_env_matches_view_direction():
    # Pixels that miss the mesh show the environment in their ray direction.
    probe = make_probe(lobe((0, 0, -1), sharpness=5.0), size=16)
    sc = sphere_scene(0.0, 0.5)
    sc.vertices = sc.vertices * 0.01 + np.array([0.0, 50.0, 0.0])  # tiny and far above: out of view
    cam = camera.Camera(position=np.zeros(3), target=np.array([0.0, 0.0, -1.0]), up=np.array([0.0, 1.0, 0.0]),
                        fov=60.0, width=9, height=9)
    res = shading.render_scene(sc, cam, probe, shading.RenderSettings(background="env"))
    centre = res.radiance[4, 4, 1]
    assert centre == pytest.approx(probe.specular.sample(np.array([[0.0, 0.0, -1.0]]))[0, 1], rel=1e-3)
    assert centre > res.radiance[0, 0, 1]


# ----------------------------------------------------------------------------- G-buffer and geometry


def test_back_facing_triangles_shade_like_front_facing():
    sc = sphere_scene(0.0, 0.5, base=(0.8, 0.8, 0.8))
    probe = make_probe(lobe((0, 1, 1), sharpness=3.0, peak=5.0), size=16)
    front = render(sc, probe, size=32)
    flipped = sphere_scene(0.0, 0.5, base=(0.8, 0.8, 0.8))
    flipped.faces = flipped.faces[:, ::-1].copy()  # inverted winding: every face is seen from its back
    flipped.normals = -flipped.normals            # and the file's normals point inward
    back = render(flipped, probe, size=32)
    np.testing.assert_allclose(back.radiance, front.radiance, atol=1e-9)
    assert back.radiance[front.alpha == 1].min() > 0.0


def test_shading_normals_never_face_away():
    sc = sphere_scene(0.0, 0.5, subdivisions=1)  # coarse: interpolated normals face away at silhouettes
    c, r = sc.bounding_sphere
    cam = camera.orbit_camera(c, r, 64, 64)
    gb = raycast.trace_gbuffer(raycast.RayCaster(sc), cam.position, camera.primary_rays(cam)[1].reshape(-1, 3))
    assert np.all(np.einsum("nc,nc->n", gb.normal, gb.view) >= raycast.MIN_NDOTV - 1e-12)
    assert np.all(np.einsum("nc,nc->n", gb.geometric_normal, gb.view) >= 0.0)


def test_gbuffer_positions_lie_on_the_sphere_and_uv_barycentrics_are_exact():
    sc = sphere_scene(0.0, 0.5, subdivisions=5)
    sc.vertices = sc.vertices + 1e4  # far from the origin: Embree float32 must not cost precision
    c, r = sc.bounding_sphere
    cam = camera.orbit_camera(c, r, 32, 32)
    gb = raycast.trace_gbuffer(raycast.RayCaster(sc), cam.position, camera.primary_rays(cam)[1].reshape(-1, 3))
    dist = np.linalg.norm(gb.position - 1e4, axis=1)
    assert np.all(np.abs(dist - 1.0) < 2e-3)  # a subdivision-5 icosphere is within 1.2e-3 of the sphere
    px, py, depth = cam.project(gb.position)
    jj, ii = np.divmod(gb.index, 32)[1], np.divmod(gb.index, 32)[0]
    np.testing.assert_allclose(px, jj + 0.5, atol=1e-4)
    np.testing.assert_allclose(py, ii + 0.5, atol=1e-4)


def test_ambient_occlusion_of_convex_and_concave_geometry():
    sc = sphere_scene(0.0, 0.5)
    c, r = sc.bounding_sphere
    cam = camera.orbit_camera(c, r, 24, 24)
    caster = raycast.RayCaster(sc)
    gb = raycast.trace_gbuffer(caster, cam.position, camera.primary_rays(cam)[1].reshape(-1, 3))
    np.testing.assert_array_equal(raycast.ambient_occlusion(caster, gb, samples=16), 1.0)
    # Inside an open box seen through its missing top: the floor centre sees 1 − (walls) < 1,
    # and the analytic value for the centre of a unit-square floor of a cube: the top opening
    # subtends a cosine-weighted fraction F = form factor of a square of side 1 at height 1.
    import trimesh

    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    keep = box.face_normals[:, 1] < 0.5  # drop the top (+Y) faces
    open_box = scene.Scene(vertices=np.asarray(box.vertices, float), faces=np.asarray(box.faces)[keep],
                           normals=np.asarray(box.vertex_normals, float), materials=[scene.Material()],
                           face_material=np.zeros(int(keep.sum()), dtype=np.int32))
    open_box = scene.clean_scene(open_box)
    caster = raycast.RayCaster(open_box)
    gb = raycast.trace_gbuffer(caster, np.array([0.0, 5.0, 0.0]), np.array([[0.0, -1.0, 0.0]]))
    assert gb.hits == 1 and gb.geometric_normal[0, 1] > 0.99
    gb.normal = gb.geometric_normal.copy()
    ao = raycast.ambient_occlusion(caster, gb, samples=4096)
    # Point-to-parallel-rectangle form factor (Howell's catalogue, C-1 for a corner, summed over
    # the four 0.5×0.5 quarters of the opening at height 1): F = (4/π)·s·atan(s), s = X/√(1 + X²), X = 0.5.
    s = 0.5 / np.sqrt(1.25)
    form_factor = 4.0 / np.pi * s * np.arctan(s)
    assert ao[0] == pytest.approx(form_factor, abs=0.02)


def test_renders_are_deterministic():
    probe = make_probe(lobe((1, 1, 0), sharpness=4.0), size=16)
    a = render(sphere_scene(0.5, 0.4), probe, size=24, mode="fis", spp=4)
    b = render(sphere_scene(0.5, 0.4), probe, size=24, mode="fis", spp=4)
    np.testing.assert_array_equal(a.radiance, b.radiance)


def test_supersampling_gives_fractional_coverage_on_edges():
    res = render(sphere_scene(0.0, 0.5), FURNACE, size=24, spp=16)
    a = res.alpha
    assert ((a > 0) & (a < 1)).sum() > 10
    # Premultiplied: radiance = coverage × 1 in the furnace.
    np.testing.assert_allclose(res.radiance[..., 0], a, atol=1e-6)


def pixel_offsets(spp, pixel: int = 0, seed: int = camera.SUBPIXEL_SEED) -> np.ndarray:
    """All ``spp`` sub-pixel offsets (spp, 2) of one pixel (row-major id), in pass order, from camera.pass_offsets."""
    return np.stack([camera.pass_offsets(spp, k, 1, 1, pixels=[pixel], seed=seed)[0] for k in range(spp)])


def test_subpixel_offsets_are_scrambled_nets_in_every_pixel():
    for spp in (2, 4, 16, 64):
        patterns = [pixel_offsets(spp, pixel) for pixel in (0, 1, 97, 12345)]
        for off in patterns:
            assert off.shape == (spp, 2) and np.all((off >= 0) & (off < 1))
            assert is_02_net(off)  # in particular each 1/spp slab of x and of y holds one sample
        assert not np.allclose(patterns[0], patterns[1])  # each pixel its own scramble
    off = pixel_offsets(16)
    assert len(set(map(tuple, np.floor(off * 4).astype(int)))) == 16  # the 4×4 grid's cells
    np.testing.assert_array_equal(pixel_offsets(1), [[0.5, 0.5]])
    np.testing.assert_array_equal(camera.pass_offsets(1, 0, 3, 2), np.full((2, 3, 2), 0.5))


def test_subpixel_offsets_are_deterministic_and_depend_only_on_the_pixel():
    a = np.stack([camera.pass_offsets(16, k, 7, 5) for k in range(16)])  # (16, 5, 7, 2)
    b = np.stack([camera.pass_offsets(16, k, 7, 5) for k in range(16)])
    np.testing.assert_array_equal(a, b)
    ids = np.array([0, 8, 34])
    for k in (0, 5, 15):
        np.testing.assert_array_equal(camera.pass_offsets(16, k, 7, 5, pixels=ids), a[k].reshape(-1, 2)[ids])
    np.testing.assert_array_equal(pixel_offsets(16, 8), a[:, 1, 1])
    other = pixel_offsets(16, 8, seed=camera.SUBPIXEL_SEED + 1)
    assert is_02_net(other) and not np.allclose(other, a[:, 1, 1])
    # Non-powers of two: the scrambled first points of the sequence, distinct and inside the pixel.
    six = pixel_offsets(6, 3)
    assert six.shape == (6, 2) and len(np.unique(six, axis=0)) == 6 and np.all((six >= 0) & (six < 1))


def test_subpixel_offsets_are_uniform_over_pixels():
    """Each pass's offset is uniformly distributed over the pixels (Owen scrambling is unbiased): 20000 pixels,
    16 bins per axis, chi-square with 15 degrees of freedom below 40 (p ≈ 5e-4) in both axes of several passes."""
    for k in (0, 3, 15):
        off = camera.pass_offsets(16, k, 200, 100).reshape(-1, 2)
        for axis in range(2):
            counts = np.bincount(np.floor(off[:, axis] * 16).astype(int), minlength=16)
            chi2 = ((counts - len(off) / 16) ** 2 / (len(off) / 16)).sum()
            assert chi2 < 40, (k, axis, chi2)


def test_pass_order_is_shuffled_per_pixel():
    """Pass k does not always take the k-th point: the first pass lands in different halves across pixels."""
    first = camera.pass_offsets(16, 0, 64, 64).reshape(-1, 2)
    assert 0.4 < np.mean(first[:, 0] < 0.5) < 0.6


def test_subpixel_offsets_reject_bad_counts():
    for bad in (0, -3, 2.5):
        with pytest.raises(InputError):
            camera.pass_offsets(bad, 0, 1, 1)
    with pytest.raises(InputError):
        camera.pass_offsets(4, 4, 2, 2)


def test_owen_scramble_keeps_nets_and_reverse_bits_is_an_involution():
    x = np.arange(1 << 12, dtype=np.uint32) * np.uint32(1048573)
    np.testing.assert_array_equal(brdf.reverse_bits32(brdf.reverse_bits32(x)), x)
    assert brdf.reverse_bits32(np.uint32(1)) == np.uint32(1 << 31)
    points = (brdf.sobol_2d(np.arange(256)) * 2.0 ** 32).astype(np.uint64).astype(np.uint32)
    for seed in (0, 1, 0xDEADBEEF):
        s = np.full(256, seed, dtype=np.uint32)
        scrambled = np.stack([camera.owen_scramble(points[:, d], s ^ np.uint32(d * 0x9E3779B9)) for d in range(2)], 1)
        assert is_02_net(scrambled.astype(np.float64) / 2.0 ** 32)
        assert len(np.unique(scrambled[:, 0])) == 256  # a bijection


def test_primary_rays_follow_the_pass_offsets():
    cam = camera.orbit_camera(np.zeros(3), 1.0, 6, 4)
    origin, dirs = camera.primary_rays(cam, 4)
    assert dirs.shape == (4, 4, 6, 3)
    off = camera.pass_offsets(4, 2, 6, 4)
    jj, ii = np.meshgrid(np.arange(6.0), np.arange(4.0))
    np.testing.assert_allclose(dirs[2], cam.ray_directions(jj + off[..., 0], ii + off[..., 1]), atol=1e-15)
    px, py, _ = cam.project(origin + dirs[2])
    np.testing.assert_allclose(px - jj, off[..., 0], atol=1e-9)
    np.testing.assert_allclose(py - ii, off[..., 1], atol=1e-9)


def test_camera_frames_the_bounding_sphere():
    cam = camera.orbit_camera(np.array([1.0, 2.0, 3.0]), 2.0, 64, 32, fov=40.0, azimuth=30.0, elevation=20.0)
    # Points on the bounding sphere project inside the image.
    rng = np.random.default_rng(0)
    d = rng.normal(size=(2000, 3))
    pts = np.array([1.0, 2.0, 3.0]) + 2.0 * d / np.linalg.norm(d, axis=1, keepdims=True)
    px, py, depth = cam.project(pts)
    assert np.all(depth > 0) and px.min() > 0 and px.max() < 64 and py.min() > 0 and py.max() < 32
    default = camera.orbit_camera(np.zeros(3), 1.0, 8, 8, elevation=0.0)
    np.testing.assert_allclose(default.basis()[2], [0.0, 0.0, -1.0], atol=1e-12)  # looks along −Z


def test_camera_json(tmp_path):
    p = tmp_path / "cam.json"
    p.write_text('{"position": [0, 0, 5], "look_at": [0, 0, 0], "fov": 30}')
    cam = camera.camera_from_json(p, 16, 8)
    assert cam.fov == 30 and cam.width == 16
    p.write_text('{"position": [0, 0, 5]}')
    with pytest.raises(InputError):
        camera.camera_from_json(p, 16, 8)
    with pytest.raises(InputError):
        camera.Camera(position=np.zeros(3), target=np.zeros(3), up=np.array([0, 1.0, 0]), fov=30, width=4, height=4)


# ----------------------------------------------------------------------------- materials and meshes


def test_flat_normal_map_changes_nothing_and_a_tilted_one_tilts():
    sc = scene.uv_sphere_scene(subdivisions=3)
    sc.uv = np.stack([0.5 + np.arctan2(sc.vertices[:, 0], sc.vertices[:, 2]) / (2 * np.pi),
                      0.5 + np.arcsin(np.clip(sc.vertices[:, 1], -1, 1)) / np.pi], axis=1)
    sc.tangents = scene.vertex_tangents(sc.vertices, sc.faces, sc.normals, sc.uv)
    flat = np.zeros((4, 4, 3), np.float32)
    flat[...] = (0.5, 0.5, 1.0)
    sc.materials[0].normal_texture = flat
    c, r = sc.bounding_sphere
    cam = camera.orbit_camera(c, r, 24, 24)
    gb = raycast.trace_gbuffer(raycast.RayCaster(sc), cam.position, camera.primary_rays(cam)[1].reshape(-1, 3))
    surf = shading.evaluate_materials(sc, gb)
    np.testing.assert_allclose(surf.normal, gb.normal, atol=1e-6)
    tilted = flat.copy()
    tilted[...] = (1.0, 0.5, 0.5)  # tangent-space normal +T
    sc.materials[0].normal_texture = tilted
    surf = shading.evaluate_materials(sc, gb)
    cos = np.einsum("nc,nc->n", surf.normal, gb.tangent[:, :3])
    assert np.median(cos) > 0.9


def test_gltf_textured_mesh_loads_with_all_maps():
    path = DATA / "meshes" / "misc" / "DamagedHelmet.glb"
    if not path.exists():
        pytest.skip("test data absent")
    sc = scene.load_mesh(path)
    m = sc.materials[0]
    assert m.base_color_texture is not None and m.normal_texture is not None and m.occlusion_texture is not None
    assert m.metallic_roughness_texture is not None and m.emissive_texture is not None
    assert sc.tangents is not None and sc.uv is not None
    res = render(sc, make_probe(lobe((0, 1, 1), 2.0, 3.0), size=16), size=32, background="color")
    assert np.all(np.isfinite(res.radiance)) and res.stats["hit_fraction"] > 0.2


def test_bunny_ply_smooth_normals(tmp_path):
    path = DATA / "meshes" / "stanford_bunny" / "bun_zipper_res4.ply"
    if not path.exists():
        pytest.skip("test data absent")
    sc = scene.load_mesh(path)
    assert len(sc.faces) > 900
    np.testing.assert_allclose(np.linalg.norm(sc.normals, axis=1), 1.0, atol=1e-9)


def test_mesh_without_faces_is_an_input_error(tmp_path):
    p = tmp_path / "points.ply"
    p.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
                 "end_header\n0 0 0\n1 0 0\n0 1 0\n")
    with pytest.raises(InputError, match="no faces"):
        scene.load_mesh(p)
    garbage = tmp_path / "garbage.obj"
    garbage.write_bytes(b"\x00\xff not a mesh")
    with pytest.raises(InputError):
        scene.load_mesh(garbage)
    with pytest.raises(InputError, match="no such file"):
        scene.load_mesh(tmp_path / "missing.obj")


def test_degenerate_and_non_manifold_triangles(tmp_path, caplog):
    # A fan of three triangles sharing one edge (non-manifold) plus a zero-area one.
    p = tmp_path / "bad.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 -1 0\nv 0 0 1\nv 2 0 0\n"
                 "f 1 2 3\nf 1 2 4\nf 1 2 5\nf 1 2 6\n")
    with caplog.at_level(logging.WARNING, logger="probetool"):
        sc = scene.load_mesh(p)
    assert len(sc.faces) == 3
    assert any("degenerate" in r.getMessage() for r in caplog.records)
    res = render(sc, FURNACE, size=24)
    assert np.all(np.isfinite(res.radiance)) and res.stats["hit_fraction"] > 0


def test_missing_texture_warns_and_uses_factors(tmp_path, caplog):
    (tmp_path / "m.mtl").write_text("newmtl red\nKd 0.8 0.1 0.1\nmap_Kd missing_texture.png\n")
    (tmp_path / "m.obj").write_text("mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\n"
                                    "usemtl red\nf 1/1 2/2 3/3\n")
    with caplog.at_level(logging.WARNING):
        sc = scene.load_mesh(tmp_path / "m.obj")
    m = sc.materials[0]
    assert m.base_color_texture is None
    np.testing.assert_allclose(m.base_color, [0.8, 0.1, 0.1], atol=0.01)
    assert any("missing_texture.png" in r.getMessage() and r.name == "probetool" for r in caplog.records)


def test_mesh_outside_the_view_renders_background_only():
    sc = sphere_scene(0.0, 0.5)
    cam = camera.Camera(position=np.array([0.0, 0.0, 5.0]), target=np.array([0.0, 0.0, 10.0]),
                        up=np.array([0.0, 1.0, 0.0]), fov=30.0, width=8, height=8)
    res = shading.render_scene(sc, cam, FURNACE, shading.RenderSettings(background="color",
                                                                        background_color=(0.25, 0.5, 0.75)))
    assert res.stats["hit_fraction"] == 0.0
    np.testing.assert_allclose(res.radiance, np.broadcast_to([0.25, 0.5, 0.75], res.radiance.shape))


def test_look_dev_spheres_grid():
    sc = scene.look_dev_spheres(columns=4, subdivisions=2)
    assert len(sc.materials) == 8
    rough = [m.roughness for m in sc.materials]
    assert rough[:4] == [0.0, 1 / 3, 2 / 3, 1.0]
    assert [m.metallic for m in sc.materials] == [0.0] * 4 + [1.0] * 4


# ----------------------------------------------------------------------------- numerical range

from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@settings(max_examples=12, deadline=None)
@given(st.floats(1e-8, 1e8), st.floats(0.0, 1.0), st.floats(0.0, 1.0))
def test_furnace_scales_linearly_over_sixteen_decades(level, roughness, metallic):
    # Shading is linear in radiance: a furnace of L gives L × (the value for 1), finite everywhere.
    probe = make_probe(constant(level), size=8, lut_size=16)
    sc = sphere_scene(metallic, roughness, base=(0.7, 0.7, 0.7), subdivisions=2)
    one = render(sphere_scene(metallic, roughness, base=(0.7, 0.7, 0.7), subdivisions=2),
                 make_probe(constant(1.0), size=8, lut_size=16), size=12)
    res = render(sc, probe, size=12)
    assert np.all(np.isfinite(res.radiance))
    np.testing.assert_allclose(res.radiance, one.radiance * level, rtol=1e-5, atol=1e-30)


def test_non_finite_probe_is_refused():
    faces = cube_from_function(constant(1.0), 8).faces.copy()
    faces[0, 0, 0, 0] = np.nan
    sh = shmod.project_cubemap(Cubemap.from_faces(np.nan_to_num(faces)), order=2)
    with pytest.raises(InputError, match="NaN/Inf"):
        shading.ProbeSampler(Cubemap(levels=[faces]), sh, FURNACE.dfg)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2 ** 32 - 1), st.integers(0, 2 ** 32 - 1), st.sampled_from([4, 16, 64, 256]))
def test_owen_scrambled_sobol_is_a_net_for_any_seeds(seed_x, seed_y, count):
    points = (brdf.sobol_2d(np.arange(count)) * 2.0 ** 32).astype(np.uint64).astype(np.uint32)
    seeds = (np.uint32(seed_x), np.uint32(seed_y))
    scrambled = np.stack([camera.owen_scramble(points[:, d], np.full(count, seeds[d], np.uint32)) for d in range(2)], 1)
    u = scrambled.astype(np.float64) / 2.0 ** 32
    assert np.all((u >= 0) & (u < 1)) and is_02_net(u)
