"""The one home of the microfacet BRDF terms used by ``prefilter``, ``lut`` and ``render``.

The model is the glTF 2.0 metallic-roughness BRDF as implemented by Filament and the
Khronos sample viewer:

* perceptual roughness r ∈ [0, 1] and GGX width α = r² (:func:`alpha_from_roughness`);
* GGX / Trowbridge–Reitz normal distribution D (Walter et al. 2007);
* height-correlated Smith visibility V = G₂ / (4 |n·l| |n·v|) (Heitz 2014, eq. 99;
  Filament's ``V_SmithGGXCorrelated``);
* Schlick's Fresnel F = F0 + (F90 − F0)(1 − cos θ)⁵;
* the "Charlie" sheen distribution (Estevez & Kulla 2017) with either its own
  visibility (the glTF ``KHR_materials_sheen`` fit) or Neubelt & Pettineo's
  V = 1/(4(n·l + n·v − n·l n·v)) (Filament's ``V_Neubelt``);
* deterministic low-discrepancy samples (Hammersley) and GGX half-vector importance
  sampling in a local frame whose +Z is the normal;
* the split-sum DFG terms (A, B) of Karis 2013 with specular = prefiltered × (F0·A + B);
* the roughness ↔ mip-level mapping of prefiltered chains (``docs/conventions.md``).

Everything is vectorised over numpy arrays of any (broadcastable) shape and evaluated
in float64. α is floored at :data:`MIN_ALPHA` so that r = 0 stays finite (the mirror
limit is handled explicitly by the callers that need it).
"""

from __future__ import annotations

import functools

import numpy as np

MIN_ALPHA = 1e-6
"""Smallest α used inside D and V (r = 0 would make D a Dirac delta)."""

ROUGHNESS_MAPPING = "linear"
ROUGHNESS_FORMULA = "roughness = level / (levels - 1)"
"""The mip-level mapping written into every prefiltered output (glTF-IBL-Sampler / three.js)."""


# ----------------------------------------------------------------------------- parameters


def alpha_from_roughness(r):
    """GGX width α = r² of perceptual roughness r (glTF, Burley 2012)."""
    return np.square(np.asarray(r, dtype=np.float64))


def roughness_for_level(level, levels: int):
    """Perceptual roughness of mip ``level`` in a chain of ``levels``: r = level / (levels − 1).

    Level 0 is the mirror (r = 0) and the last level is r = 1. A one-level chain is the
    mirror only.
    """
    if levels < 1:
        raise ValueError("a chain needs at least one level")
    level = np.asarray(level, dtype=np.float64)
    if levels == 1:
        return np.zeros_like(level)[()]
    return (level / (levels - 1))[()]


def level_for_roughness(r, levels: int):
    """Fractional mip level of perceptual roughness r (inverse of :func:`roughness_for_level`)."""
    if levels < 1:
        raise ValueError("a chain needs at least one level")
    r = np.clip(np.asarray(r, dtype=np.float64), 0.0, 1.0)
    return (r * (levels - 1))[()]


# ----------------------------------------------------------------------------- specular terms


def ggx_d(n_dot_h, alpha):
    """GGX normal distribution D(h) = α² / (π ((n·h)² (α² − 1) + 1)²) (Walter et al. 2007).

    Normalised so that ∫ D(h) (n·h) dω_h = 1 over the hemisphere; zero for n·h ≤ 0.
    """
    nh = np.asarray(n_dot_h, dtype=np.float64)
    a2 = np.square(np.maximum(np.asarray(alpha, dtype=np.float64), MIN_ALPHA))
    # (n·h)²(α²−1)+1 written as α² + (1 − (n·h)²)(1 − α²) keeps precision near n·h = 1.
    denom = a2 + (1.0 - nh * nh) * (1.0 - a2)
    return np.where(nh > 0, a2 / (np.pi * denom * denom), 0.0)


