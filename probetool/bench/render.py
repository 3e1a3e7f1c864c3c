"""Render benchmark: our image-based shading against Mitsuba 3 (an independent path tracer).

Same scene on both sides: one triangle mesh (our icosphere or the Stanford bunny, written
to PLY with its vertex normals so the geometry and shading normals are identical), one
pinhole camera, the lat-long probe as Mitsuba's ``envmap`` emitter (with the 180° yaw that
maps our frame onto Mitsuba's, proven by ``tests/test_render_mitsuba.py``), and
``path`` with ``max_depth = 2`` (direct lighting only).

The material is the same BRDF on both sides: Mitsuba renders the glTF 2.0
metallic-roughness model through the ``gltf_pbr`` plugin
(:mod:`probetool.bench._mitsuba_gltf`: GGX D, height-correlated Smith V, Schlick F with
glTF's metal/dielectric mix, Lambert diffuse), so what is measured is how well our
renderer integrates *its own* model from the baked assets, not the difference between
BRDF models. Conductor: base colour 1, metallic 1 (F = 1); dielectric: base colour 0.8,
metallic 0 (F0 = 0.04, diffuse weighted by 1 − F). The diffuse term alone is compared
against Mitsuba's ``diffuse``.

Errors are per-pixel relative errors of luminance on mesh pixels (the coverage mask eroded
by one pixel so that silhouette pixels, which mix in the background, are left out),
against a Mitsuba reference that is the mean of two independent renders; half their mean
difference is the reference's own noise floor, reported next to every row. "Time to equal
error": the Mitsuba sample count (and its seconds) whose own mean error against the
reference matches ours.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from probetool.bench import pyplot

YAW_TO_MITSUBA = 180.0
"""Mitsuba's envmap centre (u = ½) looks along local +Z, ours along −Z: to_world = R_y(180°)."""


# ----------------------------------------------------------------------------- Mitsuba side


def mitsuba_variant() -> str | None:
    """The Mitsuba variant to use (``llvm_ad_rgb`` when it loads, else ``scalar_rgb``), or None."""
    try:
        import mitsuba as mi
    except ImportError:
        return None
    for variant in ("llvm_ad_rgb", "scalar_rgb"):
        if variant in mi.variants():
            try:
                mi.set_variant(variant)
                return variant
            except Exception:  # LLVM missing or too old
                continue
    return None


