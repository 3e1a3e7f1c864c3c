"""Image-based shading of a G-buffer with baked probe assets (vectorised numpy).

The material model is glTF 2.0 metallic-roughness (Khronos glTF spec, Appendix B) with
the BRDF terms of :mod:`probetool.brdf` (GGX D, height-correlated Smith V, Schlick F):
F0 = lerp(0.04, base, metallic), c_diff = base·(1 − metallic), α = r².

Outgoing radiance toward the viewer, per hit::

    L = k_D · c_diff · E(n)/π + S + emissive

``split-sum`` (Karis 2013, "Real Shading in Unreal Engine 4"), with (A, B) the DFG LUT at
(n·v, r) and the prefiltered chain sampled at the mirror direction R = 2(n·v)n − v at the
level whose roughness (file metadata, ``Cubemap.roughness``) equals r::

    S   = P(R, r) · (F0·A + B) · c_ms           c_ms = 1 + F0·(1/(A + B) − 1)  (Filament's
                                                 multiscatter compensation, when enabled)
    k_D = 1 − (F0·A + B)·c_ms                   the energy the specular lobe took

E(n) is the SH irradiance (:func:`probetool.sh.evaluate_irradiance`), or with ``fis`` (or
``diffuse="exact"``) the exact cosine convolution of the mirror level
(:meth:`ProbeSampler.exact_irradiance`). A white dielectric
in a white furnace therefore returns exactly 1, and a white conductor returns the
directional albedo A + B (or 1 with compensation).

``fis`` — filtered importance sampling (Křivánek & Colbert 2008, "Real-time shading with
filtered importance sampling"; Colbert & Křivánek, GPU Gems 3 ch. 20): the true,
view-dependent GGX integral S = ∫ L(l) f(v, l) (n·l) dl estimated per pixel with K
Sobol half-vector samples h ~ D(h)(n·h) (rotated per pixel, below), l = reflect(−v, h), and
weights F(v·h)·V·4(n·l)(v·h)/(n·h) (the D of f cancels against the pdf), normalised to the
LUT's directional albedo (a ratio estimator, see :func:`fis_specular`). Each sample reads
the chain's mirror level (r = 0, the unfiltered radiance) through its solid-angle-weighted
mip chain at lod = ½·log2(Ω_s/Ω_p) + b (b = :data:`FIS_LOD_BIAS`) with Ω_s = 1/(K·pdf(l)) and Ω_p = 4π/(6N²), the
texel solid angle: each sample is pre-blurred over the solid angle it stands for. Bright
small sources (a sun) are first split off the mirror level with the prefilter stage's
:func:`probetool.prefilter.split_bright` and shaded exactly as point lights with the full
BRDF (:func:`point_sources_specular`), so they neither sparkle nor smear. This removes
the n = v = r assumption of the split sum, which fails at grazing angles. The sampling runs
in float32 blocks that stay in cache, on all cores (numpy and OpenCV release the GIL), with
the whole mip chain packed into one image (:class:`FISChain`) so that a trilinear lookup is
two ``cv2.remap`` calls; the GGX terms that the inverse CDF gives in closed form are not
re-evaluated (:func:`fis_specular`).

In a frame (:func:`render_scene`) the sub-pixel passes of a pixel do not draw independent sample
sets: pass p uses points [pK, (p + 1)K) of the 2-D Sobol (0, 2)-sequence (:func:`pass_sample_set`).
Unrotated, each such block is a (0, m, 2)-net of K = 2^m points and the spp blocks together a
(0, m + log2 spp, 2)-net of spp·K points. Each pixel then applies one toroidal shift (Cranley–Patterson
rotation, :func:`pixel_shifts`) to the whole sequence, the same for all its passes. The shifted points
are no longer a net (the dyadic intervals do not move with them), but the passes stay complementary
blocks of one shifted sequence — stratified as one set — and a shift keeps every point's neighbours on
the torus, so one neighbour table serves every pixel (:func:`point_set_neighbours`). On the bunny
(16 spp × 256) this lowered the noise between seeds from 1.45% (independent sets per pass) to 1.13%.

``shadows`` (opt-in, ``fis`` only) — self-shadowing by the mesh, as a direct-lighting path
tracer has it: each fis sample direction is traced (:class:`probetool.raycast.ShadowRays`,
origin moved along the geometric normal) and an occluded sample keeps its weight in the
ratio estimator's denominator only, S = albedo·Σ w F V L / Σ w F; the diffuse term is
E(n)·(Σ V L + Σ_b V_b P_b cos θ_b)/(Σ L + Σ_b P_b cos θ_b) over cosine-distributed samples and
the split-off point sources (:func:`shadowed_irradiance_ratio`), exact when nothing is
occluded and in a furnace; each point source gets one shadow ray per hit.

A pre-filtered tap averages the radiance over the sample's whole footprint Ω_s, but one ray only
says whether its centre is visible: a visible sample next to an occluder would also collect the
light from behind the occluder's edge (a systematic leak that grows with the footprint, i.e. as
the sample count falls: on the Stanford bunny under courtyard.exr it made the darkest tenth of
the pixels 9% too bright at 256 samples, 34% at 64, against Mitsuba). So visibility is traced
first, and the taps of visible samples that have an occluded neighbour in the sample set (their
footprint cells touch, :func:`shadow_edge_samples`) are read :data:`SHADOW_EDGE_SHARPENING` lod
steps sharper; all other taps keep their footprint, and nothing changes where no sample is occluded.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from probetool import brdf, raycast, sh as shmod, sphere
from probetool.brdf import pixel_shifts, sobol_2d
from probetool.camera import SUBPIXEL_SEED, check_spp, pass_offsets
from probetool.cubemap import Cubemap, CubeAtlas, build_mip_chain
from probetool.errors import InputError
from probetool.raycast import GBuffer, ShadowRays, bend_toward_viewer
from probetool.scene import Material, Scene

SPECULAR_MODES = ("split-sum", "fis")
DIELECTRIC_F0 = 0.04
MIN_NDOTV = 1e-4
FIS_LOD_BIAS = -1.0
"""Source lod = ½·log2(Ω_s/Ω_p) + bias. −1 (half the blur radius of the unbiased lod: bilinear and
box mips already widen each tap) measured best against Mitsuba over bias ∈ {+1, 0, −0.5, −1, −1.5}."""
IRRADIANCE_SIZE = 32
"""Face size of the exact irradiance cube (irradiance is smooth: bilinear at 32² is within ~0.2%)."""
IRRADIANCE_SOURCE_SIZE = 64
"""The mirror level is box-filtered to at most this face size before the cosine convolution."""
FIS_MAX_POINT_SOURCES = 256
"""At most this many bright texels are split off and shaded exactly as point lights in ``fis``."""
SHADOW_EDGE_NEIGHBOURS = 16
"""With shadows, a visible sample whose footprint may straddle an occluder's edge is one with an
occluded sample among its this many nearest neighbours in the sample set (:func:`shadow_edge_samples`)."""
SHADOW_EDGE_SHARPENING = 2.0
"""Lod steps such an edge sample's pre-filtered tap is sharpened by (blur radius ÷ 4). With 2 the leak
past a wall's edge (tests/test_render_fis.py) is ≤ 1.6% at 64 samples and ≤ 0.6% at 256 for roughness
0.35…0.9 (it was 9…45% and 2.5…10%); 1 step leaves 2…11% at 64 samples. (On the bunny against Mitsuba
1 step is 0.1–0.2 points better at 16 spp, from less noise; correctness first.)"""

DFGFunction = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""(n·v, roughness) → (…, 2) split-sum terms (A, B)."""


