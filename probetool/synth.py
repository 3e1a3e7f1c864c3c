"""Synthetic captures: photographs of a chrome ball in an HDR environment, with known truth.

The ground truth of every accuracy benchmark. A lat-long environment (radiance at
infinity, :mod:`probetool.sphere` conventions) is photographed through a camera model;
the ball is a perfect mirror sphere of reflectance ρ (Schlick Fresnel optional); the
rest of the frame shows the environment itself. Each exposure then goes through a sensor
model and a response curve and is quantised like a real camera.

Geometry (camera space, the camera looks along −Z, +Y up, +X right)
-------------------------------------------------------------------
Continuous pixel coordinates put pixel (row i, column j) over [j, j+1]×[i, i+1], so its
centre is (j + ½, i + ½); OpenCV/array-index coordinates are these minus ½.

- Background: a pinhole through every pixel, ray ∝ ((x − W/2)/f, −(y − H/2)/f, −1) with
  f = focal_mm/sensor_mm·W pixels, for both camera models.
- ``ortho`` ball: a parallel view of a sphere of image radius r at (c_x, c_y). At
  normalised (a, b) = ((x − c_x)/r, −(y − c_y)/r) the normal is n = (a, b, √(1 − a² − b²))
  and the view ray v = (0, 0, −1) reflects to v − 2(v·n)n — exactly
  :func:`probetool.sphere.mirrorball_to_direction`; the centre shows +Z.
- ``perspective`` ball: a sphere of radius R = diameter/2 whose centre C lies at distance
  D along the pixel ray through (c_x, c_y). Exact ray–sphere intersection
  t = d·C − √((d·C)² − |C|² + R²), normal n = (t·d − C)/R, reflection d − 2(d·n)n. Its
  outline is the conic where the cone of half-angle α = asin(R/D) around C meets the
  image plane — an ellipse when the ball is off-axis (see :func:`ball_outline`).
- World directions: d_world = R_cam·d_cam with R_cam = ``sphere.rotation_matrix(yaw,
  pitch)`` (yaw 90° looks along −X); the environment rotated by R_env
  (``sphere.rotation_matrix(*env_rotation)``) is looked up at R_envᵀ·d_world.
- Ball radiance: F(cos θ_i)·L(reflected), F = ρ without Fresnel, else Schlick
  F = ρ + (1 − ρ)(1 − cos θ_i)^5 with cos θ_i = −d·n (Schlick 1994).
- Camera body (optional): a black disc of the given diameter at the camera's position,
  facing the ball; reflected rays that cross it see 0, as the photographer's camera
  does in a real probe. It is centred on the projection of the sphere's centre.

Anti-aliasing: jittered stratified supersampling (n×n strata per pixel, one uniform
sample in each). Pixels are classified from the hit test at their corners: background
pixels get ``Supersampling.background``², ball pixels ``.ball``², and pixels the outline
crosses (dilated by one pixel) ``.edge``² — 16² by default; the ball's area and
centroid measured from the rendered coverage match the exact outline to 1e-4 and 0.002 px.

Sensor and camera (per exposure k)
----------------------------------
The radiance image is first blurred by an optional Gaussian point-spread function of
σ pixels (defocus). Then x_k = L·V·g·t_k, with t_k = base_time·2^(k·ev_step) (shortest
first), V the vignetting V = 1 − v·(r/r_corner)², and g the gain that maps the median luminance of the frame to
``key`` in the middle exposure (or a given ``gain``). Noise, in full-scale units, is
Gaussian with variance x/N_e + σ_r² (shot noise of N_e = full_well·100/ISO electrons at
full scale, and read noise σ_r), then the sensor clips to [0, 1], the response curve
maps to [0, 1] and the value is quantised to 8 or 16 bits with rounding.

Memory: rendering and exposure work in tiles of ``TILE_ROWS`` rows (tiles render on up
to two threads; each tile has its own random stream, so results do not depend on the
thread count); one frame's codes exist at a time when writing.

Truth
-----
``truth.exr`` holds L·V·g·t_0: the radiance in the units of an ideal merge, i.e. the
sensor exposure of the *first* (shortest) frame before noise, clipping and response,
so merged = code_to_x(frame k)/(t_k/t_0) should equal it. Divide by g·t_0 (and V) to
get back the environment's own radiance units; ``truth.json`` has every number.
"""

from __future__ import annotations

import hashlib
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from probetool import sphere
from probetool.color import luminance
from probetool.camera_response import Response, ResponseCurve, apply_forward, response_to_json
from probetool.errors import InputError, ProcessingError
from probetool.sampling import sample_latlong

TILE_ROWS = 32
MAX_SAMPLES_PER_CHUNK = 1 << 19
HALF_MAX = 65504.0
FIXED_DATETIME = "2000:01:01 00:00:00"  # written into every frame so that output bytes are reproducible

# Marked shutter speeds of cameras in 1/3-stop steps (seconds).
NOMINAL_SHUTTER_TIMES = tuple(
    [1 / d for d in (8000, 6400, 5000, 4000, 3200, 2500, 2000, 1600, 1250, 1000, 800, 640, 500, 400, 320, 250,
                     200, 160, 125, 100, 80, 60, 50, 40, 30, 25, 20, 15, 13, 10, 8, 6, 5, 4)]
    + [0.3, 0.4, 0.5, 0.6, 0.8, 1, 1.3, 1.6, 2, 2.5, 3.2, 4, 5, 6, 8, 10, 13, 15, 20, 25, 30])

FORMATS = {  # name: (extension, sample type, bits)
    "jpg": (".jpg", "uint8", 8),
    "png": (".png", "uint8", 8),
    "png16": (".png", "uint16", 16),
    "tif16": (".tif", "uint16", 16),
}


# ----------------------------------------------------------------------------- models


