"""Pinhole cameras and their primary rays.

A camera sits at ``position`` looking at ``target`` with ``up`` as the approximate up
vector; ``fov`` is the **vertical** field of view in degrees. Its frame is right-handed
like the world's: right = forward × up, and a camera with the default orientation looks
along −Z with +Y up (``docs/conventions.md``).

Orbit placement (:func:`orbit_camera`): azimuth is measured about +Y from +Z toward +X
(azimuth 0 puts the camera on the +Z side looking toward −Z, the default view), elevation
up from the XZ plane. The default distance frames the bounding sphere of radius r: the
sphere's tangent cone fills the smaller field of view, d = r / sin(fov_min / 2) · margin.
"""

from __future__ import annotations

import functools
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from probetool.atomic import read_json
from probetool.brdf import pixel_hashes, reverse_bits32, sobol_2d
from probetool.errors import InputError


@dataclass
class Camera:
    position: np.ndarray
    target: np.ndarray
    up: np.ndarray
    fov: float
    width: int
    height: int

    def __post_init__(self) -> None:
        self.position = np.asarray(self.position, dtype=np.float64)
        self.target = np.asarray(self.target, dtype=np.float64)
        self.up = np.asarray(self.up, dtype=np.float64)
        for name in ("position", "target", "up"):
            value = getattr(self, name)
            if value.shape != (3,) or not np.all(np.isfinite(value)):
                raise InputError(f"camera {name} must be three finite numbers, got {value.tolist()}")
        if not 0.0 < self.fov < 180.0:
            raise InputError(f"camera field of view must be in (0, 180) degrees, got {self.fov}")
        if self.width < 1 or self.height < 1 or self.width * self.height > 1 << 26:
            raise InputError(f"image size {self.width}×{self.height} is out of range")
        forward = self.target - self.position
        if np.linalg.norm(forward) < 1e-12:
            raise InputError("camera position and target coincide")
        if np.linalg.norm(np.cross(forward, self.up)) < 1e-9 * np.linalg.norm(forward) * np.linalg.norm(self.up):
            raise InputError("camera up vector is parallel to the viewing direction")

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(right, up, forward) unit vectors of the camera frame."""
        forward = self.target - self.position
        forward = forward / np.linalg.norm(forward)
        right = np.cross(forward, self.up)
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        return right, up, forward

    def ray_directions(self, px: np.ndarray, py: np.ndarray) -> np.ndarray:
        """Unit directions through image-plane points (px right, py down, in pixels; (0, 0) the top-left corner)."""
        right, up, forward = self.basis()
        tan_half = np.tan(np.radians(self.fov) / 2.0)
        aspect = self.width / self.height
        x = (2.0 * np.asarray(px, dtype=np.float64) / self.width - 1.0) * tan_half * aspect
        y = (1.0 - 2.0 * np.asarray(py, dtype=np.float64) / self.height) * tan_half
        d = np.multiply.outer(x, right)
        d += np.multiply.outer(y, up)
        d += forward
        d /= np.sqrt(np.einsum("...c,...c->...", d, d))[..., None]
        return d

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pixel coordinates (px, py) and depth along forward of world points (inverse of :meth:`ray_directions`)."""
        right, up, forward = self.basis()
        rel = np.asarray(points, dtype=np.float64) - self.position
        depth = rel @ forward
        tan_half = np.tan(np.radians(self.fov) / 2.0)
        aspect = self.width / self.height
        x = (rel @ right) / depth / (tan_half * aspect)
        y = (rel @ up) / depth / tan_half
        return (x + 1.0) * 0.5 * self.width, (1.0 - y) * 0.5 * self.height, depth

    def to_dict(self) -> dict:
        d = asdict(self)
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in d.items()}


SUBPIXEL_SEED = 12345
SUBPIXEL_STREAMS = (0x0FF5, 0x0FF6)
"""Seed and hash streams (point scramble, pass shuffle) of :func:`pass_offsets`; fis uses other streams."""


def check_spp(spp) -> int:
    """``spp`` as an int ≥ 1, else a clear error."""
    if isinstance(spp, bool) or int(spp) != spp or spp < 1:
        raise InputError(f"samples per pixel must be an integer ≥ 1, got {spp}")
    return int(spp)


def owen_scramble(bits: np.ndarray, seed: np.ndarray) -> np.ndarray:
    """Hash-based nested uniform (Owen) scramble of 32-bit fixed-point values in [0, 1), one seed each
    (Burley 2020, "Practical Hash-based Owen Scrambling", JCGT 9(4), after Laine & Karras 2011).

    On the bit-reversed value the Laine–Karras hash flips each bit by a function of the lower bits only
    (additions and multiplications by even constants carry upward), so in the value's own order the
    i-th binary digit is flipped by a function of the digits above it: a nested digit scramble, which
    maps every (0, m, 2)-net to a (0, m, 2)-net and every point to a uniformly distributed one."""
    return reverse_bits32(_laine_karras(reverse_bits32(bits), seed))