DIFFUSE_MODES = ("auto", "sh", "exact")


@dataclass
class ShadingOptions:
    """``diffuse``: ``sh`` — E(n) from the bundle's SH (what engines do; its truncation error is
    the sh stage's reported error); ``exact`` — :meth:`ProbeSampler.exact_irradiance`;
    ``auto`` — exact with ``fis`` (the accurate mode), SH with ``split-sum``.
    ``shadows`` (``fis`` only): every specular sample, ``shadow_diffuse_samples`` cosine samples
    of the diffuse term and every split-off point source are traced against the mesh
    (:func:`fis_specular`, :func:`shadowed_irradiance_ratio`)."""

    specular: str = "split-sum"
    multiscatter: bool = False
    fis_samples: int = 256
    seed: int = 7
    diffuse: str = "auto"
    shadows: bool = False
    shadow_diffuse_samples: int = 64

    def diffuse_source(self) -> str:
        if self.diffuse not in DIFFUSE_MODES:
            raise InputError(f"unknown diffuse mode '{self.diffuse}' (use {', '.join(DIFFUSE_MODES)})")
        if self.diffuse == "auto":
            return "exact" if self.specular == "fis" else "sh"
        return self.diffuse


@dataclass
class SurfaceSample:
    """Material parameters evaluated at the hits (textures applied), all float64."""

    base_color: np.ndarray
    metallic: np.ndarray
    roughness: np.ndarray
    emissive: np.ndarray
    occlusion: np.ndarray
    normal: np.ndarray


@dataclass
class ShadingResult:
    """Per-hit radiance and its parts (hits, 3)."""

    radiance: np.ndarray
    diffuse: np.ndarray
    specular: np.ndarray
    stats: dict[str, Any] = field(default_factory=dict)


# ----------------------------------------------------------------------------- textures