def write_ply(path: Path, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray) -> Path:
    """Binary little-endian PLY with positions, vertex normals and triangle indices."""
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(vertices)}\n"
              "property float x\nproperty float y\nproperty float z\n"
              "property float nx\nproperty float ny\nproperty float nz\n"
              f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n")
    vdata = np.concatenate([vertices, normals], axis=1).astype("<f4")
    fdata = np.empty(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    fdata["n"] = 3
    fdata["i"] = faces
    with open(path, "wb") as handle:
        handle.write(header.encode("ascii"))
        handle.write(vdata.tobytes())
        handle.write(fdata.tobytes())
    return path


def mitsuba_scene(ply: Path | None, camera, envmap: Path, bsdf: dict, spp: int, seed: int = 0,
                  yaw: float = YAW_TO_MITSUBA, max_depth: int = 2):
    import mitsuba as mi

    t = mi.ScalarTransform4f()
    scene = {
        "type": "scene",
        "integrator": {"type": "path", "max_depth": max_depth},
        "emitter": {"type": "envmap", "filename": str(envmap), "to_world": t.rotate([0, 1, 0], yaw)},
        "sensor": {
            "type": "perspective", "fov": float(camera.fov), "fov_axis": "y",
            "to_world": t.look_at(origin=camera.position.tolist(), target=camera.target.tolist(), up=camera.up.tolist()),
            "film": {"type": "hdrfilm", "width": camera.width, "height": camera.height, "rfilter": {"type": "box"},
                     "pixel_format": "rgb"},
            "sampler": {"type": "independent", "sample_count": spp, "seed": seed},
        },
    }
    if ply is not None:
        scene["shape"] = {"type": "ply", "filename": str(ply), "bsdf": bsdf, "face_normals": False}
    return mi.load_dict(scene)


def mitsuba_render(ply, camera, envmap: Path, bsdf: dict, spp: int, seed: int = 0, yaw: float = YAW_TO_MITSUBA):
    """Render with Mitsuba; returns (H, W, 3) float64 radiance and seconds (scene load excluded)."""
    import mitsuba as mi

    scene = mitsuba_scene(ply, camera, envmap, bsdf, spp, seed, yaw)
    start = time.perf_counter()
    image = np.array(mi.render(scene, spp=spp, seed=seed), dtype=np.float64)[..., :3]
    return image, time.perf_counter() - start


def conductor_bsdf(roughness: float) -> dict:
    return {"type": "roughconductor", "distribution": "ggx", "alpha": float(max(roughness, 1e-3) ** 2),
            "material": "none", "sample_visible": True}


def diffuse_bsdf(albedo: float) -> dict:
    return {"type": "diffuse", "reflectance": {"type": "rgb", "value": [albedo] * 3}}


# ----------------------------------------------------------------------------- our side


def build_probe(envmap: Path, cube_size: int, sh_order: int = 2, lut_size: int = 64):
    """Our assets from a lat-long file: cube, specular chain (the prefilter stage's GGX chain when
    that module exists, else the box mips), SH, DFG table. Returns (ProbeSampler, notes)."""
    from probetool import brdf, maps, sh
    from probetool.bundle import DFGTable
    from probetool.cubemap import Cubemap, build_mip_chain
    from probetool.shading import ProbeSampler

    cube = maps.to_cubemap(maps.read_environment(envmap), size=cube_size)
    faces = cube.faces[..., :3].astype(np.float32)
    chain, notes = None, "box mips (no prefilter module)"
    try:
        from probetool import prefilter  # noqa: F401

        chain = _prefiltered(prefilter, Cubemap(levels=[faces]))
        notes = "GGX chain from probetool.prefilter"
    except ImportError:
        pass
    if chain is None:
        levels = build_mip_chain(faces)
        chain = Cubemap(levels=levels, roughness=[float(r) for r in np.linspace(0, 1, len(levels))])
    coeffs = sh.project_cubemap(Cubemap(levels=[faces]), order=sh_order)
    g = np.linspace(0.0, 1.0, lut_size)
    rr, vv = np.meshgrid(g, g, indexing="ij")
    lut = DFGTable(brdf.dfg(vv, rr, samples=1024), texel_centres=False)
    return ProbeSampler(chain, coeffs, lut), notes, faces


def _prefiltered(prefilter, cube):
    """The prefilter stage's default chain (``prefilter.prefilter(cube).cubemap``)."""
    result = prefilter.prefilter(cube)
    return getattr(result, "cubemap", result)


def our_render(sc, cam, probe, mode: str, diffuse_only: bool = False, spp: int = 1, irradiance: str = "sh"):
    """Our linear render; for ``diffuse_only`` the Lambert term ρ·E(n)/π of the base colour alone,
    with E from the SH (``irradiance="sh"``) or the exact irradiance cube (``"exact"``)."""
    from probetool import raycast, shading
    from probetool import camera as cammod

    start = time.perf_counter()
    if not diffuse_only:
        settings = shading.RenderSettings(spp=spp, background="transparent",
                                          shading=shading.ShadingOptions(specular=mode, multiscatter=False))
        res = shading.render_scene(sc, cam, probe, settings)
        return res.radiance, res.alpha, time.perf_counter() - start
    caster = raycast.RayCaster(sc)
    _, dirs = cammod.primary_rays(cam, 1)
    gb = raycast.trace_gbuffer(caster, cam.position, dirs.reshape(-1, 3))
    surf = shading.evaluate_materials(sc, gb)
    out = np.zeros((gb.count, 3))
    e = probe.exact_irradiance(surf.normal) if irradiance == "exact" else probe.irradiance(surf.normal)
    out[gb.index] = surf.base_color * e / np.pi
    alpha = np.zeros(gb.count)
    alpha[gb.index] = 1.0
    return out.reshape(cam.height, cam.width, 3), alpha.reshape(cam.height, cam.width), time.perf_counter() - start


def interior_mask(alpha: np.ndarray) -> np.ndarray:
    """Pixels fully covered whose 8 neighbours are covered too."""
    import cv2

    full = (alpha >= 1.0).astype(np.uint8)
    return cv2.erode(full, np.ones((3, 3), np.uint8)).astype(bool)


def relative_errors(ours: np.ndarray, reference: np.ndarray, mask: np.ndarray) -> dict:
    from probetool.color import luminance

    lo, lr = luminance(ours)[mask], luminance(reference)[mask]
    floor = 1e-3 * max(float(np.mean(lr)), 1e-12)
    rel = np.abs(lo - lr) / np.maximum(lr, floor)
    return {"mean": float(np.mean(rel)), "p95": float(np.percentile(rel, 95)),
            "bias": float(np.mean(lo) / max(np.mean(lr), 1e-30) - 1.0),
            "rmae": float(np.mean(np.abs(lo - lr)) / max(float(np.mean(lr)), 1e-30))}


# ----------------------------------------------------------------------------- benchmark


ACCURACY_SPP = 16
"""Our stratified samples per pixel in the accuracy runs: Mitsuba's box filter integrates each
pixel's footprint, so a 1-spp image would be compared against an anti-aliased one."""

MATERIALS = {"conductor": ((1.0, 1.0, 1.0), 1.0), "dielectric": ((0.8, 0.8, 0.8), 0.0)}
"""Benchmark materials: (base colour, metallic)."""

FOOTPRINT_REFERENCE_SPP = 256
"""Sub-pixel samples of our own footprint reference on the bunny (quick: 64): ``fis --shadows`` at 16 spp
against it is the error of integrating the pixel footprint with 16 samples (plus the fis noise of 16 passes)."""

CONVERGED_SAMPLES = 1024
"""``fis`` samples of "ours converged": our own model integrated from the probe to well below
the other errors; split-sum against it is the split-sum approximation's own error."""


def gltf_bsdf(material: str, roughness: float) -> dict:
    """The Mitsuba ``gltf_pbr`` plugin entry for one of :data:`MATERIALS`."""
    from probetool.bench._mitsuba_gltf import gltf_bsdf as plugin

    base, metallic = MATERIALS[material]
    return plugin(base, metallic, roughness)


def run(quick: bool, out_dir: Path) -> str:
    """The render section of BENCHMARKS.md (speed, then accuracy against Mitsuba 3); PLY scratch files
    go to a temporary folder, the time-vs-error plot to ``out_dir``."""
    import tempfile

    with tempfile.TemporaryDirectory(prefix="probetool-render-bench-") as scratch:
        return _run(quick, Path(out_dir), Path(scratch))


def _data_paths() -> tuple[Path, Path]:
    """The probe (a CC0 lat-long) and the bunny mesh of the shared test data."""
    data = Path(__file__).resolve().parents[2].parent / "shared" / "data"
    return (data / "equirect" / "blender_studiolights" / "courtyard.exr",
            data / "meshes" / "stanford_bunny" / "bun_zipper.ply")


def _accuracy_setup(envmap: Path, quick: bool):
    """(image size, Mitsuba reference spp, our probe, its specular-chain notes) of the accuracy
    comparison, the same for :func:`run` and :func:`run_bunny`."""
    size, ref_spp, probe_face = (48, 64, 32) if quick else (96, 4096, 128)
    probe, notes, _ = build_probe(envmap, probe_face)
    return size, ref_spp, probe, notes


def _run(quick: bool, out_dir: Path, scratch: Path) -> str:
    from probetool import camera as cammod
    from probetool import scene as scenemod

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    envmap, bunny = _data_paths()
    lines = ["## render", ""]
    variant = mitsuba_variant()
    lines += _speed(bunny, envmap, quick)
    if variant is None or not envmap.exists():
        lines += ["", "Mitsuba 3 is not installed (or the probe data is absent): accuracy comparison skipped.", ""]
        return "\n".join(lines)
    size, ref_spp, probe, notes = _accuracy_setup(envmap, quick)
    sc = scenemod.uv_sphere_scene(subdivisions=5 if quick else 6)
    centre, radius = sc.bounding_sphere
    cam = cammod.orbit_camera(centre, radius, size, size, fov=30.0, elevation=10.0)
    ply = write_ply(scratch / "sphere.ply", sc.vertices, sc.faces, sc.normals)
    roughnesses = (0.6,) if quick else (0.1, 0.3, 0.6, 0.9)
    rows = []
    for material in MATERIALS:
        for r in roughnesses:
            rows.append(_material_row("sphere", sc, cam, ply, envmap, probe, material, r, ref_spp, quick))
    sc.override_material(base_color=(0.8, 0.8, 0.8), metallic=0.0, roughness=1.0)
    ref = _reference(ply, cam, envmap, diffuse_bsdf(0.8), ref_spp)
    diffuse = {}
    for label, irradiance in ((f"SH order {probe.sh.order}", "sh"), ("exact irradiance cube", "exact")):
        ours, alpha, secs = our_render(sc, cam, probe, "split-sum", diffuse_only=True, irradiance=irradiance)
        diffuse[label] = {**relative_errors(ours, ref["image"], interior_mask(alpha)), "noise": ref["noise"],
                          "own": _irradiance_error(probe, irradiance)}
    rows += _bunny_rows(bunny, envmap, probe, scratch, size, ref_spp, quick)

    lines += ["", f"Accuracy against Mitsuba 3 ({variant}, `path` max_depth 2 = direct lighting, the glTF BRDF as the "
              f"`gltf_pbr` plugin, reference = mean of two independent {ref_spp}-spp renders), {size}² images, "
              f"icosphere of {len(sc.faces)} triangles, courtyard.exr, probe cube {probe.specular.size}², specular "
              f"chain: {notes}, SH order {probe.sh.order} (the bake default); ours at {ACCURACY_SPP} spp per pixel "
              "(an Owen-scrambled Sobol net of positions; both sides integrate the pixel footprint), default "
              f"`fis` ({_fis_default()} samples; its diffuse "
              "term uses the exact irradiance cube, split-sum's the SH, as `--diffuse auto` does). Relative "
              "luminance error per interior mesh pixel: mean and 95th percentile; rMAE = mean |Δ| / mean(reference), "
              "which dark pixels (self-occluded in Mitsuba) cannot blow up. \"ref noise\" is the "
              "reference's own mean error (half the mean difference of its two halves): no renderer can measure "
              f"below it. \"ours conv.\" is `fis` with {CONVERGED_SAMPLES} samples; \"split-sum own\" is "
              "split-sum against it (same model, same probe): the split-sum approximation's own error. "
              f"Dielectric rows also give `fis` with the SH order {probe.sh.order} diffuse term (`--diffuse sh`), "
              "which shows what the SH truncation of the diffuse term costs. Mitsuba's bunny shadows and "
              "occludes itself: the bunny rows' `fis` columns (and \"ours conv.\") use `--shadows` (every fis "
              "sample, 64 cosine samples of the diffuse term and each split-off point source traced against the "
              "mesh); their split-sum column uses `--ao` (ambient × specular occlusion, split-sum's only "
              "occlusion), so \"split-sum own\" there mixes the two occlusion models.", "",
              *TABLE_HEADER]
    lines += [_row_line(row) for row in rows]
    lines += _bunny_table([row for row in rows if "fis-ao" in row])
    sphere_fis = [row["fis"]["mean"] for row in rows if row["scene"] == "sphere"]
    lines += ["", f"Sphere, `fis` at default settings: worst mean error {100 * max(sphere_fis):.2f}% over "
              f"{len(sphere_fis)} material × roughness cases (target ≤ 3%).", "",
              "Diffuse term alone (sphere, ρ = 0.8, our ρ·E(n)/π vs Mitsuba `diffuse`, reference "
              f"noise {100 * next(iter(diffuse.values()))['noise']:.2f}%): " + "; ".join(
                  f"{label}: mean {100 * d['mean']:.2f}%, p95 {100 * d['p95']:.2f}%, bias "
                  f"{100 * d['bias']:+.2f}% (its own error against brute-force integration of the "
                  f"same cube over 2000 normals: mean {100 * d['own']['mean']:.2f}%, max "
                  f"{100 * d['own']['max']:.2f}%)" for label, d in diffuse.items()) + ".", "",
              "Remaining differences between the two sides: our diffuse term is weighted by the energy the "
              "specular lobe takes on average, 1 − (F0·A + B) (the split-sum LUT), Mitsuba's plugin by the exact "
              "1 − F(v·h) per direction; our probe is the lat-long resampled to a cube, Mitsuba reads the "
              "lat-long itself. The Mitsuba spp column is the first sample count in "
              f"{', '.join(map(str, _equal_error_counts(quick)))} whose "
              "mean error against the reference is at or below ours (timed after a warm-up render, so Dr.Jit's "
              "kernel compilation and scene loading are excluded).", "",
              f"Command: `probetool bench --only render{' --quick' if quick else ''}`", ""]
    _plot(out_dir, rows)
    return "\n".join(lines)


TABLE_HEADER = ["| scene | material | r | ref noise | split-sum mean / p95 | fis mean / p95 / rMAE | fis bias | ours conv. "
                "| split-sum own | fis, SH diffuse | s split / fis | Mitsuba spp (s) at fis's error |",
                "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]


def _row_line(row: dict) -> str:
    """One row of the accuracy table."""
    pct = lambda e: f"{100 * e['mean']:.2f}% / {100 * e['p95']:.2f}%"  # noqa: E731
    s_, f, c, e = row["split-sum"], row["fis"], row["converged"], row["equal"]
    sh6 = f"{100 * row['fis-sh']['mean']:.2f}%" if "fis-sh" in row else "—"
    return (f"| {row['scene']} | {row['material']} | {row['roughness']} | {100 * row['noise']:.2f}% | "
            f"{pct(s_)} | {pct(f)} / {100 * f['rmae']:.2f}% | {100 * f['bias']:+.2f}% | {100 * c['mean']:.2f}% | "
            f"{100 * row['split-own']['mean']:.2f}% | {sh6} | {s_['seconds']:.2f} / {f['seconds']:.2f} | "
            f"{e['spp']} ({e['seconds']:.2f} s) |")


def _bunny_rows(bunny: Path, envmap: Path, probe, scratch: Path, size: int, ref_spp: int, quick: bool) -> list[dict]:
    """The Stanford-bunny rows (``fis --shadows``; the split-sum column with ``--ao``)."""
    from probetool import camera as cammod
    from probetool import scene as scenemod

    if not bunny.exists():
        return []
    bsc = scenemod.load_mesh(bunny)
    bc, br_ = bsc.bounding_sphere
    bcam = cammod.orbit_camera(bc, br_, size, size, fov=30.0, elevation=10.0)
    bply = write_ply(scratch / "bunny.ply", bsc.vertices, bsc.faces, bsc.normals)
    return [_material_row("bunny, fis --shadows", bsc, bcam, bply, envmap, probe, material, r, ref_spp, quick,
                          shadows=True) for material in MATERIALS for r in ((0.3,) if quick else (0.3, 0.9))]


def _bunny_table(bunny: list[dict]) -> list[str]:
    """The bunny's second table: fis with ``--ao``; with ``--shadows`` at 16 and 64 spp, each next to its
    footprint-only error (ours against ours at :data:`FOOTPRINT_REFERENCE_SPP` spp)."""
    if not bunny:
        return []
    lo, hi, ref_spp = ACCURACY_SPP, 4 * ACCURACY_SPP, bunny[0]["footprint-ref"]["spp"]
    lines = ["", "Bunny, the same `fis` with the previous occlusion approximation (`--ao`: ambient × specular "
             f"occlusion, 16 + 16 rays), and `fis --shadows` at {lo} and at {hi} spp against Mitsuba, each next to "
             f"its **footprint-only** error: ours at that spp against ours at {ref_spp} spp (same fis settings, "
             "independent sub-pixel and fis seeds), i.e. what integrating each pixel's footprint with that many "
             "sub-pixel samples costs by itself (plus the fis noise of that many passes), whatever the shading. "
             "The scanned bunny's normals, depth edges and shadows vary within a pixel at this size; the "
             "sub-pixel positions are an Owen-scrambled Sobol (0, 2)-net per pixel with a per-pixel shuffled "
             "pass order (`camera.pass_offsets`), which lowered this footprint error at 16 spp from 3.6% (one "
             "jittered 4×4 grid in every pixel) to 2.9–3.1% on conductor r = 0.3 (1.9% rMAE instead of 2.8%; "
             "measured separately over fis seeds 7–9 against a 256-spp per-pixel-jittered reference):", "",
             f"| material | r | fis --ao mean / p95 / rMAE | fis --shadows {lo} spp mean / p95 / rMAE | "
             f"footprint-only {lo} spp mean / rMAE | fis --shadows {hi} spp mean / p95 / rMAE (s) | "
             f"footprint-only {hi} spp mean / rMAE |", "|---|---:|---:|---:|---:|---:|---:|"]
    trio = lambda e: f"{100 * e['mean']:.2f}% / {100 * e['p95']:.2f}% / {100 * e['rmae']:.2f}%"  # noqa: E731
    duo = lambda e: f"{100 * e['mean']:.2f}% / {100 * e['rmae']:.2f}%"  # noqa: E731
    for row in bunny:
        lines.append(f"| {row['material']} | {row['roughness']} | {trio(row['fis-ao'])} | {trio(row['fis'])} | "
                     f"{duo(row['footprint'])} | {trio(row['fis-spp'])} ({row['fis-spp']['seconds']:.2f} s) | "
                     f"{duo(row['footprint-spp'])} |")
    worst_lo = max(r["fis"]["mean"] for r in bunny)
    worst_hi = max(r["fis-spp"]["mean"] for r in bunny)
    worst_fp = max(bunny, key=lambda r: r["footprint"]["mean"])
    verdict = lambda e: "meets" if e <= 0.03 else "misses"  # noqa: E731
    lines += ["", f"Bunny, `fis --shadows`: worst mean error {100 * worst_lo:.2f}% at {lo} spp ({verdict(worst_lo)} "
              f"the 3% target), {100 * worst_hi:.2f}% at {hi} spp ({verdict(worst_hi)} it); the {hi}-spp figure is "
              f"the footprint-integrated one. At {lo} spp ours against ours at {ref_spp} spp already differs by up to "
              f"{100 * worst_fp['footprint']['mean']:.2f}% ({worst_fp['material']} r = {worst_fp['roughness']}) before "
              f"any difference in shading: the pixel footprint sampled at {lo} positions plus the fis noise of {lo} "
              "passes. More fis samples lower only the second part (\"ours conv.\", "
              f"{CONVERGED_SAMPLES} samples at {lo} spp: {100 * worst_fp['converged']['mean']:.2f}% against Mitsuba "
              f"on that row); more sub-pixel samples lower both (at {hi} spp ours against ours is at most "
              f"{100 * max(r['footprint-spp']['mean'] for r in bunny):.2f}%, and the rest of the error against "
              f"Mitsuba is the shading and the reference's noise){_mitsuba_at(worst_fp, lo)}."]
    return lines


def _mitsuba_at(row: dict, spp: int) -> str:
    """", where Mitsuba's own ``spp``-sample render is x% from its reference" when that point was measured."""
    errors = [err for n, _, err in row["equal"]["curve"] if n == spp]
    return f"; Mitsuba's own {spp}-spp render is {100 * errors[0]:.2f}% from its reference" if errors else ""


def run_bunny(quick: bool = False) -> str:
    """Only the bunny rows of :func:`run` (about a third of its time), as Markdown, for checking a change to
    the shadowed path: ``python -c "from probetool.bench.render import run_bunny; print(run_bunny())"``."""
    import tempfile

    envmap, bunny = _data_paths()
    if mitsuba_variant() is None or not envmap.exists() or not bunny.exists():
        return "Mitsuba 3 or the bunny/probe data is absent: bunny rows skipped."
    size, ref_spp, probe, _ = _accuracy_setup(envmap, quick)
    with tempfile.TemporaryDirectory(prefix="probetool-render-bench-") as scratch:
        rows = _bunny_rows(bunny, envmap, probe, Path(scratch), size, ref_spp, quick)
    return "\n".join(TABLE_HEADER + [_row_line(row) for row in rows] + _bunny_table(rows))


def _fis_default() -> int:
    from probetool.shading import ShadingOptions

    return ShadingOptions().fis_samples


def _reference(ply, cam, envmap, bsdf, spp: int) -> dict:
    """Mean of two independent Mitsuba renders and its noise floor (half their mean relative difference)."""
    a, ta = mitsuba_render(ply, cam, envmap, bsdf, spp, seed=1)
    b, tb = mitsuba_render(ply, cam, envmap, bsdf, spp, seed=2)
    covered = (a.sum(axis=2) > 0).astype(np.float64)
    noise = 0.5 * relative_errors(a, b, interior_mask(covered))["mean"]
    return {"image": 0.5 * (a + b), "noise": noise, "seconds": ta + tb}


def _material_row(scene_label, sc, cam, ply, envmap, probe, material, r, ref_spp, quick, shadows=False) -> dict:
    """One table row: split-sum, fis, fis converged (and fis with SH diffuse for dielectrics) against
    Mitsuba. With ``shadows`` the fis runs trace shadows and split-sum uses ``--ao``; the fis
    with ``--ao`` and fis with shadows at 4× the sub-pixel samples are added."""
    from probetool import shading

    base, metallic = MATERIALS[material]
    sc.override_material(base_color=base, metallic=metallic, roughness=r)
    bsdf = gltf_bsdf(material, r)
    ref = _reference(ply, cam, envmap, bsdf, ref_spp)
    row = {"scene": scene_label, "material": material, "roughness": r, "noise": ref["noise"]}
    mask = None
    images = {}
    runs = [("split-sum", "split-sum", None, "auto"), ("fis", "fis", None, "auto"),
            ("converged", "fis", CONVERGED_SAMPLES, "auto")]
    if metallic < 1.0:
        runs.append(("fis-sh", "fis", None, "sh"))
    if shadows:
        runs += [("fis-ao", "fis", None, "auto"), ("fis-spp", "fis", None, "auto"),
                 ("footprint-ref", "fis", None, "auto")]
    for key, mode, samples, diffuse in runs:
        traced = shadows and mode == "fis" and key != "fis-ao"
        options = shading.ShadingOptions(specular=mode, multiscatter=False, diffuse=diffuse, shadows=traced)
        if samples:
            options.fis_samples = samples
        spp = 4 if (quick and key == "converged") else ACCURACY_SPP
        if key == "fis-spp":
            spp = 4 * ACCURACY_SPP
        settings = shading.RenderSettings(spp=spp, ao=shadows and not traced, background="transparent",
                                          shading=options)
        if key == "footprint-ref":  # independent of the runs it measures: other sub-pixel and fis seeds
            settings.spp = 64 if quick else FOOTPRINT_REFERENCE_SPP
            settings.subpixel_seed += 1
            options.seed += 1
        start = time.perf_counter()
        res = shading.render_scene(sc, cam, probe, settings)
        secs = time.perf_counter() - start
        if mask is None:
            mask = interior_mask(res.alpha)
        images[key] = res.radiance
        row[key] = {**relative_errors(res.radiance, ref["image"], mask), "seconds": secs}
    row["split-own"] = relative_errors(images["split-sum"], images["converged"], mask)
    if shadows:
        row["footprint"] = relative_errors(images["fis"], images["footprint-ref"], mask)
        row["footprint-spp"] = relative_errors(images["fis-spp"], images["footprint-ref"], mask)
        row["footprint-ref"]["spp"] = 64 if quick else FOOTPRINT_REFERENCE_SPP
    row["equal"] = _equal_error(ply, cam, envmap, bsdf, ref["image"], mask, row["fis"]["mean"], quick)
    return row


def _equal_error_counts(quick: bool) -> tuple[int, ...]:
    """Mitsuba sample counts tried, in order, for the time-to-equal-error column."""
    return (4, 16) if quick else (4, 16, 64, 256, 1024, 4096)


def _equal_error(ply, cam, envmap, bsdf, ref, mask, target: float, quick: bool) -> dict:
    curve = []
    mitsuba_render(ply, cam, envmap, bsdf, 1, seed=99)  # warm-up: Dr.Jit compiles and caches the kernels
    for spp in _equal_error_counts(quick):
        img, secs = mitsuba_render(ply, cam, envmap, bsdf, spp, seed=100 + spp)
        err = relative_errors(img, ref, mask)["mean"]
        curve.append((spp, secs, err))
        if err <= target:
            return {"spp": spp, "seconds": secs, "curve": curve}
    s, t, _ = curve[-1]
    return {"spp": f">{s}", "seconds": t, "curve": curve}


def _irradiance_error(probe, irradiance: str = "sh") -> dict:
    """Mean and max relative error of the probe's SH (or exact-cube) irradiance against brute force."""
    from probetool import sh as shmod
    from probetool.cubemap import Cubemap

    faces = probe.specular.levels[0]
    dirs, weights, values = shmod.cubemap_samples(Cubemap(levels=[faces]))
    normals = shmod.fibonacci_directions(2000)
    truth = shmod.brute_force_irradiance(dirs, weights, values, normals)
    approx = probe.exact_irradiance(normals) if irradiance == "exact" else probe.irradiance(normals)
    rel = np.abs(approx - truth).mean(axis=1) / np.maximum(truth.mean(axis=1), 1e-12)
    return {"mean": float(rel.mean()), "max": float(rel.max())}


def _speed(bunny: Path, envmap: Path, quick: bool) -> list[str]:
    """1024² full-resolution bunny at 1 spp: split-sum, fis and --ao timings (median of runs); fis
    --shadows (about 320 rays per hit plus the point sources) at 256², where it takes seconds."""
    from probetool import camera as cammod
    from probetool import scene as scenemod
    from probetool import shading

    if not bunny.exists() or not envmap.exists():
        return ["Speed: bunny or probe data absent, skipped."]
    size = 256 if quick else 1024
    probe, notes, _ = build_probe(envmap, 32 if quick else 128)
    start = time.perf_counter()
    sc = scenemod.load_mesh(bunny)
    load_s = time.perf_counter() - start
    sc.override_material(base_color=(0.9, 0.7, 0.5), metallic=0.0, roughness=0.4)
    centre, radius = sc.bounding_sphere
    cam = cammod.orbit_camera(centre, radius, size, size)
    small = cammod.orbit_camera(centre, radius, 256, 256)
    rows = []
    for label, mode, ao in (("split-sum", "split-sum", False), (f"fis ({_fis_default()} samples)", "fis", False),
                            ("split-sum --ao (16+16 rays)", "split-sum", True),
                            (f"fis --shadows ({_fis_default()} + 64 rays)", "fis", "shadows")):
        times = []
        for _ in range(1 if (quick or mode == "fis" or ao) else 3):
            settings = shading.RenderSettings(ao=ao is True, shading=shading.ShadingOptions(
                specular=mode, shadows=ao == "shadows"))
            t = time.perf_counter()
            res = shading.render_scene(sc, small if ao == "shadows" else cam, probe, settings)
            times.append(time.perf_counter() - t)
        if ao == "shadows":
            label = f"{label} at 256²"
        rows.append(f"| {label} | {np.median(times):.2f} | " + ", ".join(
            f"{k} {v:.2f}" for k, v in res.stats["seconds"].items() if v > 0.005) + " |")
    return [f"Speed: {size}² Stanford bunny ({len(sc.faces)} triangles, mesh load {load_s:.2f} s not included), "
            f"1 spp, probe cube {probe.specular.size}²; target ≤ 3 s for split-sum at 1024².", "",
            "| mode | seconds | breakdown (s) |", "|---|---:|---|", *rows]


def _plot(out_dir: Path, rows) -> None:
    plt = pyplot()
    if plt is None:
        return
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, material in zip(axes, MATERIALS):
        for row in (r for r in rows if r["scene"] == "sphere" and r["material"] == material):
            spp, secs, err = zip(*row["equal"]["curve"])
            line, = ax.loglog(secs, np.array(err) * 100, "o-", label=f"Mitsuba, r={row['roughness']}")
            ax.loglog([row["fis"]["seconds"]], [row["fis"]["mean"] * 100], "*", ms=12, color=line.get_color())
            ax.loglog([row["split-sum"]["seconds"]], [row["split-sum"]["mean"] * 100], "s", color=line.get_color())
        ax.set_xlabel("seconds")
        ax.set_title(f"sphere, {material}")
        ax.legend(fontsize=7)
    axes[0].set_ylabel("mean relative error (%)")
    fig.suptitle("render: time vs error (★ fis, ■ split-sum, lines Mitsuba spp)")
    fig.tight_layout()
    fig.savefig(out_dir / "render_time_vs_error.png", dpi=120)
    plt.close(fig)