def _laine_karras(reversed_bits, seed: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore"):
        x = np.asarray(seed, dtype=np.uint32) + np.asarray(reversed_bits, dtype=np.uint32)
        for constant in (0x6C50B47C, 0xB82F1E52, 0xC7AFE638, 0x8D22F6E6):
            x ^= x * np.uint32(constant)
    return x


def _pixel_seeds(ids: np.ndarray, seed: int) -> np.ndarray:
    """(P, 3) uint32 scramble seeds of pixels ``ids``: x, y and the pass shuffle, the top 32 bits of
    the hashes of :func:`probetool.brdf.pixel_hashes` on the streams :data:`SUBPIXEL_STREAMS`."""
    out = np.empty((np.size(ids), 3), dtype=np.uint32)
    out[:, :2] = pixel_hashes(ids, seed, SUBPIXEL_STREAMS[0]) >> np.uint64(32)
    out[:, 2] = pixel_hashes(ids, seed, SUBPIXEL_STREAMS[1])[:, 0] >> np.uint64(32)
    return out


@functools.lru_cache(maxsize=1)
def _image_seeds(width: int, height: int, seed: int) -> np.ndarray:
    """:func:`_pixel_seeds` of a whole image, kept for its passes (12 bytes per pixel)."""
    seeds = _pixel_seeds(np.arange(width * height), seed)
    seeds.setflags(write=False)
    return seeds


@functools.lru_cache(maxsize=16)
def _reversed_sobol(spp: int) -> np.ndarray:
    """Bit-reversed 32-bit coordinates (spp, 2) of the first ``spp`` Sobol points (read-only)."""
    table = reverse_bits32((sobol_2d(np.arange(spp)) * 2.0 ** 32).astype(np.uint64).astype(np.uint32))
    table.setflags(write=False)
    return table


def pass_offsets(spp: int, sample_pass: int, width: int, height: int, pixels: np.ndarray | None = None,
                 seed: int = SUBPIXEL_SEED) -> np.ndarray:
    """Sub-pixel offsets in [0, 1)² of pass ``sample_pass`` (0 ≤ k < ``spp``): (H, W, 2), or (P, 2) for
    the row-major pixel ids ``pixels`` (id = row·W + column).

    ``spp`` = 1 is the pixel centre. Otherwise each pixel p takes the first ``spp`` points of the 2-D Sobol
    (0, 2)-sequence (:func:`probetool.brdf.sobol_2d`), Owen-scrambled with its own seeds
    (:func:`owen_scramble`; seeds hashed from (p, ``seed``) by :func:`probetool.brdf.pixel_hashes`
    on the streams :data:`SUBPIXEL_STREAMS`, so every render is reproducible), and pass k reads point π_p(k), π_p a
    nested random permutation of the pass order (Burley's index shuffle; for spp = 2^m). For spp = 2^m each
    pixel's offsets are a (0, m, 2)-net — one point in every elementary interval of area 1/spp, in particular
    in each 1/spp slab of x and of y and each cell of a 2^⌈m/2⌉ × 2^⌊m/2⌋ grid — whose scramble differs from
    pixel to pixel, and the shuffle decorrelates the sub-pixel position from the pass's block of fis samples
    (which the same sequence orders by pass). On the 96² Stanford-bunny benchmark (conductor r = 0.3,
    ``fis --shadows``) this lowered the error of 16 spp against 256 spp from 3.6% (one jittered 4×4 grid in
    every pixel) to 2.9–3.1% (docs/benchmarks/render.md).
    """
    spp, k = check_spp(spp), int(sample_pass)
    if not 0 <= k < spp:
        raise InputError(f"sub-pixel pass {k} is outside 0…{spp - 1}")
    ids = None if pixels is None else np.asarray(pixels, dtype=np.int64).ravel()
    shape = (height, width, 2) if ids is None else (len(ids), 2)
    if spp == 1:
        return np.full(shape, 0.5)
    seeds = _image_seeds(int(width), int(height), int(seed)) if ids is None else _pixel_seeds(ids, int(seed))
    table = _reversed_sobol(spp)
    if spp & (spp - 1) == 0:  # the low m bits of a nested scramble of k < 2^m are a permutation of 0…2^m − 1
        index = owen_scramble(np.uint32(k), seeds[:, 2]) & np.uint32(spp - 1)
        points = table[index]
    else:
        points = np.broadcast_to(table[k], (len(seeds), 2))
    out = np.empty((len(seeds), 2))
    for d in range(2):
        out[:, d] = reverse_bits32(_laine_karras(points[:, d], seeds[:, d]))
    out *= 2.0 ** -32
    return out.reshape(shape)


def primary_rays(camera: Camera, spp: int = 1, seed: int = SUBPIXEL_SEED) -> tuple[np.ndarray, np.ndarray]:
    """Origin (3,) and unit directions (spp, H, W, 3) of the primary rays, pass k through
    :func:`pass_offsets` (spp, k) of every pixel."""
    spp = check_spp(spp)
    jj, ii = np.meshgrid(np.arange(camera.width, dtype=np.float64), np.arange(camera.height, dtype=np.float64))
    dirs = np.empty((spp, camera.height, camera.width, 3))
    for k in range(spp):
        offset = pass_offsets(spp, k, camera.width, camera.height, seed=seed)
        dirs[k] = camera.ray_directions(jj + offset[..., 0], ii + offset[..., 1])
    return camera.position.copy(), dirs


def orbit_camera(centre: np.ndarray, radius: float, width: int, height: int, fov: float = 35.0,
                 azimuth: float = 0.0, elevation: float = 15.0, distance: float | None = None,
                 margin: float = 1.1, target: np.ndarray | None = None, box: np.ndarray | None = None,
                 fit_box: bool = False) -> Camera:
    """A camera on a sphere around ``centre`` that frames the bounding sphere (see the module notes).

    With ``fit_box`` and an axis-aligned ``box`` (min, max corners) the default distance
    instead fits that box tightly (used for the wide look-dev grid).
    """
    if not 0.0 < fov < 180.0:
        raise InputError(f"camera field of view must be in (0, 180) degrees, got {fov}")
    if distance is None and not (fit_box and box is not None):
        half_v = np.radians(fov) / 2.0
        half_h = np.arctan(np.tan(half_v) * width / height)
        distance = radius / np.sin(min(half_v, half_h)) * margin
    if distance is not None and not distance > 0:
        raise InputError(f"camera distance must be positive, got {distance}")
    az, el = np.radians(azimuth), np.radians(elevation)
    direction = np.array([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)])
    look = np.asarray(centre if target is None else target, dtype=np.float64)
    up = np.array([0.0, 1.0, 0.0])
    if abs(np.cos(el)) < 1e-6:  # straight above/below: keep the image upright toward −Z
        up = np.array([-np.sin(az), 0.0, -np.cos(az)]) * np.sign(np.sin(el))
    if box is not None and fit_box:
        probe = Camera(position=look + direction, target=look, up=up, fov=fov, width=width, height=height)
        distance = _box_distance(probe, look, np.asarray(box, dtype=np.float64)) * margin
    return Camera(position=look + distance * direction, target=look, up=up, fov=fov,
                  width=width, height=height)