@dataclass(frozen=True)
class Camera:
    """A pinhole camera (``perspective``) or a parallel view of the ball (``ortho``).

    ``focal_mm``/``sensor_mm`` give the focal length in pixels, f = focal_mm/sensor_mm·W,
    used by the background of both models and by the perspective ball.
    """

    model: str = "ortho"
    width: int = 1024
    height: int = 768
    focal_mm: float = 50.0
    sensor_mm: float = 36.0
    yaw_deg: float = 0.0
    pitch_deg: float = 0.0

    def __post_init__(self) -> None:
        if self.model not in ("ortho", "perspective"):
            raise InputError(f"unknown camera model '{self.model}' (use ortho or perspective)")
        if not (1 <= self.width <= 65536 and 1 <= self.height <= 65536):
            raise InputError(f"image size {self.width}×{self.height} out of range (1…65536)")
        if not (self.focal_mm > 0 and self.sensor_mm > 0 and math.isfinite(self.focal_mm) and math.isfinite(self.sensor_mm)):
            raise InputError("focal length and sensor width must be positive")

    @property
    def focal_px(self) -> float:
        return self.focal_mm / self.sensor_mm * self.width

    @property
    def principal_point(self) -> tuple[float, float]:
        return self.width / 2.0, self.height / 2.0

    @property
    def rotation(self) -> np.ndarray:
        """Camera-to-world rotation R_cam."""
        return sphere.rotation_matrix(self.yaw_deg, self.pitch_deg, 0.0)

    def rays(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Unit camera-space pinhole rays through continuous pixel coordinates (x, y)."""
        px, py = self.principal_point
        f = self.focal_px
        d = np.stack([(x - px) / f, -(y - py) / f, -np.ones_like(x, dtype=np.float64)], axis=-1)
        return sphere.normalize(d)


@dataclass(frozen=True)
class Ball:
    """The chrome ball: where its centre projects, its size and its surface.

    ``radius_px`` is the image radius for ``ortho``; for ``perspective`` it is
    f·tan(asin(R/D)), the radius of the outline the ball would have on the optical axis
    (the off-axis outline is an ellipse, see :func:`ball_outline`).
    """

    centre_px: tuple[float, float]
    radius_px: float
    diameter_mm: float = 100.0
    distance_m: float = 1.0
    reflectance: float = 0.65
    fresnel: bool = False
    camera_body_mm: float = 0.0

    def __post_init__(self) -> None:
        if not (0.0 <= self.camera_body_mm <= 10000.0):
            raise InputError(f"camera body diameter must be 0…10000 mm, got {self.camera_body_mm:g}")
        if not (self.radius_px >= 1.0 and math.isfinite(self.radius_px)):
            raise InputError(f"ball radius must be at least 1 pixel, got {self.radius_px:g}")
        if not (0.0 < self.reflectance <= 1.0):
            raise InputError(f"reflectance must be in (0, 1], got {self.reflectance:g}")
        if not (self.diameter_mm > 0 and self.distance_m > self.diameter_mm / 2000.0):
            raise InputError("the camera must be outside the ball (distance > ball radius)")


def make_ball(camera: Camera, centre_px: Sequence[float] | None = None, radius_px: float | None = None, *,
              diameter_mm: float = 100.0, distance_m: float | None = None, reflectance: float = 0.65,
              fresnel: bool = False, camera_body_mm: float = 0.0) -> Ball:
    """A :class:`Ball` from either its image radius or its distance (the other is derived).

    Perspective: D = R/sin(atan(r/f)) ⇔ r = f·tan(asin(R/D)). Ortho: the equivalent
    distant camera, r = f·R/D. With neither, r = 0.3·min(W, H).
    """
    centre = tuple(float(v) for v in (centre_px if centre_px is not None else camera.principal_point))
    if len(centre) != 2 or not all(math.isfinite(v) for v in centre):
        raise InputError("ball centre must be two finite numbers X,Y")
    cx, cy = centre
    if not (0.0 <= cx <= camera.width and 0.0 <= cy <= camera.height):
        raise InputError(f"ball centre ({cx:g}, {cy:g}) is outside the {camera.width}×{camera.height} frame")
    if diameter_mm <= 0:
        raise InputError(f"ball diameter must be positive, got {diameter_mm:g} mm")
    radius_m = diameter_mm / 2000.0
    f = camera.focal_px
    if radius_px is not None and distance_m is not None:
        raise InputError("give the ball's image radius or its distance, not both")
    if radius_px is None and distance_m is None:
        radius_px = 0.3 * min(camera.width, camera.height)
    if radius_px is not None:
        if not (radius_px >= 1.0):
            raise InputError(f"ball radius must be at least 1 pixel, got {radius_px:g}")
        if camera.model == "perspective":
            distance_m = radius_m / math.sin(math.atan(radius_px / f))
        else:
            distance_m = radius_m * f / radius_px
    else:
        if not (distance_m > radius_m):
            raise InputError(f"distance {distance_m:g} m puts the camera inside the {diameter_mm:g} mm ball")
        if camera.model == "perspective":
            radius_px = f * math.tan(math.asin(radius_m / distance_m))
        else:
            radius_px = f * radius_m / distance_m
    return Ball(centre_px=(cx, cy), radius_px=float(radius_px), diameter_mm=float(diameter_mm),
                distance_m=float(distance_m), reflectance=float(reflectance), fresnel=bool(fresnel),
                camera_body_mm=float(camera_body_mm))


@dataclass(frozen=True)
class Exposure:
    """The bracket: frame k has exposure time base_time·2^(k·ev_step), shortest first."""

    count: int = 7
    ev_step: float = 1.0
    base_time: float = 1.0 / 1024.0
    nominal_times: bool = False
    f_number: float = 8.0
    iso: int = 100

    def __post_init__(self) -> None:
        if not (1 <= self.count <= 64):
            raise InputError(f"number of exposures must be 1…64, got {self.count}")
        if not (self.ev_step > 0 and math.isfinite(self.ev_step)):
            raise InputError(f"EV step must be positive, got {self.ev_step:g}")
        if not (self.base_time > 0 and math.isfinite(self.base_time)):
            raise InputError(f"base exposure time must be positive, got {self.base_time:g}")
        if not (self.f_number > 0 and 1 <= self.iso <= 409600):
            raise InputError("f-number must be positive and ISO in 1…409600")

    @property
    def times(self) -> np.ndarray:
        """The true exposure times (seconds) the sensor integrates."""
        return self.base_time * 2.0 ** (self.ev_step * np.arange(self.count))

    @property
    def exif_times(self) -> np.ndarray:
        """The times written to EXIF: the true ones, or the nearest marked shutter speed."""
        if not self.nominal_times:
            return self.times
        table = np.log2(np.asarray(NOMINAL_SHUTTER_TIMES))
        idx = np.argmin(np.abs(np.log2(self.times)[:, None] - table[None, :]), axis=1)
        return np.asarray(NOMINAL_SHUTTER_TIMES)[idx]


@dataclass(frozen=True)
class Sensor:
    """Noise and optics: full well (electrons at full scale at ISO 100; 0 = no shot noise),
    read noise σ_r (fraction of full scale), vignetting v (light lost in the corners)."""

    full_well: float = 30000.0
    read_noise: float = 0.0005
    vignetting: float = 0.0

    def __post_init__(self) -> None:
        if not (self.full_well >= 0 and self.read_noise >= 0 and math.isfinite(self.full_well) and math.isfinite(self.read_noise)):
            raise InputError("full well and read noise must be non-negative numbers")
        if not (0.0 <= self.vignetting < 1.0):
            raise InputError(f"vignetting must be in [0, 1), got {self.vignetting:g}")


@dataclass(frozen=True)
class Supersampling:
    """Strata per axis in each pixel class; ``background = 0`` chooses it from the footprint
    (:meth:`background_strata`)."""

    background: int = 0
    ball: int = 4
    edge: int = 16

    def __post_init__(self) -> None:
        if not (0 <= self.background <= 64 and all(1 <= n <= 64 for n in (self.ball, self.edge))):
            raise InputError("supersampling counts must be 1…64 per axis (background 0 = automatic)")

    def background_strata(self, camera: Camera, env_width: int) -> int:
        """The background's strata: as given, or enough that samples are no farther apart than
        environment texels, n = ⌈(1/f) / (2π/W_env)⌉ clamped to 1…8 (1 when the environment is
        magnified, as it is for any lens longer than W_env/2π pixels)."""
        if self.background:
            return self.background
        return int(min(8, max(1, math.ceil((1.0 / camera.focal_px) / (2.0 * math.pi / env_width) - 1e-9))))


# ----------------------------------------------------------------------------- outline


def ball_outline(camera: Camera, ball: Ball, offset: Sequence[float] = (0.0, 0.0)) -> dict[str, Any]:
    """Where the ball is in the image (continuous pixel coordinates), for a frame shifted by ``offset``.

    ``centre_px``: projection of the ball's centre; ``radius_px``: see :class:`Ball`;
    ``ellipse``: the exact outline (centre, semi-axes a ≥ b, angle of the major axis in
    degrees from +x toward +y, i.e. clockwise on screen); ``area_px``: π·a·b. For
    ``ortho`` the outline is the circle itself. The perspective outline is the conic
    qᵀ(ĉĉᵀ − cos²α·I)q = 0 of image-plane points q = (x − p_x, −(y − p_y), −f); when the
    cone reaches 90° off the optical axis it is unbounded and ``ellipse`` is ``None``.
    ``inside_frame``: whether the whole outline lies within the frame.
    """
    dx, dy = float(offset[0]), float(offset[1])
    cx, cy = ball.centre_px[0] + dx, ball.centre_px[1] + dy
    out: dict[str, Any] = {"centre_px": [cx, cy], "radius_px": ball.radius_px}
    if camera.model == "ortho":
        ecx, ecy, a, b, angle = cx, cy, ball.radius_px, ball.radius_px, 0.0
    else:
        px, py = camera.principal_point
        f = camera.focal_px
        c_hat = camera.rays(np.array(ball.centre_px[0]), np.array(ball.centre_px[1]))
        cos2 = 1.0 - (ball.diameter_mm / 2000.0 / ball.distance_m) ** 2
        m = np.outer(c_hat, c_hat) - cos2 * np.eye(3)
        # q = A·[x, y, 1] for unshifted pixel coordinates, then shift the conic by the offset.
        a_map = np.array([[1.0, 0.0, -px], [0.0, -1.0, py], [0.0, 0.0, -f]])
        q = a_map.T @ m @ a_map
        q2, q1 = q[:2, :2], q[:2, 2]
        centre = np.linalg.solve(q2, -q1)
        k = float(centre @ q1 + q[2, 2])
        evals, evecs = np.linalg.eigh(q2 / -k)
        if not np.all(evals > 0):  # the silhouette cone reaches 90° off the axis: a parabola or hyperbola
            out.update(ellipse=None, area_px=None, inside_frame=False, centre_index_px=[cx - 0.5, cy - 0.5],
                       ellipse_centre_index_px=None)
            return out
        axes = 1.0 / np.sqrt(evals)  # eigh sorts ascending: the first is the major axis
        a, b = float(axes[0]), float(axes[1])
        major = evecs[:, 0]
        angle = float(np.degrees(np.arctan2(major[1], major[0])))
        angle = (angle + 90.0) % 180.0 - 90.0
        ecx, ecy = float(centre[0]) + dx, float(centre[1]) + dy
    out["ellipse"] = {"centre_px": [ecx, ecy], "semi_axes_px": [a, b], "angle_deg": angle}
    out["area_px"] = math.pi * a * b
    reach_x = math.hypot(a * math.cos(math.radians(angle)), b * math.sin(math.radians(angle)))
    reach_y = math.hypot(a * math.sin(math.radians(angle)), b * math.cos(math.radians(angle)))
    out["inside_frame"] = bool(ecx - reach_x >= 0 and ecx + reach_x <= camera.width
                               and ecy - reach_y >= 0 and ecy + reach_y <= camera.height)
    out["centre_index_px"] = [cx - 0.5, cy - 0.5]
    out["ellipse_centre_index_px"] = [ecx - 0.5, ecy - 0.5]
    return out


# ----------------------------------------------------------------------------- rendering


@dataclass
class _Tracer:
    env: np.ndarray
    camera: Camera
    ball: Ball
    to_env: np.ndarray  # camera space → environment lookup frame: R_envᵀ·R_cam
    offset: tuple[float, float] = (0.0, 0.0)
    _centre_cam: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        c_hat = self.camera.rays(np.array(self.ball.centre_px[0]), np.array(self.ball.centre_px[1]))
        self._centre_cam = c_hat * self.ball.distance_m

    def hits(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Whether frame coordinates (x, y) see the ball."""
        x, y = x - self.offset[0], y - self.offset[1]
        if self.camera.model == "ortho":
            cx, cy = self.ball.centre_px
            return (x - cx) ** 2 + (y - cy) ** 2 < self.ball.radius_px ** 2
        d = self.camera.rays(x, y)
        b = d @ self._centre_cam
        radius_m = self.ball.diameter_mm / 2000.0
        return (b > 0) & (b * b - (self._centre_cam @ self._centre_cam - radius_m ** 2) > 0)

    def radiance(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Radiance (…, 3) seen through frame coordinates (x, y): ball reflection or background."""
        x, y = x - self.offset[0], y - self.offset[1]
        rays = self.camera.rays(x, y)
        ball = self.ball
        if self.camera.model == "ortho":
            cx, cy = ball.centre_px
            a = (x - cx) / ball.radius_px
            b = -(y - cy) / ball.radius_px
            rho2 = a * a + b * b
            hit = rho2 < 1.0
            nz = np.sqrt(np.clip(1.0 - rho2, 0.0, 1.0))
            reflected = np.stack([2.0 * nz * a, 2.0 * nz * b, 2.0 * nz * nz - 1.0], axis=-1)
            cos_i = nz
            # In units of the ball's radius about its centre: the camera sits at D/R along +Z.
            surface = np.stack([a, b, nz], axis=-1)
            axis = np.array([0.0, 0.0, -1.0])  # the camera body faces the ball
            camera_at = np.array([0.0, 0.0, ball.distance_m / (ball.diameter_mm / 2000.0)])
            body_radius = ball.camera_body_mm / ball.diameter_mm
        else:
            centre = self._centre_cam
            radius_m = ball.diameter_mm / 2000.0
            bb = rays @ centre
            disc = bb * bb - (centre @ centre - radius_m ** 2)
            hit = (bb > 0) & (disc > 0)
            t = bb - np.sqrt(np.maximum(disc, 0.0))
            normal = (t[..., None] * rays - centre) / radius_m
            dn = np.sum(rays * normal, axis=-1)
            reflected = rays - 2.0 * dn[..., None] * normal
            cos_i = np.clip(-dn, 0.0, 1.0)
            surface = t[..., None] * rays
            axis = centre / ball.distance_m  # the camera body, at the origin, faces the ball
            camera_at = np.zeros(3)
            body_radius = ball.camera_body_mm / 2000.0
        directions = np.where(hit[..., None], reflected, rays) @ self.to_env.T
        radiance = sample_latlong(self.env, directions)
        if ball.fresnel:
            factor = ball.reflectance + (1.0 - ball.reflectance) * (1.0 - cos_i) ** 5
        else:
            factor = np.full(cos_i.shape, ball.reflectance)
        if body_radius > 0:
            factor = np.where(_hits_disc(surface, reflected, camera_at, axis, body_radius), 0.0, factor)
        return radiance * np.where(hit, factor, 1.0)[..., None]


def _hits_disc(origin: np.ndarray, direction: np.ndarray, centre: np.ndarray, normal: np.ndarray,
               radius: float) -> np.ndarray:
    """Whether rays origin + s·direction (s > 0) cross the disc of ``radius`` at ``centre`` facing ``normal``."""
    toward = direction @ normal
    with np.errstate(divide="ignore", invalid="ignore"):
        s = ((centre - origin) @ normal) / toward
    point = origin + s[..., None] * direction - centre
    return (toward < 0) & (s > 0) & (np.sum(point * point, axis=-1) < radius * radius)


def radiance_at(env: np.ndarray, camera: Camera, ball: Ball, x: np.ndarray, y: np.ndarray, *,
                env_rotation: Sequence[float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """Radiance (…, 3) seen through exact continuous pixel coordinates (x, y): one ray each, no anti-aliasing."""
    to_env = sphere.rotation_matrix(*env_rotation).T @ camera.rotation
    tracer = _Tracer(env=np.ascontiguousarray(env, dtype=np.float32), camera=camera, ball=ball, to_env=to_env)
    return tracer.radiance(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))


def render_radiance(env: np.ndarray, camera: Camera, ball: Ball, *, env_rotation: Sequence[float] = (0.0, 0.0, 0.0),
                    offset: Sequence[float] = (0.0, 0.0), supersampling: Supersampling = Supersampling(),
                    seed_key: Sequence[int] = (0,), progress: Callable[[int], None] | None = None,
                    jobs: int | None = None) -> tuple[np.ndarray, dict]:
    """The anti-aliased radiance image (H, W, 3) float32 of one frame, and sample counts.

    ``offset`` shifts the frame's content by (dx, dy) pixels (sub-pixel jitter between
    frames). Work goes in tiles of ``TILE_ROWS`` rows, each with its own random stream
    derived from ``seed_key`` and the tile index, so the result is deterministic and does
    not depend on ``jobs`` (threads rendering tiles; default: up to 2 cores).
    """
    from concurrent.futures import ThreadPoolExecutor

    env = np.ascontiguousarray(env, dtype=np.float32)
    to_env = sphere.rotation_matrix(*env_rotation).T @ camera.rotation
    tracer = _Tracer(env=env, camera=camera, ball=ball, to_env=to_env, offset=(float(offset[0]), float(offset[1])))
    h = camera.height
    out = np.empty((h, camera.width, 3), dtype=np.float32)
    counts = {"background": 0, "ball": 0, "edge": 0}
    starts = list(range(0, h, TILE_ROWS))
    jobs = max(1, min(jobs or min(2, os.cpu_count() or 1), len(starts)))

    strata = Supersampling(supersampling.background_strata(camera, env.shape[1]), supersampling.ball, supersampling.edge)

    def tile(index: int) -> tuple[int, np.ndarray, dict]:
        rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([*map(int, seed_key), index])))
        i0 = starts[index]
        return (i0, *_render_tile(tracer, i0, min(i0 + TILE_ROWS, h), strata, rng))

    with ThreadPoolExecutor(max_workers=jobs) as pool:
        for i0, block, tile_counts in pool.map(tile, range(len(starts))):
            out[i0:i0 + block.shape[0]] = block
            for name, n in tile_counts.items():
                counts[name] += n
            if progress is not None:
                progress(block.shape[0])
    return out, counts


def _render_tile(tracer: _Tracer, i0: int, i1: int, supersampling: Supersampling,
                 rng: np.random.Generator) -> tuple[np.ndarray, dict]:
    """Pixel rows i0…i1−1: classify pixels by the hit test at their corners, then supersample each class."""
    w, h = tracer.camera.width, tracer.camera.height
    # Corner hit tests for pixel rows i0−1 … i1 (one extra row each side for the dilation).
    lo, hi = max(i0 - 1, 0), min(i1 + 1, h)
    yy, xx = np.meshgrid(np.arange(lo, hi + 1, dtype=np.float64), np.arange(w + 1, dtype=np.float64), indexing="ij")
    corner = tracer.hits(xx, yy)
    c4 = np.stack([corner[:-1, :-1], corner[:-1, 1:], corner[1:, :-1], corner[1:, 1:]])
    inside, outside = c4.all(axis=0), ~c4.any(axis=0)
    edge = _dilate(~inside & ~outside)
    rows = slice(i0 - lo, i0 - lo + (i1 - i0))
    classes = {"background": outside[rows] & ~edge[rows], "ball": inside[rows] & ~edge[rows], "edge": edge[rows]}
    block = np.zeros((i1 - i0, w, 3), dtype=np.float64)
    counts = {}
    for name, n in (("background", supersampling.background), ("ball", supersampling.ball), ("edge", supersampling.edge)):
        ii, jj = np.nonzero(classes[name])
        counts[name] = int(ii.size)
        if ii.size:
            block[ii, jj] = _pixel_means(tracer, ii + i0, jj, n, rng)
    return block.astype(np.float32), counts


def _dilate(mask: np.ndarray) -> np.ndarray:
    """3×3 binary dilation."""
    padded = np.pad(mask, 1)
    out = np.zeros_like(mask)
    h, w = mask.shape
    for di in range(3):
        for dj in range(3):
            out |= padded[di:di + h, dj:dj + w]
    return out


def _pixel_means(tracer: _Tracer, ii: np.ndarray, jj: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Mean radiance over n×n jittered strata of each pixel (row ii, column jj)."""
    strata = (np.arange(n * n) % n, np.arange(n * n) // n)
    per_chunk = max(1, MAX_SAMPLES_PER_CHUNK // (n * n))
    means = np.empty((ii.size, 3), dtype=np.float64)
    for start in range(0, ii.size, per_chunk):
        i = ii[start:start + per_chunk, None].astype(np.float64)
        j = jj[start:start + per_chunk, None].astype(np.float64)
        jitter = rng.random((2, i.shape[0], n * n))
        x = j + (strata[0][None, :] + jitter[0]) / n
        y = i + (strata[1][None, :] + jitter[1]) / n
        means[start:start + per_chunk] = tracer.radiance(x, y).mean(axis=1)
    return means


def lens_blur(radiance: np.ndarray, sigma_px: float) -> np.ndarray:
    """Defocus as a Gaussian point-spread function of σ pixels on linear radiance (edges reflected)."""
    if sigma_px <= 0:
        return radiance
    import cv2

    return cv2.GaussianBlur(radiance, (0, 0), sigmaX=float(sigma_px), sigmaY=float(sigma_px),
                            borderType=cv2.BORDER_REFLECT)


def vignetting_map(camera: Camera, strength: float) -> np.ndarray:
    """V = 1 − v·(r/r_corner)² at pixel centres, r measured from the principal point: (H, W)."""
    px, py = camera.principal_point
    x = np.arange(camera.width) + 0.5 - px
    y = np.arange(camera.height) + 0.5 - py
    r2 = y[:, None] ** 2 + x[None, :] ** 2
    return (1.0 - strength * r2 / (px * px + py * py)).astype(np.float32)



def expose(radiance: np.ndarray, scale: float, sensor: Sensor, iso: int, response: Response, bits: int,
           rng_key: Sequence[int], vignetting: np.ndarray | None = None) -> np.ndarray:
    """Integer codes of one exposure: x = L·V·scale, Gaussian shot + read noise, clip, response, rounding.

    Rows are processed in tiles of ``TILE_ROWS``, each with its own noise stream derived
    from ``rng_key`` and the tile index.
    """
    h = radiance.shape[0]
    full = float(2 ** bits - 1)
    codes = np.empty(radiance.shape, dtype=np.uint8 if bits == 8 else np.uint16)
    electrons = sensor.full_well * 100.0 / iso
    for tile, i0 in enumerate(range(0, h, TILE_ROWS)):
        i1 = min(i0 + TILE_ROWS, h)
        x = radiance[i0:i1].astype(np.float64) * scale
        if vignetting is not None:
            x *= vignetting[i0:i1, :, None]
        variance = np.full(x.shape, sensor.read_noise ** 2)
        if electrons > 0:
            variance += np.maximum(x, 0.0) / electrons
        if np.any(variance > 0):
            rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([*map(int, rng_key), tile])))
            x = x + np.sqrt(variance) * rng.standard_normal(x.shape)
        y = apply_forward(response, np.clip(x, 0.0, 1.0))
        codes[i0:i1] = np.rint(y * full).astype(codes.dtype)
    return codes


# ----------------------------------------------------------------------------- the whole capture


@dataclass(frozen=True)
class SynthSettings:
    """Everything a capture depends on (recorded in truth.json)."""

    camera: Camera
    ball: Ball
    exposure: Exposure = Exposure()
    sensor: Sensor = Sensor()
    response: Response = ResponseCurve("srgb", {})
    supersampling: Supersampling = Supersampling()
    env_rotation: tuple[float, float, float] = (0.0, 0.0, 0.0)
    jitter_px: float = 0.0
    key: float = 0.18
    gain: float | None = None
    file_format: str = "jpg"
    quality: int = 95
    seed: int = 0
    truth_type: str = "half"
    blur_px: float = 0.0

    def __post_init__(self) -> None:
        if not (0.0 <= self.blur_px <= 100.0):
            raise InputError(f"blur must be in [0, 100] pixels, got {self.blur_px:g}")
        if self.truth_type not in ("half", "float"):
            raise InputError(f"truth sample type must be half or float, got '{self.truth_type}'")
        if self.file_format not in FORMATS:
            raise InputError(f"unknown format '{self.file_format}' (use {', '.join(FORMATS)})")
        if not (0.0 <= self.jitter_px <= 100.0):
            raise InputError(f"jitter must be in [0, 100] pixels, got {self.jitter_px:g}")
        if not (0.0 < self.key < 1.0):
            raise InputError(f"key must be in (0, 1), got {self.key:g}")
        if self.gain is not None and not (self.gain > 0 and math.isfinite(self.gain)):
            raise InputError(f"gain must be positive, got {self.gain:g}")
        if not (1 <= self.quality <= 100):
            raise InputError(f"JPEG quality must be 1…100, got {self.quality}")
        if self.seed < 0:
            raise InputError("seed must be non-negative")


@dataclass
class Capture:
    """A rendered bracket in memory: codes per frame, the truth radiance, the truth record."""

    frames: list[np.ndarray]
    truth_radiance: np.ndarray
    truth: dict[str, Any]
    sample_counts: dict[str, int]


def frame_offsets(count: int, jitter_px: float, seed: int) -> np.ndarray:
    """Per-frame content shifts (dx, dy): frame 0 is the reference (0, 0), the others uniform in ±jitter."""
    offsets = np.zeros((count, 2))
    if jitter_px > 0 and count > 1:
        rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed), 2])))
        offsets[1:] = rng.uniform(-jitter_px, jitter_px, size=(count - 1, 2))
    return offsets


