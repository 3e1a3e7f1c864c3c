"""Unwrap a photographed chrome ball into directions: orthographic and perspective models.

**Frames.** The *camera frame* is the world frame of ``docs/conventions.md`` with the
camera at the origin looking along −Z (+X right, +Y up). The *ball frame* has its origin at
the ball centre and +Z pointing from the ball toward the camera; for a ball on the optical
axis (and always for the orthographic model) it equals the camera frame. Results are in
the ball frame and the rotation ``ball_to_camera`` is recorded so a caller can turn them
back (for an off-axis ball the two differ by the angle between the optical axis and the
line of sight to the ball).

**Orthographic model** (camera infinitely far): exactly ``sphere.mirrorball_to_direction``:
image point (x, y) = (cx + a·r, cy − b·r) shows direction d with θ = 2·asin ρ. Every
direction but −Z is seen; incidence cosine cos i = n_z = √(1 − ρ²).

**Perspective model** (pinhole at finite distance D from the centre of a ball of radius R):
a view ray from P = D·ẑ hits the sphere at unit normal n = (sin α·ê, cos α) and reflects
to d = v − 2(v·n)n, v = (n − P/R)/|n − P/R|. In the plane of ẑ and d the reflected polar
angle θ(α) increases monotonically from 0 (α = 0) to π − asin(R/D) at the tangent point
α = acos(R/D): the **blind cone** around −Z has half-angle asin(R/D). Mapping a direction
to the ball therefore solves θ(α) = acos(d_z) for α — the far-field case of Alhazen's
problem (Miller & Hoffman, "Illumination and reflection maps", SIGGRAPH 1984 course
notes; Debevec, "Rendering synthetic objects into real scenes", SIGGRAPH 1998) — done here
by a monotone lookup table followed by Newton steps (|Δθ| < 1e-10 rad). The point R·n is
then projected by the pinhole (focal length f in pixels, principal point at the frame
centre unless given). The line of sight to the ball and R/D come from the detected
silhouette: the two rim points on the radial line through the principal point are the
extreme rays of the silhouette cone, so its axis is their bisector and its half-angle β
half their angle, with R/D = sin β.

**Radiometry.** A chrome ball reflects a fraction F of the light: L = I / F with F the
reflectance (default 0.65, a typical polished steel/chrome ball; Reinhard et al., *High
Dynamic Range Imaging*, 2nd ed., §9.2) or, with ``fresnel``, Schlick's approximation for
a metal F(i) = F0 + (1 − F0)(1 − cos i)^5 with F0 the reflectance (Schlick, CGF 13(3), 1994).

**Reflectance calibration** (:func:`calibrate_reflectance`). The frame around the ball
shows the scene directly, and the ball shows the same directions in its outermost pixels:
the camera's view cone lies just outside the blind cone (orthographic model: a direction γ
from −Z is seen at normalised radius cos(γ/2), i.e. r·γ²/8 pixels inside the rim, at
incidence (π − γ)/2 — 70–85° for usual lenses). Each such ball pixel is traced through the
model (:func:`trace_pixels`) and compared with the direct view averaged over its reflected
footprint; R per channel is the median ratio (Schlick F0 with ``fresnel``). The rim is so
compressed that a 0.1 px outline error biases R by 1–2 %, so the outline is first corrected
photometrically (the geometry at which every ball pixel agrees with the direct view). This
is sound for a distant scene; a nearby one adds parallax between the camera and the ball.

**Validity.** Directions the ball cannot show are recorded, never invented: the blind
cone, the grazing rim within ``rim_mask_deg`` of it, the outermost ``edge_px`` source
pixels (mixed with the background), and parts of the ball outside the frame. ``fill``
replaces them by a smooth push–pull interpolation of the valid texels (Gortler et al.,
"The Lumigraph", SIGGRAPH 1996, §3.3) and says so; alpha stays the validity mask.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from probetool import sphere
from probetool.circle_fit import Circle
from probetool.errors import InputError, ProcessingError
from probetool.log import info, warn

DEFAULT_REFLECTANCE = 0.65
Reflectance = float | tuple[float, ...]
"""A reflectance: one number, or one per channel (e.g. from :func:`calibrate_reflectance`)."""
DEFAULT_RIM_MASK_DEG = 2.0
EDGE_PX = 0.75
"""Source pixels whose centre is closer than this to the silhouette mix ball and background."""


# ----------------------------------------------------------------------------- geometry


@dataclass(frozen=True)
class BallGeometry:
    """Where the ball is and how the camera saw it.

    ``circle`` the silhouette in pixels; ``camera`` 'ortho' or 'perspective'. Perspective
    only: ``focal_px``, ``principal`` (px), ``radius_over_distance`` = R/D = sin β,
    ``ball_to_camera`` (3×3 rotation from the ball frame to the camera frame).
    """

    circle: Circle
    width: int
    height: int
    camera: str = "ortho"
    focal_px: float | None = None
    principal: tuple[float, float] | None = None
    radius_over_distance: float = 0.0
    ball_to_camera: np.ndarray | None = None

    @property
    def blind_cone_deg(self) -> float:
        """Half-angle of the cone of directions hidden behind the ball: asin(R/D) (0 for ortho)."""
        return float(np.degrees(np.arcsin(self.radius_over_distance)))

    @property
    def distance_over_radius(self) -> float:
        return float("inf") if self.radius_over_distance == 0 else 1.0 / self.radius_over_distance

    def to_metadata(self) -> dict:
        c = self.circle
        meta = {"center": [round(c.cx, 4), round(c.cy, 4)], "radius": round(c.r, 4), "camera": self.camera,
                "frame": [self.width, self.height], "blind_cone_deg": round(self.blind_cone_deg, 5),
                "coordinates": "pixel centres at (column + 0.5, row + 0.5), y down"}
        if self.camera == "perspective":
            meta.update(focal_px=round(float(self.focal_px), 4), principal=[round(p, 4) for p in self.principal],
                        distance_over_radius=round(self.distance_over_radius, 6),
                        ball_to_camera=np.round(self.ball_to_camera, 9).tolist())
        return meta


def _pixel_ray(x: np.ndarray, y: np.ndarray, focal_px: float, principal: tuple[float, float]) -> np.ndarray:
    """Unit camera-frame ray through image point (x, y) (y down) of a pinhole looking along −Z."""
    d = np.stack([(np.asarray(x, float) - principal[0]) / focal_px, -(np.asarray(y, float) - principal[1]) / focal_px,
                  -np.ones(np.shape(x))], axis=-1)
    return sphere.normalize(d)


def _rotation_z_to(target: np.ndarray) -> np.ndarray:
    """The smallest rotation taking +Z to the unit vector ``target`` (Rodrigues)."""
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(z, target)
    s, c = np.linalg.norm(v), float(z @ target)
    if s < 1e-15:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = v / s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * kx + (1 - c) * kx @ kx


def ortho_geometry(circle: Circle, width: int, height: int) -> BallGeometry:
    return BallGeometry(circle=circle, width=width, height=height)


def fit_silhouette_cone(points: np.ndarray, focal_px: float, principal: tuple[float, float]) -> tuple[np.ndarray, float]:
    """Axis ĉ and half-angle β of the cone of rays tangent to the ball, from rim points.

    Every rim ray q̂ satisfies q̂·ĉ = cos β, which is linear in m = ĉ / cos β: Q·m = 1 in
    the least-squares sense, then ĉ = m/|m| and cos β = 1/|m|. Exact for the perspective
    outline whatever its ellipticity (an off-axis ball's outline is an ellipse).
    """
    q = _pixel_ray(points[:, 0], points[:, 1], focal_px, principal)
    m, *_ = np.linalg.lstsq(q, np.ones(len(q)), rcond=None)
    norm = float(np.linalg.norm(m))
    if not norm > 1.0:
        raise InputError("rim points do not describe a cone in front of the camera")
    return m / norm, float(np.arccos(1.0 / norm))


def _project(ray: np.ndarray, focal_px: float, principal: tuple[float, float]) -> tuple[float, float]:
    """Image point (y down) of a camera-frame ray in front of the pinhole (inverse of _pixel_ray)."""
    return (principal[0] + focal_px * ray[0] / -ray[2], principal[1] - focal_px * ray[1] / -ray[2])


def cone_outline_circle(axis: np.ndarray, beta: float, focal_px: float, principal: tuple[float, float]) -> Circle:
    """The circle through the outline's two points on the radial line of a silhouette cone
    (axis ĉ, half-angle β): its rays ĉ·cos β ± û·sin β, û the unit vector ⊥ ĉ toward the
    image's radial direction. The inverse of how :func:`perspective_geometry` makes the
    cone from a circle, so the two agree exactly on the radial line (an off-axis outline
    is an ellipse; this is its major axis)."""
    axis = sphere.normalize(np.asarray(axis, np.float64))
    radial = np.array([axis[0], axis[1], 0.0])  # the image's radial direction, camera frame
    if np.hypot(axis[0], axis[1]) < 1e-9:
        radial = np.array([1.0, 0.0, 0.0])
    u = sphere.normalize(radial - (radial @ axis) * axis)
    p1 = _project(np.cos(beta) * axis - np.sin(beta) * u, focal_px, principal)
    p2 = _project(np.cos(beta) * axis + np.sin(beta) * u, focal_px, principal)
    return Circle(0.5 * (p1[0] + p2[0]), 0.5 * (p1[1] + p2[1]), 0.5 * float(np.hypot(p2[0] - p1[0], p2[1] - p1[1])))


def perspective_geometry(circle: Circle, width: int, height: int, *, focal_px: float | None = None,
                         distance_over_radius: float | None = None,
                         principal: tuple[float, float] | None = None,
                         edge_points: np.ndarray | None = None) -> BallGeometry:
    """Perspective geometry from the silhouette and what is known about the camera.

    With ``focal_px``: the line of sight and R/D come from the silhouette — fitted to the
    detector's ``edge_points`` as a cone (:func:`fit_silhouette_cone`) when given (the
    geometry's circle is then that cone's outline, :func:`cone_outline_circle`), else from
    the circle's two rim points on the radial line (module docstring). Without it,
    ``distance_over_radius`` (D/R, e.g. from --distance-m and --ball-mm) gives
    β = asin(R/D) and f = r / tan β, assuming the ball near the principal point.
    """
    principal = principal or (width / 2.0, height / 2.0)
    if focal_px is None:
        if distance_over_radius is None:
            raise InputError("the perspective model needs the focal length (--focal-mm and --sensor-mm, or EXIF)"
                             " or the distance and ball size (--distance-m and --ball-mm)")
        if not distance_over_radius > 1.0:
            raise InputError(f"camera distance must exceed the ball radius (D/R = {distance_over_radius:g})")
        beta = np.arcsin(1.0 / distance_over_radius)
        focal_px = circle.r / np.tan(beta)
    if not (np.isfinite(focal_px) and focal_px > 0):
        raise InputError(f"focal length must be positive, got {focal_px:g} px")
    off = np.array([circle.cx - principal[0], circle.cy - principal[1]])
    n = np.linalg.norm(off)
    e = off / n if n > 1e-9 else np.array([1.0, 0.0])
    r1 = _pixel_ray(circle.cx - circle.r * e[0], circle.cy - circle.r * e[1], focal_px, principal)
    r2 = _pixel_ray(circle.cx + circle.r * e[0], circle.cy + circle.r * e[1], focal_px, principal)
    axis = sphere.normalize(r1 + r2)
    beta = 0.5 * np.arccos(np.clip(r1 @ r2, -1.0, 1.0))
    if edge_points is not None and len(edge_points) >= 8:
        axis, beta = fit_silhouette_cone(np.asarray(edge_points, float), focal_px, principal)
        circle = cone_outline_circle(axis, beta, focal_px, principal)  # report the outline actually used
    if distance_over_radius is not None and abs(np.sin(beta) * distance_over_radius - 1.0) > 0.05:
        warn("the focal length implies a camera distance of %.2f ball radii, not the %.2f given; using the focal length",
             1.0 / np.sin(beta), distance_over_radius)
    return BallGeometry(circle=circle, width=width, height=height, camera="perspective", focal_px=float(focal_px),
                        principal=(float(principal[0]), float(principal[1])),
                        radius_over_distance=float(np.sin(beta)), ball_to_camera=_rotation_z_to(-axis))


# ----------------------------------------------------------------------------- perspective reflection


def reflected_polar_angle(alpha: np.ndarray, distance_over_radius: float) -> np.ndarray:
    """θ(α): polar angle (from +Z) of the reflection at the sphere point of normal polar angle α,
    seen from a camera at D/R on +Z (the module docstring's plane geometry)."""
    dd = distance_over_radius
    sa, ca = np.sin(alpha), np.cos(alpha)
    length = np.sqrt(np.maximum(1.0 - 2.0 * dd * ca + dd * dd, 1e-300))
    vu, vw = sa / length, (ca - dd) / length
    vn = (1.0 - dd * ca) / length
    du, dw = vu - 2.0 * vn * sa, vw - 2.0 * vn * ca
    return np.arctan2(du, dw)


def normal_angle_for_reflection(theta: np.ndarray, distance_over_radius: float) -> np.ndarray:
    """α(θ): invert :func:`reflected_polar_angle` (θ ≤ π − asin(R/D)); orthographic limit α = θ/2."""
    theta = np.asarray(theta, dtype=np.float64)
    if not np.isfinite(distance_over_radius):
        return 0.5 * theta
    a_max = np.arccos(1.0 / distance_over_radius)
    t = np.linspace(0.0, 1.0, 4097)
    table_a = a_max * (1.0 - (1.0 - t) ** 2)  # denser toward the grazing end
    table_t = reflected_polar_angle(table_a, distance_over_radius)
    alpha = np.interp(theta, table_t, table_a)
    for _ in range(3):  # Newton on θ(α) − θ, derivative by central differences
        h = 1e-7
        f = reflected_polar_angle(alpha, distance_over_radius) - theta
        df = (reflected_polar_angle(alpha + h, distance_over_radius) - reflected_polar_angle(alpha - h, distance_over_radius)) / (2 * h)
        alpha = np.clip(alpha - f / np.where(np.abs(df) > 1e-12, df, 1e-12), 0.0, a_max)
    return alpha


@dataclass
class BallLookup:
    """Where each requested direction is seen in the photograph.

    ``x``, ``y`` source image positions (pixel-centre convention); ``valid`` whether the
    ball shows the direction there (not blind, not rim-masked, inside the frame);
    ``cos_incidence`` cos i at the reflection point; ``theta`` polar angle from +Z (ball frame).
    """

    x: np.ndarray
    y: np.ndarray
    valid: np.ndarray
    cos_incidence: np.ndarray
    theta: np.ndarray
    in_frame: np.ndarray


def lookup_directions(geom: BallGeometry, directions: np.ndarray, rim_mask_deg: float = DEFAULT_RIM_MASK_DEG,
                      edge_px: float = EDGE_PX) -> BallLookup:
    """Source positions of ball-frame ``directions`` (…, 3) in the photo, with validity."""
    d = sphere.normalize(directions)
    c = geom.circle
    theta = np.arccos(np.clip(d[..., 2], -1.0, 1.0))
    limit = np.pi - np.arcsin(geom.radius_over_distance) - np.radians(max(rim_mask_deg, 0.0))
    if geom.camera == "ortho":
        a, b = sphere.direction_to_mirrorball(d)
        x, y = c.cx + a * c.r, c.cy - b * c.r
        cos_i = np.sqrt(np.clip(1.0 - (a * a + b * b), 0.0, 1.0))
        image_r = np.hypot(a, b) * c.r
    else:
        alpha = normal_angle_for_reflection(np.minimum(theta, np.pi - np.arcsin(geom.radius_over_distance)),
                                            geom.distance_over_radius)
        rxy = np.hypot(d[..., 0], d[..., 1])
        ex = np.where(rxy > 0, d[..., 0] / np.where(rxy > 0, rxy, 1.0), 1.0)
        ey = np.where(rxy > 0, d[..., 1] / np.where(rxy > 0, rxy, 1.0), 0.0)
        sa, ca = np.sin(alpha), np.cos(alpha)
        n_ball = np.stack([sa * ex, sa * ey, ca], axis=-1)
        dd = geom.distance_over_radius
        length = np.sqrt(np.maximum(1.0 - 2.0 * dd * ca + dd * dd, 1e-300))
        cos_i = np.clip((dd * ca - 1.0) / length, 0.0, 1.0)
        rot = geom.ball_to_camera
        centre_cam = -rot[:, 2] * dd  # the ball centre, D/R along the line of sight
        p_cam = n_ball @ rot.T + centre_cam
        f, (px, py) = geom.focal_px, geom.principal
        depth = np.maximum(-p_cam[..., 2], 1e-12)
        x = px + f * p_cam[..., 0] / depth
        y = py - f * p_cam[..., 1] / depth
        # Distance inside the outline, measured as the angle to the silhouette cone (exact for
        # the elliptical outline of an off-axis ball), converted to pixels by f.
        ray = sphere.normalize(p_cam)
        gamma = np.arccos(np.clip(ray @ (-rot[:, 2]), -1.0, 1.0))
        image_r = c.r + (gamma - np.arcsin(geom.radius_over_distance)) * f
    in_frame = (x >= 0.5) & (x <= geom.width - 0.5) & (y >= 0.5) & (y <= geom.height - 0.5)
    valid = (theta <= limit) & (image_r <= c.r - edge_px) & in_frame
    return BallLookup(x=x, y=y, valid=valid, cos_incidence=cos_i, theta=theta, in_frame=in_frame)


def camera_reflection(geom: BallGeometry) -> dict:
    """Where the camera's own reflection is: direction +Z of the ball frame, seen at the point of
    the ball facing the camera (the disc centre of the mirror-ball map)."""
    look = lookup_directions(geom, np.array([0.0, 0.0, 1.0]), rim_mask_deg=0.0, edge_px=0.0)
    direction_cam = (geom.ball_to_camera[:, 2] if geom.ball_to_camera is not None else np.array([0.0, 0.0, 1.0]))
    return {"image_px": [round(float(look.x), 4), round(float(look.y), 4)], "map_uv": [0.5, 0.5],
            "direction_ball": [0.0, 0.0, 1.0], "direction_camera": np.round(direction_cam, 9).tolist()}


# ----------------------------------------------------------------------------- sampling


def reflectance_factor(cos_incidence: np.ndarray, reflectance: Reflectance, fresnel: bool) -> np.ndarray:
    """F = reflectance, or Schlick's F0 + (1 − F0)(1 − cos i)^5 with F0 = reflectance.

    ``reflectance`` is a number (result shaped like ``cos_incidence``) or one value per
    channel (result shaped ``cos_incidence.shape + (C,)``).
    """
    r = np.asarray(reflectance, dtype=np.float64)
    cos_i = np.asarray(cos_incidence, dtype=np.float64)
    if r.ndim:
        cos_i = cos_i[..., None]
    if not fresnel:
        return np.broadcast_to(r, cos_i.shape if not r.ndim else cos_i.shape[:-1] + r.shape).astype(np.float64)
    return r + (1.0 - r) * (1.0 - np.clip(cos_i, 0.0, 1.0)) ** 5


def check_reflectance(reflectance):
    """A reflectance as given (number) or as a per-channel tuple; InputError unless every value is in (0, 1]."""
    r = np.asarray(reflectance, dtype=np.float64)
    if r.ndim > 1 or r.size == 0 or not np.all((r > 0.0) & (r <= 1.0)):
        raise InputError(f"reflectance must be in (0, 1], got {np.round(r, 6).tolist()}")
    return float(r) if r.ndim == 0 else tuple(float(v) for v in r)


def reflectance_record(reflectance):
    """JSON form of a reflectance: a number, or a list per channel."""
    r = np.asarray(reflectance, dtype=np.float64)
    return round(float(r), 6) if r.ndim == 0 else [round(float(v), 6) for v in r]


def sample_photo(pixels: np.ndarray, x: np.ndarray, y: np.ndarray, footprint_px: float = 1.0) -> np.ndarray:
    """Bilinear samples of an H×W×C photo at (x, y) (pixel-centre convention): (…, C).

    ``footprint_px`` is the output texel spacing in source pixels; above 1.25 the source
    region is first area-averaged by that factor (``cv2.resize`` INTER_AREA) so that a
    small output does not alias. Samples outside the frame replicate the border (callers
    mask them).
    """
    import cv2

    pixels = np.asarray(pixels, dtype=np.float32)
    if pixels.ndim == 2:
        pixels = pixels[..., None]
    h, w, ch = pixels.shape
    shape = np.shape(x)
    xs, ys = np.asarray(x, np.float64).ravel(), np.asarray(y, np.float64).ravel()
    fin = np.isfinite(xs) & np.isfinite(ys)
    xs, ys = np.where(fin, xs, 0.5), np.where(fin, ys, 0.5)
    x0 = int(np.clip(np.floor(xs.min()) - 2, 0, w - 1))
    y0 = int(np.clip(np.floor(ys.min()) - 2, 0, h - 1))
    x1 = int(np.clip(np.ceil(xs.max()) + 3, x0 + 1, w))
    y1 = int(np.clip(np.ceil(ys.max()) + 3, y0 + 1, h))
    roi = np.ascontiguousarray(pixels[y0:y1, x0:x1])
    roi = np.nan_to_num(roi, nan=0.0, posinf=0.0, neginf=0.0)
    sx = sy = 1.0
    if footprint_px > 1.25 and min(roi.shape[:2]) > 4:
        nw, nh = max(2, round(roi.shape[1] / footprint_px)), max(2, round(roi.shape[0] / footprint_px))
        sx, sy = nw / roi.shape[1], nh / roi.shape[0]
        roi = cv2.resize(roi, (nw, nh), interpolation=cv2.INTER_AREA).reshape(nh, nw, ch)
    # remap wants maps below 32767 on each side: lay the points out in rows of 4096.
    cols = 4096
    n = xs.size
    pad = (-n) % cols
    mx = np.pad(((xs - x0) * sx - 0.5).astype(np.float32), (0, pad)).reshape(-1, cols)
    my = np.pad(((ys - y0) * sy - 0.5).astype(np.float32), (0, pad)).reshape(-1, cols)
    out = np.empty((mx.size, ch), np.float32)
    rows = 1024
    for s in range(0, mx.shape[0], rows):
        part = cv2.remap(roi, mx[s:s + rows], my[s:s + rows], interpolation=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)
        out[s * cols:(s + part.shape[0]) * cols] = part.reshape(-1, ch)
    out = out[:n]
    return out.reshape(*shape, ch)


def push_pull_fill(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Fill invalid texels of an H×W×C array smoothly from valid ones (push–pull pyramid)."""
    import cv2

    values = np.asarray(values, np.float32)
    w = valid.astype(np.float32)
    levels = [(values * w[..., None], w)]
    while min(levels[-1][1].shape) > 1 and levels[-1][1].min() == 0:
        v, ww = levels[-1]
        h2, w2 = max(1, (v.shape[0] + 1) // 2), max(1, (v.shape[1] + 1) // 2)
        v2 = cv2.resize(v, (w2, h2), interpolation=cv2.INTER_AREA).reshape(h2, w2, -1)
        ww2 = cv2.resize(ww, (w2, h2), interpolation=cv2.INTER_AREA).reshape(h2, w2)
        levels.append((v2, ww2))
    v, ww = levels[-1]
    filled = v / np.maximum(ww, 1e-12)[..., None]
    for v, ww in reversed(levels[:-1]):
        up = cv2.resize(filled, (v.shape[1], v.shape[0]), interpolation=cv2.INTER_LINEAR).reshape(v.shape)
        own = v / np.maximum(ww, 1e-12)[..., None]
        t = np.clip(ww, 0.0, 1.0)[..., None]
        filled = own * t + up * (1.0 - t)
    return np.where(valid[..., None], values, filled)


@dataclass
class Unwrapped:
    """An unwrapped ball: ``pixels`` H×W×(C+1) with alpha = validity, and what was done."""

    pixels: np.ndarray
    valid: np.ndarray
    info: dict


def unwrap_directions(pixels: np.ndarray, geom: BallGeometry, directions: np.ndarray, *,
                      reflectance: Reflectance = DEFAULT_REFLECTANCE, fresnel: bool = False,
                      rim_mask_deg: float = DEFAULT_RIM_MASK_DEG, footprint_px: float = 1.0,
                      radiometric: bool = True, edge_px: float = EDGE_PX) -> tuple[np.ndarray, BallLookup]:
    """Radiance seen in ball-frame ``directions`` (…, 3): photo value / F, and the lookup.

    With ``radiometric=False`` (display-encoded brackets) values are resampled but not divided.
    """
    reflectance = check_reflectance(reflectance)
    look = lookup_directions(geom, directions, rim_mask_deg=rim_mask_deg, edge_px=edge_px)
    values = sample_photo(pixels, look.x, look.y, footprint_px)
    if radiometric:
        factor = reflectance_factor(look.cos_incidence, reflectance, fresnel)
        if np.ndim(reflectance) == 0:
            factor = factor[..., None]
        elif factor.shape[-1] != values.shape[-1]:
            raise InputError(f"{factor.shape[-1]} reflectance values for a {values.shape[-1]}-channel image")
        values = values / factor.astype(np.float32)
    values = np.where(look.valid[..., None], values, 0.0).astype(np.float32)
    return values, look


def unwrap_mirrorball(pixels: np.ndarray, geom: BallGeometry, size: int, *, reflectance: Reflectance = DEFAULT_REFLECTANCE,
                      fresnel: bool = False, rim_mask_deg: float = DEFAULT_RIM_MASK_DEG, fill: bool = False,
                      radiometric: bool = True, edge_px: float = EDGE_PX) -> Unwrapped:
    """The ball as a size×size orthographic mirror-ball map (``sphere`` layout) in the ball frame.

    For the orthographic model this is the photo's disc resampled; for the perspective model
    each texel's direction (``sphere.mirrorball_to_direction``) is looked up exactly through
    the perspective reflection, giving the equivalent orthographic map.
    """
    if not 8 <= size <= 16384:
        raise InputError(f"output size must be in 8…16384, got {size}")
    a, b = sphere.disc_pixel_coordinates(size, size)
    d, in_disc = sphere.mirrorball_to_direction(a, b)
    footprint = 2.0 * geom.circle.r / size
    values, look = unwrap_directions(pixels, geom, d, reflectance=reflectance, fresnel=fresnel,
                                     rim_mask_deg=rim_mask_deg, footprint_px=footprint, radiometric=radiometric,
                                     edge_px=edge_px)
    valid = look.valid & in_disc
    values = np.where(valid[..., None], values, 0.0)
    filled = 0
    if fill:
        todo = in_disc & ~valid
        filled = int(todo.sum())
        if filled and valid.any():
            values = np.where(in_disc[..., None], push_pull_fill(values, valid), 0.0)
            info("filled %d texel(s) the ball does not show by smooth inpainting (alpha still marks them invalid)", filled)
    out = np.concatenate([values, valid[..., None].astype(np.float32)], axis=-1).astype(np.float32)
    cut = float(np.mean(~look.in_frame[in_disc])) if in_disc.any() else 0.0
    return Unwrapped(pixels=out, valid=valid, info={
        "size": size, "valid_fraction_of_disc": round(float(valid[in_disc].mean()), 6),
        "outside_frame_fraction": round(cut, 6), "filled_texels": filled, "reflectance": reflectance_record(reflectance),
        "fresnel": fresnel, "rim_mask_deg": rim_mask_deg, "radiometric": radiometric})


def unwrap_latlong(pixels: np.ndarray, geom: BallGeometry, width: int, *, reflectance: Reflectance = DEFAULT_REFLECTANCE,
                   fresnel: bool = False, rim_mask_deg: float = DEFAULT_RIM_MASK_DEG, edge_px: float = EDGE_PX,
                   rotation: np.ndarray | None = None) -> Unwrapped:
    """The ball directly as a width×width/2 lat-long map (``sphere`` layout).

    Directions are in the ball frame, or with ``rotation`` R in the frame where the ball
    frame's direction d appears as R·d (texel direction t looks up Rᵀ·t).
    """
    height = max(2, width // 2)
    d = sphere.latlong_texel_directions(width, height)
    if rotation is not None:
        d = d @ np.asarray(rotation)  # row-vector form of Rᵀ·t
    footprint = 2.0 * geom.circle.r / max(width / np.pi, 1.0)
    values, look = unwrap_directions(pixels, geom, d, reflectance=reflectance, fresnel=fresnel,
                                     rim_mask_deg=rim_mask_deg, footprint_px=min(footprint, 4.0), edge_px=edge_px)
    out = np.concatenate([values, look.valid[..., None].astype(np.float32)], axis=-1)
    return Unwrapped(pixels=out, valid=look.valid, info={"width": width, "height": height,
                                                         "valid_fraction": round(float(look.valid.mean()), 6)})


# ----------------------------------------------------------------------------- whole images


def focal_px_from_metadata(metadata: dict, width: int, focal_mm: float | None = None,
                           sensor_mm: float | None = None) -> tuple[float | None, str]:
    """Focal length in pixels, f = focal_mm / sensor_mm · W, from options or EXIF.

    EXIF FocalLength gives focal_mm; the sensor width comes from ``sensor_mm`` or from
    FocalLengthIn35mmFilm (sensor = 36 mm · focal / focal_35mm). Returns (f or None, how).
    """
    attrs = metadata.get("attributes", {}) if metadata else {}
    how = "options"
    if focal_mm is None and metadata.get("focal_length_mm"):
        focal_mm, how = float(metadata["focal_length_mm"]), "EXIF"
    if focal_mm is None:
        return None, "unknown"
    if sensor_mm is None:
        f35 = metadata.get("focal_length_35mm") or attrs.get("Exif:FocalLengthIn35mmFilm")
        if isinstance(f35, list):
            f35 = f35[0] if f35 else None
        if f35:
            sensor_mm, how = 36.0 * focal_mm / float(f35), how + "+35mm-equivalent"
    if sensor_mm is None:
        return None, "no sensor width"
    if not (focal_mm > 0 and sensor_mm > 0):
        raise InputError(f"focal length and sensor width must be positive ({focal_mm:g} mm, {sensor_mm:g} mm)")
    return focal_mm / sensor_mm * width, how


def image_geometry(image, detection, camera: str = "ortho", *, focal_mm: float | None = None,
                   sensor_mm: float | None = None, ball_mm: float | None = None,
                   distance_m: float | None = None) -> BallGeometry:
    """The ball geometry of an :class:`~probetool.image.HDRImage` from its detection and the camera model.

    Perspective: the focal length from the options or EXIF (:func:`focal_px_from_metadata`),
    D/R from ``distance_m`` and ``ball_mm`` (both or neither), the line of sight fitted to the
    detection's inlier edge points (:func:`perspective_geometry`).
    """
    if camera == "ortho":
        return ortho_geometry(detection.circle, image.width, image.height)
    if camera != "perspective":
        raise InputError(f"unknown camera model '{camera}' (use ortho or perspective)")
    focal_px, _ = focal_px_from_metadata(image.metadata, image.width, focal_mm, sensor_mm)
    d_over_r = None
    if (ball_mm is None) != (distance_m is None):
        raise InputError("the ball diameter and the camera distance go together (--ball-mm and --distance-m)")
    if ball_mm is not None:
        if not (ball_mm > 0 and distance_m > 0):
            raise InputError("the ball diameter and the camera distance must be positive")
        d_over_r = distance_m * 1000.0 / (ball_mm / 2.0)
    points = detection.edge_points[detection.inliers] if len(detection.edge_points) else None
    return perspective_geometry(detection.circle, image.width, image.height, focal_px=focal_px,
                                distance_over_radius=d_over_r, edge_points=points)


def crop_image(image, geom: BallGeometry, size: int | None = None, *, reflectance: Reflectance = DEFAULT_REFLECTANCE,
               fresnel: bool = False, rim_mask_deg: float = DEFAULT_RIM_MASK_DEG, fill: bool = False,
               edge_px: float = EDGE_PX, calibration: "ReflectanceCalibration | None" = None):
    """An :class:`~probetool.image.HDRImage` mirror-ball map (RGBA, alpha = validity) of ``image``'s ball.

    Linear images are divided by the reflectance; display-encoded ones (LDR brackets) are
    only resampled — ``metadata['ball']['reflectance_applied']`` says which — and keep
    integer code values (rounded) so that ``merge`` can run on the crops. A ``calibration``
    (:func:`calibrate_reflectance`) is recorded in ``metadata['ball']['reflectance_calibration']``.
    """
    from dataclasses import replace

    from probetool.image import HDRImage

    size = int(size or max(8, min(16384, round(2.0 * geom.circle.r))))
    linear = image.metadata.get("encoding", "linear") != "display"
    u = unwrap_mirrorball(image.rgb(), geom, size, reflectance=reflectance, fresnel=fresnel,
                          rim_mask_deg=rim_mask_deg, fill=fill, radiometric=linear, edge_px=edge_px)
    ball = {**geom.to_metadata(), "reflectance": reflectance_record(reflectance), "fresnel": fresnel,
            "reflectance_applied": linear,
            "rim_mask_deg": rim_mask_deg, "edge_px": edge_px, "filled_texels": u.info["filled_texels"],
            "valid_fraction_of_disc": u.info["valid_fraction_of_disc"],
            "outside_frame_fraction": u.info["outside_frame_fraction"],
            "camera_reflection": camera_reflection(geom), "frame_of_directions": "ball frame (+Z toward the camera)"}
    if calibration is not None:
        ball["reflectance_calibration"] = calibration.to_metadata()
    meta = {k: v for k, v in image.metadata.items() if k != "attributes"}
    meta.update(envmap="mirrorball", ball=ball)
    out = HDRImage(pixels=u.pixels, channels=("R", "G", "B", "A"), metadata=meta, path=image.path)
    if not linear and image.codes is not None:
        full = float(2 ** image.bits - 1)
        codes = np.rint(np.clip(u.pixels, 0.0, 1.0) * full).astype(image.codes.dtype)
        codes[..., 3] = np.where(u.valid, int(full), 0)
        out = replace(out, codes=codes, bits=image.bits)
    return out


# ----------------------------------------------------------------------------- reflectance calibration


def trace_pixels(geom: BallGeometry, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Forward model of the ball at image points (x, y): what each view ray reflects to.

    Returns the reflected direction in the ball frame (…, 3), cos i at the hit point and the
    signed distance inside the outline in pixels (negative outside, where the direction and
    cos i are meaningless). Orthographic: the parallel ray (0, 0, −1) hits the normal
    n = (a, b, √(1 − a² − b²)). Perspective: the pinhole ray v meets the sphere of unit radius
    centred at C = D/R·ĉ at t = v·C − √((v·C)² − |C|² + 1), n = t·v − C, d = v − 2(v·n)n; the
    inside distance is (β − γ)·f with γ the ray's angle to the line of sight ĉ (as in
    :func:`lookup_directions`).
    """
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    c = geom.circle
    if geom.camera == "ortho":
        a, b = (x - c.cx) / c.r, -(y - c.cy) / c.r
        nz = np.sqrt(np.clip(1.0 - (a * a + b * b), 0.0, 1.0))
        d = np.stack([2.0 * nz * a, 2.0 * nz * b, 2.0 * nz * nz - 1.0], axis=-1)
        return d, nz, c.r - np.hypot(x - c.cx, y - c.cy)
    rot = geom.ball_to_camera
    axis = -rot[:, 2]
    dd = geom.distance_over_radius
    v = _pixel_ray(x, y, geom.focal_px, geom.principal)
    vc = (v @ axis) * dd
    t = vc - np.sqrt(np.maximum(vc * vc - (dd * dd - 1.0), 0.0))
    n = t[..., None] * v - dd * axis
    vn = np.sum(v * n, axis=-1)
    d = (v - 2.0 * vn[..., None] * n) @ rot  # row-vector form of rotᵀ·d: camera → ball frame
    gamma = np.arccos(np.clip(v @ axis, -1.0, 1.0))
    return d, np.clip(-vn, 0.0, 1.0), (np.arcsin(geom.radius_over_distance) - gamma) * geom.focal_px


def _inside_outline_px(geom: BallGeometry, x: np.ndarray, y: np.ndarray, focal_px: float,
                       principal: tuple[float, float]) -> np.ndarray:
    """Signed distance (px) inside the ball's outline of image points; negative outside."""
    if geom.camera == "ortho":
        return geom.circle.r - np.hypot(x - geom.circle.cx, y - geom.circle.cy)
    ray = _pixel_ray(x, y, focal_px, principal)
    gamma = np.arccos(np.clip(ray @ (-geom.ball_to_camera[:, 2]), -1.0, 1.0))
    return (np.arcsin(geom.radius_over_distance) - gamma) * focal_px


def shifted_geometry(geom: BallGeometry, dx: float, dy: float, dr: float) -> BallGeometry:
    """``geom`` with its outline moved by (dx, dy) pixels and grown by dr pixels.

    Orthographic: the circle itself. Perspective: the line of sight turns to the pixel ray
    through its image point moved by (dx, dy), and tan β grows by dr/f (r = f·tan β on axis).
    """
    from dataclasses import replace

    c = geom.circle
    circle = Circle(c.cx + dx, c.cy + dy, c.r + dr)
    if geom.camera == "ortho":
        return replace(geom, circle=circle)
    f = geom.focal_px
    axis = -geom.ball_to_camera[:, 2]
    ax, ay = _project(axis, f, geom.principal)
    ax, ay = ax + dx, ay + dy
    beta = np.arctan(np.tan(np.arcsin(geom.radius_over_distance)) + dr / f)
    return replace(geom, circle=circle, radius_over_distance=float(np.sin(beta)),
                   ball_to_camera=_rotation_z_to(-_pixel_ray(ax, ay, f, geom.principal)))


@dataclass
class ReflectanceCalibration:
    """The chrome's reflectance measured against the directly seen scene.

    ``reflectance`` per channel (F, or Schlick's F0 with ``fresnel``): the median of the
    per-sample estimates; ``spread`` 1.4826·MAD (a robust standard deviation of one sample);
    ``quartiles`` (2, C); ``standard_error`` ≈ 1.2533·spread/√n (of the median);
    ``samples`` ball pixels used; ``rejected`` counts by reason; ``region`` (x, y, w, h) or
    None for the whole frame; ``incidence_deg`` and ``depth_px`` the range of incidence angles
    and of depths inside the outline of the ball pixels used; ``geometry_correction_px``
    (dx, dy, dr) found by the photometric refinement (zeros without it).
    """

    reflectance: np.ndarray
    spread: np.ndarray
    quartiles: np.ndarray
    standard_error: np.ndarray
    samples: int
    rejected: dict
    region: tuple | None
    fresnel: bool
    incidence_deg: tuple[float, float]
    depth_px: tuple[float, float]
    geometry_correction_px: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def value(self) -> tuple[float, ...]:
        return tuple(float(v) for v in self.reflectance)

    def to_metadata(self) -> dict:
        def r(a):
            return [round(float(v), 6) for v in np.ravel(a)]

        return {"reflectance": r(self.reflectance), "spread": r(self.spread),
                "quartiles": [r(q) for q in self.quartiles], "standard_error": r(self.standard_error),
                "samples": self.samples, "rejected": dict(self.rejected),
                "region": list(self.region) if self.region is not None else "whole frame outside the ball",
                "model": "Schlick F0 (fresnel)" if self.fresnel else "constant F",
                "incidence_deg": [round(v, 3) for v in self.incidence_deg],
                "depth_inside_outline_px": [round(v, 3) for v in self.depth_px],
                "geometry_correction_px": [round(v, 4) for v in self.geometry_correction_px],
                "method": "median over ball pixels of ball value / mean of the direct view over the pixel's "
                          "reflected footprint"}


@dataclass
class _CalibrationSetup:
    pixels: np.ndarray
    focal_px: float
    principal: tuple[float, float]
    box: tuple[float, float, float, float]
    clip_level: float
    dark: float
    edge_px: float
    direct_margin_px: float
    supersample: int
    invalid: np.ndarray | None = None
    clean: np.ndarray | None = None


def _direct_position(setup: _CalibrationSetup, geom: BallGeometry, d_ball: np.ndarray):
    """Image position where the camera sees ball-frame direction d directly, and whether it is ahead."""
    rot = geom.ball_to_camera if geom.camera == "perspective" else np.eye(3)
    d_cam = d_ball @ rot.T
    depth = -d_cam[..., 2]
    ahead = depth > 1e-9
    safe = np.where(ahead, depth, 1.0)
    f, (px, py) = setup.focal_px, setup.principal
    return px + f * d_cam[..., 0] / safe, py - f * d_cam[..., 1] / safe, ahead


def _usable_direct(setup: _CalibrationSetup, geom: BallGeometry, xd, yd, ahead):
    x0, y0, x1, y1 = setup.box
    inside_region = (xd >= x0) & (xd <= x1) & (yd >= y0) & (yd <= y1)
    outside_ball = _inside_outline_px(geom, xd, yd, setup.focal_px, setup.principal) < -setup.direct_margin_px
    return ahead & inside_region & outside_ball


def _candidate_pixels(setup: _CalibrationSetup, geom: BallGeometry) -> tuple[np.ndarray, np.ndarray]:
    """Ball pixels (x, y centres) inside the outline whose centre reflects into the usable direct view."""
    h, w = setup.pixels.shape[:2]
    c = geom.circle
    reach = c.r * (1.6 if geom.camera == "perspective" else 1.0) + 4  # an off-axis outline is an ellipse
    bx0, bx1 = int(max(0, np.floor(c.cx - reach))), int(min(w, np.ceil(c.cx + reach)))
    by0, by1 = int(max(0, np.floor(c.cy - reach))), int(min(h, np.ceil(c.cy + reach)))
    # The frame's directions lie within γ_max of the far axis (the largest angle is at a corner of
    # the region, the sets {angle ≤ t} being convex cones); the ball shows them no deeper inside
    # its outline than the direction at polar angle π − γ_max does, since depth grows as θ falls.
    x0, y0, x1, y1 = setup.box
    corners = _pixel_ray(np.array([x0, x1, x0, x1]), np.array([y0, y0, y1, y1]), setup.focal_px, setup.principal)
    far_axis = -(geom.ball_to_camera[:, 2] if geom.camera == "perspective" else np.array([0.0, 0.0, 1.0]))
    gamma_max = float(np.max(np.arccos(np.clip(corners @ far_axis, -1.0, 1.0))))
    theta = max(np.pi - gamma_max, 0.0)
    look = lookup_directions(geom, np.array([np.sin(theta), 0.0, np.cos(theta)]), rim_mask_deg=0.0, edge_px=0.0)
    depth_max = float(_inside_outline_px(geom, look.x, look.y, setup.focal_px, setup.principal)) + 2.0
    xs, ys = [], []
    rows_per_chunk = max(1, 262144 // max(1, bx1 - bx0))
    for r0 in range(by0, by1, rows_per_chunk):
        jj, ii = np.meshgrid(np.arange(bx0, bx1), np.arange(r0, min(by1, r0 + rows_per_chunk)))
        xc, yc = jj.ravel() + 0.5, ii.ravel() + 0.5
        depth = _inside_outline_px(geom, xc, yc, setup.focal_px, setup.principal)
        ring = (depth >= setup.edge_px) & (depth <= depth_max)
        xc, yc = xc[ring], yc[ring]
        d, _, _ = trace_pixels(geom, xc, yc)
        keep = _usable_direct(setup, geom, *_direct_position(setup, geom, d))
        xs.append(xc[keep])
        ys.append(yc[keep])
    return np.concatenate(xs), np.concatenate(ys)


def _sample_points(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear taps of a clean (finite, float32, contiguous) image at pixel-centre coordinates: (…, C)."""
    from probetool.sampling import remap_points

    return remap_points(image, np.ravel(x) - 0.5, np.ravel(y) - 0.5).reshape(np.shape(x) + (image.shape[-1],))


def _calibration_samples(setup: _CalibrationSetup, geom: BallGeometry, xc: np.ndarray, yc: np.ndarray,
                         supersample: int) -> dict:
    """Per ball pixel: its value B, the direct view's mean L̄ over its reflected footprint, the mean
    S of (1 − cos i)⁵·L, the mean Fresnel term s, cos i and the depth inside the outline."""
    n = int(supersample)
    offs = (np.arange(n) + 0.5) / n - 0.5
    sub_x, sub_y = [o.ravel() for o in np.meshgrid(offs, offs)]
    _, _, inside = trace_pixels(geom, xc, yc)
    keep = inside >= setup.edge_px
    xc, yc, inside = xc[keep], yc[keep], inside[keep]
    xs, ys = xc[:, None] + sub_x[None, :], yc[:, None] + sub_y[None, :]
    ds, cos_s, inside_s = trace_pixels(geom, xs, ys)
    xd, yd, ahead = _direct_position(setup, geom, ds)
    ok = (_usable_direct(setup, geom, xd, yd, ahead) & (inside_s > 0)).all(axis=1)
    tap_ok = np.ones(xd.shape, bool)
    if ok.any() and setup.invalid is not None:  # taps touching a NaN/Inf pixel are left out …
        tap_ok[ok] = _sample_points(setup.invalid, xd[ok], yd[ok])[..., 0] == 0
        ok &= tap_ok.mean(axis=1) >= 0.75  # … and a footprint missing more than a quarter is dropped
    ch = setup.pixels.shape[-1]
    if ok.any():
        direct = _sample_points(setup.clean, xd[ok], yd[ok]).astype(np.float64)  # (m, n², C)
    else:
        direct = np.zeros((0, n * n, ch))
    weight = tap_ok[ok].astype(np.float64)[..., None]
    count = weight.sum(axis=1)
    s = (1.0 - cos_s[ok]) ** 5
    cols, rows = np.floor(xc[ok]).astype(int), np.floor(yc[ok]).astype(int)
    return {"ball": setup.pixels[rows, cols].astype(np.float64), "direct": (weight * direct).sum(axis=1) / count,
            "direct_max": np.where(weight > 0, direct, -np.inf).max(axis=1, initial=-np.inf),
            "fresnel_weighted": (weight * s[..., None] * direct).sum(axis=1) / count, "s": s.mean(axis=1),
            "cos_i": cos_s[ok].mean(axis=1), "depth": inside[ok], "footprint_rejected": int((~ok).sum())}


def _estimates(setup: _CalibrationSetup, smp: dict, fresnel: bool, max_fresnel_term: float):
    ball, direct, fres = smp["ball"], smp["direct"], smp["fresnel_weighted"]
    rejected = {"footprint_leaves_region": smp["footprint_rejected"]}
    good = np.isfinite(ball).all(1) & np.isfinite(direct).all(1) & (ball > 0).all(1)
    good &= (ball < setup.clip_level).all(1) & (smp["direct_max"] < setup.clip_level).all(1)
    rejected["clipped_or_invalid"] = int((~good).sum())
    bright = (direct > setup.dark).all(1)
    rejected["dark"] = int((good & ~bright).sum())
    good &= bright
    if fresnel:
        conditioned = smp["s"] <= max_fresnel_term
        rejected["fresnel_ill_conditioned"] = int((good & ~conditioned).sum())
        good &= conditioned
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        estimate = (ball - fres) / np.maximum(direct - fres, 1e-30) if fresnel else ball / direct
    return estimate[good], good, rejected


def physical_reflectance(value: np.ndarray) -> tuple[float, ...]:
    """A measured reflectance as one to divide by: ProcessingError outside (0.01, 1.05] (not a
    chrome ball as assumed), values in (1, 1.05] (noise) clamped to 1 with a warning."""
    value = np.asarray(value, float)
    if not np.all((value > 0.01) & (value <= 1.05)):
        raise ProcessingError(f"calibrated reflectance {np.round(value, 4).tolist()} is not physical: the region is "
                              "probably not what the ball reflects (nearby scene, clipping, wrong camera model)")
    if np.any(value > 1.0):
        warn("calibrated reflectance %s exceeds 1 (within noise): clamped to 1", np.round(value, 4).tolist())
    return tuple(float(v) for v in np.minimum(value, 1.0))


def _disagreement(estimate: np.ndarray, scale: float = 0.05) -> float:
    """Robust, smooth measure of how much per-sample estimates disagree: the mean Cauchy loss
    log(1 + (e/scale)²) of their log deviations e from the per-channel median."""
    if len(estimate) < 8 or not np.all(np.isfinite(estimate)):
        return float("inf")
    logs = np.log(np.maximum(estimate, 1e-12))
    e = (logs - np.median(logs, axis=0)) / scale
    return float(np.mean(np.log1p(e * e)))


def calibrate_reflectance(pixels: np.ndarray, geom: BallGeometry, *,
                          region: tuple[float, float, float, float] | None = None,
                          focal_px: float | None = None, principal: tuple[float, float] | None = None,
                          fresnel: bool = False, edge_px: float = EDGE_PX, direct_margin_px: float = 2.0,
                          supersample: int = 8, clip_level: float | None = None, min_samples: int = 30,
                          max_fresnel_term: float = 0.5, refine: bool = True,
                          max_correction_px: float = 3.0, max_relative_spread: float = 0.25) -> ReflectanceCalibration:
    """Measure the ball's reflectance from directions the photo shows both directly and in the ball.

    The camera sees the scene around the ball directly: image point q shows the direction
    of its pinhole ray, rotated into the ball frame. The ball shows the same directions at
    its rim — the frame's view cone lies just outside the blind cone, at grazing incidence
    (orthographic model: a direction γ from −Z appears at normalised radius ρ = cos(γ/2),
    i.e. r·γ²/8 pixels inside the outline, with incidence angle (π − γ)/2). For every ball
    pixel entirely inside the outline (its centre ``edge_px`` deep) whose reflected footprint
    lands entirely in ``region`` (x, y, w, h in image pixels; default the whole frame) and
    outside the ball by ``direct_margin_px``: the pixel's footprint is traced (``supersample``²
    reflected rays, :func:`trace_pixels`), the direct view is sampled where each lands, and
    the ball value is compared with their mean — a box filter matched to the ball pixel,
    which at the rim spans degrees radially. Per channel the sample's estimate is B/L̄
    (constant F) or, with ``fresnel``, F0 = (B − S)/(L̄ − S) with S the mean of (1 − cos i)⁵·L
    (Schlick: B = F0·L̄ + (1 − F0)·S exactly); samples whose mean Fresnel term exceeds
    ``max_fresnel_term`` (F0 ill-determined) are dropped. The result is the median over
    samples, robust to texture edges.

    Because the rim is so compressed, a 0.1 px error of the outline shifts the matched
    directions by about a degree and biases R by 1–2 % (measured on synth). With ``refine``
    the outline is therefore corrected photometrically: (dx, dy, dr) of
    :func:`shifted_geometry` (within ±``max_correction_px``) minimise the disagreement of
    the per-sample estimates (mean Cauchy loss of their log deviations), since the correct
    geometry makes every ball pixel agree with the direct view. The search starts from the
    best of a ±0.5 px grid and of a hierarchical ±2 px grid, then Nelder–Mead to 0.01 px; it
    recovers deliberate shifts to ≤ 0.01 px and a detector's 2 px miss on a Fresnel rim. The
    correction is reported; the unwrap geometry is not changed.

    A relative spread (1.4826·MAD / median) above ``max_relative_spread`` means the ball pixels
    do not agree with the direct view — a wrong outline or camera model, a nearby scene — and
    is an error rather than a number.

    Rejected: non-finite or non-positive values, values at or above ``clip_level`` in the ball
    pixel or anywhere in its direct footprint (default: the image maximum when it is a plateau of clipped pixels), direct samples
    darker than 1e-4 of the 99th percentile. Assumes the scene is distant compared with the
    camera–ball distance (no parallax) — the usual light-probe assumption.

    ``focal_px`` / ``principal``: the direct view's pinhole (default: the perspective
    geometry's own; required for the orthographic model, whose ball frame is the camera frame).
    """
    px = np.asarray(pixels, dtype=np.float32)
    if px.ndim == 2:
        px = px[..., None]
    h, w, ch = px.shape
    if geom.camera == "perspective":
        focal_px = focal_px or geom.focal_px
        principal = principal or geom.principal
    elif focal_px is None:
        raise InputError("calibrating the reflectance needs the focal length to know which directions the frame "
                         "shows directly (--focal-mm and --sensor-mm, or EXIF)")
    principal = principal or (w / 2.0, h / 2.0)
    if not (np.isfinite(focal_px) and focal_px > 0):
        raise InputError(f"focal length must be positive, got {focal_px:g} px")
    if region is None:
        x0, y0, x1, y1 = 0.0, 0.0, float(w), float(h)
    else:
        rx, ry, rw, rh = (float(v) for v in region)
        if not (rw > 0 and rh > 0 and np.isfinite([rx, ry, rw, rh]).all()):
            raise InputError(f"calibration region {rx:g},{ry:g},{rw:g},{rh:g} must have a positive width and height")
        x0, y0, x1, y1 = max(rx, 0.0), max(ry, 0.0), min(rx + rw, float(w)), min(ry + rh, float(h))
        if not (x1 > x0 and y1 > y0):
            raise InputError(f"calibration region {rx:g},{ry:g},{rw:g},{rh:g} lies outside the {w}×{h} frame")
    box = (max(x0, 1.0), max(y0, 1.0), min(x1, w - 1.0), min(y1, h - 1.0))  # room for the bilinear taps
    finite = px[np.isfinite(px)]
    if clip_level is None:
        top = float(finite.max()) if finite.size else 0.0
        plateau = np.count_nonzero(finite >= top * (1 - 1e-6)) if top > 0 else 0
        clip_level = top * (1 - 1e-6) if plateau > max(16, 1e-4 * px.size) else np.inf
    dark = 1e-4 * float(np.percentile(finite, 99)) if finite.size else 0.0
    setup = _CalibrationSetup(pixels=px, focal_px=float(focal_px), principal=principal, box=box,
                              clip_level=float(clip_level), dark=dark, edge_px=max(float(edge_px), 0.0),
                              direct_margin_px=float(direct_margin_px), supersample=int(supersample),
                              invalid=None if finite.size == px.size else (~np.isfinite(px)).any(-1, keepdims=True).astype(np.float32),
                              clean=np.ascontiguousarray(np.nan_to_num(px, nan=0.0, posinf=0.0, neginf=0.0)))
    xc, yc = _candidate_pixels(setup, geom)
    if xc.size == 0:
        raise ProcessingError("no ball pixel reflects a direction seen directly in the calibration region "
                              "(it must lie outside the ball, inside the frame)")
    correction = np.zeros(3)
    if refine:
        correction = _refine_outline(setup, geom, xc, yc, fresnel, max_fresnel_term, max_correction_px)
        geom = shifted_geometry(geom, *correction)
        xc, yc = _candidate_pixels(setup, geom)
    smp = _calibration_samples(setup, geom, xc, yc, supersample)
    estimate, good, rejected = _estimates(setup, smp, fresnel, max_fresnel_term)
    if len(estimate) < min_samples:
        raise ProcessingError(f"only {len(estimate)} ball pixel(s) usable for calibrating the reflectance "
                              f"(need {min_samples}): enlarge the region, or give --reflectance")
    median = np.median(estimate, axis=0)
    spread = 1.4826 * np.median(np.abs(estimate - median), axis=0)
    relative = float(np.max(spread / np.maximum(np.abs(median), 1e-12)))
    if relative > max_relative_spread:
        raise ProcessingError(f"the ball's rim does not match the directly seen scene (relative spread {relative:.2f} "
                              f"> {max_relative_spread:g}): check the circle (--circle) and the camera model, or give "
                              "--reflectance")
    incidence = np.degrees(np.arccos(np.clip(smp["cos_i"][good], 0, 1)))
    depth = smp["depth"][good]
    return ReflectanceCalibration(
        reflectance=median, spread=spread, quartiles=np.percentile(estimate, [25, 75], axis=0),
        standard_error=1.2533 * spread / np.sqrt(len(estimate)), samples=int(len(estimate)), rejected=rejected,
        region=None if region is None else tuple(float(v) for v in region), fresnel=fresnel,
        incidence_deg=(float(incidence.min()), float(incidence.max())), depth_px=(float(depth.min()), float(depth.max())),
        geometry_correction_px=tuple(float(v) for v in correction))


def _refine_outline(setup: _CalibrationSetup, geom: BallGeometry, xc: np.ndarray, yc: np.ndarray, fresnel: bool,
                    max_fresnel_term: float, limit: float, max_pixels: int = 2000) -> np.ndarray:
    """(dx, dy, dr) minimising the disagreement of the per-sample estimates (see calibrate_reflectance)."""
    import cv2

    h, w = setup.pixels.shape[:2]
    # Candidates for every outline within reach: the initial candidates dilated by the search range.
    span = int(np.ceil(limit)) + 1
    cols, rows = np.floor(xc).astype(int), np.floor(yc).astype(int)
    x0, y0 = max(0, cols.min() - span), max(0, rows.min() - span)
    x1, y1 = min(w, cols.max() + span + 1), min(h, rows.max() + span + 1)
    mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
    mask[rows - y0, cols - x0] = 1
    mask = cv2.dilate(mask, np.ones((2 * span + 1, 2 * span + 1), np.uint8))
    ii, jj = np.nonzero(mask)
    band = np.arange(len(ii))[::max(1, len(ii) // max_pixels)]  # a regular subset bounds the cost of one evaluation
    x_band, y_band = jj[band] + x0 + 0.5, ii[band] + y0 + 0.5
    evaluations = 0

    def cost(p, model_fresnel=fresnel):
        nonlocal evaluations
        if np.max(np.abs(p)) > limit:
            return float("inf")
        evaluations += 1
        g = shifted_geometry(geom, *p)
        samples = _calibration_samples(setup, g, x_band, y_band, 3)
        return _disagreement(_estimates(setup, samples, model_fresnel, max_fresnel_term)[0])

    # The cost has local minima along the valley where moving and growing the outline look alike
    # (samples on one side of the rim): start from the best of coarse grids, then restart once.
    # The Fresnel estimate (B − S)/(L̄ − S) amplifies mismatch and has more of them, so it starts
    # from the outline that the constant model (B/L̄, better conditioned) prefers.
    constant = lambda p: cost(p, False)  # noqa: E731

    def grid_best(centre, offsets):
        grid = [centre + np.array(p) for p in np.stack(np.meshgrid(offsets, offsets, offsets), -1).reshape(-1, 3)]
        return min(grid, key=constant)

    unit = np.arange(-1.0, 2.0)
    starts = [grid_best(np.zeros(3), 0.5 * unit)]
    if limit >= 2:  # also from ±2 px (a detector misled by a Fresnel rim is that far off), hierarchically
        starts.append(grid_best(grid_best(grid_best(np.zeros(3), 2.0 * unit), unit), 0.5 * unit))
    params, value = min((nelder_mead(constant, p, step=0.25, tolerance=0.01) for p in starts), key=lambda r: r[1])
    params, value = nelder_mead(constant, params, step=0.25, tolerance=0.01)  # a restart escapes a collapsed simplex
    if fresnel:
        params, value = nelder_mead(cost, params, step=0.1, tolerance=0.01)
    info("reflectance calibration: outline corrected by (%.3f, %.3f, %.3f) px after %d evaluations",
         *params, evaluations)
    return params


def nelder_mead(cost, start: np.ndarray, step: float, tolerance: float, max_evaluations: int = 400):
    """Minimise ``cost`` from ``start`` by the Nelder–Mead simplex (Nelder & Mead, Computer Journal
    7(4), 1965; standard coefficients 1, 2, ½, ½); stops when every vertex is within
    ``tolerance`` of the best. Returns (argmin, minimum)."""
    n = len(start)
    simplex = [np.asarray(start, float)] + [np.asarray(start, float) + step * np.eye(n)[i] for i in range(n)]
    values = [cost(v) for v in simplex]
    evaluations = n + 1
    while evaluations < max_evaluations:
        order = np.argsort(values)
        simplex, values = [simplex[i] for i in order], [values[i] for i in order]
        if max(np.max(np.abs(v - simplex[0])) for v in simplex[1:]) < tolerance:
            break
        centroid = np.mean(simplex[:-1], axis=0)
        reflected = centroid + (centroid - simplex[-1])
        f_r = cost(reflected)
        evaluations += 1
        if f_r < values[0]:
            expanded = centroid + 2.0 * (centroid - simplex[-1])
            f_e = cost(expanded)
            evaluations += 1
            simplex[-1], values[-1] = (expanded, f_e) if f_e < f_r else (reflected, f_r)
        elif f_r < values[-2]:
            simplex[-1], values[-1] = reflected, f_r
        else:
            contracted = centroid + 0.5 * (simplex[-1] - centroid)
            f_c = cost(contracted)
            evaluations += 1
            if f_c < values[-1]:
                simplex[-1], values[-1] = contracted, f_c
            else:  # shrink toward the best vertex
                simplex = [simplex[0]] + [simplex[0] + 0.5 * (v - simplex[0]) for v in simplex[1:]]
                values = [values[0]] + [cost(v) for v in simplex[1:]]
                evaluations += n
    best = int(np.argmin(values))
    return simplex[best], values[best]