def smith_visibility_height_correlated(n_dot_v, n_dot_l, alpha):
    """Height-correlated Smith visibility V = G₂/(4 n·l n·v) for GGX (Heitz 2014, eq. 99).

    V = 0.5 / (n·l √((n·v)²(1 − α²) + α²) + n·v √((n·l)²(1 − α²) + α²)),
    Filament's ``V_SmithGGXCorrelated``; zero where either cosine is ≤ 0.
    """
    nv = np.asarray(n_dot_v, dtype=np.float64)
    nl = np.asarray(n_dot_l, dtype=np.float64)
    a2 = np.square(np.maximum(np.asarray(alpha, dtype=np.float64), MIN_ALPHA))
    nvc = np.maximum(nv, 0.0)
    nlc = np.maximum(nl, 0.0)
    lv = nlc * np.sqrt(nvc * nvc * (1.0 - a2) + a2)
    ll = nvc * np.sqrt(nlc * nlc * (1.0 - a2) + a2)
    denom = lv + ll
    ok = (nv > 0) & (nl > 0) & (denom > 0)
    return np.where(ok, 0.5 / np.where(ok, np.maximum(denom, 1e-300), 1.0), 0.0)


def fresnel_schlick(cos_theta, f0, f90=1.0):
    """Schlick's approximation F = F0 + (F90 − F0)(1 − cos θ)⁵ (Schlick 1994)."""
    c = np.clip(np.asarray(cos_theta, dtype=np.float64), 0.0, 1.0)
    return np.asarray(f0) + (np.asarray(f90) - np.asarray(f0)) * (1.0 - c) ** 5


# ----------------------------------------------------------------------------- sheen


def charlie_d(n_dot_h, alpha):
    """"Charlie" sheen distribution D = (2 + 1/α) sin(θ_h)^(1/α) / (2π) (Estevez & Kulla 2017).

    α is the sheen roughness squared (glTF ``KHR_materials_sheen``: α_g = r²).
    """
    nh = np.clip(np.asarray(n_dot_h, dtype=np.float64), 0.0, 1.0)
    inv = 1.0 / np.maximum(np.asarray(alpha, dtype=np.float64), 1e-3)
    sin2 = np.maximum(1.0 - nh * nh, 0.0)
    return (2.0 + inv) * np.power(sin2, 0.5 * inv) / (2.0 * np.pi)


def _charlie_l(x, alpha):
    """The fitted exponent L(x) of the Charlie shadowing term (glTF ``KHR_materials_sheen``)."""
    t = np.square(1.0 - alpha)
    a = 21.5473 + (25.3245 - 21.5473) * t
    b = 3.82987 + (3.32435 - 3.82987) * t
    c = 0.19823 + (0.16801 - 0.19823) * t
    d = -1.97760 + (-1.27393 + 1.97760) * t
    e = -4.32054 + (-4.85967 + 4.32054) * t
    return a / (1.0 + b * np.power(x, c)) + d * x + e


def _charlie_lambda(cos_theta, alpha):
    c = np.abs(cos_theta)
    inner = np.exp(_charlie_l(np.minimum(c, 0.5), alpha))
    outer = np.exp(2.0 * _charlie_l(0.5, alpha) - _charlie_l(np.maximum(1.0 - c, 0.0), alpha))
    return np.where(c < 0.5, inner, outer)


def charlie_visibility(n_dot_v, n_dot_l, alpha):
    """Estevez–Kulla sheen visibility V = 1 / ((1 + Λ(n·v) + Λ(n·l)) · 4 n·v n·l).

    Λ is the glTF ``KHR_materials_sheen`` fit (without the terminator softening).
    """
    nv = np.asarray(n_dot_v, dtype=np.float64)
    nl = np.asarray(n_dot_l, dtype=np.float64)
    alpha = np.clip(np.asarray(alpha, dtype=np.float64), 1e-3, 1.0)
    ok = (nv > 0) & (nl > 0)
    nvs, nls = np.where(ok, np.maximum(nv, 1e-12), 1.0), np.where(ok, np.maximum(nl, 1e-12), 1.0)
    v = 1.0 / ((1.0 + _charlie_lambda(nvs, alpha) + _charlie_lambda(nls, alpha)) * 4.0 * nvs * nls)
    return np.where(ok, v, 0.0)