def render_capture(env: np.ndarray, settings: SynthSettings, progress: Callable[[int], None] | None = None,
                   on_frame: Callable[[int, np.ndarray], None] | None = None) -> Capture:
    """Render every frame of a bracket (codes) and the truth radiance; nothing is written.

    With ``on_frame(k, codes)`` each frame is handed over as soon as it exists and not kept
    (``Capture.frames`` stays empty), so memory holds one frame's codes at a time.
    """
    env = np.asarray(env, dtype=np.float32)
    if env.ndim != 3 or env.shape[2] != 3:
        raise InputError(f"environment must be an H×W×3 image, got shape {env.shape}")
    if not np.isfinite(env).all():
        raise InputError(f"environment has {int(np.count_nonzero(~np.isfinite(env)))} non-finite sample(s)")
    if env.min() < 0:
        raise InputError("environment has negative radiance (clamp it first, as read_environment does)")
    s = settings
    cam, ball, exp = s.camera, s.ball, s.exposure
    bits = FORMATS[s.file_format][2]
    offsets = frame_offsets(exp.count, s.jitter_px, s.seed)
    times = exp.times
    vignette = vignetting_map(cam, s.sensor.vignetting) if s.sensor.vignetting > 0 else None
    radiance0, counts = render_radiance(env, cam, ball, env_rotation=s.env_rotation, offset=offsets[0],
                                        supersampling=s.supersampling, seed_key=(s.seed, 0, 0), progress=progress)
    radiance0 = lens_blur(radiance0, s.blur_px)
    lit = radiance0 if vignette is None else radiance0 * vignette[:, :, None]
    if s.gain is not None:
        gain, gain_rule = float(s.gain), "given"
    else:
        lum = luminance(lit)
        level = float(np.median(lum))
        if not level > 0:
            level = float(np.mean(lum))
        if not (level > 0 and math.isfinite(level)):
            raise ProcessingError("the rendered frame is black: cannot choose an exposure (give --gain)")
        middle = exp.count // 2
        gain = s.key / (level * times[middle])
        gain_rule = f"median luminance of frame {middle} → {s.key:g} of full scale"
    frames, stats = [], []
    for k in range(exp.count):
        if k == 0 or not np.any(offsets[k] != offsets[0]):
            radiance = radiance0
        else:
            radiance, _ = render_radiance(env, cam, ball, env_rotation=s.env_rotation, offset=offsets[k],
                                          supersampling=s.supersampling, seed_key=(s.seed, 0, k), progress=progress)
            radiance = lens_blur(radiance, s.blur_px)
        codes = expose(radiance, gain * times[k], s.sensor, exp.iso, s.response, bits,
                       rng_key=(s.seed, 1, k), vignetting=vignette)
        stats.append({"saturated_fraction": float((codes == 2 ** bits - 1).any(axis=2).mean()),
                      "black_fraction": float((codes == 0).all(axis=2).mean())})
        if on_frame is None:
            frames.append(codes)
        else:
            on_frame(k, codes)
        del radiance
    truth_radiance = (lit * np.float32(gain * times[0])).astype(np.float32)
    truth_type = "float" if float(truth_radiance.max()) > HALF_MAX else s.truth_type  # never clamp the truth
    truth = _truth_record(s, offsets, gain, gain_rule, counts, bits, truth_type, env.shape[1], stats)
    return Capture(frames=frames, truth_radiance=truth_radiance, truth=truth, sample_counts=counts)


