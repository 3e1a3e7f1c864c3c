"""Conversions between environment mappings: lat-long, angular, mirror ball and cube maps.

Every conversion is a *gather*: each output texel is the average of the source radiance
over the texel's footprint on the sphere, L_out = ∫_texel L dω / Ω_texel, estimated with a
grid of taps inside the texel, each tap a bilinear lookup in a source level chosen so that
taps are at most ``spacing`` source texels apart (supersampled texture filtering, Heckbert
1989, "Fundamentals of Texture Mapping and Image Warping"; mip maps, Williams 1983,
"Pyramidal Parametrics"; rip maps for the lat-long poles; the minor axis picks the level
of anisotropic footprints, as in GPU anisotropic filtering, up to 16:1).

The footprint of a texel is measured from the exact source positions of its four
corners, so the local Jacobian of the mapping (the 1/√(1−ρ²) squeeze of the mirror-ball
rim, the 1/sin θ stretch of lat-long rows) sets the tap count; taps are placed by
bilinear interpolation of the corners. Texels where that model fails (a pole of the
lat-long map, the −Z point of a disc map, the rim of a disc output) are detected by the
mismatch of their diagonals and tapped exactly.

Energy: a bilinear gather integrates a few very bright texels (a sun) only to within a
few per cent. The brightest source texels are therefore split: their radiance above a
threshold is splatted into the output with the bilinear kernel (the gather's adjoint,
so it looks the same), sharing each splat point among the four output texels around
it, which carries their power over exactly.

Mirror-ball sources need care at the rim, where the mirror ball squeezes
the last ~10° around −Z into two texels of radius. Bilinear tents are conservative only
where they lie inside the disc; a texel crossed by the rim holds the mean over its valid
sliver, far from its centre. Renormalising bilinear taps by the interpolated coverage
(the usual fix) keeps constants constant but gives such texels half their weight and
their inner neighbours too much: 1.3e-3 of ∫L dω on a real interior probe (an angular
map's rim holds almost no solid angle, dω/dA → 0, and keeps that scheme). So the rim
band (texels whose tent leaves the disc) gets its own kernels, K_j = (1 − U)·α_j·tent_j /
Σ_k α_k·tent_k with U the sum of the inner texels' tents: a partition of unity with the
inner tents for any α, and α fitted once per size (Sinkhorn matrix scaling) so that
∫K_j dω is the texel's exact solid angle (disc ∩ texel area, in closed form). Taps
combine the band's channels per tap (:meth:`_ImageSource.combine_taps`). Two more rules
keep the gather honest there: chords of the arc-shaped footprints bow inward, moving
weight between rings degrees apart, so footprints that bow off their bilinear quad by
more than ``BOW_LIMIT`` texels take exact taps; and taps stay in levels whose filter
does not reach the rim.

Consequences: shrinking does not alias; enlarging or same-size conversion uses one
bilinear tap (blur ≤ one source texel; a 90° rotation of a cube is an exact face
permutation); ∫L dω is preserved to ~1e-4 on real probes, from any mapping
(``docs/benchmarks/maps.md``). Longitude wraps, lat-long rows continue across the poles,
cube faces are sampled through a border copied from their neighbours (no seams). An
alpha channel on the source is a validity mask: colours average valid samples only and
alpha becomes the valid fraction.

Speed: the work splits into a *plan* that depends only on the geometry (source mapping and
size, whether a mirror ball's rim band has its own channels, output mapping and size,
rotation, spacing) and a cheap pass over the pixels. The
plan maps the texel corners, chooses levels and tap grids, sorts texels into groups of
equal (level, tap grid) so every group is a contiguous slice, and stores every tap's
coordinates in its level image (float32); running it is one OpenCV ``remap`` per group
and a box mean. Plans are cached (``PLAN_CACHE_BYTES``, :func:`clear_plan_cache`), so
repeated conversions at the same sizes skip the geometry. The output is cut into row
bands that run on a thread pool (numpy and OpenCV release the GIL); results do not
depend on the thread count.

Conventions (mappings, face table, rotation) are those of :mod:`probetool.sphere`.
"""

from __future__ import annotations

import functools
import os
import threading
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from probetool import sphere
from probetool.cubemap import Cubemap, downsample_faces, pad_faces
from probetool.errors import InputError
from probetool.image import HDRImage, default_channel_names
from probetool.sampling import remap_points, resize_area

MAPPINGS = ("latlong", "angular", "mirrorball", "cube")
DISC_MAPPINGS = ("angular", "mirrorball")

# Names other tools and the OpenEXR header use for the same mappings.
_MAPPING_ALIASES = {
    "latlong": "latlong", "lat-long": "latlong", "equirect": "latlong", "equirectangular": "latlong",
    "latlong environment": "latlong", "0": "latlong",
    "angular": "angular", "angularmap": "angular", "probe": "angular",
    "mirrorball": "mirrorball", "mirror-ball": "mirrorball", "ball": "mirrorball", "chrome": "mirrorball",
    "cube": "cube", "cubemap": "cube", "cubeface environment": "cube", "1": "cube",
}


def canonical_mapping(name: str) -> str:
    """The probetool name of a mapping given any of its usual spellings."""
    key = str(name).strip().lower()
    if key not in _MAPPING_ALIASES:
        raise InputError(f"unknown mapping '{name}' (use one of {', '.join(MAPPINGS)})")
    return _MAPPING_ALIASES[key]


@dataclass
class Environment:
    """An environment map in one of the four mappings.

    ``image`` holds the pixels of a lat-long, angular or mirror-ball map; ``cubemap``
    those of a cube map (``mapping == 'cube'``). ``metadata`` carries what the source
    file said (its path, detected cube layout, attributes).
    """

    mapping: str
    image: HDRImage | None = None
    cubemap: Cubemap | None = None
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.mapping = canonical_mapping(self.mapping)
        if self.mapping == "cube":
            if self.cubemap is None:
                raise ValueError("a cube environment needs a cubemap")
        elif self.image is None:
            raise ValueError(f"a {self.mapping} environment needs an image")

    @property
    def nchannels(self) -> int:
        return self.cubemap.nchannels if self.mapping == "cube" else self.image.nchannels

    @property
    def has_alpha(self) -> bool:
        return self.nchannels in (2, 4)

    @property
    def pixels(self) -> np.ndarray:
        """The raw array: (6, N, N, C) faces for a cube, (H, W, C) otherwise."""
        return self.cubemap.faces if self.mapping == "cube" else self.image.pixels


# ----------------------------------------------------------------------------- detection and reading


def detect_mapping(image: HDRImage, mapping: str | None = None) -> tuple[str, str | None]:
    """(mapping, cube layout) of an image: the explicit ``mapping``, else the file's own tag
    (OpenEXR ``envmap`` attribute, probetool ``envmap`` metadata), else the aspect ratio
    (see :func:`mapping_from_shape`)."""
    tag = _mapping_tag(image) if mapping is None else None
    return mapping_from_shape(image.width, image.height, mapping or tag, _name(image),
                              cube_layout=image.metadata.get("cube_layout"))


def mapping_from_shape(width: int, height: int, mapping: str | None = None, name: str = "image",
                       cube_layout: str | None = None) -> tuple[str, str | None]:
    """(mapping, cube layout) from a claimed or tagged ``mapping`` and the image shape.

    2:1 → latlong; 1:6 → cube (OpenEXR ``envmap`` strip); 6:1 → cube ``hstrip``;
    4:3 → ``hcross``; 3:4 → ``vcross``. A square image is angular or mirror ball and
    cannot be told apart: an :class:`InputError` asks for ``--from``. A claimed mapping
    that contradicts the shape is an error too.
    """
    from probetool import cube_io

    w, h = width, height
    layout = cube_io.layout_of_shape(w, h)
    if mapping is not None:
        mapping = canonical_mapping(mapping)
        if mapping == "latlong" and w != 2 * h:
            raise InputError(f"{name}: a lat-long map must be 2:1, this image is {w}×{h}")
        if mapping in DISC_MAPPINGS and w != h:
            raise InputError(f"{name}: an {mapping} map must be square, this image is {w}×{h}")
        if mapping == "cube":
            layout = cube_layout if cube_layout in cube_io.IMAGE_LAYOUTS else layout
            if layout is None:
                raise InputError(f"{name}: a {w}×{h} image is not a cube layout "
                                 "(expected 1:6 envmap, 6:1 hstrip, 4:3 hcross or 3:4 vcross)")
        return mapping, (layout if mapping == "cube" else None)
    if w == 2 * h:
        return "latlong", None
    if layout is not None:
        return "cube", layout
    if w == h:
        raise InputError(f"{name}: a square image may be an angular map or a mirror ball; "
                         "say which with --from angular or --from mirrorball")
    raise InputError(f"{name}: cannot tell the mapping of a {w}×{h} image "
                     "(2:1 lat-long, 1:6/6:1/4:3/3:4 cube, square disc); give --from")


def _mapping_tag(image: HDRImage) -> str | None:
    attrs = image.metadata.get("attributes", {}) or {}
    for value in (image.metadata.get("envmap"), attrs.get("envmap"), attrs.get("probetool:envmap"),
                  attrs.get("textureformat")):
        if value is None:
            continue
        text = str(value).strip().lower()
        if text in _MAPPING_ALIASES:
            return _MAPPING_ALIASES[text]
    return None


def _name(image: HDRImage) -> str:
    return image.path or "image"


def read_environment(path: str | Path, mapping: str | None = None, layout: str | None = None) -> Environment:
    """Read an environment map from a file and detect its mapping.

    ``.ktx2`` files are cube textures; ``NAME_px.ext`` (or ``NAME.ext`` when only the six
    ``NAME_px/nx/py/ny/pz/nz.ext`` files exist) is a ``faces`` cube; other images go
    through :func:`detect_mapping`.
    """
    from probetool import cube_io
    from probetool.image_io import read_image

    path = Path(path)
    if mapping is not None:
        mapping = canonical_mapping(mapping)
    faces_base = cube_io.faces_base(path)
    one_of_six = faces_base is not None and (not path.exists() or path != faces_base)
    if path.suffix.lower() == ".ktx2" or layout == "faces" or (one_of_six and mapping in (None, "cube")):
        if mapping not in (None, "cube"):
            raise InputError(f"{path}: a cube file cannot be read as {mapping}")
        cube = cube_io.read_cubemap(path, layout=layout)
        return Environment("cube", cubemap=cube, metadata={"path": str(path), "layout": cube.metadata.get("layout")})
    image = read_image(path)
    if layout is not None and layout in cube_io.IMAGE_LAYOUTS:
        mapping = "cube"
        image.metadata["cube_layout"] = layout
    mapping, found_layout = detect_mapping(image, mapping)
    if mapping == "cube":
        cube = cube_io.image_to_cubemap(image, found_layout)
        return Environment("cube", cubemap=cube, metadata={"path": str(path), "layout": found_layout})
    return Environment(mapping, image=our_orientation(image, mapping), metadata={"path": str(path)})


def our_orientation(image: HDRImage, mapping: str = "latlong") -> HDRImage:
    """``image`` (a ``mapping`` map) in probetool's orientation. A lat-long map tagged with OpenEXR's
    typed ``envmap = latlong`` is in OpenEXR's orientation (``ImfEnvmap.h``): turned into ours
    (:func:`probetool.sphere.latlong_from_openexr`; its metadata then says so, so it is turned
    once). Any other image is returned as it is. The one place that decides the turn."""
    if mapping != "latlong" or image.metadata.get("envmap_orientation") != "openexr":
        return image
    from probetool.log import info

    info("%s: OpenEXR lat-long orientation (image centre +Z): turned 180° about +Y into probetool's",
         image.path or "image")
    return image.with_pixels(sphere.latlong_from_openexr(image.pixels), channels=image.channels,
                             envmap_orientation="probetool")


def as_environment(env: Environment | HDRImage | Cubemap, mapping: str | None = None) -> Environment:
    """Wrap an image or cube (as handed over in a chain) as an :class:`Environment`."""
    if isinstance(env, Environment):
        if mapping is not None and canonical_mapping(mapping) != env.mapping:
            raise InputError(f"the environment is a {env.mapping} map, not {mapping}")
        return env
    if isinstance(env, Cubemap):
        return Environment("cube", cubemap=env)
    if isinstance(env, HDRImage):
        found, layout = detect_mapping(env, mapping)
        if found == "cube":
            from probetool import cube_io

            return Environment("cube", cubemap=cube_io.image_to_cubemap(env, layout))
        return Environment(found, image=our_orientation(env, found))
    raise TypeError(f"not an environment: {type(env).__name__}")


# ----------------------------------------------------------------------------- solid angles and energy