def neubelt_visibility(n_dot_v, n_dot_l):
    """Neubelt & Pettineo 2013 cloth visibility V = 1 / (4 (n·l + n·v − n·l n·v)) (Filament ``V_Neubelt``)."""
    nv = np.clip(np.asarray(n_dot_v, dtype=np.float64), 0.0, 1.0)
    nl = np.clip(np.asarray(n_dot_l, dtype=np.float64), 0.0, 1.0)
    denom = 4.0 * (nl + nv - nl * nv)
    ok = (nv > 0) & (nl > 0)
    return np.where(ok, 1.0 / np.where(ok, np.maximum(denom, 1e-300), 1.0), 0.0)


# ----------------------------------------------------------------------------- sampling


def reverse_bits32(x: np.ndarray) -> np.ndarray:
    """Bit reversal of uint32 values."""
    x = np.asarray(x, dtype=np.uint32)
    for shift, mask in ((1, 0x55555555), (2, 0x33333333), (4, 0x0F0F0F0F), (8, 0x00FF00FF)):
        s, m = np.uint32(shift), np.uint32(mask)
        x = ((x >> s) & m) | ((x & m) << s)
    return (x >> np.uint32(16)) | (x << np.uint32(16))


def radical_inverse_base2(i) -> np.ndarray:
    """Van der Corput radical inverse in base 2 of non-negative integers (32-bit reversal)."""
    b = (np.asarray(i, dtype=np.uint64) & np.uint64(0xFFFFFFFF)).astype(np.uint32)
    return reverse_bits32(b).astype(np.float64) / 4294967296.0


def hammersley(n: int) -> np.ndarray:
    """The n-point Hammersley set in [0, 1)²: ((i + ½)/n, Φ₂(i)), shape (n, 2). Deterministic.

    The first coordinate is shifted to stratum centres so no sample sits on u = 0.
    """
    if n < 1:
        raise ValueError("need at least one sample")
    i = np.arange(n)
    return np.stack([(i + 0.5) / n, radical_inverse_base2(i)], axis=-1)


def sobol_2d(index) -> np.ndarray:
    """Points (N, 2) in [0, 1)² of the 2-D Sobol (0, 2)-sequence at integer indices: x = Φ₂(i), the
    base-2 radical inverse, y = the second Sobol coordinate, whose generator matrix is Pascal's
    triangle mod 2 (Sobol' 1967; Kollig & Keller 2002). Every block of 2^m points starting at a
    multiple of 2^m is a (0, m, 2)-net: each elementary interval of area 2^−m holds one point."""
    i = np.asarray(index, dtype=np.uint64).ravel()
    y = np.zeros_like(i)
    v = np.uint64(1 << 31)
    for bit in range(32):
        on = ((i >> np.uint64(bit)) & np.uint64(1)).astype(bool)
        y ^= np.where(on, v, np.uint64(0))
        v ^= v >> np.uint64(1)
    return np.stack([radical_inverse_base2(i), y.astype(np.float64) / 2.0 ** 32], axis=-1)


def pixel_hashes(pixel, seed: int, stream: int = 0) -> np.ndarray:
    """(P, 2) uint64 hashes of (pixel id, seed, stream): SplitMix64's finaliser (Steele et al.
    2014) of 2·id + j, j = 0, 1, xor a key mixed from (seed, stream)."""
    def mix(z):
        z = z + np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return z ^ (z >> np.uint64(31))

    key = mix(np.array([(int(seed) & 0xFFFFFFFF) | ((int(stream) & 0xFFFF) << 32)], dtype=np.uint64))
    ids = np.asarray(pixel, dtype=np.uint64).ravel()
    return np.stack([mix(ids * np.uint64(2) ^ key), mix(ids * np.uint64(2) + np.uint64(1) ^ key)], axis=-1)