def _truth_record(s: SynthSettings, offsets: np.ndarray, gain: float, gain_rule: str, counts: dict, bits: int,
                  truth_type: str, env_width: int, stats: list[dict]) -> dict:
    cam, ball, exp = s.camera, s.ball, s.exposure
    times, exif_times = exp.times, exp.exif_times
    ext = FORMATS[s.file_format][0]
    frames = []
    for k in range(exp.count):
        outline = ball_outline(cam, ball, offsets[k])
        frames.append({
            "file": frame_name(k, ext),
            "exposure_time": float(times[k]),
            "exif_exposure_time": float(exif_times[k]),
            "relative_exposure": float(times[k] / times[0]),
            "ev": float(k * exp.ev_step),
            "jitter_px": [float(offsets[k][0]), float(offsets[k][1])],
            "ball": outline,
            **stats[k],
        })
    blind_half_angle = math.degrees(math.asin(ball.diameter_mm / 2000.0 / ball.distance_m)) if cam.model == "perspective" else 0.0
    return {
        "format_version": 1,
        "generator": generator_versions(),
        "pixel_convention": "continuous pixel coordinates: pixel (row i, column j) spans [j, j+1]×[i, i+1], "
                            "centre (j+0.5, i+0.5); *_index_px fields are the same points in array-index "
                            "(OpenCV) coordinates, i.e. minus 0.5",
        "image": {"width": cam.width, "height": cam.height, "format": s.file_format, "bits": bits,
                  "jpeg_quality": s.quality if s.file_format == "jpg" else None},
        "camera": {**asdict(cam), "focal_px": cam.focal_px, "principal_point_px": list(cam.principal_point),
                   "focal_35mm_equivalent": cam.focal_mm * 36.0 / cam.sensor_mm,
                   "camera_to_world": cam.rotation.tolist(),
                   "forward_world": (cam.rotation @ np.array([0.0, 0.0, -1.0])).tolist()},
        "ball": {**asdict(ball), "centre_px": list(ball.centre_px),
                 "blind_cone_half_angle_deg": blind_half_angle, "outline": ball_outline(cam, ball),
                 "camera_body": {"diameter_mm": ball.camera_body_mm, "radiance": 0.0,
                                 "model": "a black disc at the camera's position facing the ball",
                                 "angular_radius_deg": math.degrees(math.atan(ball.camera_body_mm / 2000.0 / ball.distance_m))}},
        "exposure": {"count": exp.count, "ev_step": exp.ev_step, "base_time": exp.base_time,
                     "times": [float(t) for t in times], "exif_times": [float(t) for t in exif_times],
                     "exif_times_are": "nominal marked shutter speeds (the sensor integrates the true times)"
                     if exp.nominal_times else "the true times",
                     "f_number": exp.f_number, "iso": exp.iso, "order": "shortest first"},
        "optics": {"blur_sigma_px": s.blur_px, "blur_model": "Gaussian PSF on linear radiance, before vignetting"},
        "sensor": {"full_well": s.sensor.full_well, "electrons_at_full_scale": s.sensor.full_well * 100.0 / exp.iso,
                   "read_noise": s.sensor.read_noise, "vignetting": s.sensor.vignetting,
                   "noise_model": "x + N(0, x/electrons + read_noise²), x in full-scale units, then clip to [0, 1]",
                   "vignetting_model": "V = 1 − vignetting·(r/r_corner)², r from the principal point"},
        "gain": gain,
        "gain_rule": gain_rule,
        "response": response_to_json(s.response, code_table_bits=bits),
        "radiance": {"file": "truth.exr", "sample_type": truth_type,
                     "units": "sensor exposure of frame 0 before noise, clipping and response: "
                              "L_env·F·V·gain·times[0]; a merged HDR relative to the first frame should equal it",
                     "scale_to_environment": 1.0 / (gain * float(times[0]))},
        "environment": {"rotation_deg": list(s.env_rotation)},
        "supersampling": {**asdict(s.supersampling), "background_used": s.supersampling.background_strata(cam, env_width),
                          "pixels": counts, "method": "jittered stratified, n×n per pixel"},
        "jitter_px": s.jitter_px,
        "seed": s.seed,
        "frames": frames,
    }