def texel_solid_angles(mapping: str, width: int, height: int | None = None) -> np.ndarray:
    """Solid angle of every texel of a map, broadcastable to its pixel grid.

    cube: (N, N) exact (one face, the same for all six); latlong: (H, 1) exact; disc maps:
    (S, S), the density dω/dA integrated over the part of each texel inside the disc
    (mirror ball: exact, 4 × the disc ∩ texel area; angular: 3×3 Gauss–Legendre inside,
    32×32 midpoint rule on texels crossed by the rim).
    """
    mapping = canonical_mapping(mapping)
    if mapping == "cube":
        return sphere.cube_texel_solid_angles(width)
    height = width if height is None else height
    if mapping == "latlong":
        return sphere.latlong_texel_solid_angles(width, height)
    return _disc_texel_integral(width, mapping)


def _disc_density(mapping: str):
    return sphere.angular_solid_angle_density if mapping == "angular" else sphere.mirrorball_solid_angle_density


def _disc_position(col, row, width: int, height: int):
    """Disc coordinates (a, b) of the centre of texel (row, col) of a width × height disc map
    (continuous indices welcome): a = 2(col + ½)/w − 1, b = 1 − 2(row + ½)/h."""
    return 2.0 * (col + 0.5) / width - 1.0, 1.0 - 2.0 * (row + 0.5) / height


def _abs_bounds(lo, hi):
    """(nearest, farthest) |x| over the intervals between lo and hi (either order): the nearest
    is 0 where the interval holds 0."""
    return (np.where(lo * hi <= 0, 0.0, np.minimum(np.abs(lo), np.abs(hi))),
            np.maximum(np.abs(lo), np.abs(hi)))


def disc_rectangle_area(x0, x1, y0, y1) -> np.ndarray:
    """Exact area of the unit disc inside the rectangles [x0, x1] × [y0, y1] (x0 ≤ x1, y0 ≤ y1).

    Inclusion–exclusion over the corner quadrant areas Q(x, y) = area of the disc inside
    [0, x] × [0, y] (odd in x and in y); for x, y ≥ 0, with g(u) = ∫₀ᵘ √(1 − t²) dt =
    (u√(1 − u²) + asin u)/2 and u* = √(1 − y²) where the disc's edge meets height y,
    Q = y·min(x, u*) + g(x) − g(u*) when x > u*, else x·y (x, y clipped to [0, 1]).
    """
    def g(u):
        return 0.5 * (u * np.sqrt(np.maximum(1.0 - u * u, 0.0)) + np.arcsin(u))

    def quadrant(x, y):
        sign = np.sign(x) * np.sign(y)
        x, y = np.minimum(np.abs(x), 1.0), np.minimum(np.abs(y), 1.0)
        u_star = np.sqrt(np.maximum(1.0 - y * y, 0.0))
        return sign * np.where(x > u_star, y * u_star + g(x) - g(u_star), x * y)

    x0, x1, y0, y1 = (np.asarray(v, dtype=np.float64) for v in (x0, x1, y0, y1))
    area = quadrant(x1, y1) - quadrant(x0, y1) - quadrant(x1, y0) + quadrant(x0, y0)
    return np.maximum(area, 0.0)


@functools.lru_cache(maxsize=16)
def _disc_texel_integral(size: int, kind: str) -> np.ndarray:
    """∫ density dA over each texel of a size² disc map ((a, b) ∈ [−1, 1]², zero outside the disc).

    ``kind``: 'angular' or 'mirrorball' (dω/dA of that map) or 'coverage' (1 inside the
    disc: the texel's area fraction times its area). The mirror ball's density is the
    constant 4, so its texels and the coverage are exact disc ∩ texel areas
    (:func:`disc_rectangle_area`). Angular texels inside the disc use a 3×3 Gauss–Legendre
    rule (the density is smooth there), texels crossed by the rim a 32×32 midpoint rule of
    the clipped density (which vanishes at the rim). Cached; treat the result as read-only.
    """
    step = 2.0 / size
    edges = np.arange(size + 1) * step - 1.0
    near, far = _abs_bounds(edges[:-1], edges[1:])
    rho_min = np.hypot(near[:, None], near[None, :])
    rho_max = np.hypot(far[:, None], far[None, :])
    inside = rho_max <= 1.0
    crossed = (rho_min < 1.0) & ~inside
    if kind in ("coverage", "mirrorball"):
        area = disc_rectangle_area(edges[None, :-1], edges[None, 1:], edges[:-1, None], edges[1:, None])
        out = np.where(inside, step * step, np.where(crossed, area, 0.0))  # no rounding dust outside
        out = out * (4.0 if kind == "mirrorball" else 1.0)
        out.setflags(write=False)
        return out
    density = _disc_density(kind)
    out = np.zeros((size, size))
    nodes, weights = np.polynomial.legendre.leggauss(3)
    centres = edges[:-1] + 0.5 * step
    offsets = 0.5 * step * nodes
    for wi, oi in zip(weights, offsets):
        for wj, oj in zip(weights, offsets):
            rho = np.hypot(centres[None, :] + oj, centres[:, None] + oi)
            out += np.where(inside, 0.25 * wi * wj * density(np.minimum(rho, 1.0)), 0.0)
    out *= step * step
    rows, cols = np.nonzero(crossed)
    k = 32
    sub = (np.arange(k) + 0.5) / k * step
    for start in range(0, rows.size, 256):
        r, c = rows[start:start + 256], cols[start:start + 256]
        a = edges[c][:, None] + sub[None, :]
        b = edges[r][:, None] + sub[None, :]
        rho = np.hypot(a[:, None, :], b[:, :, None])
        out[r, c] = density(rho).mean(axis=(1, 2)) * step * step
    out.setflags(write=False)
    return out


def integrate(env: Environment | HDRImage | Cubemap, mapping: str | None = None) -> np.ndarray:
    """∫ L dω over the sphere of every colour channel (alpha excluded): shape (C,)."""
    env = as_environment(env, mapping)
    pixels = env.pixels.astype(np.float64)
    ncol = pixels.shape[-1] - (1 if env.has_alpha else 0)
    pixels = pixels[..., :ncol]
    if env.mapping == "cube":
        omega = sphere.cube_texel_solid_angles(pixels.shape[1])
        return np.einsum("fijc,ij->c", pixels, omega)
    h, w = pixels.shape[:2]
    omega = np.broadcast_to(texel_solid_angles(env.mapping, w, h), (h, w))
    return np.einsum("ijc,ij->c", pixels, omega)


# ----------------------------------------------------------------------------- sources


def _remap(src: np.ndarray, x: np.ndarray, y: np.ndarray, border: int) -> np.ndarray:
    """Bilinear lookup of 1-D coordinate arrays in an (H, W, C) float32 array: (n, C)."""
    return remap_points(src, x, y, border)


MAX_ANISOTROPY = 16.0
ONE_TAP = 1.01  # footprints up to this many source texels get one bilinear tap
RIM_MIN_THETA = 64  # θ points at least across a rim texel's tent (its kernel has sub-texel structure)
RIM_TAP_SPACING = 0.25  # tap spacing (× ``spacing``) on footprints within 3 texels of a mirror ball's rim
BOW_LIMIT = 0.005  # level texels a disc-source footprint may bow off its bilinear quad (else exact taps)


def _level(span: np.ndarray, max_taps: int, top: int) -> np.ndarray:
    """The coarsest level where ``span`` source texels need at most ``max_taps`` taps."""
    return np.clip(np.ceil(np.log2(np.maximum(span, 1e-12) / max_taps)), 0, top).astype(np.int16)


def _anisotropic_level(span_x, span_y, minor, max_taps, top) -> np.ndarray:
    """Level from the footprint's minor axis (major/16 at least), as anisotropic texture filtering
    does: thin footprints (the rim of a disc map) get many taps along their length instead
    of a blur across it."""
    major = np.maximum(span_x, span_y)
    return _level(np.maximum(minor, major / MAX_ANISOTROPY), max_taps, top)


class _Source:
    """A source map with premultiplied [L·m, m] values (m: validity) and a pyramid of levels.

    ``base`` is level 0; ``grid()`` views it as (planes, H, W, C+1) (2C+4 channels for a disc
    source with its rim band, see :meth:`_ImageSource.combine_taps`). ``texel_directions``
    maps continuous texel-edge coordinates (texel j spans [j, j+1]) to directions, for
    splitting source texels into sub-texels.
    """

    planes = 1
    mapping: str | None = None  # lat-long or disc mapping of an image source (None: a cube)
    rim_channels = False  # the base holds a mirror ball's rim-band channels (see _ImageSource)
    period_x: float | None = None
    base: np.ndarray
    rim: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # disc rim band: (rows, cols, L·m)
    support: np.ndarray | None = None  # texels that cover any direction (None: all)

    def combine_taps(self, vals: np.ndarray) -> np.ndarray:
        return vals

    def plane_of(self, d: np.ndarray) -> np.ndarray:
        return np.zeros(d.shape[:-1], dtype=np.int8)

    def grid(self) -> np.ndarray:
        return self.base[None] if self.planes == 1 else self.base

    def texel_solid_angles(self) -> np.ndarray:
        raise NotImplementedError

    def texel_directions(self, plane: np.ndarray, px: np.ndarray, py: np.ndarray):
        raise NotImplementedError

    def texel_density(self, px: np.ndarray, py: np.ndarray) -> np.ndarray:
        raise NotImplementedError