def pixel_shifts(pixel, seed: int, stream: int = 0) -> np.ndarray:
    """Cranley–Patterson shifts (P, 2) in [0, 1)² that depend only on (pixel id, seed, stream): the same
    rotation for every sub-pixel pass of a pixel; the top 53 bits of :func:`pixel_hashes` (exact in float64)."""
    return (pixel_hashes(pixel, seed, stream) >> np.uint64(11)).astype(np.float64) * 2.0 ** -53


def sample_ggx_half_vector(u1, u2, alpha) -> np.ndarray:
    """GGX half vectors in the local frame (+Z = normal) from uniforms u1, u2: (…, 3).

    The inverse CDF of D(h)(n·h): cos²θ_h = (1 − u1)/(1 + (α² − 1) u1), φ = 2π u2
    (Walter et al. 2007, eq. 35–36; Karis 2013). The pdf of h is D(h)(n·h).
    """
    u1 = np.asarray(u1, dtype=np.float64)
    u2 = np.asarray(u2, dtype=np.float64)
    a2 = np.square(np.maximum(np.asarray(alpha, dtype=np.float64), MIN_ALPHA))
    cos2 = (1.0 - u1) / (1.0 + (a2 - 1.0) * u1)
    cos_t = np.sqrt(np.clip(cos2, 0.0, 1.0))
    sin_t = np.sqrt(np.clip(1.0 - cos2, 0.0, 1.0))
    phi = 2.0 * np.pi * u2
    return np.stack(np.broadcast_arrays(sin_t * np.cos(phi), sin_t * np.sin(phi), cos_t), axis=-1)


def ggx_pdf_reflected(n_dot_h, v_dot_h, alpha):
    """Solid-angle pdf of l = reflect(−v, h) when h is drawn from D(h)(n·h): D (n·h) / (4 v·h)."""
    nh = np.asarray(n_dot_h, dtype=np.float64)
    vh = np.asarray(v_dot_h, dtype=np.float64)
    ok = vh > 0
    return np.where(ok, ggx_d(nh, alpha) * nh / (4.0 * np.where(ok, vh, 1.0)), 0.0)


def tangent_frame(n) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal tangent t and bitangent b with (t, b, n) right-handed, for unit normals (…, 3).

    Branchless construction of Duff et al. 2017 ("Building an orthonormal basis, revisited").
    """
    n = np.asarray(n, dtype=np.float64)
    x, y, z = n[..., 0], n[..., 1], n[..., 2]
    sign = np.where(z >= 0, 1.0, -1.0)
    a = -1.0 / (sign + z)
    b = x * y * a
    t = np.stack([1.0 + sign * x * x * a, sign * b, -sign * x], axis=-1)
    bt = np.stack([b, sign + y * y * a, -y], axis=-1)
    return t, bt


def local_to_world(local, n) -> np.ndarray:
    """Rotate local vectors (…, 3) (+Z = normal) into the world frame of unit normals n (…, 3)."""
    local = np.asarray(local, dtype=np.float64)
    t, b = tangent_frame(n)
    n = np.asarray(n, dtype=np.float64)
    return local[..., 0:1] * t + local[..., 1:2] * b + local[..., 2:3] * n


def cosine_directions(xi, n) -> tuple[np.ndarray, np.ndarray]:
    """Cosine-distributed directions about unit normals n from uniforms xi (…, 2) in [0, 1)²:
    (directions (…, 3), cos θ (…)), n broadcasting against xi[..., 0] (e.g. (P, 1, 3) for xi (P, K, 2)).

    Malley's method: a uniform point of the unit disk, radius √ξ₀ and angle 2πξ₁, lifted to the
    hemisphere, cos θ = √(1 − ξ₀), so the pdf is cos θ/π (Pharr, Jakob & Humphreys, PBRT 3rd ed. §13.6.3);
    the local +Z is turned onto n by :func:`local_to_world`.
    """
    xi = np.asarray(xi, dtype=np.float64)
    radius = np.sqrt(xi[..., 0])
    phi = 2.0 * np.pi * xi[..., 1]
    cos_t = np.sqrt(np.maximum(1.0 - xi[..., 0], 0.0))
    local = np.stack([radius * np.cos(phi), radius * np.sin(phi), cos_t], axis=-1)
    return local_to_world(local, n), cos_t


# ----------------------------------------------------------------------------- split sum


@functools.lru_cache(maxsize=32)
def gauss_legendre_01(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss–Legendre nodes and weights on [0, 1] (cached: numpy solves an eigenproblem)."""
    x, w = np.polynomial.legendre.leggauss(int(n))
    x, w = 0.5 * (x + 1.0), 0.5 * w
    x.flags.writeable = False
    w.flags.writeable = False
    return x, w