def generator_versions() -> dict[str, str]:
    """Versions of what determines the output bytes (the encoders, the random streams)."""
    import OpenImageIO

    from probetool import __version__

    return {"probetool": __version__, "openimageio": OpenImageIO.__version__, "numpy": np.__version__}


def frame_name(index: int, ext: str) -> str:
    return f"frame_{index:02d}{ext}"


def file_sha256(path: str | os.PathLike) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def output_names(settings: SynthSettings) -> list[str]:
    """The files of a capture, in writing order: the frames, truth.exr, truth.json."""
    ext = FORMATS[settings.file_format][0]
    return [frame_name(k, ext) for k in range(settings.exposure.count)] + ["truth.exr", "truth.json"]


def synthesize(env: np.ndarray, settings: SynthSettings, out_dir: str | os.PathLike, *, env_record: dict[str, Any],
               attributes: dict[str, Any], progress: Callable[[int], None] | None = None) -> tuple[Capture, list[Path]]:
    """Render a capture and write it into ``out_dir`` as one atomic group.

    Each frame goes to a temporary file in ``out_dir`` as soon as it is rendered (memory
    holds one frame's codes); all files are renamed into place together at the end, so a
    failure leaves the folder as it was. Returns the capture (without frames) and the paths.
    """
    from probetool.atomic import atomic_outputs

    out_dir = _output_folder(out_dir)
    paths = [out_dir / name for name in output_names(settings)]
    with atomic_outputs(paths) as temps:
        capture = render_capture(env, settings, progress,
                                 on_frame=lambda k, codes: _write_frame(temps[k], codes, settings, k, attributes))
        _write_truth(temps[-2], temps[-1], capture, env_record, attributes)
    return capture, paths


