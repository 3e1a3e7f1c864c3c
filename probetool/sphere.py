"""Direction conventions — the single home of every mapping between directions and images.

World frame: right-handed, +Y up, −Z forward (the direction a default camera looks),
+X to the right. Directions are unit 3-vectors in the last axis of an array. All
formulas are documented in ``docs/conventions.md``; everything here is vectorised and
works on arrays of any leading shape.

Image coordinates: a W×H image has texel (row i, column j) centred at normalised
coordinates u = (j + 0.5)/W, v = (i + 0.5)/H, with row 0 at the top.

Mappings
--------
cube       OpenGL / KTX face order +X −X +Y −Y +Z −Z with the OpenGL per-face
           (s, t) table; s runs along columns, t along rows (row 0 is t = 0).
latlong    u = 0.5 + atan2(x, −z)/(2π), v = acos(y)/π: the image centre looks
           forward (−Z), +X is at u = 0.75, +Y is the top row.
angular    Debevec's angular map: centre +Z, rim −Z, (a, b) = ρ·(x, y)/√(x²+y²) with
           ρ = acos(z)/π, a to the right, b up (the seed report's getSphericalUVs).
mirrorball orthographic chrome ball seen by a camera looking along −Z: same layout as
           angular with ρ = sin(θ/2), θ = acos(z).
"""

from __future__ import annotations

import numpy as np

FACE_NAMES = ("px", "nx", "py", "ny", "pz", "nz")
FACE_LABELS = ("+X", "-X", "+Y", "-Y", "+Z", "-Z")

# OpenGL cube-map table: for each face, the world direction of (s, t) is
#   d = major + s * s_axis + t * t_axis         (s, t in [-1, 1], unnormalised)
# which inverts the OpenGL rule sc/|ma|, tc/|ma| (OpenGL 4.6 spec, table 8.19).
FACE_MAJOR = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.float64)
FACE_S_AXIS = np.array([[0, 0, -1], [0, 0, 1], [1, 0, 0], [1, 0, 0], [1, 0, 0], [-1, 0, 0]], dtype=np.float64)
FACE_T_AXIS = np.array([[0, -1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1], [0, -1, 0], [0, -1, 0]], dtype=np.float64)


def normalize(v: np.ndarray, eps: float = 1e-300) -> np.ndarray:
    """``v / |v|`` along the last axis (zero vectors stay zero)."""
    v = np.asarray(v, dtype=np.float64)
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    n = np.sqrt(x * x + y * y + z * z)[..., None]  # explicit: a reduction over an axis of 3 is slow
    return v / np.maximum(n, eps)


def texel_centres(n: int) -> np.ndarray:
    """Centres of ``n`` texels spanning [−1, 1]: (2k + 1)/n − 1."""
    return (2.0 * np.arange(n, dtype=np.float64) + 1.0) / n - 1.0


# ----------------------------------------------------------------------------- cube