def _box_distance(camera: "Camera", look: np.ndarray, box: np.ndarray) -> float:
    """Smallest distance along the camera's axis at which all 8 corners of ``box`` (2, 3) are in view.

    A corner q (relative to the look-at point) at distance d has depth d + q·f and must satisfy
    |q·r| ≤ (d + q·f)·tan(h_fov/2) and |q·u| ≤ (d + q·f)·tan(v_fov/2).
    """
    right, up, forward = camera.basis()
    corners = np.array([[box[i, 0], box[j, 1], box[k, 2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)]) - look
    tan_v = np.tan(np.radians(camera.fov) / 2.0)
    tan_h = tan_v * camera.width / camera.height
    need = np.maximum(np.abs(corners @ right) / tan_h, np.abs(corners @ up) / tan_v) - corners @ forward
    return float(max(need.max(), 1e-9))


def camera_from_json(path: str | os.PathLike, width: int, height: int) -> Camera:
    """Read ``{"position": [x,y,z], "target" | "look_at": [x,y,z], "up": [x,y,z], "fov": deg}``.

    ``width``/``height`` in the file, when present, are used only if the caller gave none.
    """
    path = Path(path)
    data = read_json(path, "a JSON camera")
    if not isinstance(data, dict) or "position" not in data:
        raise InputError(f"{path}: a camera file needs at least 'position' and 'target' (or 'look_at')")
    target = data.get("target", data.get("look_at"))
    if target is None:
        raise InputError(f"{path}: a camera file needs 'target' (or 'look_at')")
    try:
        return Camera(position=np.asarray(data["position"], dtype=np.float64),
                      target=np.asarray(target, dtype=np.float64),
                      up=np.asarray(data.get("up", [0, 1, 0]), dtype=np.float64),
                      fov=float(data.get("fov", 35.0)), width=int(width or data.get("width", 512)),
                      height=int(height or data.get("height", 512)))
    except (TypeError, ValueError) as exc:
        raise InputError(f"{path}: bad camera values ({exc})") from None