def write_capture(capture: Capture, settings: SynthSettings, out_dir: str | os.PathLike, *,
                  env_record: dict[str, Any], attributes: dict[str, Any]) -> list[Path]:
    """Write an in-memory capture (frames, truth.exr, truth.json) into ``out_dir`` as one atomic group."""
    from probetool.atomic import atomic_outputs

    if len(capture.frames) != settings.exposure.count:
        raise ProcessingError("the capture holds no frames (it was rendered with on_frame)")
    out_dir = _output_folder(out_dir)
    paths = [out_dir / name for name in output_names(settings)]
    with atomic_outputs(paths) as temps:
        for k, codes in enumerate(capture.frames):
            _write_frame(temps[k], codes, settings, k, attributes)
        _write_truth(temps[-2], temps[-1], capture, env_record, attributes)
    return paths


def _output_folder(out_dir: str | os.PathLike) -> Path:
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"{out_dir}: exists and is not a directory")
    out_dir.mkdir(parents=True, exist_ok=True)
    return out_dir


def _write_frame(path: Path, codes: np.ndarray, settings: SynthSettings, k: int, attributes: dict[str, Any]) -> None:
    from probetool.image_io import write_image

    _, sample_type, bits = FORMATS[settings.file_format]
    exp, cam = settings.exposure, settings.camera
    exif = {"exposure_time": float(exp.exif_times[k]), "f_number": exp.f_number, "iso": exp.iso,
            "focal_length_mm": cam.focal_mm, "make": "probetool", "model": "synth"}
    attrs = {**attributes, "DateTime": FIXED_DATETIME,
             "Exif:FocalLengthIn35mmFilm": int(round(cam.focal_mm * 36.0 / cam.sensor_mm))}
    write_image(path, codes.astype(np.float32) / np.float32(2 ** bits - 1), sample_type=sample_type, exif=exif,
                quality=settings.quality, attributes=attrs)