def cube_to_direction(face: np.ndarray | int, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Unit direction of face coordinates (s, t) ∈ [−1, 1]² (OpenGL table)."""
    face = np.asarray(face)
    s = np.asarray(s, dtype=np.float64)[..., None]
    t = np.asarray(t, dtype=np.float64)[..., None]
    d = FACE_MAJOR[face] + s * FACE_S_AXIS[face] + t * FACE_T_AXIS[face]
    return normalize(d)


def direction_to_cube(d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Face index and (s, t) ∈ [−1, 1]² of directions (need not be unit length).

    The face is the axis of largest magnitude; ties go to X over Y over Z.
    """
    d = np.asarray(d, dtype=np.float64)
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    ax, ay, az = np.abs(x), np.abs(y), np.abs(z)
    face = np.where((ax >= ay) & (ax >= az), np.where(x >= 0, 0, 1),
                    np.where(ay >= az, np.where(y >= 0, 2, 3), np.where(z >= 0, 4, 5)))
    major = np.maximum(np.maximum(ax, ay), az)
    major = np.where(major > 0, major, 1.0)
    s = np.einsum("...k,...k->...", d, FACE_S_AXIS[face]) / major
    t = np.einsum("...k,...k->...", d, FACE_T_AXIS[face]) / major
    return face, s, t


def direction_to_cube_components(x: np.ndarray, y: np.ndarray, z: np.ndarray):
    """:func:`direction_to_cube` for the float32 component arrays of many sample directions
    (the hot path of filtered importance sampling): face (as float32) and (s, t) ∈ [−1, 1].

    The same face choice and table, written with arithmetic masks instead of gathers of the
    axis table, so it stays in float32 and needs no (…, 3) copies::

        ±X: s = ∓z, t = −y      ±Y: s = x, t = ±z      ±Z: s = ±x, t = −y
    """
    one, two = np.float32(1.0), np.float32(2.0)
    ax, ay, az = np.abs(x), np.abs(y), np.abs(z)
    is_x = (ax >= ay) & (ax >= az)
    is_y = (ay >= az) & ~is_x
    is_z = ~(is_x | is_y)
    neg_x, neg_y, neg_z = np.signbit(x), np.signbit(y), np.signbit(z)
    inv = one / np.maximum(np.maximum(np.maximum(ax, ay), az), np.float32(1e-30))
    s = is_y * x + is_z * ((one - two * neg_z) * x) - is_x * ((one - two * neg_x) * z)
    s *= inv
    t = is_y * ((one - two * neg_y) * z) - (~is_y) * y
    t *= inv
    negative = (is_x & neg_x) | (is_y & neg_y) | (is_z & neg_z)
    face = (is_y.view(np.uint8) << 1) | (is_z.view(np.uint8) << 2) | negative.view(np.uint8)
    return face.astype(np.float32), s, t


def cube_texel_directions(n: int) -> np.ndarray:
    """Unit directions of all texel centres of an n² cube: shape (6, n, n, 3), [face, row, col]."""
    c = texel_centres(n)
    t, s = np.meshgrid(c, c, indexing="ij")
    return cube_to_direction(np.arange(6)[:, None, None], s[None], t[None])


def _corner_area(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Solid angle of the face region [0, x]×[0, y] of a unit-distance face: atan2(xy, √(x²+y²+1))."""
    return np.arctan2(x * y, np.sqrt(x * x + y * y + 1.0))


def cube_texel_solid_angles(n: int) -> np.ndarray:
    """Exact solid angle of each texel of one n² face (the same for all six): shape (n, n).

    Ω = A(x0, y0) − A(x0, y1) − A(x1, y0) + A(x1, y1), with A the corner area above.
    The 6n² values sum to 4π.
    """
    edges = np.linspace(-1.0, 1.0, n + 1)
    a = _corner_area(edges[:, None], edges[None, :])
    omega = a[1:, 1:] - a[1:, :-1] - a[:-1, 1:] + a[:-1, :-1]
    return omega  # symmetric, so row/column order does not matter


# ----------------------------------------------------------------------------- lat-long


def latlong_to_direction(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Direction of normalised lat-long coordinates u, v ∈ [0, 1] (v = 0 is the top, +Y)."""
    phi = (np.asarray(u, dtype=np.float64) - 0.5) * 2.0 * np.pi
    theta = np.asarray(v, dtype=np.float64) * np.pi
    st = np.sin(theta)
    return np.stack([st * np.sin(phi), np.cos(theta), -st * np.cos(phi)], axis=-1)


def latlong_from_openexr(pixels: np.ndarray) -> np.ndarray:
    """A lat-long map in OpenEXR's orientation (``ImfEnvmap.h``: longitude +π…−π from left to
    right, longitude 0 = +Z at the centre, +X at u = ¼) turned into ours: the same sphere turned
    180° about +Y, i.e. the columns rolled by half the width. The turn is exact (a permutation of
    the texels, no resampling), but the grids differ: OpenEXR's ``LatLongMap::pixelPosition``
    spaces its samples over w − 1 and h − 1 (pixel 0 at longitude +π, pixel w − 1 at −π, rows 0
    and h − 1 on the poles) where ours puts texel centres at (j + ½)/W and (i + ½)/H, so every
    texel is read up to ½ texel from where OpenEXR's formula puts it (0 at the centre, ½ at the
    edges and poles)."""
    pixels = np.asarray(pixels)
    return np.roll(pixels, pixels.shape[1] // 2, axis=1)


def direction_to_latlong(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalised lat-long (u, v) ∈ [0, 1) × [0, 1] of directions."""
    d = normalize(d)
    u = 0.5 + np.arctan2(d[..., 0], -d[..., 2]) / (2.0 * np.pi)
    v = np.arccos(np.clip(d[..., 1], -1.0, 1.0)) / np.pi
    return np.mod(u, 1.0), v


def latlong_texel_directions(width: int, height: int) -> np.ndarray:
    """Unit directions of texel centres of a width×height lat-long map: (height, width, 3)."""
    u = (np.arange(width) + 0.5) / width
    v = (np.arange(height) + 0.5) / height
    vv, uu = np.meshgrid(v, u, indexing="ij")
    return latlong_to_direction(uu, vv)


def latlong_texel_solid_angles(width: int, height: int) -> np.ndarray:
    """Exact solid angle of each texel row of a lat-long map, (2π/W)(cos θ0 − cos θ1): shape (height, 1)."""
    theta = np.linspace(0.0, np.pi, height + 1)
    return ((2.0 * np.pi / width) * (np.cos(theta[:-1]) - np.cos(theta[1:])))[:, None]


# ----------------------------------------------------------------------------- angular and mirror ball
# Both maps share one layout: (a, b) ∈ [−1, 1]², a to the right, b up, the centre looking
# along +Z and the rim toward −Z. They differ in the radial law ρ(θ), θ = acos(z).


def _disc_to_direction(a: np.ndarray, b: np.ndarray, theta: np.ndarray, rho: np.ndarray) -> np.ndarray:
    st = np.sin(theta)
    safe = np.where(rho > 0, rho, 1.0)
    return np.stack([st * a / safe, st * b / safe, np.cos(theta)], axis=-1)


def _direction_to_disc(d: np.ndarray, rho: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = normalize(d)
    r_xy = np.hypot(d[..., 0], d[..., 1])
    # Exactly −Z has no azimuth: place it on the rim at a = 1 (any rim point is that direction).
    rim = (r_xy == 0) & (d[..., 2] < 0)
    # A subnormal r_xy (next to ±Z) would overflow ρ/r_xy and carries too few digits for the
    # azimuth (the rim's θ = 2 asin ρ turns an error ε of ρ into √ε): scale (x, y) by 2¹⁰⁰⁰ first.
    tiny = (r_xy > 0) & (r_xy < np.finfo(np.float64).tiny)
    x, y = d[..., 0], d[..., 1]
    if np.any(tiny):
        x, y = np.where(tiny, np.ldexp(x, 1000), x), np.where(tiny, np.ldexp(y, 1000), y)
        r_xy = np.where(tiny, np.hypot(x, y), r_xy)
    scale = np.where(r_xy > 0, rho / np.where(r_xy > 0, r_xy, 1.0), 0.0)
    return np.where(rim, 1.0, x * scale), y * scale


def angular_to_direction(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Direction and validity (inside the unit disc) of angular-map coordinates: θ = π·ρ."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    rho = np.hypot(a, b)
    return _disc_to_direction(a, b, np.pi * np.minimum(rho, 1.0), rho), rho <= 1.0


def direction_to_angular(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Angular-map (a, b) of directions: ρ = acos(z)/π, (a, b) = ρ·(x, y)/√(x²+y²)."""
    d = normalize(d)
    return _direction_to_disc(d, np.arccos(np.clip(d[..., 2], -1.0, 1.0)) / np.pi)


def mirrorball_to_direction(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Reflected direction and validity of mirror-ball coordinates (orthographic camera): θ = 2·asin ρ."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    rho = np.hypot(a, b)
    return _disc_to_direction(a, b, 2.0 * np.arcsin(np.minimum(rho, 1.0)), rho), rho <= 1.0


def direction_to_mirrorball(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mirror-ball (a, b) of directions: ρ = sin(θ/2) = √((1 − z)/2), θ = acos(z)."""
    d = normalize(d)
    return _direction_to_disc(d, np.sqrt(np.clip(0.5 * (1.0 - d[..., 2]), 0.0, 1.0)))


def disc_pixel_coordinates(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """(a, b) of texel centres of a square disc map (angular or mirror ball): a right, b up."""
    a = (np.arange(width) + 0.5) / width * 2.0 - 1.0
    b = 1.0 - (np.arange(height) + 0.5) / height * 2.0
    bb, aa = np.meshgrid(b, a, indexing="ij")
    return aa, bb


def angular_solid_angle_density(rho: np.ndarray) -> np.ndarray:
    """dω/dA of the angular map per unit (a, b) area: π·sin(πρ)/ρ (π² at the centre)."""
    rho = np.asarray(rho, dtype=np.float64)
    safe = np.where(rho > 0, rho, 1.0)
    return np.where(rho > 0, np.pi * np.sin(np.pi * np.minimum(rho, 1.0)) / safe, np.pi**2) * (rho <= 1.0)


def mirrorball_solid_angle_density(rho: np.ndarray) -> np.ndarray:
    """dω/dA of the orthographic mirror ball per unit (a, b) area: exactly 4 inside the disc."""
    return np.where(np.asarray(rho) <= 1.0, 4.0, 0.0)


# ----------------------------------------------------------------------------- direction sets


def fibonacci_directions(count: int) -> np.ndarray:
    """``count`` near-uniform unit directions (spherical Fibonacci lattice, golden-angle steps): (count, 3)."""
    k = np.arange(count, dtype=np.float64) + 0.5
    z = 1.0 - 2.0 * k / count
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = np.pi * (1.0 + np.sqrt(5.0)) * k
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


# ----------------------------------------------------------------------------- rotation


def rotation_matrix(yaw_deg: float = 0.0, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
    """R = R_y(yaw) · R_x(pitch) · R_z(roll), right-handed rotations in degrees.

    Rotating an environment by R moves the light seen in direction d to direction R·d:
    the rotated map is L'(d) = L(Rᵀ·d). A positive yaw turns the scene counter-clockwise
    seen from above (from −Z toward −X).
    """
    y, p, r = np.radians([yaw_deg, pitch_deg, roll_deg])
    cy, sy, cp, sp, cr, sr = np.cos(y), np.sin(y), np.cos(p), np.sin(p), np.cos(r), np.sin(r)
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    return ry @ rx @ rz