def _quadrature_split(samples: int, azimuth_share: float = 1.0) -> tuple[int, int]:
    """Split a node budget into (elevation, azimuth) counts of a product rule.

    The azimuth count is ``azimuth_share`` × √samples (at least 4).
    """
    n_phi = max(4, int(round(azimuth_share * np.sqrt(samples))))
    return max(2, samples // n_phi), n_phi


def _ggx_terms(nv: np.ndarray, alpha: np.ndarray, samples: int) -> np.ndarray:
    """(A, B) for flat arrays n_dot_v, alpha (P,) by a product Gauss–Legendre rule: (P, 2).

    Half vectors are parametrised by the GGX inverse CDF u₁ = 1 − s² (the substitution
    removes the 1/(n·h) endpoint singularity of the importance-sampled integrand) and the
    azimuth φ. For each s the set {φ : n·l > 0} is the interval [0, φ_max] with
    cos φ_max = n·v (1 − 2(n·h)²) / (2 n·h sin θ_v sin θ_h), so the rule integrates a smooth
    function on it (mirror symmetry in φ halves the range). The integrand is
    F D V (n·l) / pdf(l) = V · 4 (n·l)(v·h)/(n·h), weighted by F_c or 1 − F_c.
    """
    # The azimuthal integrand is smooth on [0, φ_max]: a few nodes converge (8 of 512 → 2e-4).
    n_s, n_phi = _quadrature_split(samples, 0.25)
    s, ws = gauss_legendre_01(n_s)
    x, wx = gauss_legendre_01(n_phi)
    nv = nv[:, None]
    a2 = np.square(np.maximum(alpha, MIN_ALPHA))[:, None]
    sin_v = np.sqrt(np.maximum(1.0 - nv * nv, 0.0))
    cos2 = s * s / (1.0 + (a2 - 1.0) * (1.0 - s * s))  # (P, n_s)
    nh = np.sqrt(cos2)
    sin_h = np.sqrt(np.maximum(1.0 - cos2, 0.0))
    num = nv * (1.0 - 2.0 * cos2)
    den = 2.0 * nh * sin_v * sin_h
    with np.errstate(divide="ignore", invalid="ignore"):
        c0 = np.where(den > 0, num / den, np.where(num < 0, -np.inf, np.inf))
    phi_max = np.arccos(np.clip(c0, -1.0, 1.0))  # (P, n_s)
    phi = phi_max[..., None] * x  # (P, n_s, n_phi)
    vh = (sin_v * sin_h)[..., None] * np.cos(phi) + (nv * nh)[..., None]
    nl = np.maximum(2.0 * vh * nh[..., None] - nv[..., None], 0.0)
    # V (height-correlated Smith, inlined: n·v > 0 and n·l ≥ 0 here) × 4 (n·l)(v·h)/(n·h).
    lam_v = np.sqrt(nv * nv * (1.0 - a2) + a2)[..., None]
    g = 2.0 * nl * vh / (nh[..., None] * (nl * lam_v + nv[..., None] * np.sqrt(nl * nl * (1.0 - a2[..., None]) + a2[..., None])))
    one_minus = 1.0 - vh
    fc = one_minus * one_minus
    fc *= fc
    fc *= one_minus
    # ∫ du₁ = ∫ 2s ds; the φ average over [0, π] is (φ_max/π) × mean over the nodes.
    weight = (2.0 * s * ws)[None, :, None] * (phi_max / np.pi)[..., None] * wx
    g *= weight
    b = np.einsum("psk,psk->p", g, fc)
    return np.stack([g.sum(axis=(1, 2)) - b, b], axis=-1)


def _sheen_terms(nv: np.ndarray, alpha: np.ndarray, samples: int) -> np.ndarray:
    """∫ D_charlie V_charlie (n·l) dω for flat arrays (P,), product Gauss–Legendre over (cos θ_l, φ): (P, 1)."""
    n_mu, n_phi = _quadrature_split(samples)
    mu, wmu = gauss_legendre_01(n_mu)
    x, wx = gauss_legendre_01(n_phi)
    phi = np.pi * x
    nv = nv[:, None, None]
    a = alpha[:, None, None]
    sin_v = np.sqrt(np.maximum(1.0 - nv * nv, 0.0))
    nl = mu[:, None]
    sin_l = np.sqrt(np.maximum(1.0 - nl * nl, 0.0))
    hx = sin_v + sin_l * np.cos(phi)
    hy = sin_l * np.sin(phi)
    hz = nv + nl
    nh = hz / np.maximum(np.sqrt(hx * hx + hy * hy + hz * hz), 1e-300)
    f = charlie_d(nh, a) * charlie_visibility(nv, nl, a) * nl
    # dω = dμ dφ; symmetric in φ, so 2 ∫₀^π.
    return (2.0 * np.pi * np.einsum("pmk,m,k->p", f, wmu, wx))[:, None]


def dfg(n_dot_v, roughness, samples: int = 512, *, chunk: int = 1 << 18) -> np.ndarray:
    """Split-sum DFG terms (A, B) of the GGX/height-correlated-Smith BRDF: shape (…, 2).

    A = ∫ (1 − F_c) f/F n·l dω, B = ∫ F_c f/F n·l dω with F_c = (1 − v·h)⁵, so that the
    directional albedo is F0·A + B·F90 (Karis 2013, "Real Shading in Unreal Engine 4").
    Integrated with a deterministic product Gauss–Legendre rule of about ``samples``
    nodes over GGX-distributed half vectors (see :func:`_ggx_terms`); 512 nodes are
    within 2e-4 of the converged integral everywhere on [0, 1]² (tests/test_brdf.py). The
    single-scattering energy E_ss = A + B is what multiple-scattering compensation needs
    (Fdez-Agüera 2019; Filament's ``1 + F0 (1/E_ss − 1)``).
    """
    return _split_sum(n_dot_v, roughness, samples, "ggx", chunk)


def sheen_dfg(n_dot_v, roughness, samples: int = 1024, *, chunk: int = 1 << 18) -> np.ndarray:
    """Directional albedo of the Charlie sheen lobe, ∫ D_charlie V_charlie n·l dω: shape (…).

    The split-sum scale of a sheen layer lit by a Charlie-prefiltered environment
    (Estevez & Kulla 2017; the visibility is :func:`charlie_visibility`).
    """
    return _split_sum(n_dot_v, roughness, samples, "sheen", chunk)[..., 0]


def _split_sum(n_dot_v, roughness, samples: int, kind: str, chunk: int) -> np.ndarray:
    nv, r = np.broadcast_arrays(np.asarray(n_dot_v, dtype=np.float64), np.asarray(roughness, dtype=np.float64))
    shape = nv.shape
    nv = np.clip(nv.reshape(-1), 1e-6, 1.0)
    alpha = alpha_from_roughness(np.clip(r.reshape(-1), 0.0, 1.0))
    k = 1 if kind == "sheen" else 2
    terms = _sheen_terms if kind == "sheen" else _ggx_terms
    out = np.empty((nv.size, k))
    step = max(1, chunk // samples)
    for start in range(0, nv.size, step):
        sl = slice(start, start + step)
        out[sl] = terms(nv[sl], alpha[sl], samples)
    return out.reshape(*shape, k)