def _write_truth(exr_path: Path, json_path: Path, capture: Capture, env_record: dict[str, Any],
                 attributes: dict[str, Any]) -> None:
    from probetool.atomic import write_json_atomic
    from probetool.image_io import write_image

    write_image(exr_path, capture.truth_radiance, sample_type=capture.truth["radiance"]["sample_type"],
                attributes={**attributes, "DateTime": FIXED_DATETIME})
    write_json_atomic(json_path, {**capture.truth, "environment": {**env_record, **capture.truth["environment"]}})


def settings_record(settings: SynthSettings) -> dict[str, Any]:
    """The settings as plain JSON (the response without its code table), for provenance attributes."""
    s = settings
    return {"camera": asdict(s.camera), "ball": asdict(s.ball), "exposure": asdict(s.exposure), "truth_type": s.truth_type,
            "sensor": asdict(s.sensor), "response": response_to_json(s.response),
            "supersampling": asdict(s.supersampling), "env_rotation": list(s.env_rotation),
            "jitter_px": s.jitter_px, "blur_px": s.blur_px, "key": s.key, "gain": s.gain, "format": s.file_format,
            "quality": s.quality, "seed": s.seed}


def read_environment(path: str | os.PathLike) -> tuple[np.ndarray, dict[str, Any]]:
    """A lat-long HDR environment as (H, W, 3) float32 radiance, and a record of the file.

    A map in OpenEXR's typed lat-long orientation is turned into ours. Refuses display-encoded
    (8/16-bit) images, maps that are not 2:1 and non-finite values;
    clamps negative samples (lossy EXR compression leaves small ones) to 0 with a warning.
    """
    from probetool.image_io import read_image
    from probetool.log import warn
    from probetool.maps import our_orientation

    image = read_image(path, check_finite=False)
    if image.metadata.get("encoding") == "display":
        raise InputError(f"{path}: an {image.bits}-bit display image, not a linear HDR environment (use EXR, HDR or PFM)")
    if abs(image.width - 2 * image.height) > 1:
        raise InputError(f"{path}: a lat-long environment must be 2:1, got {image.width}×{image.height}")
    pixels = np.ascontiguousarray(our_orientation(image, "latlong").rgb(), dtype=np.float32)
    bad = int(np.count_nonzero(~np.isfinite(pixels)))
    if bad:
        raise InputError(f"{path}: {bad} non-finite (NaN/Inf) sample(s) in the environment")
    negative = int(np.count_nonzero(pixels < 0))
    if negative:
        warn("%s: %d negative sample(s) clamped to 0", path, negative)
        pixels = np.maximum(pixels, 0.0)
    record = {"path": str(path), "name": Path(path).name, "sha256": file_sha256(path),
              "width": image.width, "height": image.height, "max": float(pixels.max())}
    return pixels, record