class _ImageSource(_Source):
    """Lat-long or disc map. Coordinates: continuous level-0 pixel indices (texel centres at integers)."""

    PAD = 2

    def __init__(self, mapping: str, pixels: np.ndarray, alpha: bool, split_rim: bool = False):
        import cv2

        self.mapping = mapping
        self.h, self.w = pixels.shape[:2]
        colour = pixels[..., :-1] if alpha else pixels
        mask = pixels[..., -1:].astype(np.float32) if alpha else np.ones((self.h, self.w, 1), np.float32)
        mask = np.where(np.isfinite(mask), np.clip(mask, 0.0, 1.0), 0.0).astype(np.float32)
        self.ncolour = colour.shape[2]
        self.rim = None
        self.rim_channels = False
        if mapping in DISC_MAPPINGS:
            coverage = _disc_texel_integral(self.w, "coverage") / (2.0 / self.w) ** 2
            self.support = coverage > 0
        if mapping == "mirrorball" and split_rim:
            # Conservative reconstruction at the rim (see _rim_kernel_images): the gathered
            # texels keep their tents, the rim band fills the rest of a partition of unity.
            # (Not needed on an angular map: its rim holds almost no solid angle, dω/dA → 0.)
            # Channels: [L·m·inner (C), m·inner, α·L·m (C), α·m, α, inner], combined per tap.
            inner, alpha_image = _rim_kernel_images(self.w)
            nc = self.ncolour
            lm = colour * mask
            self.base = np.empty((self.h, self.w, 2 * nc + 4), dtype=np.float32)
            self.base[..., :nc] = lm * inner[..., None]
            self.base[..., nc] = mask[..., 0] * inner
            self.base[..., nc + 1:2 * nc + 1] = lm * alpha_image[..., None]
            self.base[..., 2 * nc + 1] = mask[..., 0] * alpha_image
            self.base[..., 2 * nc + 2] = alpha_image
            self.base[..., 2 * nc + 3] = inner
            rows, cols = np.nonzero(alpha_image > 0)
            self.rim = (rows, cols, lm[rows, cols].astype(np.float64))
            self.rim_channels = True
            self.support = inner > 0  # texels whose radiance the inner channels hold
        else:
            if mapping in DISC_MAPPINGS:  # point sampling: bilinear taps renormalised by the coverage
                mask = mask * coverage[..., None].astype(np.float32)
            self.base = np.empty((self.h, self.w, self.ncolour + 1), dtype=np.float32)
            if not alpha and mapping not in DISC_MAPPINGS:
                self.base[..., :-1] = colour
            else:
                np.multiply(colour, mask, out=self.base[..., :-1])
            self.base[..., -1:] = mask
        self.periodic = mapping == "latlong"
        self.period_x = float(self.w) if self.periodic else None
        self.border = cv2.BORDER_WRAP if self.periodic else cv2.BORDER_CONSTANT
        self.max_lx = int(np.floor(np.log2(self.w)))
        self.max_ly = int(np.floor(np.log2(self.h)))
        self._levels: dict[tuple[int, int], tuple[np.ndarray, int, int]] = {}
        self._raw: dict[tuple[int, int], np.ndarray] = {}
        self._parts: dict[tuple[int, int], list[np.ndarray]] = {}
        self._lock = threading.Lock()

    def texel_solid_angles(self) -> np.ndarray:
        return np.broadcast_to(texel_solid_angles(self.mapping, self.w, self.h), (self.h, self.w))[None]

    def texel_directions(self, plane, px, py):
        if self.mapping == "latlong":
            return sphere.latlong_to_direction(px / self.w, py / self.h), None
        a, b = 2.0 * px / self.w - 1.0, 1.0 - 2.0 * py / self.h
        return (sphere.angular_to_direction(a, b) if self.mapping == "angular" else sphere.mirrorball_to_direction(a, b))

    def texel_density(self, px, py):
        if self.mapping == "latlong":
            return np.sin(np.pi * np.clip(py / self.h, 0.0, 1.0))
        return _disc_density(self.mapping)(np.hypot(2.0 * px / self.w - 1.0, 1.0 - 2.0 * py / self.h))

    def _rim_bounds(self, rows, cols):
        """Polar bounds (θ_lo, θ_hi, φ_lo, φ_hi) of the tent squares (±1 texel) of mirror-ball
        texels (θ = 2 asin ρ; the rim methods serve only mirror balls, whose rim band has its
        own kernels), with the centres (a, b) and the texel side in (a, b) units."""
        step = 2.0 / self.w
        ac, bc = _disc_position(cols, rows, self.w, self.h)
        a_lo, a_hi, b_lo, b_hi = ac - step, ac + step, bc - step, bc + step
        near_a, far_a = _abs_bounds(a_lo, a_hi)
        near_b, far_b = _abs_bounds(b_lo, b_hi)
        rho_lo = np.minimum(np.hypot(near_a, near_b), 1.0)
        rho_hi = np.minimum(np.hypot(far_a, far_b), 1.0)
        phi_c = np.arctan2(bc, ac)
        dphi = np.stack([np.angle(np.exp(1j * (np.arctan2(b, a) - phi_c)))
                         for a in (a_lo, a_hi) for b in (b_lo, b_hi)])
        around = (a_lo <= 0) & (a_hi >= 0) & (b_lo <= 0) & (b_hi >= 0)  # the square holds the centre
        phi_lo = np.where(around, -np.pi, phi_c + dphi.min(axis=0))
        phi_hi = np.where(around, np.pi, phi_c + dphi.max(axis=0))
        return 2.0 * np.arcsin(rho_lo), 2.0 * np.arcsin(rho_hi), phi_lo, phi_hi, ac, bc, step

    @staticmethod
    def _rim_lattice(bounds, ft, fp):
        """Points on lattices even in (θ, φ) over the tent squares of :meth:`_rim_bounds`
        (``bounds``), at fractions ``ft`` (…, n_θ) and ``fp`` (…, n_φ) of each texel's polar
        bounds: θ (m, n_θ, 1), φ (m, 1, n_φ), disc positions a = ρ cos φ, b = ρ sin φ with
        ρ = sin(θ/2), and the texels' tents (1 − |a − a_c|/s)⁺·(1 − |b − b_c|/s)⁺, (m, n_θ, n_φ)."""
        t_lo, t_hi, p_lo, p_hi, ac, bc, step = bounds
        theta = (t_lo[:, None] + ft * (t_hi - t_lo)[:, None])[:, :, None]
        phi = (p_lo[:, None] + fp * (p_hi - p_lo)[:, None])[:, None, :]
        rho = np.sin(0.5 * theta)
        a, b = rho * np.cos(phi), rho * np.sin(phi)
        tent = (np.maximum(1.0 - np.abs(a - ac[:, None, None]) / step, 0.0)
                * np.maximum(1.0 - np.abs(b - bc[:, None, None]) / step, 0.0))
        return theta, phi, a, b, tent

    def rim_point_counts(self, rows, cols, output: "_Output", r, rim: bool = True) -> np.ndarray:
        """(n, 2) lattice sizes (n_θ, n_φ) that put the rim splat points of each texel about half
        an output texel apart along θ and along φ (the output's own texel lengths along
        those curves, :meth:`_Output.path_pixels`), powers of two in [RIM_MIN_THETA, 256] × [8, 64]
        for rim kernels (``rim``; they have kinks inside the tent), [4, 256] × [4, 64] for tents."""
        t_lo, t_hi, p_lo, p_hi, *_ = self._rim_bounds(rows, cols)
        k = 9
        f = np.linspace(0.0, 1.0, k)

        def curve(theta, phi):
            theta, phi = np.broadcast_arrays(theta, phi)
            d = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], axis=-1)
            return d if r is None else _rotate(d, r.T)

        p_mid, t_mid = 0.5 * (p_lo + p_hi), 0.5 * (t_lo + t_hi)
        along_theta = curve(t_lo[:, None] + f * (t_hi - t_lo)[:, None], p_mid[:, None])
        along_phi = [curve(t[:, None], p_lo[:, None] + f * (p_hi - p_lo)[:, None]) for t in (t_lo, t_mid, t_hi)]
        n_theta = np.clip(np.ceil(2.0 * output.path_pixels(along_theta)), RIM_MIN_THETA if rim else 4, 256)
        n_phi = np.clip(np.ceil(2.0 * np.max([output.path_pixels(c) for c in along_phi], axis=0)), 8 if rim else 4, 64)
        return np.exp2(np.ceil(np.log2(np.stack([n_theta, n_phi], axis=1)))).astype(np.int64)

    def _disc_corners(self, a: np.ndarray, b: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """The four texels around disc positions (a, b) and their bilinear weights (float64):
        [(row, col, weight)] for corners 00, 01, 10, 11; rows and cols may lie outside the map."""
        x = (a + 1.0) * 0.5 * self.w - 0.5
        y = (1.0 - b) * 0.5 * self.h - 0.5
        x0, y0 = np.floor(x), np.floor(y)
        fx, fy = x - x0, y - y0
        x0, y0 = x0.astype(np.intp), y0.astype(np.intp)
        return [(y0 + dy, x0 + dx, wx * wy)
                for dy, wy in ((0, 1.0 - fy), (1, fy)) for dx, wx in ((0, 1.0 - fx), (1, fx))]

    def _disc_bilinear(self, image: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Bilinear interpolation (float64 weights, zero beyond the map) of a (S, S) texel image
        at disc positions (a, b): Σ_k tent_k(a, b)·image_k."""
        padded = np.pad(image, 1)
        total = np.zeros(np.shape(a))
        for rows, cols, weight in self._disc_corners(a, b):
            total = total + weight * padded[np.clip(rows + 1, 0, self.h + 1), np.clip(cols + 1, 0, self.w + 1)]
        return total

    def rim_kernel_terms(self, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(1 − U, S) at disc positions: U = Σ of the tents of the gathered texels, S = Σ α_k·tent_k
        over the rim band (see :func:`_rim_kernel_images`)."""
        inner, alpha_image = _rim_kernel_images(self.w)
        return 1.0 - self._disc_bilinear(inner, a, b), self._disc_bilinear(alpha_image, a, b)

    def rim_points(self, rows, cols, n_theta: int, n_phi: int, rim: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Splat points of disc texels on an n_θ × n_φ lattice even in (θ, φ) over their tent
        squares: directions (m, n, 3) and weights K_j × sin θ (dω = sin θ dθ dφ), (m, n), with
        K_j the texel's rim kernel (:func:`_rim_kernel_images`; ``rim``) or its tent."""
        # Each texel's lattice is shifted by its own fraction (a Kronecker sequence of its
        # index), so the lattices of neighbouring texels do not line up into moiré when
        # their points are binned into output texels.
        key = (rows.astype(np.float64) * self.w + cols)[:, None]
        ft = (np.arange(n_theta)[None, :] + np.mod(key * 0.6180339887498949, 1.0)) / n_theta
        fp = (np.arange(n_phi)[None, :] + np.mod(key * 0.7548776662466927, 1.0)) / n_phi
        theta, phi, a, b, tent = self._rim_lattice(self._rim_bounds(rows, cols), ft, fp)
        st = np.sin(theta)
        weight = tent * st
        if rim:
            # The rim band's kernels fill what the gathered texels' tents leave of 1 (partition
            # of unity: constants stay constant), shared by the band's tents scaled by α.
            rest, shared = self.rim_kernel_terms(a, b)
            alpha = _rim_kernel_images(self.w)[1][rows, cols][:, None, None]
            safe = np.where(shared > 0, shared, 1.0)
            weight = np.where(shared > 0, weight * np.maximum(rest, 0.0) * alpha / safe, 0.0)
        shape = (rows.size, n_theta, n_phi)
        d = np.stack([np.broadcast_to(st * np.cos(phi), shape), np.broadcast_to(st * np.sin(phi), shape),
                      np.broadcast_to(np.cos(theta), shape)], axis=-1)
        return d.reshape(rows.size, -1, 3), weight.reshape(rows.size, -1)

    def project(self, d: np.ndarray, plane: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        if self.mapping == "latlong":
            u, v = sphere.direction_to_latlong(d)
            return u * self.w - 0.5, v * self.h - 0.5
        a, b = (sphere.direction_to_angular(d) if self.mapping == "angular" else sphere.direction_to_mirrorball(d))
        return (a + 1.0) * 0.5 * self.w - 0.5, (1.0 - b) * 0.5 * self.h - 0.5

    def choose_levels(self, span_x: np.ndarray, span_y: np.ndarray, minor: np.ndarray,
                      max_taps: int) -> tuple[np.ndarray, np.ndarray]:
        if self.periodic:  # rip-map: lat-long footprints near the poles are long and thin, along x
            return _level(span_x, max_taps, self.max_lx), _level(span_y, max_taps, self.max_ly)
        lod = _anisotropic_level(span_x, span_y, minor, max_taps, min(self.max_lx, self.max_ly))
        return lod, lod

    def level(self, lx: int, ly: int) -> tuple[np.ndarray, int, int]:
        """(padded image, width, height) of rip level (lx, ly): level 0 shrunk 2^lx × 2^ly by area
        averaging. Lat-long levels get ``PAD`` rows above and below that continue across the
        pole at the opposite longitude; their columns wrap in ``remap`` (``BORDER_WRAP``).
        Disc levels get a zero border. Built once per source (thread-safe)."""
        key = (int(lx), int(ly))
        found = self._levels.get(key)
        if found is not None:
            return found
        with self._lock:
            if key not in self._levels:
                self._levels[key] = self._build_level(*key)
            return self._levels[key]

    def geometry(self) -> tuple:
        """What the tap positions depend on (not the pixels): the mapping, the size and whether
        the rim band has its own channels (its footprints take denser taps, see :func:`_plan_band`)."""
        return ("image", self.mapping, self.w, self.h, self.rim_channels)

    def level_size(self, lx: int, ly: int) -> tuple[int, int]:
        return max(1, int(round(self.w / 2 ** lx))), max(1, int(round(self.h / 2 ** ly)))

    def _build_level(self, lx: int, ly: int) -> tuple[np.ndarray, int, int]:
        w, h = self.level_size(lx, ly)
        img = self._raw_level(lx, ly)
        p = self.PAD
        if self.periodic:
            top = np.roll(img[:p] if h >= p else np.repeat(img[:1], p, 0), w // 2, axis=1)[::-1]
            bottom = np.roll(img[-p:] if h >= p else np.repeat(img[-1:], p, 0), w // 2, axis=1)[::-1]
            img = np.concatenate([top, img, bottom], axis=0)
        else:
            img = np.pad(img, ((p, p), (p, p), (0, 0)))
        return np.ascontiguousarray(img, dtype=np.float32), w, h

    def _raw_level(self, lx: int, ly: int) -> np.ndarray:
        """Unpadded level (lx, ly): halved from the next finer level when that is exactly twice
        its size (2×2 box averages of box averages are box averages), else area-resized from
        level 0. Called under the level lock."""
        key = (int(lx), int(ly))
        if key == (0, 0):
            return self.base
        if key in self._raw:
            return self._raw[key]
        w, h = self.level_size(lx, ly)
        parent = None
        for finer in ((lx - 1, ly), (lx, ly - 1)):
            if min(finer) >= 0 and self.level_size(*finer) in ((2 * w, h), (w, 2 * h)):
                parent = self._raw_level(*finer)
                break
        img = resize_area(self.base if parent is None else parent, w, h)
        self._raw[key] = img
        return img

    def level_affine(self, lx: int, ly: int) -> tuple[float, float, float, float]:
        """(sx, bx, sy, by): level-0 coordinates (x, y) → coordinates in the padded level image,
        (x·sx + bx, y·sy + by). Level texel centres sit at the centres of their 2^l children."""
        w, h = self.level_size(lx, ly)
        p = self.PAD
        px = 0 if self.periodic else p
        sx, sy = w / self.w, h / self.h
        bx = float(px) if w == self.w else 0.5 * sx + px - 0.5
        by = float(p) if h == self.h else 0.5 * sy + p - 0.5
        return sx, bx, sy, by

    def sample_level(self, lx: int, ly: int, plane: np.ndarray | None, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear taps at coordinates already in the padded level image (see :meth:`level_affine`)."""
        img, _, _ = self.level(lx, ly)
        if img.shape[2] <= 4:
            return _remap(img, x, y, self.border)
        # More than four channels (a mirror ball's rim channels, or many colour channels):
        # remap_points would cut the whole level into four-channel copies on every call,
        # so the level's slices are cut once and kept.
        key = (int(lx), int(ly))
        parts = self._parts.get(key)
        if parts is None:
            with self._lock:
                parts = self._parts.get(key)
                if parts is None:
                    parts = [np.ascontiguousarray(img[:, :, c:c + 4]) for c in range(0, img.shape[2], 4)]
                    self._parts[key] = parts
        return np.concatenate([_remap(part, x, y, self.border) for part in parts], axis=1)

    def combine_taps(self, vals: np.ndarray) -> np.ndarray:
        """Per-tap [L·m, m] from the sampled channels: the rim band's normalised share
        (1 − inner)·(α·L·m)/α added to the gathered texels' part (identity without a rim)."""
        if not self.rim_channels:
            return vals
        nc = self.ncolour
        alpha = vals[:, 2 * nc + 2:2 * nc + 3]
        share = np.where(alpha > 0, np.maximum(1.0 - vals[:, 2 * nc + 3:], 0.0) / np.where(alpha > 0, alpha, 1.0), 0.0)
        out = vals[:, :nc + 1] + share * vals[:, nc + 1:2 * nc + 2]
        return out.astype(np.float32, copy=False)

    def sample(self, lx: int, ly: int, plane: np.ndarray | None, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear taps at level-0 coordinates ``x, y`` (texel centres at integers) in level (lx, ly)."""
        sx, bx, sy, by = self.level_affine(lx, ly)
        xl = x + bx if sx == 1.0 else x * sx + bx
        yl = y + by if sy == 1.0 else y * sy + by
        return self.sample_level(lx, ly, plane, xl, yl)


_REMAP_MAX_SIDE = 32767  # OpenCV remap's limit on image sides

# Every axis of the face table is a signed unit vector: its component index and sign.
_AXIS_TABLES = {"major": sphere.FACE_MAJOR, "s": sphere.FACE_S_AXIS, "t": sphere.FACE_T_AXIS}
_AXIS_INDEX = {k: np.abs(v).argmax(axis=1) for k, v in _AXIS_TABLES.items()}
_AXIS_SIGN = {k: v[np.arange(6), _AXIS_INDEX[k]] for k, v in _AXIS_TABLES.items()}
assert all(np.count_nonzero(v, axis=1).max() == 1 for v in _AXIS_TABLES.values())


class _CubeSource(_Source):
    """Cube map source: plane = face; coordinates are level-0 texel indices within the face."""

    planes = 6

    def __init__(self, faces: np.ndarray, alpha: bool):
        self.n = faces.shape[1]
        colour = faces[..., :-1] if alpha else faces
        mask = faces[..., -1:].astype(np.float32) if alpha else np.ones(faces.shape[:3] + (1,), np.float32)
        mask = np.where(np.isfinite(mask), np.clip(mask, 0.0, 1.0), 0.0).astype(np.float32)
        self.ncolour = colour.shape[3]
        self.base = np.concatenate([colour * mask, mask], axis=3).astype(np.float32)
        self._chain = [self.base]
        self._padded: dict[int, np.ndarray] = {}
        self._lock = threading.Lock()
        size, top = self.n, 0
        while size % 2 == 0 and size > 1:
            size //= 2
            top += 1
        self.max_level = top

    def geometry(self) -> tuple:
        return ("cube", self.n)

    def plane_of(self, d: np.ndarray) -> np.ndarray:
        return sphere.direction_to_cube(d)[0].astype(np.int8)

    def project_own(self, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(face, x, y) of directions on the face that holds them (same values as :meth:`project`)."""
        face, s, t = sphere.direction_to_cube(d)
        return face.astype(np.int8), (s + 1.0) * 0.5 * self.n - 0.5, (t + 1.0) * 0.5 * self.n - 0.5

    def texel_solid_angles(self) -> np.ndarray:
        return sphere.cube_texel_solid_angles(self.n)[None]

    def texel_directions(self, plane, px, py):
        return sphere.cube_to_direction(plane, 2.0 * px / self.n - 1.0, 2.0 * py / self.n - 1.0), None

    def texel_density(self, px, py):
        s, t = 2.0 * px / self.n - 1.0, 2.0 * py / self.n - 1.0
        return (1.0 + s * s + t * t) ** -1.5

    def project(self, d: np.ndarray, plane: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Gnomonic projection of ``d`` onto the plane of face ``plane`` (NaN behind it)."""
        face = self.plane_of(d) if plane is None else plane
        shape = np.broadcast_shapes(d.shape[:-1], np.shape(face))
        flat = np.ascontiguousarray(np.broadcast_to(d, shape + (3,)), dtype=np.float64).reshape(-1)
        face = np.broadcast_to(face, shape).reshape(-1).astype(np.intp)
        start = np.arange(0, flat.size, 3)

        def along(axis_table):  # d · axis for the face's axis (a signed unit vector of the face table)
            index, sign = _AXIS_INDEX[axis_table], _AXIS_SIGN[axis_table]
            return np.take(flat, start + index[face]) * sign[face]

        major = along("major")
        safe = np.where(major > 1e-6, major, np.nan)
        s = (along("s") / safe).reshape(shape)
        t = (along("t") / safe).reshape(shape)
        return (s + 1.0) * 0.5 * self.n - 0.5, (t + 1.0) * 0.5 * self.n - 0.5

    def choose_levels(self, span_x, span_y, minor, max_taps):
        lod = _anisotropic_level(span_x, span_y, minor, max_taps, self.max_level)
        return lod, lod

    def _level(self, k: int) -> np.ndarray:
        """Level k (halved k times, solid-angle weighted) with a one-texel border from the
        neighbouring faces, the six faces stacked vertically: (6·(n+2), n+2, C). Thread-safe."""
        found = self._padded.get(k)
        if found is not None:
            return found
        with self._lock:
            while len(self._chain) <= k:
                self._chain.append(downsample_faces(self._chain[-1]))
            if k not in self._padded:
                padded = pad_faces(self._chain[k])
                self._padded[k] = np.ascontiguousarray(padded.reshape(-1, *padded.shape[2:]))
            return self._padded[k]

    def level_affine(self, lx: int, ly: int) -> tuple[float, float, float, float]:
        """(sx, bx, sy, by): level-0 face coordinates → coordinates in level lx's padded face."""
        n = self.n >> int(lx)  # levels halve an even size
        scale = n / self.n
        return scale, 0.5 * scale + 0.5, scale, 0.5 * scale + 0.5

    def sample_level(self, lx: int, ly: int, plane: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear taps at padded-face coordinates of level lx on faces ``plane``: the taps are
        clamped to the face's border (so they never reach the next face in the stack)."""
        import cv2

        stacked = self._level(int(lx))
        side = stacked.shape[1]
        if stacked.shape[0] < _REMAP_MAX_SIDE:
            xl = np.clip(x, 0.0, side - 1.0)
            yl = np.clip(y, 0.0, side - 1.0) + (np.asarray(plane, dtype=np.float32) * side)
            return _remap(stacked, xl, yl, cv2.BORDER_REPLICATE)
        # Too tall for OpenCV (faces above 5459²): one lookup per face.
        out = np.empty((np.size(x), stacked.shape[2]), np.float32)
        for f in range(6):
            sel = plane == f
            if np.any(sel):
                out[sel] = _remap(stacked[f * side:(f + 1) * side], np.clip(x[sel], 0.0, side - 1.0),
                                  np.clip(y[sel], 0.0, side - 1.0), cv2.BORDER_REPLICATE)
        return out

    def sample(self, lx: int, ly: int, plane: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear taps at level-0 face coordinates on faces ``plane``, in level lx."""
        sx, bx, sy, by = self.level_affine(lx, ly)
        return self.sample_level(lx, ly, plane, x * sx + bx, y * sy + by)


def _make_source(env: Environment, split_rim: bool = False) -> _Source:
    if env.mapping == "cube":
        return _CubeSource(env.cubemap.faces.astype(np.float32), env.has_alpha)
    return _ImageSource(env.mapping, np.asarray(env.image.pixels, dtype=np.float32), env.has_alpha, split_rim)


@functools.lru_cache(maxsize=8)
def _rim_kernel_images(size: int) -> tuple[np.ndarray, np.ndarray]:
    """(gathered-texel indicator, α on the rim band) images of a size² mirror ball, read-only
    (an angular map keeps renormalised bilinear taps: its rim holds almost no solid angle).

    Kernels of the rim band: K_j = (1 − U)·α_j·tent_j / Σ_k α_k·tent_k, with U the sum
    of the tents of the gathered texels. For any α they complete those tents to a partition
    of unity on the disc (a constant environment stays constant); α is fitted by Sinkhorn
    iterations (matrix scaling) so that every ∫K_j dω equals the texel's solid angle Ω_j,
    which makes the reconstruction Σ L_j·K_j conserve energy texel by texel.
    """
    coverage = _disc_texel_integral(size, "coverage")
    band = _disc_rim_band(size)
    rows, cols = np.nonzero(band & (coverage > 0))
    inner = ((coverage > 0) & ~band).astype(np.float64)
    alpha_image = np.zeros((size, size))
    alpha_image[rows, cols] = 1.0
    if rows.size:
        source = _ImageSource("mirrorball", np.zeros((size, size, 1), np.float32), False)
        omega = texel_solid_angles("mirrorball", size)[rows, cols]
        n_theta, n_phi = 16, 16
        bounds = source._rim_bounds(rows, cols)
        t_lo, t_hi, p_lo, p_hi = bounds[:4]
        theta, _, a, b, tent = source._rim_lattice(bounds, (np.arange(n_theta) + 0.5) / n_theta,
                                                   (np.arange(n_phi) + 0.5) / n_phi)  # cell midpoints
        # solid angle of each lattice cell: sin θ dθ dφ
        cell = np.sin(theta) * ((t_hi - t_lo) / n_theta * (p_hi - p_lo) / n_phi)[:, None, None]
        rest = np.maximum(1.0 - source._disc_bilinear(inner, a, b), 0.0) * tent * cell
        # S at every lattice point = Σ over its four surrounding texels of tent·α: precompute them
        index = np.full(size * size, -1, np.intp)
        index[rows * size + cols] = np.arange(rows.size)
        corners, weights = [], []
        for yi, xi, w in source._disc_corners(a, b):
            ok = (yi >= 0) & (yi < size) & (xi >= 0) & (xi < size)
            k = np.where(ok, index[np.clip(yi, 0, size - 1) * size + np.clip(xi, 0, size - 1)], -1)
            corners.append(k)
            weights.append(np.where(k >= 0, w, 0.0))
        live = rest > 0  # only lattice points that carry weight take part
        owner = np.broadcast_to(np.arange(rows.size)[:, None, None], rest.shape)[live]
        rest = rest[live]
        corners = [np.maximum(k, 0)[live] for k in corners]
        weights = [w[live] for w in weights]
        alpha = np.ones(rows.size)
        # Sinkhorn converges in a few steps to the lattice's quadrature floor (~5e-4 of Ω,
        # solid-angle weighted); more steps only chase that floor.
        for _ in range(12):
            shared = sum(w * alpha[k] for k, w in zip(corners, weights))
            share = np.where(shared > 0, rest / np.where(shared > 0, shared, 1.0), 0.0)
            integral = alpha * np.bincount(owner, weights=share, minlength=rows.size)
            ratio = np.where(integral > 0, omega / np.where(integral > 0, integral, 1.0), 1.0)
            alpha = alpha * ratio
            if np.max(np.abs(ratio - 1.0)) < 1e-4:
                break
        alpha_image[rows, cols] = alpha
    inner.setflags(write=False)
    alpha_image.setflags(write=False)
    return inner, alpha_image


@functools.lru_cache(maxsize=16)
def _disc_rim_band(size: int) -> np.ndarray:
    """Texels of a size² disc map whose bilinear tent (the square of ±1 texel around the
    centre) is not wholly inside the unit disc: (size, size) bool, read-only.

    Bilinear interpolation is conservative only where every tent lies inside the domain:
    a texel crossed by the rim holds the mean over its valid sliver, which lies on the far
    side of its centre, so renormalised bilinear taps give it about half its weight and
    its inner neighbours too much. These texels get the kernels of
    :func:`_rim_kernel_images` instead; the tents of all others lie inside the disc.
    """
    step = 2.0 / size
    lo = np.arange(size) * step - 1.0 - 0.5 * step  # tent squares: [centre − step, centre + step]
    hi = lo + 2.0 * step
    far = _abs_bounds(lo, hi)[1]
    band = np.hypot(far[:, None], far[None, :]) > 1.0
    band.setflags(write=False)
    return band


# ----------------------------------------------------------------------------- outputs


class _Output:
    """An output map: planes of texels; ``directions`` of continuous pixel coordinates."""

    def __init__(self, mapping: str, width: int, height: int):
        self.mapping = mapping
        self.width, self.height = width, height
        self.planes = 6 if mapping == "cube" else 1

    def directions(self, plane: int, x: np.ndarray, y: np.ndarray,
                   unit: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """Unit directions and validity (None: all valid) at pixel coordinates (x, y).

        ``unit=False`` may skip the normalisation (cube faces: major + s·s_axis + t·t_axis of
        :mod:`probetool.sphere`'s face table) for callers whose projections normalise anyway.
        """
        if self.mapping == "cube":
            n = self.width
            s, t = 2.0 * x / n - 1.0, 2.0 * y / n - 1.0
            if unit:
                return sphere.cube_to_direction(plane, s, t), None
            major, s_axis, t_axis = sphere.FACE_MAJOR[plane], sphere.FACE_S_AXIS[plane], sphere.FACE_T_AXIS[plane]
            return np.stack([major[k] + s * s_axis[k] + t * t_axis[k] for k in range(3)], axis=-1), None
        if self.mapping == "latlong":
            return sphere.latlong_to_direction(x / self.width, y / self.height), None
        a = 2.0 * x / self.width - 1.0
        b = 1.0 - 2.0 * y / self.height
        d, valid = (sphere.angular_to_direction(a, b) if self.mapping == "angular"
                    else sphere.mirrorball_to_direction(a, b))
        return d, valid

    def pixel_coordinates(self, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(plane, x, y): continuous pixel coordinates of directions (texel j spans [j, j+1])."""
        if self.mapping == "cube":
            face, s, t = sphere.direction_to_cube(d)
            return face.astype(np.int64), (s + 1.0) * 0.5 * self.width, (t + 1.0) * 0.5 * self.width
        if self.mapping == "latlong":
            u, v = sphere.direction_to_latlong(d)
            return np.zeros(u.shape, np.int64), u * self.width, v * self.height
        a, b = (sphere.direction_to_angular(d) if self.mapping == "angular" else sphere.direction_to_mirrorball(d))
        return np.zeros(a.shape, np.int64), (a + 1.0) * 0.5 * self.width, (1.0 - b) * 0.5 * self.height

    def bilinear_bins(self, plane, x, y):
        """The four texels around (x, y) and their bilinear weights (within a plane; x wraps in lat-long)."""
        x0 = np.floor(x - 0.5)
        y0 = np.floor(y - 0.5)
        fx, fy = x - 0.5 - x0, y - 0.5 - y0
        x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
        out = []
        for dy, wy in ((0, 1.0 - fy), (1, fy)):
            for dx, wx in ((0, 1.0 - fx), (1, fx)):
                xi = x0 + dx
                xi = np.mod(xi, self.width) if self.mapping == "latlong" else np.clip(xi, 0, self.width - 1)
                yi = np.clip(y0 + dy, 0, self.height - 1)
                out.append(((plane * self.height + yi) * self.width + xi, wx * wy))
        return out

    def pixel_of(self, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(plane, row, column) of the output texel that holds each direction."""
        if self.mapping == "cube":
            face, s, t = sphere.direction_to_cube(d)
            n = self.width
            col = np.clip(np.floor((s + 1.0) * 0.5 * n), 0, n - 1).astype(np.int64)
            row = np.clip(np.floor((t + 1.0) * 0.5 * n), 0, n - 1).astype(np.int64)
            return face.astype(np.int64), row, col
        if self.mapping == "latlong":
            u, v = sphere.direction_to_latlong(d)
            col = np.mod(np.floor(u * self.width), self.width).astype(np.int64)
            row = np.clip(np.floor(v * self.height), 0, self.height - 1).astype(np.int64)
        else:
            a, b = (sphere.direction_to_angular(d) if self.mapping == "angular" else sphere.direction_to_mirrorball(d))
            col = np.clip(np.floor((a + 1.0) * 0.5 * self.width), 0, self.width - 1).astype(np.int64)
            row = np.clip(np.floor((1.0 - b) * 0.5 * self.height), 0, self.height - 1).astype(np.int64)
        return np.zeros_like(col), row, col

    def path_pixels(self, d: np.ndarray) -> np.ndarray:
        """Length in output texels of the polylines through directions d (m, k, 3): (m,).

        Longitude wraps; a segment whose ends fall on different cube faces (or across the
        rim of a disc output, where the map tears) is measured by its angle over the
        smallest texel extent at its start instead."""
        plane, x, y = self.pixel_coordinates(d)
        dx, dy = np.diff(x, axis=1), np.diff(y, axis=1)
        if self.mapping == "latlong":
            dx = dx - self.width * np.rint(dx / self.width)
        length = np.hypot(dx, dy)
        cos = np.clip(np.sum(d[:, 1:] * d[:, :-1], axis=-1), -1.0, 1.0)
        angle = np.arccos(cos)
        extent = self.texel_min_extent(*self.pixel_of(d[:, :-1]))
        by_angle = angle / np.maximum(extent, 1e-12)
        torn = (np.diff(plane, axis=1) != 0) | (length > 4.0 * by_angle + 2.0)
        return np.where(torn, np.minimum(by_angle, 4.0 * max(self.width, self.height)), length).sum(axis=1)

    def texel_min_extent(self, plane, row, col) -> np.ndarray:
        """Smallest angular extent (radians) of output texels (sub-texel splats must be finer)."""
        x, y = col + 0.5, row + 0.5
        if self.mapping == "cube":
            n = self.width
            s, t = 2.0 * x / n - 1.0, 2.0 * y / n - 1.0
            return (2.0 / n) / (1.0 + s * s + t * t)
        if self.mapping == "latlong":
            return np.minimum(np.pi / self.height, 2.0 * np.pi * np.sin(np.pi * y / self.height) / self.width)
        rho = np.clip(np.hypot(2.0 * x / self.width - 1.0, 1.0 - 2.0 * y / self.height), 1e-6, 1.0)
        if self.mapping == "angular":
            return (2.0 / self.width) * np.minimum(np.pi, np.sin(np.pi * rho) / rho)
        return (2.0 / self.width) * 2.0 * np.sqrt(np.maximum(1.0 - rho * rho, 0.0))

    def outside_disc(self, r0: int, r1: int) -> np.ndarray:
        """Disc maps: which texels of rows [r0, r1) lie wholly outside the unit disc (flat, row-major)."""
        def nearest(edges):  # |coordinate| of each texel's point nearest the centre
            return _abs_bounds(edges[:-1], edges[1:])[0]

        a = nearest(2.0 * np.arange(self.width + 1) / self.width - 1.0)
        b = nearest(1.0 - 2.0 * np.arange(r0, r1 + 1) / self.height)
        return (np.hypot(b[:, None], a[None, :]) > 1.0).reshape(-1)

    def texel_solid_angles(self) -> np.ndarray:
        """(planes, H, W) solid angles of the output texels (the valid part, for disc maps)."""
        omega = texel_solid_angles(self.mapping, self.width, self.height)
        return np.broadcast_to(omega, (self.planes, self.height, self.width))

    def density(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """dω per unit pixel area (up to a constant), the weight of a tap at (x, y)."""
        if self.mapping == "cube":
            n = self.width
            s, t = 2.0 * x / n - 1.0, 2.0 * y / n - 1.0
            return (1.0 + s * s + t * t) ** -1.5
        if self.mapping == "latlong":
            return np.sin(np.pi * np.clip(y / self.height, 0.0, 1.0))
        rho = np.hypot(2.0 * x / self.width - 1.0, 1.0 - 2.0 * y / self.height)
        return _disc_density(self.mapping)(rho)


# ----------------------------------------------------------------------------- the resampler


def _rotation(rotation) -> np.ndarray | None:
    if rotation is None:
        return None
    r = np.asarray(rotation, dtype=np.float64)
    if r.shape == (3,):
        r = sphere.rotation_matrix(*r)
    if r.shape != (3, 3):
        raise InputError(f"a rotation is (yaw, pitch, roll) in degrees or a 3×3 matrix, got shape {r.shape}")
    if np.allclose(r, np.eye(3), atol=1e-15):
        return None
    return r


def _rotate(d: np.ndarray, r: np.ndarray | None) -> np.ndarray:
    # L'(d) = L(Rᵀ d): as row vectors, Rᵀ d is d @ R (written out: no threaded BLAS call).
    if r is None:
        return d
    return np.stack([d[..., 0] * r[0, j] + d[..., 1] * r[1, j] + d[..., 2] * r[2, j] for j in range(3)], axis=-1)


def resample(env: Environment, mapping: str, width: int, height: int | None = None, rotation=None,
             spacing: float = 1.0, max_taps: int = 8, progress=None, conserve: bool = True,
             threads: int | None = None) -> np.ndarray:
    """Resample ``env`` into ``mapping`` at the given size: the output pixel array.

    Returns (6, N, N, C) for a cube, (H, W, C) otherwise; C includes alpha when the source
    has it. ``spacing`` is the largest distance between taps in source texels (smaller is
    slower and closer to the exact footprint integral); ``max_taps`` per axis bounds the
    work before a coarser source level is used. With ``conserve`` the radiance of the
    brightest texels above a threshold is splatted exactly (see :func:`_extract_hot`), so
    suns and lamps keep their power, and a mirror ball's rim band is reconstructed with its
    conservative kernels (:func:`_rim_kernel_images`); without it, rim taps are bilinear
    renormalised by coverage (as :func:`sample` does). The output is computed in row bands on ``threads``
    threads (default: :func:`_worker_count`); the result does not depend on the count.
    """
    mapping = canonical_mapping(mapping)
    if height is None:
        height = width // 2 if mapping == "latlong" else width
    if width < 1 or height < 1:
        raise InputError(f"output size must be positive, got {width}×{height}")
    if spacing <= 0 or max_taps < 1:
        raise InputError("spacing must be > 0 and max_taps ≥ 1")
    source = _make_source(env, split_rim=conserve)
    output = _Output(mapping, width, height)
    r = _rotation(rotation)
    hot = _extract_hot(source, output, r) if conserve else None
    nout = source.ncolour + (1 if env.has_alpha else 0)
    values = np.empty((output.planes, height, width, nout), dtype=np.float32)
    workers = _worker_count(threads)
    bands = _row_bands(output.planes, height, workers, width)

    def work(plane: int, r0: int, r1: int) -> None:
        acc = _resample_plane(source, output, plane, r, spacing, max_taps, rows=(r0, r1))
        values[plane, r0:r1] = _finish(acc, source.ncolour, env.has_alpha)

    if workers == 1:
        for plane, plane_bands in enumerate(bands):
            for r0, r1 in plane_bands:
                work(plane, r0, r1)
            if progress is not None:
                progress(1)
    else:  # numpy's array loops and OpenCV's remap release the GIL: bands run in parallel
        with ThreadPoolExecutor(max_workers=workers) as pool:
            futures = [[pool.submit(work, plane, r0, r1) for r0, r1 in plane_bands] for plane, plane_bands in enumerate(bands)]
            for plane_futures in futures:
                for future in plane_futures:
                    future.result()
                if progress is not None:
                    progress(1)
    if hot is not None:
        touched, radiance = _scatter_hot(hot, source, output, r)
        flat = values.reshape(-1, values.shape[-1])
        flat[touched, :source.ncolour] += radiance
    return values if mapping == "cube" else values[0]


def _worker_count(threads: int | None) -> int:
    """Threads for :func:`resample`: ``threads``, else ``PROBETOOL_THREADS``, else the usable CPUs (≤ 8)."""
    if threads is None:
        env = os.environ.get("PROBETOOL_THREADS", "").strip()
        if env.isdigit() and int(env) > 0:
            threads = int(env)
        else:
            try:
                threads = len(os.sched_getaffinity(0))
            except (AttributeError, OSError):
                threads = os.cpu_count() or 1
    return int(max(1, min(int(threads), 8)))


BAND_TEXELS = 1 << 20  # at most about this many output texels per band (bounds the tap arrays)


def _row_bands(planes: int, height: int, workers: int, width: int | None = None) -> list[list[tuple[int, int]]]:
    """Row ranges of every output plane: one band per plane single-threaded, else enough bands
    for about four work items per thread (so uneven bands — poles, rims — still balance);
    bands have at most ``BAND_TEXELS`` texels."""
    width = height if width is None else width
    per_plane = 1 if workers == 1 else max(1, -(-4 * workers // planes))
    per_plane = min(max(per_plane, -(-height * width // BAND_TEXELS)), height)
    edges = np.linspace(0, height, per_plane + 1).round().astype(int)
    return [[(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:]) if b > a] for _ in range(planes)]


def _finish(acc: np.ndarray, ncolour: int, keep_alpha: bool) -> np.ndarray:
    """[Σw·L·m, Σw·m, Σw] accumulators → colour (and alpha = coverage); 0 where nothing was covered."""
    acc = acc.astype(np.float32, copy=False)
    num, cov, wsum = acc[..., :ncolour], acc[..., ncolour:ncolour + 1], acc[..., ncolour + 1:]
    colour = num / np.where(cov > 1e-12, cov, np.float32(np.inf))
    if keep_alpha:
        alpha = cov / np.where(wsum > 0, wsum, np.float32(np.inf))
        return np.concatenate([colour, alpha], axis=-1)
    return colour


HOT_FACTOR = 16.0
POLAR_SPLAT_RHO = 0.7  # hot mirror-ball texels this far out are splatted on a polar lattice
SPLAT_DENSITY = 2.0  # tent splat points per source texel ÷ output texels the tent crosses (2: ¼ texel apart)
HOT_BUDGET = (0.01, 1024, 1 << 16)  # hot texels at most: max(1% of texels, 1024), capped at 65536


@dataclass
class _Hot:
    """Source texels whose radiance above a threshold is carried by exact scattering."""

    plane: np.ndarray  # (n,)
    row: np.ndarray
    col: np.ndarray
    values: np.ndarray  # (n, C) radiance above the threshold (premultiplied by validity)
    omega: np.ndarray  # (n,) texel solid angle
    threshold: float
    kind: np.ndarray  # (n,) int8: 0 tent on a square lattice, 1 tent on a polar lattice (a mirror
    # ball's outer rings, stretched along θ), 2 rim kernel on a polar lattice (its rim band)


def _extract_hot(source: _Source, output: _Output, r: np.ndarray | None, factor: float = HOT_FACTOR) -> _Hot | None:
    """Split the source into a clamped part and a sparse part above T (in place on ``source.base``).

    T = factor × median of the brightest channel over valid texels, raised to the value of
    the HOT_BUDGET-th brightest texel when more texels than that exceed it (bright skies,
    windows: the splat stays cheap, the gathered contrast stays bounded). The clamped part, of bounded contrast, is gathered; the excess L − T of the
    few hot texels (suns, lamps, specular highlights) is splatted into the output, which
    conserves their power exactly. Hot texels of a disc source's rim band (``source.rim``)
    are split the same way, their excess splatted with the band's kernels.
    """
    grid = source.grid()
    ncol = source.ncolour
    colour = grid[..., :ncol]
    peak = functools.reduce(np.maximum, [colour[..., c] for c in range(ncol)])
    valid = grid[..., ncol] > 0
    if source.support is not None:
        valid &= source.support
    parts = []
    threshold = np.inf
    if np.any(valid):
        vals = peak[valid]
        if source.rim is not None:  # the rim band's radiance is in its own channels
            rim_peak = source.rim[2].max(axis=1)
            vals = np.concatenate([vals, rim_peak])
        stride = max(1, vals.size >> 18)  # the median is a statistic: a regular subsample of ≤ 2^18 texels
        threshold = factor * max(float(np.median(vals[::stride])), 0.0)
        fraction, floor, cap = HOT_BUDGET
        budget = int(min(max(fraction * vals.size, floor), cap))
        if np.count_nonzero(vals > threshold) > budget:
            threshold = max(threshold, float(np.partition(vals, vals.size - budget)[vals.size - budget]))
        if np.isfinite(threshold) and threshold > 0:
            plane, row, col = np.nonzero((peak > threshold) & valid)
            if plane.size:
                excess = np.maximum(colour[plane, row, col] - np.float32(threshold), 0.0)
                colour[plane, row, col] -= excess  # writes through to source.base
                parts.append((plane, row, col, excess.astype(np.float64)))
    if parts:
        plane, row, col, _ = parts[0]
        kind = np.zeros(plane.size, np.int8)
        if source.rim_channels:  # mirror ball: θ-stretched texels on a polar lattice
            rho = np.hypot(*_disc_position(col, row, source.w, source.h))
            kind[rho >= POLAR_SPLAT_RHO] = 1
        parts[0] += (kind,)
    if source.rim is not None and source.rim[0].size and np.isfinite(threshold) and threshold > 0:
        # Hot texels of the rim band: their excess leaves the band's channel (scaled by α there)
        # and is splatted with the band's own kernels.
        rows, cols, values = source.rim
        hot_rim = np.nonzero(values.max(axis=1) > threshold)[0]
        if hot_rim.size:
            rows, cols = rows[hot_rim], cols[hot_rim]
            excess = np.maximum(values[hot_rim] - threshold, 0.0)
            alpha = source.base[rows, cols, 2 * ncol + 2].astype(np.float64)
            source.base[rows, cols, ncol + 1:2 * ncol + 1] -= (alpha[:, None] * excess).astype(np.float32)
            parts.append((np.zeros_like(rows), rows, cols, excess, np.full(rows.size, 2, np.int8)))
    if not parts:
        return None
    plane, row, col, values, kind = (np.concatenate(v) for v in zip(*parts))
    omega = np.asarray(source.texel_solid_angles())
    omega = omega[np.minimum(plane, omega.shape[0] - 1), row, col]
    return _Hot(plane, row, col, values, omega.astype(np.float64), float(threshold), kind)


def _tent_point_counts(hot: _Hot, ids: np.ndarray, source: _Source, output: _Output, r) -> np.ndarray:
    """(n,) splat points m per source texel of the tent's half-width, the same along its x and y
    axes (the splat stays isotropic): m = ⌈SPLAT_DENSITY × P⌉ clipped to [2, 32], with P the most
    output texels crossed by a line through the tent (±1 texel) along either axis, so that the
    2m points across the tent lie about 1/(2·SPLAT_DENSITY) output texel apart (a quarter texel)."""
    f = np.linspace(-1.0, 1.0, 9)
    plane, row, col = hot.plane[ids, None], hot.row[ids, None] + 0.5, hot.col[ids, None] + 0.5
    counts = []
    for px, py in ((col + f, row + 0.0 * f), (col + 0.0 * f, row + f)):
        d, _ = source.texel_directions(np.broadcast_to(plane, px.shape), px, py)
        d = sphere.normalize(d if r is None else _rotate(d, r.T))
        counts.append(np.clip(np.ceil(SPLAT_DENSITY * output.path_pixels(d)), 2, 32))
    return np.maximum(counts[0], counts[1]).astype(np.int64)  # the same along both axes


def _scatter_hot(hot: _Hot, source: _Source, output: _Output, r: np.ndarray | None):
    """(flat texel indices, radiance (n, C)) of the hot excess, splatted with the bilinear (tent) kernel.

    Each hot texel's power Ω·L is spread over its tent footprint (±1 texel) on a 2m × 2m
    lattice of points about a quarter of an output texel apart (:func:`_tent_point_counts`),
    with weights tent × dω/dA normalised to one per texel (the adjoint of the bilinear gather, so it looks as gathering would),
    and each point's power is shared bilinearly by the four output texels around it
    (partition of unity: no binning noise). Every hot texel's power lands in the output.
    Hot texels of a mirror ball's rim band are splatted with their rim kernels on a polar
    lattice instead (:meth:`_ImageSource.rim_points`), evenly spaced in θ (there a tent
    covers up to 15° of θ but a fraction of a degree across, and θ(ρ) is singular at the
    rim), each point's power going to the one output texel that holds it: the rim kernels
    complete the gathered tents to one and the gather integrates output texels as boxes,
    so the splat must too (bilinear bins would blur it against the gather by a texel).
    """
    omega_out = output.texel_solid_angles()
    ncol = hot.values.shape[1]
    size = omega_out.size
    energy = None  # dense accumulator, for chunks with many points relative to the output
    flats, powers = [], []

    def deposit(ids, d, share, box=False):
        """Add the power of texels ``ids`` carried by points d (m, npts, 3) with shares (m, npts)
        (rows sum to 1): each point's power shared bilinearly by the four output texels around
        it, or (``box``) all of it to the texel that holds it."""
        d = d.reshape(-1, 3)
        d = d if r is None else _rotate(d, r.T)
        if box:
            pl, row_, col_ = output.pixel_of(d)
            bins = [((pl * output.height + row_) * output.width + col_, 1.0)]
        else:
            bins = output.bilinear_bins(*output.pixel_coordinates(d))  # each point's power shared by 4 texels
        nonlocal energy
        flat = np.concatenate([bi[0] for bi in bins])
        dense = 8 * flat.size >= size and size <= 1 << 25
        if dense and energy is None:
            energy = np.zeros((ncol, size))
        point_power = []
        for c in range(ncol):
            e = (share * (hot.omega[ids] * hot.values[ids, c])[:, None]).reshape(-1)
            weight = np.concatenate([bi[1] * e for bi in bins])
            if dense:
                energy[c] += np.bincount(flat, weights=weight, minlength=size)
            else:
                point_power.append(weight)
        if not dense:
            flats.append(flat)
            powers.append(np.stack(point_power, axis=1))

    square = np.nonzero(hot.kind == 0)[0]
    counts = _tent_point_counts(hot, square, source, output, r)
    for m in np.unique(counts):
        sel = square[counts == m]
        offsets = (np.arange(2 * int(m)) + 0.5) / int(m) - 1.0
        oy, ox = np.meshgrid(offsets, offsets, indexing="ij")  # (−1, 1)²: the tent's support
        ox, oy = ox.ravel(), oy.ravel()
        tent = (1.0 - np.abs(ox)) * (1.0 - np.abs(oy))
        chunk = max(1, (1 << 20) // ox.size)
        for start in range(0, sel.size, chunk):
            ids = sel[start:start + chunk]
            px = hot.col[ids, None] + 0.5 + ox[None, :]
            py = hot.row[ids, None] + 0.5 + oy[None, :]
            d, valid = source.texel_directions(hot.plane[ids, None], px, py)
            weight = tent[None, :] * np.abs(source.texel_density(px, py))
            if valid is not None:
                weight = weight * valid
            total = weight.sum(axis=1, keepdims=True)
            deposit(ids, d, np.where(total > 0, weight / np.where(total > 0, total, 1.0), 0.0))
    for kind in (1, 2):
        ring = np.nonzero(hot.kind == kind)[0]
        if not ring.size:
            continue
        counts = source.rim_point_counts(hot.row[ring], hot.col[ring], output, r, rim=kind == 2)
        for key in np.unique(counts, axis=0):
            sel = ring[np.all(counts == key, axis=1)]
            chunk = max(1, (1 << 20) // int(key[0] * key[1]))
            for start in range(0, sel.size, chunk):
                ids = sel[start:start + chunk]
                d, weight = source.rim_points(hot.row[ids], hot.col[ids], int(key[0]), int(key[1]), rim=kind == 2)
                total = weight.sum(axis=1, keepdims=True)
                # Box bins for the rim kernels: they complete the gathered tents to one, and the
                # gather integrates output texels as boxes, so the splat must too.
                deposit(ids, d, np.where(total > 0, weight / np.where(total > 0, total, 1.0), 0.0), box=kind == 2)
    if flats:
        flat = np.concatenate(flats)
        power = np.concatenate(powers)
        if energy is not None:  # fold the sparse chunks into the dense accumulator
            for c in range(ncol):
                energy[c] += np.bincount(flat, weights=power[:, c], minlength=size)
    if energy is not None:
        touched = np.flatnonzero(np.any(energy != 0, axis=0))
        energy = energy[:, touched].T
    else:
        touched, inverse = np.unique(flat, return_inverse=True)
        energy = np.stack([np.bincount(inverse, weights=power[:, c], minlength=touched.size)
                           for c in range(ncol)], axis=1)
    omega_t = omega_out.reshape(-1)[touched].astype(np.float64)
    radiance = np.where(omega_t[:, None] > 0, energy / np.where(omega_t > 0, omega_t, 1.0)[:, None], 0.0)
    return touched, radiance.astype(np.float32)


# The small matrix products below are written out: OpenBLAS threads a (n, 4) @ (4, k)
# product and, on a loaded machine, its spinning threads cost 50× the arithmetic.


def _interpolate_corners(corners: np.ndarray, fx: np.ndarray, fy: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of (m, 4) corner values [00, 01, 10, 11] at a ky × kx tap grid
    (fractions ``fy`` down, ``fx`` across): (m·ky·kx,), taps in row-major order per texel.
    Interpolated down the two sides first, then across, so only two passes touch every tap."""
    f32 = np.float32
    fx, fy = fx.astype(f32), fy.astype(f32)
    left = corners[:, 0:1] + (corners[:, 2:3] - corners[:, 0:1]) * fy
    right = corners[:, 1:2] + (corners[:, 3:4] - corners[:, 1:2]) * fy
    taps = (right - left)[:, :, None] * fx
    taps += left[:, :, None]
    return taps.reshape(-1)


def _rows_of(quads: np.ndarray, index: np.ndarray) -> np.ndarray:
    """``quads[index]`` for a C-contiguous (n, 4) float32 array, gathering each row as one
    16-byte element (4× faster than numpy's generic row gather)."""
    return quads.view(np.complex128).reshape(-1)[index].view(np.float32).reshape(-1, 4)


def _mean_of_taps(vals: np.ndarray, m: int, ntap: int) -> np.ndarray:
    """Mean of consecutive groups of ``ntap`` rows of (m·ntap, C) tap values: (m, C)."""
    if ntap == 1:
        return vals
    grouped = vals.reshape(m, ntap, -1)
    if grouped.shape[2] <= 4:  # OpenCV's box filter: an exact mean of each row's ntap pixels
        import cv2

        return cv2.resize(grouped, (1, m), interpolation=cv2.INTER_AREA).reshape(m, -1)
    if ntap > 16:
        return grouped.mean(axis=1, dtype=np.float32)
    total = grouped[:, 0] + grouped[:, 1]
    for j in range(2, ntap):
        total += grouped[:, j]
    total *= np.float32(1.0 / ntap)
    return total


def _resample_plane(source: _Source, output: _Output, plane: int, r, spacing: float, max_taps: int,
                    rows: tuple[int, int] | None = None, cache: bool = True) -> np.ndarray:
    """Accumulators [Σw·L·m (C), Σw·m, Σw] of output rows ``rows`` (default all) of one plane: (h, W, C+2)."""
    rows = (0, output.height) if rows is None else rows
    plan = (_cached_plan(source, output, plane, r, spacing, max_taps, rows) if cache
            else _plan_band(source, output, plane, r, spacing, max_taps, rows))
    return _run_plan(source, plan)


def _rim_distance(source: _Source, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Level-0 texels from the rim of a disc source to points (x, y) in its level-0 coordinates."""
    return (1.0 - np.hypot(*_disc_position(x, y, source.w, source.h))) * 0.5 * source.w


def _plan_band(source: _Source, output: _Output, plane: int, r, spacing: float, max_taps: int,
               rows: tuple[int, int]) -> _BandPlan:
    """The taps of output rows ``rows`` of one plane (see the module docstring)."""
    r0, r1 = rows
    h, w = r1 - r0, output.width

    # Exact source positions of the texel corners.
    cy, cx = np.mgrid[r0:r1 + 1, 0:w + 1].astype(np.float64)
    d_corner, valid_corner = output.directions(plane, cx, cy, unit=source.planes != 1)
    d_corner = _rotate(d_corner, r)
    if source.planes == 1:
        src_plane = np.zeros(h * w, dtype=np.int8)
        gx, gy = source.project(d_corner.reshape(-1, 3))
        gx = gx.astype(np.float32).reshape(h + 1, w + 1)
        gy = gy.astype(np.float32).reshape(h + 1, w + 1)
    else:  # project all four corners on the face that holds the texel's middle direction
        mid = d_corner[:-1, :-1] + d_corner[:-1, 1:] + d_corner[1:, :-1] + d_corner[1:, 1:]
        src_plane = source.plane_of(mid.reshape(-1, 3))
        # Each corner on its own face once; only corners of texels on another face are redone.
        grid_face, gx, gy = source.project_own(d_corner.reshape(-1, 3))
        grid_face, gx, gy = (a.reshape(h + 1, w + 1) for a in (grid_face, gx, gy))
    corner_xy = []
    for dy, dx in ((0, 0), (0, 1), (1, 0), (1, 1)):
        x, y = gx[dy:dy + h, dx:dx + w].reshape(-1), gy[dy:dy + h, dx:dx + w].reshape(-1)
        if source.planes > 1:
            other = np.flatnonzero(grid_face[dy:dy + h, dx:dx + w].reshape(-1) != src_plane)
            if other.size:
                xo, yo = source.project(d_corner[dy:dy + h, dx:dx + w].reshape(-1, 3)[other], src_plane[other])
                x, y = x.copy(), y.copy()
                x[other], y[other] = xo, yo
        x, y = x.astype(np.float32, copy=False), y.astype(np.float32, copy=False)
        if source.period_x is not None and corner_xy:
            period = np.float32(source.period_x)
            ref = corner_xy[0][0]
            offset = x - ref
            x = ref + (offset - period * np.rint(offset / period))  # the copy of x nearest to ref
        corner_xy.append((x, y))
    (x00, y00), (x01, y01), (x10, y10), (x11, y11) = corner_xy

    span_x = np.nan_to_num(np.fmax(np.fmax(x00, x01), np.fmax(x10, x11)) - np.fmin(np.fmin(x00, x01), np.fmin(x10, x11)))
    span_y = np.nan_to_num(np.fmax(np.fmax(y00, y01), np.fmax(y10, y11)) - np.fmin(np.fmin(y00, y01), np.fmin(y10, y11)))
    # Minor axis of the footprint: twice the quad's area over its longest edge.
    area = 0.5 * np.abs((x11 - x00) * (y01 - y10) - (y11 - y00) * (x01 - x10))
    longest = np.fmax(np.fmax(np.hypot(x01 - x00, y01 - y00), np.hypot(x10 - x00, y10 - y00)),
                      np.fmax(np.hypot(x11 - x01, y11 - y01), np.hypot(x11 - x10, y11 - y10)))
    minor = np.nan_to_num(area / np.maximum(longest, 1e-12))
    lx, ly = source.choose_levels(span_x, span_y, minor, max_taps)
    disc_source = source.mapping in DISC_MAPPINGS
    # Disc sources: level-0 texels between the rim and the footprint's corner nearest to it
    # (it caps the level just below and, on a mirror ball with rim channels, sets the tap spacing).
    dist = (np.fmin(np.fmin(_rim_distance(source, x00, y00), _rim_distance(source, x01, y01)),
                    np.fmin(_rim_distance(source, x10, y10), _rim_distance(source, x11, y11)))
            if disc_source else None)
    if disc_source:
        # A tap in level l spreads each source texel over ±1.5·2^l texels; where that reaches
        # the rim, part of the spread falls outside the disc, where no taps are, and the
        # texel loses weight. Keep every tap ≥ 3·2^l texels inside the rim (level 0 within 6
        # texels of it). There a mirror ball's rim band is gathered through its rim-kernel
        # channels (:meth:`_ImageSource.combine_taps`), only its hot excess being splatted;
        # without them (conserve off, angular maps) rim taps are renormalised by the coverage.
        cap = np.floor(np.log2(np.maximum(np.nan_to_num(dist, nan=0.0), 1e-3) / 3.0))
        cap = np.clip(cap, 0, None).astype(np.int16)
        lx = np.minimum(lx, cap)
        ly = np.minimum(ly, cap)
    scale_x = np.exp2(-lx.astype(np.float32))
    scale_y = np.exp2(-ly.astype(np.float32))

    # Texels where the bilinear model of the mapping fails (a pole, the −Z point of a disc,
    # a cube edge, the rim of a disc output) take the exact path: the two diagonals of a
    # texel whose corners are mapped almost affinely cross at their midpoints.
    twist = np.hypot((x00 + x11 - x01 - x10) * scale_x, (y00 + y11 - y01 - y10) * scale_y) * 0.5
    exact = ~np.isfinite(twist) | (twist > 0.25)
    if disc_source:
        # Near the rim of a disc source footprints are thin arcs whose chords (the bilinear
        # quad) cut through the neighbouring rings: a bow of the texel's centre off the
        # quad's centre moves weight radially, between directions degrees apart.
        cy, cx = np.mgrid[r0:r1, 0:w].astype(np.float64) + 0.5
        d_mid, _ = output.directions(plane, cx, cy)
        xm, ym = source.project(_rotate(d_mid, r).reshape(-1, 3))
        bow = np.hypot((xm - 0.25 * (x00 + x01 + x10 + x11)) * scale_x,
                       (ym - 0.25 * (y00 + y01 + y10 + y11)) * scale_y)
        bowed = ~np.isfinite(bow) | (bow > BOW_LIMIT)
    else:
        bowed = None
    if valid_corner is not None:
        vc = valid_corner
        corner_ok = vc[:-1, :-1] & vc[:-1, 1:] & vc[1:, :-1] & vc[1:, 1:]
        exact |= ~corner_ok.reshape(-1)
    if source.period_x is None:
        # Their corner spread says nothing about the footprint's width (around the −Z point
        # of a disc it is a thin ring): sample them on level 0 with many taps instead.
        lx = np.where(exact, 0, lx).astype(np.int16)
        ly = np.where(exact, 0, ly).astype(np.int16)
        scale_x = np.where(exact, 1.0, scale_x).astype(np.float32)
        scale_y = np.where(exact, 1.0, scale_y).astype(np.float32)
    if bowed is not None:  # exact taps, in the level the footprint chose
        exact |= bowed

    # Tap counts along the output axes, measured in the chosen level's texels.
    def length(xa, ya, xb, yb):
        return np.hypot((xb - xa) * scale_x, (yb - ya) * scale_y)

    len_u = np.fmax(length(x00, y00, x01, y01), length(x10, y10, x11, y11))
    len_v = np.fmax(length(x00, y00, x10, y10), length(x01, y01, x11, y11))
    kcap = int(2 * MAX_ANISOTROPY * max_taps)
    # One tap when the footprint is at most a source texel (enlarging, same size: plain
    # bilinear, so a 90° rotation is an exact permutation); a tap grid when shrinking.
    len_u = np.nan_to_num(len_u, nan=kcap)
    len_v = np.nan_to_num(len_v, nan=kcap)
    tap_spacing = spacing
    if source.rim_channels:  # a mirror ball: ``dist`` is set
        # The rim kernels have kinks at every texel edge and centre: taps 4× denser there.
        tap_spacing = np.where(np.nan_to_num(dist, nan=0.0) < 3.0, RIM_TAP_SPACING * spacing, spacing)
    kx = np.where(len_u <= ONE_TAP, 1, np.clip(np.ceil(len_u / tap_spacing - 1e-6), 1, kcap)).astype(np.int32)
    ky = np.where(len_v <= ONE_TAP, 1, np.clip(np.ceil(len_v / tap_spacing - 1e-6), 1, kcap)).astype(np.int32)
    kx[exact] = np.clip(kx[exact], 2, 32)
    ky[exact] = np.clip(ky[exact], 2, 32)
    # Tap counts above 4 rounded up to a power of two: a few more taps, far fewer groups.
    kx = np.where(kx > 4, np.exp2(np.ceil(np.log2(kx))), kx).astype(np.int32)
    ky = np.where(ky > 4, np.exp2(np.ceil(np.log2(ky))), ky).astype(np.int32)

    # Texels sharing (levels, tap grid, path) form a group; sorted by group (a stable radix
    # sort on a 16-bit key keeps raster order inside a group), each group is a contiguous
    # slice of the corner arrays and of the result, so there is no per-group fancy indexing.
    if output.mapping in DISC_MAPPINGS:
        # Texels wholly outside the disc stay 0 with 0 coverage (what their taps would give).
        outside = output.outside_disc(r0, r1)
        lx[outside], ly[outside], kx[outside], ky[outside], exact[outside] = 0, 0, 0, 0, True
    codes = _tap_codes(int(max(kx.max(initial=1), ky.max(initial=1))))
    base = int(codes.max()) + 1
    key = (((lx.astype(np.int64) * 16 + ly) * base + codes[kx]) * base + codes[ky]) * 2 + exact
    if key.max(initial=0) < 1 << 16:
        key = key.astype(np.uint16)
    order = np.argsort(key, kind="stable")
    sorted_keys = key[order]
    bounds = np.concatenate([[0], np.flatnonzero(np.diff(sorted_keys)) + 1, [order.size]])
    corners_x = _rows_of(np.stack([x00, x01, x10, x11], axis=1), order)
    corners_y = _rows_of(np.stack([y00, y01, y10, y11], axis=1), order)
    plane_sorted = src_plane[order]
    pieces = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        i0 = order[a]
        glx, gly, gkx, gky, gexact = int(lx[i0]), int(ly[i0]), int(kx[i0]), int(ky[i0]), bool(exact[i0])
        if gkx == 0:
            continue
        fx = (np.arange(gkx) + 0.5) / gkx
        fy = (np.arange(gky) + 0.5) / gky
        fyy, fxx = np.meshgrid(fy, fx, indexing="ij")
        fxx, fyy = fxx.ravel(), fyy.ravel()
        ntap = fxx.size
        chunk = max(1, (1 << 21) // ntap)
        sx, bx, sy, by = source.level_affine(glx, gly)
        if gexact:
            for start in range(a, b, chunk):
                sel = order[start:min(b, start + chunk)]
                px = (sel % w).astype(np.float64)[:, None] + fxx[None, :]
                py = (sel // w + r0).astype(np.float64)[:, None] + fyy[None, :]
                d_tap, valid = output.directions(plane, px, py, unit=source.planes != 1)
                d_tap = _rotate(d_tap, r).reshape(-1, 3)
                wgt = output.density(px, py).reshape(-1)
                if valid is not None:
                    wgt = wgt * valid.reshape(-1)
                tplane = source.plane_of(d_tap)
                tx, ty = source.project(d_tap, tplane)
                bad = ~(np.isfinite(tx) & np.isfinite(ty))
                if np.any(bad):
                    tx, ty, wgt = np.where(bad, 0.0, tx), np.where(bad, 0.0, ty), np.where(bad, 0.0, wgt)
                pieces.append(_Piece(start, start + sel.size, glx, gly, ntap,
                                     (tx * sx + bx).astype(np.float32), (ty * sy + by).astype(np.float32),
                                     tplane if source.planes > 1 else None, wgt))
            continue
        # Taps interpolate the corners bilinearly; the map to level coordinates is affine, so
        # it is applied to the four corners instead of to every tap.
        sx, bx, sy, by = (np.float32(v) for v in (sx, bx, sy, by))
        for start in range(a, b, chunk):
            rows = slice(start, min(b, start + chunk))
            tx = _interpolate_corners(corners_x[rows] * sx + bx, fx, fy)
            ty = _interpolate_corners(corners_y[rows] * sy + by, fx, fy)
            tplane = None if source.planes == 1 else np.repeat(plane_sorted[rows], ntap)
            pieces.append(_Piece(rows.start, rows.stop, glx, gly, ntap, tx, ty, tplane, None))
    return _BandPlan(order, pieces, h, w)


@dataclass
class _Piece:
    """Taps of output texels [start, stop) (in group order) in source level (lx, ly)."""

    start: int
    stop: int
    lx: int
    ly: int
    ntap: int
    x: np.ndarray  # (n·ntap,) level-image coordinates, float32
    y: np.ndarray
    plane: np.ndarray | None  # source face of every tap (cube sources)
    weight: np.ndarray | None  # float64 tap weights dω/dA·validity (exact taps), None: plain mean

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.x, self.y, self.plane, self.weight) if a is not None)


@dataclass
class _BandPlan:
    """Everything about a band of output texels that depends only on the geometry: the
    group order of its texels and their taps. Reused across conversions of the same sizes."""

    order: np.ndarray
    pieces: list[_Piece]
    height: int
    width: int

    @property
    def nbytes(self) -> int:
        return self.order.nbytes + sum(p.nbytes for p in self.pieces)


def _run_plan(source: _Source, plan: _BandPlan) -> np.ndarray:
    """Accumulators [Σw·L·m (C), Σw·m, Σw] of a planned band: (h, w, C+2)."""
    nval = source.ncolour + 1
    out = np.zeros((plan.order.size, nval + 1), dtype=np.float32)  # in group order; untapped texels stay 0
    for piece in plan.pieces:
        vals = source.combine_taps(source.sample_level(piece.lx, piece.ly, piece.plane, piece.x, piece.y))
        m = piece.stop - piece.start
        rows = slice(piece.start, piece.stop)
        if piece.weight is None:
            out[rows, :nval] = _mean_of_taps(vals, m, piece.ntap)
            out[rows, nval] = 1.0
        else:
            wgt = piece.weight
            wv = (vals * wgt[:, None]).reshape(m, piece.ntap, nval).sum(axis=1)
            ws = wgt.reshape(m, piece.ntap).sum(axis=1)
            out[rows, :nval] = wv / np.where(ws > 0, ws, np.inf)[:, None]
            out[rows, nval] = ws > 0
    acc = np.empty_like(out)
    acc[plan.order] = out
    return acc.reshape(plan.height, plan.width, nval + 1)


_PLAN_CACHE: OrderedDict = OrderedDict()
_PLAN_CACHE_LOCK = threading.Lock()
PLAN_CACHE_BYTES = 256 << 20  # tap plans kept for reuse (most recently used first out)


def _cached_plan(source: _Source, output: _Output, plane: int, r, spacing: float, max_taps: int,
                 rows: tuple[int, int]) -> _BandPlan:
    key = (source.geometry(), output.mapping, output.width, output.height, plane, rows,
           None if r is None else r.tobytes(), float(spacing), int(max_taps))
    with _PLAN_CACHE_LOCK:
        plan = _PLAN_CACHE.get(key)
        if plan is not None:
            _PLAN_CACHE.move_to_end(key)
            return plan
    plan = _plan_band(source, output, plane, r, spacing, max_taps, rows)
    size = plan.nbytes
    with _PLAN_CACHE_LOCK:
        if size <= PLAN_CACHE_BYTES // 4:
            _PLAN_CACHE[key] = plan
            total = sum(p.nbytes for p in _PLAN_CACHE.values())
            while total > PLAN_CACHE_BYTES and len(_PLAN_CACHE) > 1:
                _, old = _PLAN_CACHE.popitem(last=False)
                total -= old.nbytes
    return plan


def clear_plan_cache() -> None:
    """Forget the cached tap plans (memory, or to time a cold conversion)."""
    with _PLAN_CACHE_LOCK:
        _PLAN_CACHE.clear()


@functools.lru_cache(maxsize=8)
def _tap_codes(kmax: int) -> np.ndarray:
    """Lookup table of small codes of tap counts 0…kmax (1…4, then powers of two: 5, 6, …)."""
    codes = np.zeros(max(kmax, 4) + 1, dtype=np.int64)
    codes[1:5] = np.arange(1, 5)
    powers = 2 ** np.arange(3, int(np.log2(max(kmax, 4))) + 1)
    codes[powers] = np.arange(5, 5 + powers.size)
    return codes


# ----------------------------------------------------------------------------- public conversions


def _pixels_per_radian(mapping: str, size: int) -> float:
    """Angular resolution of a map at its best-sampled point (equator, face centre, disc centre)."""
    return {"latlong": size / (2.0 * np.pi), "cube": size / 2.0, "angular": size / (2.0 * np.pi),
            "mirrorball": size / 4.0}[mapping]


def _source_size(env: Environment) -> int:
    return env.cubemap.size if env.mapping == "cube" else env.image.width


def _default_cube_size(env: Environment) -> int:
    """The power of two nearest (in log2) to the source's resolution at a face centre."""
    if env.mapping == "cube":
        return env.cubemap.size
    guess = _pixels_per_radian(env.mapping, env.image.width) / _pixels_per_radian("cube", 1)
    return int(2 ** max(0, round(np.log2(max(guess, 1.0)))))


def _default_width(env: Environment, mapping: str) -> int:
    """Output width with the source's angular resolution, rounded to a power of two."""
    if env.mapping == mapping:
        return _source_size(env)
    width = _pixels_per_radian(env.mapping, _source_size(env)) / _pixels_per_radian(mapping, 1)
    return int(2 ** max(1, round(np.log2(max(width, 2.0)))))


def _check_finite(env: Environment, fix_nonfinite: bool) -> Environment:
    pixels = env.pixels
    bad = ~np.isfinite(pixels)
    count = int(np.count_nonzero(bad))
    if not count:
        return env
    if not fix_nonfinite:
        raise InputError(f"{env.metadata.get('path') or 'environment'}: {count} non-finite (NaN/Inf) sample(s); "
                         "fix the source or pass --fix-nonfinite to replace them by 0")
    fixed = np.where(bad, 0.0, pixels).astype(np.float32)
    if env.mapping == "cube":
        cube = Cubemap(levels=[fixed], metadata=dict(env.cubemap.metadata))
        return Environment("cube", cubemap=cube, metadata={**env.metadata, "nonfinite_fixed": count})
    return Environment(env.mapping, image=env.image.with_pixels(fixed), metadata={**env.metadata, "nonfinite_fixed": count})


def to_cubemap(env: Environment | HDRImage | Cubemap, size: int | None = None, mapping: str | None = None,
               rotation=None, *, spacing: float = 1.0, max_taps: int = 8, fix_nonfinite: bool = False,
               progress=None, threads: int | None = None) -> Cubemap:
    """Convert an environment (any mapping) to a size² cube map with footprint-integrated texels.

    ``threads``: worker threads (default: the usable CPUs, or ``PROBETOOL_THREADS``)."""
    env = _check_finite(as_environment(env, mapping), fix_nonfinite)
    size = size or _default_cube_size(env)
    faces = resample(env, "cube", size, size, rotation, spacing, max_taps, progress, threads=threads)
    meta = {"source_mapping": env.mapping, "envmap": "cube"}
    if rotation is not None:
        meta["rotation"] = np.asarray(rotation).tolist()
    return Cubemap(levels=[faces], metadata=meta)


def _to_image(env, target: str, width, height, mapping, rotation, spacing, max_taps, fix_nonfinite, progress,
              threads=None) -> HDRImage:
    env = _check_finite(as_environment(env, mapping), fix_nonfinite)
    width = width or _default_width(env, target)
    if target == "latlong":
        height = height or width // 2
        if width != 2 * height:
            raise InputError(f"a lat-long map is 2:1, got {width}×{height}")
    else:
        height = width
    pixels = resample(env, target, width, height, rotation, spacing, max_taps, progress, threads=threads)
    channels = default_channel_names(pixels.shape[2])
    meta = {"envmap": target, "source_mapping": env.mapping, "encoding": "linear"}
    if rotation is not None:
        meta["rotation"] = np.asarray(rotation).tolist()
    return HDRImage(pixels=pixels, channels=channels, metadata=meta)


def to_latlong(env, width: int | None = None, height: int | None = None, mapping: str | None = None, rotation=None,
               *, spacing: float = 1.0, max_taps: int = 8, fix_nonfinite: bool = False, progress=None,
               threads: int | None = None) -> HDRImage:
    """Convert to a width × width/2 lat-long map (``metadata['envmap'] = 'latlong'``)."""
    return _to_image(env, "latlong", width, height, mapping, rotation, spacing, max_taps, fix_nonfinite, progress,
                     threads)


def to_angular(env, size: int | None = None, mapping: str | None = None, rotation=None, *, spacing: float = 1.0,
               max_taps: int = 8, fix_nonfinite: bool = False, progress=None, threads: int | None = None) -> HDRImage:
    """Convert to a size² Debevec angular map (texels outside the disc are 0)."""
    return _to_image(env, "angular", size, None, mapping, rotation, spacing, max_taps, fix_nonfinite, progress,
                     threads)


def to_mirrorball(env, size: int | None = None, mapping: str | None = None, rotation=None, *, spacing: float = 1.0,
                  max_taps: int = 8, fix_nonfinite: bool = False, progress=None, threads: int | None = None) -> HDRImage:
    """Convert to a size² orthographic mirror-ball image (texels outside the disc are 0)."""
    return _to_image(env, "mirrorball", size, None, mapping, rotation, spacing, max_taps, fix_nonfinite, progress,
                     threads)


def convert(env, to: str, size: int | None = None, mapping: str | None = None, rotation=None, **options) -> Environment:
    """Convert to mapping ``to``; returns an :class:`Environment`."""
    to = canonical_mapping(to)
    if to == "cube":
        return Environment("cube", cubemap=to_cubemap(env, size, mapping, rotation, **options))
    fn = {"latlong": to_latlong, "angular": to_angular, "mirrorball": to_mirrorball}[to]
    return Environment(to, image=fn(env, size, mapping=mapping, rotation=rotation, **options))


def sample(env: Environment | HDRImage | Cubemap, directions: np.ndarray, mapping: str | None = None) -> np.ndarray:
    """Point-sample (bilinear) an environment in world directions (…, 3): (…, C)."""
    env = as_environment(env, mapping)
    source = _make_source(env)
    shape = directions.shape[:-1]
    d = sphere.normalize(directions.reshape(-1, 3))
    plane = source.plane_of(d)
    x, y = source.project(d, plane)
    vals = source.sample(0, 0, plane, x, y).astype(np.float64)
    out = _finish(np.concatenate([vals, np.ones((vals.shape[0], 1))], axis=1), source.ncolour, env.has_alpha)
    return out.reshape(*shape, -1)


def rotation_from_text(text: str | Sequence[float] | None) -> np.ndarray | None:
    """YAW,PITCH,ROLL in degrees (one to three numbers) → rotation matrix (None for none)."""
    if text is None:
        return None
    if isinstance(text, str):
        try:
            values = [float(v) for v in text.split(",") if v.strip() != ""]
        except ValueError:
            raise InputError(f"--rotate expects YAW[,PITCH[,ROLL]] in degrees, got '{text}'") from None
    else:
        values = [float(v) for v in text]
    if not 1 <= len(values) <= 3 or not all(np.isfinite(values)):
        raise InputError(f"--rotate expects one to three finite angles in degrees, got '{text}'")
    values = values + [0.0] * (3 - len(values))
    return sphere.rotation_matrix(*values)


__all__ = [
    "MAPPINGS", "Environment", "canonical_mapping", "detect_mapping", "read_environment", "as_environment",
    "our_orientation",
    "texel_solid_angles", "disc_rectangle_area", "integrate", "resample", "to_cubemap", "to_latlong",
    "to_angular", "to_mirrorball", "convert", "sample", "rotation_from_text", "clear_plan_cache",
]