def remap_points(image: np.ndarray, x: np.ndarray, y: np.ndarray, border: int) -> np.ndarray:
    """Bilinear ``cv2.remap`` of an (H, W, C) image at N scattered pixel coordinates: (N, C).

    OpenCV limits map sizes to < 32767 per side, so the points are laid out as rows of 4096.
    """
    import cv2

    width = 4096
    n = x.size
    rows = max(1, -(-n // width))
    pad = rows * width - n
    mx = np.concatenate([np.asarray(x, dtype=np.float32).ravel(), np.zeros(pad, np.float32)]).reshape(rows, width)
    my = np.concatenate([np.asarray(y, dtype=np.float32).ravel(), np.zeros(pad, np.float32)]).reshape(rows, width)
    src = np.ascontiguousarray(image, dtype=np.float32)
    channels = src.shape[2] if src.ndim == 3 else 1
    out = np.empty((rows, width, channels), dtype=np.float32)
    for start in range(0, rows, 4096):  # also bounds the output of one call
        sl = slice(start, start + 4096)
        if channels <= 4:
            part = cv2.remap(src, mx[sl], my[sl], interpolation=cv2.INTER_LINEAR, borderMode=border)
            out[sl] = part.reshape(part.shape[0], width, channels)
        else:
            for c in range(channels):
                out[sl, :, c] = cv2.remap(src[:, :, c], mx[sl], my[sl], interpolation=cv2.INTER_LINEAR,
                                          borderMode=border)
    return out.reshape(-1, channels)[:n]


def sample_texture(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear, repeating lookup of a (H, W, C) texture at UVs (N, 2) with v up (OBJ/trimesh): (N, C)."""
    import cv2

    h, w = texture.shape[:2]
    x = np.mod(uv[:, 0] * w - 0.5, w)
    y = np.mod((1.0 - uv[:, 1]) * h - 0.5, h)
    return remap_points(texture, x, y, cv2.BORDER_WRAP).astype(np.float64)


def evaluate_materials(scene: Scene, gbuffer: GBuffer) -> SurfaceSample:
    """Factors × textures of each hit's material; normal maps applied to the shading normal."""
    n = gbuffer.hits
    base = np.zeros((n, 3))
    metallic = np.zeros(n)
    rough = np.zeros(n)
    emissive = np.zeros((n, 3))
    occlusion = np.ones(n)
    normal = gbuffer.normal.copy()
    for index, m in enumerate(scene.materials):
        rows = np.nonzero(gbuffer.material == index)[0]
        if rows.size == 0:
            continue
        uv = gbuffer.uv[rows] if gbuffer.uv is not None else None
        _apply_material(m, rows, uv, gbuffer, base, metallic, rough, emissive, occlusion, normal)
    return SurfaceSample(base_color=np.clip(base, 0.0, None), metallic=np.clip(metallic, 0.0, 1.0),
                         roughness=np.clip(rough, 0.0, 1.0), emissive=np.clip(emissive, 0.0, None),
                         occlusion=np.clip(occlusion, 0.0, 1.0), normal=normal)


def _apply_material(m: Material, rows, uv, gbuffer, base, metallic, rough, emissive, occlusion, normal) -> None:
    base[rows] = m.base_color[:3]
    metallic[rows] = m.metallic
    rough[rows] = m.roughness
    emissive[rows] = m.emissive[:3]
    if uv is None:
        return
    if m.base_color_texture is not None:
        base[rows] *= sample_texture(m.base_color_texture, uv)[:, :3] if m.base_color_texture.shape[2] >= 3 else \
            sample_texture(m.base_color_texture, uv)[:, :1]
    if m.metallic_roughness_texture is not None and m.metallic_roughness_texture.shape[2] >= 3:
        mr = sample_texture(m.metallic_roughness_texture, uv)
        rough[rows] *= mr[:, 1]
        metallic[rows] *= mr[:, 2]
    if m.emissive_texture is not None:
        emissive[rows] *= sample_texture(m.emissive_texture, uv)[:, :3]
    if m.occlusion_texture is not None:
        occ = sample_texture(m.occlusion_texture, uv)[:, 0]
        occlusion[rows] = 1.0 + m.occlusion_strength * (occ - 1.0)
    if m.normal_texture is not None and gbuffer.tangent is not None and m.normal_texture.shape[2] >= 3:
        tn = sample_texture(m.normal_texture, uv)[:, :3] * 2.0 - 1.0
        tn[:, :2] *= m.normal_scale
        t = gbuffer.tangent[rows, :3]
        nrm = gbuffer.normal[rows]
        b = gbuffer.tangent[rows, 3:4] * np.cross(nrm, t)
        mapped = tn[:, :1] * t + tn[:, 1:2] * b + tn[:, 2:3] * nrm
        mapped /= np.maximum(np.linalg.norm(mapped, axis=1, keepdims=True), 1e-300)
        normal[rows] = bend_toward_viewer(mapped, gbuffer.view[rows])


# ----------------------------------------------------------------------------- probe lookups


def level_for(cube: Cubemap, roughness: np.ndarray) -> np.ndarray:
    """Fractional level whose roughness is ``roughness``, by the chain's own per-level roughness.

    Piecewise-linear inverse of ``cube.roughness`` (any monotone mapping the file records);
    without metadata the shared default of :func:`probetool.brdf.level_for_roughness`.
    """
    if cube.roughness is not None and len(cube.roughness) == cube.nlevels and cube.nlevels > 1:
        rl = np.asarray(cube.roughness, dtype=np.float64)
        return np.interp(roughness, rl, np.arange(cube.nlevels, dtype=np.float64))
    return np.asarray(brdf.level_for_roughness(roughness, cube.nlevels), dtype=np.float64)


class ProbeSampler:
    """The probe assets prepared for lookups: padded specular levels, mirror mips for ``fis``."""

    def __init__(self, specular: Cubemap, sh, dfg: DFGFunction, multiscatter_available: bool = False) -> None:
        for k, level in enumerate(specular.levels):
            bad = int(np.count_nonzero(~np.isfinite(level)))
            if bad:
                raise InputError(f"the specular cube has {bad} NaN/Inf sample(s) in level {k}; re-bake it")
        if not np.all(np.isfinite(shmod.as_coefficients(sh) if hasattr(shmod, "as_coefficients") else sh.coefficients)):
            raise InputError("the SH coefficients are not finite; re-bake them")
        self.specular = specular
        self.sh = sh
        self.dfg = dfg
        self.multiscatter_available = multiscatter_available
        self._atlas = CubeAtlas(specular.levels)
        self._mirror: CubeAtlas | None = None
        self._bright = None
        self._irradiance: CubeAtlas | None = None
        self._warned_blurred = False

    def radiance_level(self) -> np.ndarray:
        """The chain's first level as the environment's radiance (6, N, N, 3) float32 ≥ 0, for
        ``fis`` and the exact irradiance. A chain baked for a scene's roughness range
        (``bake --scene``) may start above roughness 0: that level is already GGX-blurred, which
        is said once."""
        roughness = self.specular.roughness
        if roughness and roughness[0] > 1e-6 and not self._warned_blurred:
            from probetool.log import warn

            warn("the specular chain starts at roughness %.3g, not at the mirror level: fis and the exact "
                 "irradiance read that blurred level as the radiance (bake without --scene for the mirror level)",
                 roughness[0])
            self._warned_blurred = True
        return np.maximum(self.specular.levels[0][..., :3].astype(np.float32), 0.0)

    def prefiltered(self, directions: np.ndarray, roughness: np.ndarray) -> np.ndarray:
        lod = level_for(self.specular, roughness)
        return self._atlas.sample_lod(directions, lod)[..., :3]

    def mirror_chain(self):
        """The mirror level split into a smooth part's mip chain (a :class:`FISChain`) and bright
        texels (:func:`probetool.prefilter.split_bright`'s ``BrightSources``, or None), for ``fis``."""
        if self._mirror is None:
            from probetool.prefilter import split_bright

            faces = self.radiance_level()
            faces, bright = split_bright(faces, max_texels=FIS_MAX_POINT_SOURCES)
            self._bright = bright if bright.count else None
            self._mirror = FISChain(faces)
        return self._mirror, self._bright

    def irradiance(self, normals: np.ndarray) -> np.ndarray:
        """E(n) from the SH coefficients (their truncation error included)."""
        return np.maximum(np.asarray(shmod.evaluate_irradiance(self.sh, normals), dtype=np.float64)[..., :3], 0.0)

    def exact_irradiance(self, normals: np.ndarray) -> np.ndarray:
        """E(n) without truncation: a cube of the brute-force cosine convolution
        Σ_k L_k Ω_k max(0, n·ω_k) (:func:`probetool.sh.brute_force_irradiance`) of the mirror
        level, box-filtered to at most :data:`IRRADIANCE_SOURCE_SIZE`² (solid-angle-weighted, so
        Σ L Ω is exact), normalised by the same sum over a constant 1 (so a furnace is exact), at
        :data:`IRRADIANCE_SIZE`² per face, looked up bilinearly; built once."""
        if self._irradiance is None:
            from probetool.cubemap import downsample_faces

            faces = self.radiance_level()
            while faces.shape[1] > IRRADIANCE_SOURCE_SIZE and faces.shape[1] % 2 == 0:
                faces = downsample_faces(faces)
            directions, weights, values = shmod.cubemap_samples(faces)
            size = min(IRRADIANCE_SIZE, faces.shape[1])
            normals_grid = sphere.cube_texel_directions(size)
            normals_flat = normals_grid.reshape(-1, 3)
            cube = shmod.brute_force_irradiance(directions, weights, values, normals_flat)
            # Divide by the same sum over a constant 1 (π up to the texel-centre cosines at the
            # horizon): a furnace comes out exact and that discretisation bias cancels.
            ones = np.ones(values.shape[:-1] + (1,), dtype=values.dtype)
            furnace = shmod.brute_force_irradiance(directions, weights, ones, normals_flat)
            cube = cube * (np.pi / furnace)
            self._irradiance = CubeAtlas([cube.reshape(6, size, size, -1).astype(np.float32)])
        return np.maximum(self._irradiance.sample(np.asarray(normals), 0)[..., :3].astype(np.float64), 0.0)


# ----------------------------------------------------------------------------- shading


def shade(surface: SurfaceSample, view: np.ndarray, probe: ProbeSampler, options: ShadingOptions,
          specular_occlusion: np.ndarray | None = None, ambient_occlusion: np.ndarray | None = None,
          shadows: ShadowRays | None = None, pixel: np.ndarray | None = None, sample_pass: int = 0) -> ShadingResult:
    """Outgoing radiance (hits, 3) of each surface sample toward the viewer (module formulas).

    With ``options.shadows`` the ``shadows`` rays (one origin per surface sample) shadow the
    specular samples and point sources (:func:`fis_specular`) and scale E(n) by
    :func:`shadowed_irradiance_ratio`; the point sources' visibility is traced once here
    (:func:`point_source_visibility`) and serves both. ``pixel`` (one id per surface sample; needed by fis) and
    ``sample_pass`` (the sub-pixel pass) make the passes of a pixel strata of one sample sequence (module notes)."""
    if options.specular not in SPECULAR_MODES:
        raise InputError(f"unknown specular mode '{options.specular}' (use {' or '.join(SPECULAR_MODES)})")
    if options.shadows:
        if options.specular != "fis":
            raise InputError("shadows need --specular fis (the split sum has no per-direction samples to trace)")
        if shadows is None or len(shadows) != len(surface.normal):
            raise InputError("shadows need the mesh's shadow rays, one origin per surface sample")
    else:
        shadows = None
    if options.specular == "fis" and pixel is None:
        raise InputError("fis needs the pixel id of every surface sample (its sample rotation)")
    n = surface.normal
    point_visibility = None
    if shadows is not None:
        _, bright = probe.mirror_chain()
        if bright is not None:
            point_visibility = point_source_visibility(n, _point_lights(bright)[0], shadows)
    nv = np.clip(np.einsum("nc,nc->n", n, view), MIN_NDOTV, 1.0)
    r = surface.roughness
    base, metal = surface.base_color, surface.metallic[:, None]
    f0 = DIELECTRIC_F0 * (1.0 - metal) + base * metal
    c_diff = base * (1.0 - metal)
    ab = np.asarray(probe.dfg(nv, r), dtype=np.float64)
    a, b = ab[:, 0:1], ab[:, 1:2]
    albedo = f0 * a + b
    comp = 1.0 + f0 * (1.0 / np.maximum(a + b, 1e-6) - 1.0) if options.multiscatter else 1.0
    if options.specular == "split-sum":
        refl = 2.0 * nv[:, None] * n - view
        spec = probe.prefiltered(refl, r) * albedo * comp
    else:
        spec = fis_specular(n, view, r, f0, albedo, probe, options.fis_samples, options.seed, shadows=shadows,
                            pixel=pixel, sample_pass=sample_pass, point_visibility=point_visibility) * comp
    k_d = 1.0 - albedo * comp
    irradiance = probe.exact_irradiance(n) if options.diffuse_source() == "exact" else probe.irradiance(n)
    if shadows is not None:
        irradiance = irradiance * shadowed_irradiance_ratio(n, probe, shadows, options.shadow_diffuse_samples,
                                                            options.seed, pixel=pixel, sample_pass=sample_pass,
                                                            point_visibility=point_visibility)
    diffuse = c_diff * k_d * irradiance / np.pi
    occ = surface.occlusion[:, None]
    diffuse = diffuse * occ
    spec = spec * occ
    if ambient_occlusion is not None:
        diffuse = diffuse * ambient_occlusion[:, None]
    if specular_occlusion is not None:
        spec = spec * specular_occlusion[:, None]
    radiance = diffuse + spec + surface.emissive
    return ShadingResult(radiance=radiance, diffuse=diffuse, specular=spec)


def ggx_reflection_samples(n: np.ndarray, view: np.ndarray, roughness: np.ndarray, count: int, seed: int | None):
    """Per-hit GGX samples: directions l (hits, K, 3), n·l, v·h, n·h and pdf(l), from Hammersley
    points, Cranley–Patterson rotated per hit unless ``seed`` is None (then one set for all)."""
    u = brdf.hammersley(count)
    if seed is None:
        xi = np.broadcast_to(u[None], (len(n), count, 2))
    else:
        shifts = np.random.default_rng(seed).random((len(n), 1, 2))
        xi = np.mod(u[None] + shifts, 1.0)
    alpha = brdf.alpha_from_roughness(roughness)[:, None]
    h_local = brdf.sample_ggx_half_vector(xi[..., 0], xi[..., 1], alpha)
    h = brdf.local_to_world(h_local, n[:, None, :])
    vh = np.einsum("nkc,nc->nk", h, view)
    l_dir = 2.0 * vh[..., None] * h - view[:, None, :]
    nl = np.einsum("nkc,nc->nk", l_dir, n)
    nh = h_local[..., 2]
    pdf = brdf.ggx_pdf_reflected(nh, vh, alpha)
    return l_dir, nl, vh, nh, pdf


class FISChain:
    """The smooth mirror level's mip chain packed into one image, for per-sample trilinear lookups.

    Every level's padded faces (:meth:`probetool.cubemap.CubeAtlas.atlas`, the seamless
    neighbour borders) sit side by side in one four-channel float32 image (OpenCV's vector
    path), so the two bilinear taps of a trilinear lookup at per-sample fractional levels are
    two ``cv2.remap`` calls with per-sample coordinates and no grouping by level.
    """

    def __init__(self, faces: np.ndarray) -> None:
        faces = np.ascontiguousarray(faces, dtype=np.float32)
        if faces.shape[3] > 4:
            raise ValueError("FISChain holds at most four channels")
        atlas = CubeAtlas(build_mip_chain(faces))
        self.size = faces.shape[1]
        self.nlevels = atlas.nlevels
        self.nchannels = faces.shape[3]
        self.texel_solid_angle = 4.0 * np.pi / (6.0 * self.size * self.size)
        images = [atlas.atlas(k) for k in range(self.nlevels)]
        widths = [a.shape[1] + 1 for a in images]  # +1: a zero column between levels
        self.image = np.zeros((images[0].shape[0], sum(widths), 4), dtype=np.float32)
        offsets = np.concatenate([[0], np.cumsum(widths)[:-1]])
        for a, x0 in zip(images, offsets):
            self.image[:a.shape[0], x0:x0 + a.shape[1], :self.nchannels] = a
        self._x_offset = offsets.astype(np.float32)
        if any(a.shape[1] - 2 != self.size >> k for k, a in enumerate(images)):
            raise ValueError("FISChain needs a chain of halving levels")

    face_coordinates = staticmethod(sphere.direction_to_cube_components)

    def _coordinates(self, face, s, t, level):
        """Atlas pixel coordinates (texel centres at integers) of face coordinates in per-sample levels."""
        half = np.ldexp(np.float32(0.5 * self.size), -level).astype(np.float32, copy=False)
        centre = half + np.float32(0.5)
        last = half * np.float32(2.0) + np.float32(1.0)  # the far border texel
        x = np.minimum(np.maximum(s * half + centre, np.float32(0.0)), last)
        x += np.take(self._x_offset, level)
        y = np.minimum(np.maximum(t * half + centre, np.float32(0.0)), last)
        y += face * (last + np.float32(1.0))
        return x, y

    def taps(self, x, y, z, lod):
        """The two bilinear taps of a trilinear lookup of directions (components (M,) float32) at
        fractional levels lod (M,): (A, B, frac) with A, B (M, 4) and the result A + frac·(B − A)."""
        from probetool.sampling import remap_points

        face, s, t = self.face_coordinates(x, y, z)
        lod = np.minimum(np.maximum(lod, np.float32(0.0)), np.float32(self.nlevels - 1))
        lo = lod.astype(np.int32)
        frac = lod - lo
        a = remap_points(self.image, *self._coordinates(face, s, t, lo))
        if self.nlevels == 1:
            return a, a, np.zeros_like(frac)
        b = remap_points(self.image, *self._coordinates(face, s, t, np.minimum(lo + 1, self.nlevels - 1)))
        return a, b, frac

    def sample(self, directions: np.ndarray, lod) -> np.ndarray:
        """Trilinear lookup of directions (M, 3) at per-direction fractional levels (M,): (M, C) float32."""
        d = np.asarray(directions, dtype=np.float32)
        lod = np.broadcast_to(np.asarray(lod, dtype=np.float32), d.shape[:1])
        a, b, frac = self.taps(d[:, 0], d[:, 1], d[:, 2], lod)
        return (a + (b - a) * frac[:, None])[:, :self.nchannels]


FIS_BLOCK_SAMPLES = 1 << 16
"""Samples per work unit of :func:`fis_specular`: its float32 temporaries stay in cache."""


def worker_count() -> int:
    """Threads for the shading loops (numpy and OpenCV release the GIL): the cores this process may
    run on, at most 8."""
    import os

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(8, cores))


def parallel_blocks(function: Callable[[slice], None], count: int, block: int, workers: int | None = None) -> None:
    """Call ``function(slice)`` over [0, count) in blocks of ``block`` rows on a thread pool.

    Each call writes its own rows of a preallocated output, so the result does not depend
    on the number of threads or the order blocks finish in.
    """
    slices = [slice(start, min(start + block, count)) for start in range(0, count, block)]
    workers = worker_count() if workers is None else max(1, int(workers))
    if workers == 1 or len(slices) <= 1:
        for sl in slices:
            function(sl)
        return
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=workers) as pool:
        for _ in pool.map(function, slices):
            pass


def fis_specular(n: np.ndarray, view: np.ndarray, roughness: np.ndarray, f0: np.ndarray, albedo: np.ndarray,
                 probe: ProbeSampler, samples: int = 256, seed: int | None = 7, lod_bias: float = FIS_LOD_BIAS,
                 workers: int | None = None, shadows: ShadowRays | None = None, *, pixel: np.ndarray,
                 sample_pass: int = 0, point_visibility: np.ndarray | None = None) -> np.ndarray:
    """∫ L(l) f_spec(v, l) (n·l) dl by filtered importance sampling (module notes): (hits, 3).

    Ratio estimator: the directional albedo F0·A + B comes from the LUT (exact, noise-free)
    and the samples only distribute it, S = albedo · Σ w_i F_i L_i / Σ w_i F_i, which is
    consistent (→ the true integral as K grows) and exact in a furnace at any K.

    The K points are the Sobol block of ``sample_pass`` (:func:`pass_sample_set`; unrotated a
    (0, m, 2)-net for K = 2^m) shifted by the one toroidal shift of the row's ``pixel`` id
    (:func:`pixel_shifts` of ``seed``; None: no shift), the same for every pass, so the sub-pixel
    passes of a pixel are complementary blocks of one shifted (0, 2)-sequence (module notes); the
    azimuthal shift is applied as a rotation of the tangent frame. With
    q = 1 + (α² − 1)u₁ the GGX inverse CDF gives cos²θ_h = (1 − u₁)/q, sin²θ_h = α²u₁/q and
    D(h) = q²/(πα²) in closed form, so the source lod
    ½·log2(Ω_s/Ω_p) + bias with Ω_s = 1/(K pdf(l)) = 4πα²(v·h)/(K q² cos θ_h) costs one log2
    per sample. The weight V·4(n·l)(v·h)/(n·h) with the height-correlated V is
    2(n·l)(v·h)/(cos θ_h (n·l Λ_v + n·v Λ_l)), Λ_x = √(x²(1 − α²) + α²). Samples are processed
    in float32 blocks of about :data:`FIS_BLOCK_SAMPLES` on ``workers`` threads.

    With ``shadows`` each sample direction l_i is traced (all rays of a block in one Embree
    call) and S = albedo · Σ w_i F_i V_i L_i / Σ w_i F_i: an occluded sample adds no radiance
    but keeps its share of the albedo in the denominator, so an unoccluded pixel is unchanged
    and a fully occluded one is black. The rays are traced before the lookups, and a visible
    sample with an occluded neighbour (:func:`shadow_edge_samples`) reads its tap
    :data:`SHADOW_EDGE_SHARPENING` lod steps sharper, so its footprint does not reach past the
    occluder's edge (module notes). Point sources get one shadow ray per (hit, source): the
    visibility ``point_visibility`` (hits, B) of :func:`point_source_visibility` when the caller
    traced it already (:func:`shade` shares it with :func:`shadowed_irradiance_ratio`), else traced here.
    """
    chain, bright = probe.mirror_chain()
    n = np.asarray(n, dtype=np.float64)
    view = np.asarray(view, dtype=np.float64)
    count = len(n)
    k = int(samples)
    u, shifts, neighbour_table = _sample_plan(k, count, seed, pixel, sample_pass, stream=0)
    phi = 2.0 * np.pi * u[:, 1]
    cos_phi, sin_phi = np.cos(phi).astype(np.float32), np.sin(phi).astype(np.float32)
    lod_offset = 0.5 * np.log2(4.0 * np.pi / (k * chain.texel_solid_angle)) + lod_bias
    neighbours = neighbour_table() if shadows is not None else None
    out = np.empty((count, 3))

    def block(sl: slice) -> None:
        out[sl] = _fis_block(n[sl], view[sl], roughness[sl], f0[sl], albedo[sl], shifts[sl], u[:, 0], cos_phi,
                             sin_phi, lod_offset, chain, None if shadows is None else shadows.subset(sl), neighbours)

    parallel_blocks(block, count, max(1, FIS_BLOCK_SAMPLES // k), workers)
    if bright is not None:
        directions, power = _point_lights(bright)
        out += point_sources_specular(n, view, roughness, f0, directions, power, workers=workers, shadows=shadows,
                                      visibility=point_visibility)
    return out


def _fis_block(n, view, roughness, f0, albedo, shifts, u1_base, cos_phi, sin_phi, lod_offset: float,
               chain: FISChain, shadows: ShadowRays | None = None, neighbours: np.ndarray | None = None) -> np.ndarray:
    """:func:`fis_specular` for one block of P pixels (all K samples), float32 inside: (P, 3).

    Written for numpy's fast paths: (P, K) arrays with per-pixel (P, 1) factors, masks
    applied by multiplication (every masked value is finite by construction), and the
    trilinear blend folded into the weights (Σ w L = Σ w(1 − f) L_lo + Σ w f L_hi).
    """
    f32 = np.float32
    one = f32(1.0)
    p, k = len(n), u1_base.size
    a2_64 = np.square(np.maximum(brdf.alpha_from_roughness(roughness), brdf.MIN_ALPHA))
    t, b = brdf.tangent_frame(n)
    c0, s0 = np.cos(2.0 * np.pi * shifts[:, 1:2]), np.sin(2.0 * np.pi * shifts[:, 1:2])
    t, b = c0 * t + s0 * b, c0 * b - s0 * t
    nv64 = np.clip(np.einsum("nc,nc->n", n, view), MIN_NDOTV, 1.0)
    column = lambda x: np.ascontiguousarray(x, dtype=f32).reshape(p, 1)  # noqa: E731
    vx, vy, nv = column(np.einsum("nc,nc->n", t, view)), column(np.einsum("nc,nc->n", b, view)), column(nv64)
    a2, lam_v = column(a2_64), column(np.sqrt(nv64 * nv64 * (1.0 - a2_64) + a2_64))
    u1 = u1_base.astype(f32)[None, :] + column(shifts[:, 0])
    u1 -= u1 >= one
    one_u = one - u1
    inv_q = one / (one_u + a2 * u1)
    cos_h = np.sqrt(one_u * inv_q)
    sin_h = np.sqrt(a2 * u1 * inv_q)
    hx = sin_h * cos_phi
    hy = sin_h * sin_phi
    vh = hx * vx + hy * vy + cos_h * nv
    nl = f32(2.0) * vh * cos_h - nv
    ok = (nl > 0) & (vh > 0)
    nlc = np.maximum(nl, f32(0.0))
    vhc = np.minimum(np.maximum(vh, f32(1e-30)), one)
    denom = nlc * lam_v + nv * np.sqrt(nlc * nlc * (one - a2) + a2)
    w = f32(2.0) * nlc * vhc / (cos_h * denom)
    w *= ok
    with np.errstate(divide="ignore"):
        lod = np.log2((a2 * vhc) * (inv_q * inv_q) / cos_h)  # + log2(4π/(K Ω_p)) in lod_offset
    lod *= f32(0.5)
    lod += f32(lod_offset)
    two_vh = f32(2.0) * vh
    lx = two_vh * hx - vx
    ly = two_vh * hy - vy
    components = [lx * column(t[:, c]) + ly * column(b[:, c]) + nl * column(n[:, c]) for c in range(3)]
    visibility = None
    if shadows is not None:
        traced = w > 0
        visibility = shadows.visibility(np.stack(components, axis=-1), mask=traced)
        if neighbours is not None:
            lod -= f32(SHADOW_EDGE_SHARPENING) * shadow_edge_samples(visibility > 0, traced, neighbours)
    tap_lo, tap_hi, frac = chain.taps(*(c.reshape(-1) for c in components), lod.reshape(-1))
    frac = frac.reshape(p, k)
    fc = one - vhc
    fc = fc * fc * fc * fc * fc
    weights = np.empty((p, 2, k), dtype=f32)
    np.multiply(w, one - fc, out=weights[:, 0])  # the F0 part of F = F0 (1 − Fc) + Fc
    np.multiply(w, fc, out=weights[:, 1])
    totals = weights.sum(axis=2, dtype=np.float64)
    if visibility is not None:
        weights *= visibility[:, None, :]
    sums = np.matmul(weights * (one - frac)[:, None, :], tap_lo.reshape(p, k, 4))
    sums += np.matmul(weights * frac[:, None, :], tap_hi.reshape(p, k, 4))
    sums = sums[..., :3].astype(np.float64)
    numerator = f0 * sums[:, 0] + sums[:, 1]
    total = f0 * totals[:, :1] + totals[:, 1:]
    fallback = tap_lo.reshape(p, k, 4)[:, 0, :3].astype(np.float64)
    return albedo * np.divide(numerator, total, out=fallback, where=total > 0)


def _point_lights(bright) -> tuple[np.ndarray, np.ndarray]:
    """Directions (B, 3) and power L·Ω (B, C) of the texels :func:`probetool.prefilter.split_bright` split off."""
    directions, power = bright.points(1)
    return np.asarray(directions, dtype=np.float64), np.asarray(power, dtype=np.float64)


def point_sources_specular(n: np.ndarray, view: np.ndarray, roughness: np.ndarray, f0: np.ndarray,
                           directions: np.ndarray, power: np.ndarray, chunk: int = 1024,
                           workers: int | None = None, shadows: ShadowRays | None = None,
                           visibility: np.ndarray | None = None) -> np.ndarray:
    """Σ_i P_i · D(h_i)·V(v, l_i)·F(v·h_i)·(n·l_i)⁺ — the exact GGX response to distant point
    lights of power P_i (radiance × solid angle) in directions l_i: (hits, 3). Blocks of
    ``chunk`` hits on ``workers`` threads. Each term is multiplied by the visibility of l_i from the
    hit: ``visibility`` (hits, B) as from :func:`point_source_visibility`, or with ``shadows`` traced
    here by that function (one shadow ray per (hit, source) with n·l_i > 0)."""
    out = np.zeros((len(n), 3))
    power = np.asarray(power, dtype=np.float64)[:, :3]
    directions = np.asarray(directions, dtype=np.float64)
    if visibility is None and shadows is not None:
        visibility = point_source_visibility(n, directions, shadows)

    def block(sl: slice) -> None:
        nn, vv = n[sl], view[sl]
        alpha = brdf.alpha_from_roughness(roughness[sl])[:, None]
        nl = nn @ directions.T
        nv = np.clip(np.einsum("nc,nc->n", nn, vv), MIN_NDOTV, 1.0)[:, None]
        # h = (l + v)/|l + v| with |l + v|² = 2 + 2 v·l, so n·h and v·h need only the dot products.
        vl = vv @ directions.T
        inv_len = 1.0 / np.sqrt(np.maximum(2.0 + 2.0 * vl, 1e-300))
        nh = (nl + np.einsum("nc,nc->n", nn, vv)[:, None]) * inv_len
        vh = (vl + 1.0) * inv_len
        weight = brdf.ggx_d(nh, alpha) * brdf.smith_visibility_height_correlated(nv, nl, alpha) * np.maximum(nl, 0.0)
        if visibility is not None:
            weight = weight * visibility[sl]
        fc = (1.0 - np.clip(vh, 0.0, 1.0)) ** 5
        # F = F0 (1 − Fc) + Fc: Σ_i P_i w_i F_i = F0 ⊙ Σ P_i w_i (1 − Fc_i) + Σ P_i w_i Fc_i.
        out[sl] = f0[sl] * ((weight * (1.0 - fc)) @ power) + (weight * fc) @ power

    parallel_blocks(block, len(n), chunk, workers)
    return out


POINT_VISIBILITY_BLOCK = 1 << 18
"""(hit, source) pairs per Embree call of :func:`point_source_visibility` (bounds its temporaries)."""


def point_source_visibility(n: np.ndarray, directions: np.ndarray, shadows: ShadowRays) -> np.ndarray:
    """Visibility (P, B) float64 of B distant point sources in ``directions`` (B, 3) from the P shadow-ray
    origins with shading normals ``n`` (P, 3): one ray per (hit, source) with n·l > 0, 0 for the others
    (no term of :func:`point_sources_specular` or :func:`shadowed_irradiance_ratio` uses them). Traced in
    blocks of about :data:`POINT_VISIBILITY_BLOCK` pairs."""
    n = np.asarray(n, dtype=np.float64)
    directions = np.asarray(directions, dtype=np.float64)
    out = np.zeros((len(shadows), len(directions)))
    step = max(1, POINT_VISIBILITY_BLOCK // max(1, len(directions)))
    for start in range(0, len(shadows), step):
        sl = slice(start, start + step)
        part = shadows.subset(sl)
        d = np.broadcast_to(directions[None, :, :], (len(part),) + directions.shape)
        out[sl] = part.visibility(d, mask=n[sl] @ directions.T > 0)
    return out


@functools.lru_cache(maxsize=64)
def pass_sample_set(count: int, sample_pass: int = 0) -> np.ndarray:
    """The K = ``count`` 2-D sample points of sub-pixel pass ``sample_pass``: points [pK, (p + 1)K) of
    :func:`sobol_2d` (read-only). For K = 2^m each pass is a (0, m, 2)-net and passes 0…S − 1 together
    the first S·K points of the sequence."""
    points = sobol_2d(np.arange(sample_pass * count, (sample_pass + 1) * count))
    points.setflags(write=False)
    return points


def _sample_plan(count: int, n: int, seed: int | None, pixel, sample_pass: int, stream: int):
    """(points (K, 2), shifts (n, 2), neighbour table) of one fis/irradiance call: the pass's Sobol block
    and the toroidal shifts of the rows' ``pixel`` ids (none when ``seed`` is None)."""
    points = pass_sample_set(count, int(sample_pass))
    shifts = np.zeros((n, 2)) if seed is None else pixel_shifts(pixel, seed, stream)
    return points, shifts, lambda: _pass_neighbours(count, int(sample_pass))


@functools.lru_cache(maxsize=64)
def _pass_neighbours(count: int, sample_pass: int) -> np.ndarray:
    table = point_set_neighbours(pass_sample_set(count, sample_pass))
    table.setflags(write=False)
    return table


def point_set_neighbours(points: np.ndarray, count: int = SHADOW_EDGE_NEIGHBOURS) -> np.ndarray:
    """Indices (K, m) of each point's m = min(count, K − 1) nearest other points of a 2-D point set
    in [0, 1)² on the unit torus. A Cranley–Patterson rotation is a shift on the torus, so the
    neighbours of the rotated set are the same indices: one table serves every pixel."""
    points = np.asarray(points, dtype=np.float64)
    k = len(points)
    m = max(0, min(int(count), k - 1))
    out = np.empty((k, m), dtype=np.int64)
    if m == 0:
        return out
    for start in range(0, k, 256):
        rows = points[start:start + 256]
        d = np.abs(rows[:, None, :] - points[None, :, :])
        d = np.minimum(d, 1.0 - d)
        dist = np.einsum("ikc,ikc->ik", d, d)
        dist[np.arange(len(rows)), np.arange(start, start + len(rows))] = np.inf
        out[start:start + len(rows)] = np.argpartition(dist, m - 1, axis=1)[:, :m]
    return out


def shadow_edge_samples(visible: np.ndarray, traced: np.ndarray, neighbours: np.ndarray) -> np.ndarray:
    """(P, K) bool: the samples that are visible and have a traced, occluded sample among their
    ``neighbours`` ((K, m) indices into the sample set): their footprint straddles an occluder's edge."""
    visible = np.asarray(visible, dtype=bool)
    if neighbours.shape[1] == 0:
        return np.zeros_like(visible)
    blocked = np.asarray(traced, dtype=bool) & ~visible
    return visible & blocked[:, neighbours].any(axis=2)


SHADOW_BLOCK_SAMPLES = 1 << 16
"""Samples per work unit of :func:`shadowed_irradiance_ratio`."""


def shadowed_irradiance_ratio(n: np.ndarray, probe: ProbeSampler, shadows: ShadowRays, samples: int = 64,
                              seed: int | None = 7, lod_bias: float = FIS_LOD_BIAS,
                              workers: int | None = None, *, pixel: np.ndarray,
                              sample_pass: int = 0, point_visibility: np.ndarray | None = None) -> np.ndarray:
    """The shadowed fraction of E(n), per channel: (hits, 3) in [0, 1], 1 where nothing is occluded.

    E(n) = ∫ L(l)(n·l)⁺ dl splits into the smooth mirror level of :meth:`ProbeSampler.mirror_chain`
    and its bright point sources (P_b, l_b). With K cosine-distributed directions l_k
    (pdf = cos θ/π, Malley's method on the points of :func:`fis_specular`: the Sobol block of
    ``sample_pass`` shifted per ``pixel`` id; each tap pre-filtered at lod = ½·log2(Ω_s/Ω_p) + bias,
    Ω_s = π/(K cos θ_k), as there) and visibility V::

        ratio = (π/K Σ_k V_k L_k + Σ_b V_b P_b (n·l_b)⁺) / (π/K Σ_k L_k + Σ_b P_b (n·l_b)⁺)

    a ratio estimator: multiplied into the exact (or SH) irradiance it reproduces it exactly when
    every ray escapes, and in a constant environment it is the cosine-weighted visible fraction.
    Visible samples with an occluded neighbour read their taps :data:`SHADOW_EDGE_SHARPENING` lod
    steps sharper (both sums use the same taps), as in :func:`fis_specular`. V_b is ``point_visibility``
    (hits, B) when given (:func:`shade` traces it once for this and :func:`fis_specular`), else
    :func:`point_source_visibility` traced here.
    """
    chain, bright = probe.mirror_chain()
    n = np.asarray(n, dtype=np.float64)
    count, k = len(n), max(1, int(samples))
    u, shifts, neighbour_table = _sample_plan(k, count, seed, pixel, sample_pass, stream=0x5AD0)
    lod_offset = 0.5 * np.log2(np.pi / (k * chain.texel_solid_angle)) + lod_bias
    neighbours = neighbour_table()
    if bright is not None:
        light_dirs, light_power = _point_lights(bright)
        light_power = light_power[:, :3]
        if point_visibility is None:
            point_visibility = point_source_visibility(n, light_dirs, shadows)
    out = np.ones((count, 3))

    def block(sl: slice) -> None:
        nn = n[sl]
        dirs, cos_t = brdf.cosine_directions(np.mod(u[None] + shifts[sl, None, :], 1.0), nn[:, None, :])
        vis = shadows.subset(sl).visibility(dirs)
        lod = 0.5 * np.log2(1.0 / np.maximum(cos_t, 1e-6)) + lod_offset
        lod -= SHADOW_EDGE_SHARPENING * shadow_edge_samples(vis > 0, np.ones(vis.shape, dtype=bool), neighbours)
        radiance = chain.sample(dirs.reshape(-1, 3), lod.reshape(-1)).astype(np.float64)[:, :3].reshape(len(nn), k, 3)
        vis = vis.astype(np.float64)
        total = radiance.sum(axis=1) * (np.pi / k)
        seen = (radiance * vis[..., None]).sum(axis=1) * (np.pi / k)
        if bright is not None:
            cos_b = np.maximum(nn @ light_dirs.T, 0.0)
            total = total + cos_b @ light_power
            seen = seen + (cos_b * point_visibility[sl]) @ light_power
        out[sl] = np.divide(seen, total, out=np.ones_like(seen), where=total > 0)

    parallel_blocks(block, count, max(1, SHADOW_BLOCK_SAMPLES // k), workers)
    return np.clip(out, 0.0, 1.0)


def specular_occlusion_traced(caster, gbuffer: GBuffer, surface: SurfaceSample, samples: int = 16, seed: int = 11):
    """Ray-traced specular occlusion: the BRDF-weighted fraction of GGX reflection samples that
    reach the environment, Σ w·V / Σ w with the same weights as :func:`fis_specular`. (hits,)."""
    from probetool.raycast import directional_visibility

    n, view = surface.normal, gbuffer.view
    l_dir, nl, vh, nh, _ = ggx_reflection_samples(n, view, surface.roughness, samples, seed)
    nv = np.clip(np.einsum("nc,nc->n", n, view), MIN_NDOTV, 1.0)
    alpha = brdf.alpha_from_roughness(surface.roughness)[:, None]
    ok = (nl > 0) & (vh > 0)
    w = np.where(ok, brdf.smith_visibility_height_correlated(nv[:, None], nl, alpha) * nl * vh / np.maximum(nh, 1e-12), 0.0)
    vis = directional_visibility(caster, gbuffer, np.where(ok[..., None], l_dir, n[:, None, :]))
    total = w.sum(axis=1)
    return np.where(total > 0, (w * vis).sum(axis=1) / np.maximum(total, 1e-300), 1.0)


# ----------------------------------------------------------------------------- the frame


BACKGROUNDS = ("env", "color", "transparent")


@dataclass
class RenderSettings:
    """Everything about a frame that is not the scene, camera or probe. ``shading.shadows`` (traced
    shadows in ``fis``) supersedes ``ao`` (ambient × specular occlusion), which is then not computed.
    ``subpixel_seed`` seeds the per-pixel scrambles of the sub-pixel positions
    (:func:`probetool.camera.pass_offsets`)."""

    spp: int = 1
    subpixel_seed: int = SUBPIXEL_SEED
    ao: bool = False
    ao_samples: int = 16
    specular_occlusion_samples: int = 16
    background: str = "env"
    background_color: tuple[float, float, float] = (0.0, 0.0, 0.0)
    shading: ShadingOptions = field(default_factory=ShadingOptions)


@dataclass
class RenderResult:
    """Linear radiance (H, W, 3), coverage alpha (H, W), and per-pass numbers."""

    radiance: np.ndarray
    alpha: np.ndarray
    stats: dict[str, Any]

    def rgba(self, premultiplied: bool = True) -> np.ndarray:
        """(H, W, 4): premultiplied (EXR convention) or straight (PNG) colour with alpha."""
        rgb = self.radiance
        if not premultiplied:
            a = self.alpha[..., None]
            rgb = np.divide(rgb, a, out=np.zeros_like(rgb), where=a > 0)
        return np.concatenate([rgb, self.alpha[..., None]], axis=2)


def render_scene(scene: Scene, camera, probe: ProbeSampler, settings: RenderSettings,
                 background: Cubemap | None = None, progress=None) -> RenderResult:
    """Ray-cast and shade ``settings.spp`` samples per pixel; average them (a box filter). Pass k casts
    every pixel's k-th sub-pixel position (:func:`probetool.camera.pass_offsets`: an Owen-scrambled
    Sobol net per pixel) and shades it with the k-th block of the pixel's fis sample sequence.

    Misses see the background: the environment cube (``background``, else the probe's
    mirror level) in the ray direction, a constant colour, or nothing (alpha 0). With
    ``transparent`` the radiance is premultiplied by coverage.
    """
    import time

    if settings.background not in BACKGROUNDS:
        raise InputError(f"unknown background '{settings.background}' (use env, color:R,G,B or transparent)")
    timings = {"raycast": 0.0, "materials": 0.0, "shading": 0.0, "occlusion": 0.0, "background": 0.0}
    t0 = time.perf_counter()
    caster = raycast.RayCaster(scene)
    timings["bvh"] = time.perf_counter() - t0
    h, w = camera.height, camera.width
    origin = camera.position
    spp = check_spp(settings.spp)
    jj, ii = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    total = np.zeros((h * w, 3))
    coverage = np.zeros(h * w)
    env = background if background is not None else probe.specular
    env_atlas = None
    hits = 0
    for k in range(spp):
        t = time.perf_counter()
        offset = pass_offsets(spp, k, w, h, seed=settings.subpixel_seed)
        dirs = camera.ray_directions(jj + offset[..., 0], ii + offset[..., 1]).reshape(-1, 3)
        gb = raycast.trace_gbuffer(caster, origin, dirs)
        timings["raycast"] += time.perf_counter() - t
        hits += gb.hits
        if gb.hits:
            t = time.perf_counter()
            surface = evaluate_materials(scene, gb)
            timings["materials"] += time.perf_counter() - t
            ao = so = shadow_rays = None
            if settings.shading.shadows:
                shadow_rays = raycast.ShadowRays.from_gbuffer(caster, gb)
            elif settings.ao:
                t = time.perf_counter()
                ao = raycast.ambient_occlusion(caster, gb, settings.ao_samples, seed=101 + k)
                so = specular_occlusion_traced(caster, gb, surface, settings.specular_occlusion_samples, seed=202 + k)
                timings["occlusion"] += time.perf_counter() - t
            t = time.perf_counter()
            # Pass k shades with the k-th block of the pixel's sample sequence: the passes are strata.
            shaded = shade(surface, gb.view, probe, settings.shading, specular_occlusion=so, ambient_occlusion=ao,
                           shadows=shadow_rays, pixel=gb.index, sample_pass=k)
            timings["shading"] += time.perf_counter() - t
            total[gb.index] += shaded.radiance
            coverage[gb.index] += 1.0
        miss = np.ones(h * w, dtype=bool)
        miss[gb.index] = False
        if settings.background == "env" and miss.any():
            t = time.perf_counter()
            if env_atlas is None:
                env_atlas = CubeAtlas(env.levels[:1])
            total[miss] += env_atlas.sample(dirs[miss], 0).astype(np.float64)[:, :3]
            timings["background"] += time.perf_counter() - t
        elif settings.background == "color":
            total[miss] += np.asarray(settings.background_color, dtype=np.float64)
        if progress is not None:
            progress.update(1)
    n = float(spp)
    radiance = (total / n).reshape(h, w, 3)
    alpha = (coverage / n).reshape(h, w)
    if settings.background != "transparent":
        alpha = np.ones_like(alpha)
    stats = {"width": w, "height": h, "spp": int(n), "triangles": int(len(scene.faces)),
             "hit_fraction": hits / (n * h * w), "seconds": {k: round(v, 4) for k, v in timings.items()}}
    return RenderResult(radiance=radiance, alpha=alpha, stats=stats)
