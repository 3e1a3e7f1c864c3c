"""The blurred-step model of a mirror ball's rim: the last, sub-pixel stage of ball detection
(:mod:`probetool.ball_detect`, step 4).

The rim is located on full-resolution radial profiles of *linear* luminance (sRGB-decoded for
display-encoded frames, clipped samples censored) by fitting, per profile, a blurred step over a
linear background plus the √depth variation of the reflection just inside the rim, on a window
that reaches only a fraction of a pixel inside the rim hypothesis (:func:`fit_blurred_steps`).
The blur width σ is estimated once per image from the sharpest quarter of the profiles
(:func:`rim_blur_widths`, :func:`rim_blur`): reflected detail and noise only widen an edge, and
excess σ moves the rim inward. The circle then follows by the robust geometric fit, the profiles
are re-centred and the fit repeated (:func:`refine_rim_step`), from several starts just outside
the edge-point circle (:func:`apply_rim_step`); on a sharp rim the radius is finally refitted
with σ from a lower quantile of the profiles' widths. Each profile's rim value is tied to its
background by one line for the whole ball (:func:`fit_rim_line`).

Why a step model at all: maximum-gradient edges sit 0.3–0.5 px inside the rim on average,
because just inside it the reflection is compressed into rings parallel to the rim, often
stronger edges than the rim itself (measured in ``docs/benchmarks/crop.md``).

Known limits: the model's position follows the blur width σ it is given (a σ too large moves it
inward, too small outward), so on a pure step it is off by up to 0.4 px with noise and 0.7 px
without; its result is accepted only within max(2 px, 1 % r) beyond its largest start. σ is
itself estimated about the edge-point circle, and a circle 1 px too large gives a σ 0.25–0.4 px
too small (blur 1.5 px, r ≈ 50 px), which moves the rim outward by about as much again: a start
error of the edge points on a small blurred ball largely persists (a start 0.99 px too large
ends 1.09 px too large; the largest HDR radius errors). Searching ±3 px instead of ±1 px for
each profile's rim in the blur estimate makes σ independent of the start but overstates it by
the reflected rings (ortho radius p95 1.59 → 1.16 %, median centre error 0.16 → 0.21 px;
benchmark, 2026-12). Even from the detected circle, the σ that would put the radius on the truth
differs from the estimate by 27 % (standard deviation, 1.5 px defocus; ``BLUR_SPREAD``), both
ways, from capture to capture: that uncertainty is what :func:`blur_sensitivity` carries over to
the circle, for the detector's reported uncertainties.

At 1.5 px defocus the largest errors are the model's, not the search's: on the five worst HDR
benchmark captures the detected circle explains the pixels better than the true one (the sum
over 360 profiles of log SSE(step model) / SSE(line only), taken at the circle, is lower by
160–300), and on four of them the refinement started on the true circle ends 0.7–1.7 px
from it for every σ from 1.15 to 1.7 px. Two mechanisms were seen. (1) Orthographic captures:
from the true circle, the profiles of orthographic #14 put the rim 1–2 px inside at the
bottom and 0.5–1.5 px outside at the top. The rim reflects the one direction straight behind
the ball, and where a horizon passes through it the reflection just inside the rim is sky
above and ground below — not what a per-profile level + β·√depth describes once a blur of
1.5 px mixes in the first 3–4 px.
(2) Dark-on-dark rims seen in perspective: the rim itself is a sliver about R·background,
darker than the background, lying just outside a brighter reflected ring; the rim line, fitted
through free steps that mostly lock onto the ring, predicts a step of the wrong sign there, and
the rim is placed on the ring 1–1.5 px inside (perspective capture #3, left side). A line
forced through the origin (rim = α·background, the perspective limit) fixes that capture
(0.66 → 0.10 px) but not the set (perspective centre p95 HDR 1.05 → 1.10 px, 8-bit 1.10 →
0.92 px; HDR #9 0.81 → 1.81 px; benchmark, 2026-12).

On an 8-bit frame whose background is clipped all round the ball (3 of the 98 benchmark
frames: small balls against a bright sky) no step can be fitted, even from the true circle.
The background level is censored, and with it the step's height, which trades against the
step's position. The edge-point circle is kept there (radius errors 0.6–2.4 %). A censored
(Tobit) likelihood for the clipped samples might recover some of them; it was not tried.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from probetool.circle_fit import Circle, fit_circle_geometric, mad_scale
from probetool.color import srgb_decode as srgb_to_linear
from probetool.errors import InputError, ProcessingError
from probetool.radial_profiles import as_float_pixels, profile_samples

if TYPE_CHECKING:
    from probetool.ball_detect import Detection


STEP_SIGMAS = (0.5, 0.62, 0.78, 0.95, 1.15, 1.4, 1.7, 2.05, 2.5)
"""Candidate widths (pixels) of the rim's blur (pixel footprint ⊗ bilinear sampling ⊗ defocus)."""

STEP_GRID_PX = 0.05
"""Spacing of the grid of rim positions tried on each profile (refined by a parabola)."""

STEP_SAMPLE_PX = 0.25
"""Radial sample spacing of the profiles the step model is fitted to."""

STEP_FIT_SCALE = 0.25
"""Cap (pixels, at least 0.3 σ) of the robust residual scale in the step passes' circle fit: mode-seeking."""

STEP_MAX_PROFILES = 360
"""At most this many radial profiles per step pass (statistical error ≈ rms/√(N/2), a few hundredths of a pixel)."""

STEP_PASSES = 3
"""Step-model passes (profile fit → robust circle fit → re-centred profiles)."""

BLUR_GRID_PX = 0.05
"""Grid of rim positions in the blur estimate (a coarser 0.1 px grid changes σ enough to move the rim)."""

BLUR_QUANTILE = 0.25
"""The rim's σ is this quantile of the per-profile widths (see :func:`rim_blur`)…"""

BLUR_SHARP_BELOW = 1.2
"""… except on a sharp rim, whose median per-profile width is below this (pixels), …"""

BLUR_SHARP_QUANTILE = 0.15
"""… where the circle fit of a display-encoded frame takes this lower quantile (on a sharp rim
the widening by reflected detail is large against σ). Over the 98 benchmark frames (8-bit) the
radius error improved on 26 captures and got worse on 4, centre error 0.26 / 1.64 → 0.21 /
1.56 px, radius error 0.19 / 1.11 → 0.11 / 1.11 % (median / p95); blurred rims (median width
1.2 px or more) are unchanged. On linear (HDR) frames centres did not improve (median 0.170 →
0.178 px; the nine small captures of the tests 0.12 → 0.26 px), so their circle keeps the
quarter quantile; 0.10 on 8-bit frames was worse (centre 0.21 → 0.25 px, benchmark, 2026-12)…"""

BLUR_RADIUS_QUANTILE = 0.10
"""… and the radius of every sharp rim is refitted, its centre kept, with this lower quantile
(:func:`apply_rim_step`): an overstated σ moves every profile's rim inward alike, which shifts
the radius but not the centre. On the HDR benchmark captures at 0.7 px defocus the quarter
quantile is 0.94 px at the median, this one 0.78 px, and the σ that puts the rim on the truth
(from the true circle) 0.75 px. Over the 98 benchmark captures, HDR radius error 0.130 → 0.094 %
at the median (24 captures better, 7 worse; at 0.7 px defocus 0.262 → 0.143 %), 8-bit 0.113 →
0.106 % (12 better, 7 worse; at blur 0 p95 0.47 → 0.35 %), centres unchanged; 0.05 was no
better on 8-bit frames (0.109 %; benchmark, 2026-12)."""

BLUR_WINDOW = (-0.5, 6.0)
"""Common window (t − t₀, pixels) on which the candidate blur widths are compared."""

STEP_SQRT = True
"""Model the reflection just inside the rim as level + β·√depth (a sphere's reflection angle
changes as √depth near its rim), blurred like the step. A further term γ·depth (blurred ramp)
was worse: HDR centre 0.161 / 1.006 → 0.236 / 1.061 px (median / p95), radius p95 0.96 →
1.32 % (benchmark, 2026-12)."""

RIM_STARTS = (0.0, 1.0, 2.0, 3.0, 4.0)
"""Starts of the rim-step refinement: the edge-point radius grown by these × max(1 px, 0.4 % r)."""

RIM_START_FRACTION = 0.004
"""The unit of ``RIM_STARTS`` as a fraction of the radius (at least one pixel)."""

RIM_MIN_SUPPORT = 0.5
"""A start's fit competes only with at least this fraction of the best-supported fit's inliers."""

RIM_SELECT_PASSES = 1
"""Rim-step passes run from every start before the winner is chosen and refined alone."""

RIM_SELECT_GRID_PX = 0.1
"""Spacing of the rim-position grid in the passes that only choose among the starts."""

RIM_LINE = True
"""Tie every profile's rim value to its background by one line for the whole ball,
rim = α·background + g₀ (see :func:`fit_rim_line`), instead of a free step per profile.
Used on 8-bit display frames too: over the 98 benchmark frames the centre error went from
0.29 / 1.92 to 0.24 / 1.73 px (median / p95) and the radius error from 0.24 / 1.24 to
0.19 / 1.23 %, for 20–30 % more detection time (benchmark, 2026-12), about half of which
:func:`apply_rim_step` wins back. Fitting the line through unclipped profiles only was
tried and left out (16 frames better, 10 worse)."""

RIM_LINE_START_POINTS = 1000
"""The repeated-median start of :func:`fit_rim_line` uses at most this many points (every k-th):
it costs m² (the profiles of a ball are at most ``STEP_MAX_PROFILES``)."""

STEP_INSIDE = (0.5, 0.5)
"""The step model's window reaches a + b·σ pixels inside the rim hypothesis. Over the 98 HDR
benchmark captures (centre error median / p95, px) this gives 0.161 / 1.006; (0.5, 1.0) gave
0.200 / 1.059, (1.0, 0.5) 0.242 / 1.106, (0.25, 0.5) 0.196 / 1.167 and (0.5, 0.25)
0.183 / 1.074 (benchmark, 2026-12)."""

BLUR_SPREAD = 0.2
"""Relative uncertainty of the rim's blur width for :func:`blur_sensitivity`. On the HDR benchmark
captures at 1.5 px defocus, the σ that put the radius refined from the detected circle on the
truth was 0.61 to 1.65 times the estimate (median 1.00, standard deviation of the log ratio 0.27;
30 of 33 captures, the other three had no such σ within 0.6–1.7 times; benchmark, 2026-12). The
smaller 0.2 is used because the result is added in quadrature to the jackknife's part, and with
it 94 % of the HDR radius errors already lie within twice the reported uncertainty."""

SENSITIVITY_PASSES = 1
"""Rim-step passes of each of the two refits of :func:`blur_sensitivity` (on the
``RIM_SELECT_GRID_PX`` grid)."""

DISPLAY_CLIP = 1.0 - 0.5 / 255.0
"""Display-encoded values at or above this are clipped highlights: excluded from the fit."""


def step_fit_scale(sigma: float) -> float:
    """The robust circle fit's residual-scale cap (pixels) for rim-step points of a rim of blur σ."""
    return max(STEP_FIT_SCALE, 0.3 * sigma)


def _norm_cdf(x: np.ndarray) -> np.ndarray:
    """Standard normal CDF Φ(x) = ½(1 + erf(x/√2)); erf by Abramowitz & Stegun 7.1.26 (|ε| < 1.5e-7)."""
    z = np.abs(x) / np.sqrt(2.0)
    t = 1.0 / (1.0 + 0.3275911 * z)
    poly = t * (0.254829592 + t * (-0.284496736 + t * (1.421413741 + t * (-1.453152027 + t * 1.061405429))))
    erf = 1.0 - poly * np.exp(-z * z)
    return 0.5 * (1.0 + np.sign(x) * erf)


def _blurred_sqrt_table() -> tuple[np.ndarray, np.ndarray]:
    """G(x) = ∫ √max(x − v, 0) φ(v) dv (a √-ramp blurred by a unit Gaussian), tabulated."""
    v = np.arange(-8.0, 8.0 + 1e-9, 0.01)
    phi = np.exp(-0.5 * v * v) / np.sqrt(2.0 * np.pi) * 0.01
    x = np.arange(-8.0, 64.0 + 1e-9, 0.02)
    g = np.sqrt(np.maximum(x[:, None] - v[None, :], 0.0)) @ phi
    return x, g


_SQRT_X, _SQRT_G = _blurred_sqrt_table()


def _blurred_sqrt(x: np.ndarray) -> np.ndarray:
    return np.where(x < _SQRT_X[-1], np.interp(x, _SQRT_X, _SQRT_G), np.sqrt(np.maximum(x, 0.0)))


def _solve_spd(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """x with a·x = b for a batch (…×m×m, …×m) of small symmetric positive-definite systems:
    Cholesky a = L·Lᵀ unrolled over m, each step vectorised over the batch (3–4× faster than
    LAPACK's per-matrix calls for m ≤ 4)."""
    m = a.shape[-1]
    low = [[None] * m for _ in range(m)]
    for j in range(m):
        pivot = a[..., j, j] - sum(low[j][k] * low[j][k] for k in range(j))
        low[j][j] = np.sqrt(np.maximum(pivot, 1e-300))
        for i in range(j + 1, m):
            low[i][j] = (a[..., i, j] - sum(low[i][k] * low[j][k] for k in range(j))) / low[j][j]
    y = [None] * m
    for i in range(m):  # L·y = b
        y[i] = (b[..., i] - sum(low[i][k] * y[k] for k in range(i))) / low[i][i]
    x = [None] * m
    for i in reversed(range(m)):  # Lᵀ·x = y
        x[i] = (y[i] - sum(low[k][i] * x[k] for k in range(i + 1, m))) / low[i][i]
    return np.stack(x, axis=-1)


def fit_blurred_steps(profiles: np.ndarray, weights: np.ndarray, offsets: np.ndarray, sigma: float,
                      reach: float, window: tuple[float, float] | None = None,
                      grid_px: float = STEP_GRID_PX, rim_line: tuple[float, float] | None = None) -> dict:
    """Per-profile rim position by least squares on a blurred step with a linear background.

    Each profile pₖ(t) (t: radial offset from the current circle, outward) is modelled, for a
    rim hypothesis t₀, on the window t − t₀ ∈ [−(a + b·σ), 4σ + 2] (``STEP_INSIDE`` = (a, b)) as

        pₖ(t) = aₖ + bₖ·(t − t₀) + Δₖ·Φ((t₀ − t)/σ) + βₖ·√σ·G((t₀ − t)/σ)

    — the background seen beside the ball (locally linear), the ball's step of height Δₖ
    at the rim blurred by a Gaussian of width σ (pixel footprint ⊗ bilinear sampling ⊗
    defocus; Φ the normal CDF), and the way the reflection changes just inside the rim: a
    sphere's reflected direction turns as √depth there, so the reflection varies as
    β·√(t₀ − t), blurred alike (G = √· ⊗ Gaussian, tabulated; ``STEP_SQRT``). The window
    reaches only a short way inside: farther in, the reflection is compressed into rings
    parallel to the rim (a whole hemisphere in the last pixels) whose edges are often
    stronger than the rim, which biases maximum-gradient and half-way-crossing locators
    inward. The coefficients enter linearly and are solved per profile (one BLAS product
    for all profiles) for each t₀ of a grid over ±``reach``; t₀ maximises how much of the
    window the step explains, SSE(line only) / SSE(step model) — a likelihood ratio that,
    unlike the residual alone, does not prefer windows lying wholly on the smooth
    background — refined by a parabola through the three best grid values. ``window``
    overrides the window; ``grid_px`` is the spacing of the t₀ grid. ``weights`` (K×S) are 0 for clipped or out-of-frame samples, so
    clipped highlights are censored, not fitted. Three alternatives were measured worse over
    the 98 benchmark captures (centre error median / p95, px; 2026-12): requiring four unclipped
    samples beyond t₀ + σ (8-bit 0.225 / 1.558 → 0.243 / 1.635); taking the outermost local
    optimum within 0.5 of the best log score instead of the best (HDR 0.161 / 1.006 → 0.242 /
    1.151, 8-bit → 0.258 / 2.033); and ending the window at 3σ + 1.5 or 5σ + 3 instead of
    4σ + 2 (HDR 0.194 / 1.402 and 0.188 / 1.175).

    The window's ends are hard, so the score jumps whenever a sample (every
    ``STEP_SAMPLE_PX``, at the same offsets on every profile) enters or leaves it: the optima
    cluster at the samples' phase, and in :func:`rim_blur_widths` 44–81 % of the per-profile
    widths land exactly on a ``STEP_SIGMAS`` value (perspective captures at 1.5 px defocus).
    Ends ramped linearly over one sample spacing make the score continuous in t₀ but were worse
    (median / p95): HDR centre 0.161 / 1.006 → 0.208 / 1.094 px, radius 0.085 / 0.960 → 0.111 /
    0.990 %; ramped in the blur estimate only 0.182 / 0.963 px and 0.099 / 0.956 %, in the
    circle passes only 0.171 / 1.019 px and 0.097 / 1.064 % (benchmark, 2026-12). The
    blur-width quantiles were chosen with the hard window; with ramps the radius at 0.7 px
    defocus moved inward (median signed error −0.09 → −0.18 %).

    ``rim_line`` = (α, g₀) replaces the free step by the ball's rim value α·aₖ + g₀
    (:func:`fit_rim_line`): Δₖ = (α − 1)·aₖ + g₀, one fewer unknown per profile, so that
    the step's position can no longer trade against the reflection just inside it.

    Returns ``offset`` (K, NaN where the fit is undetermined or the optimum lies on the edge
    of the grid), ``delta`` (K), ``level`` (K, background at the rim), ``rms`` (K, residual)
    and ``relative_residual`` (K, residual over the window's spread).
    """
    t = offsets
    lo, hi = window if window is not None else (-STEP_INSIDE[0] - STEP_INSIDE[1] * sigma, 4.0 * sigma + 2.0)
    grid = np.arange(-reach, reach + 1e-9, grid_px)
    pw, ww = profiles.astype(np.float64), weights.astype(np.float64)
    k = pw.shape[0]
    m = (3 if rim_line is None else 2) + (1 if STEP_SQRT else 0)
    gsize = grid.size
    wp = ww * pw
    scale = np.maximum(np.sqrt(np.sum(wp * pw, axis=1) / np.maximum(ww.sum(axis=1), 1e-30)), 1e-30)  # conditioning
    pn = pw / scale[:, None]
    wpn = ww * pn
    rim_offset = None if rim_line is None else rim_line[1] / scale  # g₀ in each profile's units
    # Normal equations of every window (line only, and the step model) for every rim hypothesis
    # t₀ at once: the bases are G×S (zero outside the window, which moves with t₀), and each
    # sum over samples is one product of the K×S weighted profiles with an S×(G·…) matrix.
    inside = ((t[None, :] >= grid[:, None] + lo) & (t[None, :] <= grid[:, None] + hi)).astype(np.float64)
    from_rim = (t[None, :] - grid[:, None]) * inside  # t − t₀ in the window
    x = (grid[:, None] - t[None, :]) / sigma
    step = _norm_cdf(x) * inside
    ramp = [np.sqrt(sigma) * _blurred_sqrt(x) * inside] if STEP_SQRT else []

    def moments(basis: np.ndarray) -> np.ndarray:  # Σₛ w·bᵢ·bⱼ: G×K×n×n
        n = basis.shape[2]
        outer = (basis[..., :, None] * basis[..., None, :]).transpose(1, 0, 2, 3).reshape(basis.shape[1], -1)
        return (ww @ outer).reshape(k, gsize, n, n).transpose(1, 0, 2, 3)

    def project(a: np.ndarray, basis: np.ndarray) -> np.ndarray:  # Σₛ aₖ·bᵢ: G×K×n
        return (a @ basis.transpose(1, 0, 2).reshape(basis.shape[1], -1)).reshape(k, gsize, -1).transpose(1, 0, 2)

    total = ((wpn * pn) @ inside.T).T
    wsum = (ww @ inside.T).T
    wmean = (wpn @ inside.T).T
    counts = ((ww != 0) @ inside.T).T
    line = np.stack([inside, from_rim], axis=2)  # the window without the step
    n2, r2 = moments(line), project(wpn, line)
    if rim_line is None:
        basis = np.stack([inside, from_rim, step] + ramp, axis=2)  # G×S×(3|4)
        rhs, total_y = project(wpn, basis), total
    else:  # level·(1 + (α − 1)·Φ) + g₀·Φ: the known g₀·Φ moves to the left-hand side
        basis = np.stack([inside + (rim_line[0] - 1.0) * step, from_rim] + ramp, axis=2)
        off = rim_offset[None, :]
        rhs = project(wpn, basis) - off[..., None] * project(ww, basis * step[..., None])
        total_y = total - 2.0 * off * ((wpn @ step.T).T) + off * off * ((ww @ (step * step).T).T)
    normal = moments(basis)
    normal += (1e-9 * np.trace(normal, axis1=2, axis2=3) + 1e-9)[..., None, None] * np.eye(m)
    c = _solve_spd(normal, rhs)  # G×K×m
    sse = np.maximum(total_y - np.sum(c * rhs, axis=2), 0.0)
    c2 = _solve_spd(n2 + 1e-9 * np.eye(2), r2)
    sse_line = np.maximum(total - np.sum(c2 * r2, axis=2), 0.0)  # how much of it does the step explain?
    mean = wmean / np.maximum(wsum, 1e-30)
    spread = np.maximum(total - wsum * mean * mean, 1e-300)
    if rim_line is not None:  # report (level, slope, Δ, β) as the free model does
        delta = (rim_line[0] - 1.0) * c[..., 0] + rim_offset
        c = np.concatenate([c[..., :2], delta[..., None], c[..., 2:]], axis=2)
    score = (-sse_line / np.maximum(sse, 1e-12 * spread)).T  # K×G
    rel = (sse / spread).T
    mse = (sse / np.maximum(wsum, 1e-30)).T
    coefs = np.zeros((k, gsize, 4))
    coefs[..., :c.shape[2]] = np.transpose(c, (1, 0, 2)) * scale[:, None, None]
    counts = counts.T
    j = np.argmin(score, axis=1)
    rows = np.arange(k)
    jj = np.clip(j, 1, grid.size - 2)
    a, b, c = score[rows, jj - 1], score[rows, jj], score[rows, jj + 1]
    den = a - 2.0 * b + c
    frac = np.where(den > 0, 0.5 * (a - c) / np.where(den > 0, den, 1.0), 0.0)
    offset = grid[jj] + np.clip(frac, -1.0, 1.0) * grid_px
    n = counts[rows, j]
    interior = (j > 0) & (j < grid.size - 1) & (n >= 8)
    best = coefs[rows, j]
    rms = np.sqrt(mse[rows, j] * n / np.maximum(n - (5 if rim_line is None else 4), 1)) * scale
    return {"offset": np.where(interior, offset, np.nan), "delta": best[:, 2], "level": best[:, 0], "rms": rms,
            "relative_residual": rel[rows, j]}


def _step_profiles(pixels: np.ndarray, circle: Circle, n_angles: int, inner: float, outer: float,
                   encoding: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Linear-luminance radial profiles (K×S), their weights, offsets from the rim (S) and angles (K).

    Luminance, not colour: fitting R, G and B with one rim position per profile (the channels'
    log likelihood ratios summed) was worse over the 98 HDR benchmark captures, centre error
    0.161 / 1.006 → 0.191 / 0.976 px and radius error 0.085 / 0.960 → 0.094 / 1.103 % (median /
    p95), for about twice the time (benchmark, 2026-12)."""
    h = STEP_SAMPLE_PX
    half = max(inner, outer)
    lum, radii, angles, inside = profile_samples(pixels, circle, half, n_angles, h)
    t = radii - circle.r
    keep = (t >= -inner - 1e-9) & (t <= outer + 1e-9)
    lum, t, inside = lum[:, keep], t[keep], inside[:, keep]
    lum = np.asarray(lum, dtype=np.float64)
    finite = np.isfinite(lum)
    weights = (inside & finite).astype(np.float64)
    lum = np.where(finite, lum, 0.0)
    if encoding == "display":
        weights[lum >= DISPLAY_CLIP] = 0.0
        lum = srgb_to_linear(lum)
    return lum, weights, t, angles


def rim_blur_widths(pixels: np.ndarray, circle: Circle, encoding: str = "linear", n_angles: int = 90) -> np.ndarray:
    """Per-profile blur widths σ (pixels) of the rim, on ``n_angles`` profiles (the smallest
    of STEP_SIGMAS alone when fewer than 12 profiles can be fitted).

    Each profile's blurred-step fit is compared over the candidate widths of STEP_SIGMAS on
    a common window t − t₀ ∈ [−0.5, 6] px (residual relative to the profile's spread in the
    window, scale-free); the profile's own σ is the minimum, refined by a parabola in log σ.
    """
    p, w, t, _ = _step_profiles(pixels, circle, n_angles, 2.0, 8.0, encoding)
    sigmas = np.asarray(STEP_SIGMAS, float)
    rel = np.full((sigmas.size, p.shape[0]), np.nan)
    for i, sigma in enumerate(sigmas):
        fit = fit_blurred_steps(p, w, t, sigma, 1.0, window=BLUR_WINDOW, grid_px=BLUR_GRID_PX)
        rel[i] = np.where(np.isfinite(fit["offset"]), fit["relative_residual"], np.nan)
    ok = np.isfinite(rel).sum(axis=0) >= 3
    if np.count_nonzero(ok) < 12:
        return np.full(1, sigmas[0])
    rel = np.where(np.isfinite(rel[:, ok]), rel[:, ok], np.inf)
    j = np.argmin(rel, axis=0)
    jj = np.clip(j, 1, sigmas.size - 2)
    cols = np.arange(rel.shape[1])
    a, b, c = rel[jj - 1, cols], rel[jj, cols], rel[jj + 1, cols]
    x = np.log(sigmas)
    with np.errstate(invalid="ignore"):  # a neighbour without a fit (∞): no parabola
        den = a - 2.0 * b + c
        good = np.isfinite(den) & (den > 0) & (j == jj)
        frac = np.where(good, 0.5 * (a - c) / np.where(good, den, 1.0), 0.0)
    frac = np.clip(frac, -1.0, 1.0)
    step = np.where(frac >= 0, x[np.minimum(jj + 1, sigmas.size - 1)] - x[jj], x[jj] - x[jj - 1])
    return np.exp(x[j] + frac * step)


def rim_blur(widths: np.ndarray, encoding: str = "linear", for_radius: bool = False) -> float:
    """The ball's σ from the per-profile widths of :func:`rim_blur_widths`: their
    ``BLUR_QUANTILE``. Reflected detail just inside the rim (a whole hemisphere is compressed
    into its last pixels) can only widen an edge, never sharpen it, so the median over
    profiles overstates the blur — and the rim's fitted position moves inward by one (noisy)
    to four (noise-free) pixels per pixel of excess σ. On a noise-free pure step the quantile
    can fall below the true width (outward bias).

    On a sharp rim (median width below ``BLUR_SHARP_BELOW``) the quarter quantile overstates
    σ (HDR benchmark captures at 0.7 px defocus: 0.94 against the 0.75 px that puts the rim
    on the truth, at the median), and lower quantiles are taken: ``BLUR_RADIUS_QUANTILE`` for
    the radius (``for_radius``), ``BLUR_SHARP_QUANTILE`` for the circle fit of a
    display-encoded frame.

    The ball's interior, which shares the rim's focus, did not give a better σ: the
    gradient-magnitude ratio of its edges before and after a known re-blur (S. Zhuo and T.
    Sim, "Defocus map estimation from a single image", Pattern Recognition 44(9), 2011) put
    the HDR benchmark captures at 1.5 px defocus anywhere from 1.2 to 1.8 px (median over the
    strongest edges, p10–p90), and at 0.8–1.2 px the small balls, whose compressed reflections
    are fine texture (benchmark, 2026-12)."""
    quantile = BLUR_QUANTILE
    if float(np.median(widths)) < BLUR_SHARP_BELOW:
        quantile = BLUR_RADIUS_QUANTILE if for_radius else BLUR_SHARP_QUANTILE if encoding == "display" else quantile
    return float(np.quantile(widths, quantile))


def estimate_rim_blur(pixels: np.ndarray, circle: Circle, encoding: str = "linear", n_angles: int = 90) -> float:
    """The rim's blur width σ (pixels) for the circle fit: :func:`rim_blur` of
    :func:`rim_blur_widths`."""
    return rim_blur(rim_blur_widths(pixels, circle, encoding, n_angles), encoding)


def fit_rim_line(background: np.ndarray, rim: np.ndarray, iterations: int = 20) -> tuple[float, float] | None:
    """The line rim = α·background + g₀ through the per-profile (background, rim value) pairs
    of a free step fit: Siegel's repeated median (α the median over points of the median slope
    to every other point, g₀ the median intercept; A. F. Siegel, "Robust regression using
    repeated medians", Biometrika 69(1), 1982), then Tukey-weighted least squares; None when it
    is undetermined.

    One line for the ball, not a rim value per profile: letting each profile's rim value
    follow a running median (9 or 31 profiles) of the line's residuals was worse (HDR centre
    0.161 / 1.006 → 0.215 / 1.449 and 0.233 / 1.321 px, median / p95; benchmark, 2026-12):
    the free steps' rim values are biased by the reflection just inside. So was a rim value
    varying round the ball by one or two harmonics, rim = α·background + g₀ + Σₕ (aₕ cos hφ +
    bₕ sin hφ) (0.229 / 1.496 and 0.234 / 1.351 px; kept only where its edge points fit their
    circle better, 0.180 / 1.104 and 0.189 / 1.095 px): a rim value that varies as cos φ moves
    the rim as cos φ, which is a shift of the centre. It mended orthographic capture #19 (2.12 →
    0.10 px), where a horizon passes behind the ball, and broke #30 (0.48 → 6.45 px).

    The repeated median resists up to half the points being outliers, as the least median of
    squares over 400 random point pairs that it replaced did, but it draws nothing at random
    and moves continuously with its data. Over the 98 benchmark captures: HDR centre error
    0.170 / 1.054 → 0.161 / 1.006 px (median / p95), radius 0.088 → 0.085 % at the median;
    8-bit centre 0.210 → 0.225 px at the median, radius 0.113 → 0.105 %; HDR captures moved
    by more than 0.05 px by 1e-6 relative noise 16 → 13, the largest move 1.8 → 1.0 px
    (benchmark, 2026-12). Where the pairs fall in two clusters, which line wins still depends
    on which profiles the free fits keep.

    Physics: a mirror sphere's rim reflects the grazing ray, which continues past the
    ball. Seen from a finite distance it is the direction of the background just beside
    the rim, so the rim is the ball's reflectance times that background (α = R, g₀ = 0);
    from far away (the orthographic limit) every rim point reflects the same direction
    straight behind the ball (α = 0, g₀ = R·L(−view)). One line covers both and every
    camera in between, and ties the step at each profile to its own background.
    """
    x, y = np.asarray(background, np.float64), np.asarray(rim, np.float64)
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = x[ok], y[ok]
    n = x.size
    if n < 12 or not np.ptp(x) > 0:
        return None
    stride = int(np.ceil(n / RIM_LINE_START_POINTS))
    xs, ys = x[::stride], y[::stride]
    m = xs.size
    others = ~np.eye(m, dtype=bool)  # the slope from each point to every other point: m × (m − 1)
    dx = (xs[None, :] - xs[:, None])[others].reshape(m, m - 1)
    dy = (ys[None, :] - ys[:, None])[others].reshape(m, m - 1)
    vertical = np.abs(dx) <= 1e-12 * np.ptp(x)
    slopes = np.where(vertical, np.copysign(np.inf, dy), dy / np.where(vertical, 1.0, dx))
    alpha = float(np.median(np.median(slopes, axis=1)))
    if not np.isfinite(alpha):
        return None
    offset = float(np.median(ys - alpha * xs))
    for _ in range(iterations):
        res = y - (alpha * x + offset)
        scale = max(mad_scale(res), 1e-12 * max(np.abs(y).max(), 1e-30))
        u = res / (4.685 * scale)
        w = np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0)
        if np.count_nonzero(w) < 12:
            return None
        sw = np.sqrt(w)
        (alpha, offset), *_ = np.linalg.lstsq(np.stack([x, np.ones_like(x)], axis=1) * sw[:, None], y * sw, rcond=None)
    if not np.isfinite([alpha, offset]).all():
        return None
    return float(alpha), float(offset)


def refine_rim_step(pixels: np.ndarray, start: Circle, *, encoding: str = "linear", sigma: float | None = None,
                    passes: int = STEP_PASSES, rim_line: bool | None = None, reach: float | None = None,
                    grid_px: float = STEP_GRID_PX) -> tuple[Circle, np.ndarray, np.ndarray, dict]:
    """Sub-pixel circle from the blurred-step model of :func:`fit_blurred_steps` on full-resolution
    profiles (linear luminance; sRGB-decoded when ``encoding == "display"``).

    Each pass fits the rim position on every profile, then the circle by the robust geometric
    fit (Tukey, prior weight ∝ the step's signal-to-residual ratio), and re-centres the
    profiles on the new circle with a narrower search (``reach``, ± pixels, starts at
    max(1.5, 1.5σ) unless given). ``sigma`` (the rim's blur) is
    estimated by :func:`estimate_rim_blur` when not given. With ``rim_line`` (default:
    ``RIM_LINE``) each pass first fits free steps, takes the ball's rim line through them
    (:func:`fit_rim_line`) and locates the rim on every profile with it.

    ``grid_px`` is the spacing of the rim-position grid of :func:`fit_blurred_steps`.

    The circle fit's prior weight is the step's signal-to-residual ratio over its median,
    capped at 2; equal weights gave HDR centre 0.161 / 1.006 → 0.198 / 0.948 px (median / p95)
    but radius p95 0.96 → 1.25 %, the ratio squared (capped at 4) 0.190 / 1.128 px
    (benchmark, 2026-12).

    Returns (circle, edge points N×2, inlier mask N, facts: sigma, profiles used, rms, reach and
    the rim line (α, g₀) of the last pass, None without one).
    """
    pixels = as_float_pixels(pixels)
    if rim_line is None:
        rim_line = RIM_LINE
    if sigma is None:
        sigma = estimate_rim_blur(pixels, start, encoding)
    circle = start
    reach = max(1.5, 1.5 * sigma) if reach is None else float(reach)
    pts = np.zeros((0, 2))
    inl = np.zeros(0, bool)
    rms = float("inf")
    line = None
    for _ in range(passes):
        n_angles = int(np.clip(2.0 * np.pi * circle.r / 1.5, 90, STEP_MAX_PROFILES))
        prof, w, t, angles = _step_profiles(pixels, circle, n_angles, reach + STEP_INSIDE[0] + STEP_INSIDE[1] * sigma,
                                            reach + 4.0 * sigma + 2.5, encoding)
        line = None
        if rim_line:  # the ball's rim line from free fits on these profiles
            free = fit_blurred_steps(prof, w, t, sigma, reach, grid_px=grid_px)
            ok = np.isfinite(free["offset"])
            line = fit_rim_line(free["level"][ok], (free["level"] + free["delta"])[ok])
        fit = fit_blurred_steps(prof, w, t, sigma, reach, rim_line=line, grid_px=grid_px)
        snr = np.abs(fit["delta"]) / np.maximum(fit["rms"], 1e-30)
        ok = (np.isfinite(fit["offset"]) & np.isfinite(snr) & (snr >= 4.0)
              & (np.abs(fit["delta"]) >= 0.03 * np.abs(fit["level"])))
        if np.count_nonzero(ok) < 12:
            raise ProcessingError("too few rim profiles fit a blurred step")
        radius = circle.r + fit["offset"][ok]
        a = angles[ok]
        pts = np.stack([circle.cx + radius * np.cos(a), circle.cy + radius * np.sin(a)], axis=1)
        prior = np.minimum(snr[ok] / np.median(snr[ok]), 2.0)
        new, robust_w = fit_circle_geometric(pts, circle, prior, max_scale=step_fit_scale(sigma))
        if np.hypot(new.cx - circle.cx, new.cy - circle.cy) > 2.0 * reach or abs(new.r - circle.r) > 2.0 * reach:
            break  # the step model disagrees wildly: keep the previous circle
        circle = new
        res = np.hypot(pts[:, 0] - circle.cx, pts[:, 1] - circle.cy) - circle.r
        inl = robust_w > 0
        rms = float(np.sqrt(np.mean(res[inl] ** 2))) if inl.any() else float("inf")
        reach = max(1.0, min(reach, 4.0 * rms + 0.5))
    return circle, pts, inl, {"rim_sigma_px": float(sigma), "rim_profiles": int(len(pts)), "rim_rms_px": rms,
                              "rim_reach_px": float(reach), "rim_line": line}


def rim_step_circle(pixels: np.ndarray, start: Circle, encoding: str = "linear"
                    ) -> tuple[Circle, np.ndarray, np.ndarray, dict] | None:
    """The detector's rim-step stage: the circle refined by :func:`refine_rim_step` from the
    edge-point circle ``start``, as (circle, edge points, inlier mask, facts) like
    :func:`refine_rim_step`.

    The step model converges only within about a pixel of the rim, and the edge-point circle
    tends to sit inside it (on the first bright reflected feature), so it is started from
    that circle grown by each of ``RIM_STARTS`` × max(1 px, 0.4 % r), sigma estimated once
    (estimating it again about each start, or about the chosen circle before the remaining
    passes, was worse: HDR centre 0.161 / 1.006 → 0.186 / 1.484 and 0.202 / 1.381 px, median /
    p95; benchmark, 2026-12).
    After ``RIM_SELECT_PASSES`` passes from each (on a ``RIM_SELECT_GRID_PX`` grid: choosing
    needs less than finishing), the fit whose edge points agree best with their circle
    (least residual RMS, among fits that keep at least ``RIM_MIN_SUPPORT`` of the
    best-supported fit's inlier profiles) wins — profiles converge on one circle only at the
    rim itself — and alone runs the remaining passes. On display frames the passes that choose
    fit free steps and only the remaining passes the rim line (``RIM_LINE``): as good (98
    benchmark frames: centre p95 1.73 → 1.64 px, radius p95 1.23 → 1.11 %, medians 0.01 px
    and 0.01 % worse) for about 20 % less time in this stage; on linear (HDR) pixels choosing
    that way was worse (orthographic set: centre 0.16 / 1.63 → 0.21 / 1.79 px). It returns None
    (and :func:`apply_rim_step` keeps the edge-point circle) when the step model cannot be
    fitted (too few unclipped, contrasted profiles) or moves the circle by more than
    max(2 px, 1 % r) beyond the largest start. On a sharp
    rim one more pass with the lower σ of ``BLUR_RADIUS_QUANTILE`` gives the radius (the
    centre, edge points and residual stay those of the fit).

    The growths cannot mend an edge-point circle that is off to one side. On the 8-bit frame of
    size-range capture #28 (r = 283 px, 1.5 px defocus) clipped sky leaves no edge points on
    the upper left, about a third of the rim; on the right they lie 3–5 px inside the rim, on
    the left 4–6 px outside it, and the circle ends 5.5 px off (0.14 px on the HDR image, whose
    edge points go all round). On that capture three other searches were tried, and none was
    accepted: a ±6 px search and a search extended outward by the largest growth end 2.6–4.3 px
    off (one to three passes); the circle that maximises the profiles' summed log likelihood
    ratio over ±8 px ends 2.9 px off (HDR 3.7 px), because the reflected edges score higher
    than the rim. From the true circle the edge points' RMS is larger (0.72 against 0.61 px),
    so the RMS choice would not pick it either. Running the stage a second time from its own
    circle (σ estimated again about a better circle) was worse over the 98 benchmark captures:
    HDR centre 0.161 / 1.006 → 0.205 / 1.011 px and radius 0.085 / 0.960 → 0.114 / 0.961 %
    (median / p95), 8-bit radius p95 1.106 → 1.263 % (2026-12). Started on the true circle,
    this stage still misses the p95 targets at 1.5 px defocus on balls under 150 px
    (``docs/benchmarks/crop.md``, the rows "from the true circle"): that part of the error is
    the rim model's, not the search's.
    """
    if encoding not in ("linear", "display"):
        raise InputError(f"unknown pixel encoding {encoding!r} (linear or display)")
    c = start
    unit = max(1.0, RIM_START_FRACTION * c.r)
    try:
        widths = rim_blur_widths(as_float_pixels(pixels), c, encoding)
    except ProcessingError:
        return None
    sigma, radius_sigma = rim_blur(widths, encoding), rim_blur(widths, encoding, for_radius=True)
    fits = []
    select = RIM_SELECT_PASSES if len(RIM_STARTS) > 1 else STEP_PASSES
    choose_line = RIM_LINE and (encoding == "linear" or select == STEP_PASSES)
    for grow in RIM_STARTS:
        try:
            fits.append(refine_rim_step(pixels, Circle(c.cx, c.cy, c.r + grow * unit), encoding=encoding, sigma=sigma,
                                        rim_line=choose_line, passes=select,
                                        grid_px=RIM_SELECT_GRID_PX if len(RIM_STARTS) > 1 else STEP_GRID_PX))
        except ProcessingError:
            continue
    limit = max(2.0, 0.01 * c.r) + max(RIM_STARTS) * unit
    fits = [f for f in fits if np.isfinite([f[0].cx, f[0].cy, f[0].r]).all() and np.isfinite(f[3]["rim_rms_px"])
            and np.hypot(f[0].cx - c.cx, f[0].cy - c.cy) <= limit and abs(f[0].r - c.r) <= limit]
    if not fits:
        return None
    support = max(int(np.count_nonzero(f[2])) for f in fits)
    circle, pts, inl, facts = min((f for f in fits if np.count_nonzero(f[2]) >= RIM_MIN_SUPPORT * support),
                                  key=lambda f: f[3]["rim_rms_px"])
    if select < STEP_PASSES:
        try:
            circle, pts, inl, facts = refine_rim_step(pixels, circle, encoding=encoding, sigma=sigma, rim_line=RIM_LINE,
                                                      passes=STEP_PASSES - select, reach=facts["rim_reach_px"])
        except ProcessingError:
            pass
    if radius_sigma < sigma:  # a sharp rim: the radius from the lower σ, the centre kept (see rim_blur)
        try:
            sharp = refine_rim_step(pixels, circle, encoding=encoding, sigma=radius_sigma, rim_line=RIM_LINE, passes=1,
                                    reach=facts["rim_reach_px"])[0]
            if abs(sharp.r - circle.r) <= limit:
                circle = Circle(circle.cx, circle.cy, sharp.r)
        except ProcessingError:
            pass
    return circle, pts, inl, facts


def apply_rim_step(pixels: np.ndarray, detection: Detection, encoding: str = "linear") -> Detection:
    """``detection`` with its circle refined by :func:`rim_step_circle` (edge points, inliers,
    residual and blur width replaced by the step model's); unchanged when the model cannot be
    fitted."""
    refined = rim_step_circle(pixels, detection.circle, encoding)
    if refined is None:
        return detection
    circle, pts, inl, facts = refined
    detection.circle = circle
    detection.edge_points, detection.inliers = pts, inl
    detection.residual_rms = facts["rim_rms_px"]
    detection.rim_sigma_px = facts["rim_sigma_px"]
    detection.method = detection.method + "+rim-step"
    return detection


def blur_sensitivity(pixels: np.ndarray, circle: Circle, sigma: float, encoding: str = "linear",
                     spread: float = BLUR_SPREAD) -> tuple[float, float]:
    """How far the rim-step circle moves when the blur width is off by the fraction ``spread``:
    half the distance between the centres, and half the difference of the radii, of the
    circles refined from ``circle`` with σ·(1 − spread) and σ·(1 + spread)
    (``SENSITIVITY_PASSES`` passes each). (NaN, NaN) when either refit fails.

    The rim's position follows the σ it is fitted with, by as much as 2 px per pixel of σ on a
    small blurred ball, and the σ that would put it on the truth differs from the estimate, one
    way or the other, by about ``BLUR_SPREAD`` of it. An error of σ moves the whole rim, and
    with uneven contrast round the rim also the centre, but the edge points stay on a circle,
    so the sector jackknife of :mod:`probetool.circle_fit` cannot see it. This carries the
    uncertainty of σ over to the circle, as a finite difference.
    """
    fits = []
    for factor in (1.0 - spread, 1.0 + spread):
        try:
            fits.append(refine_rim_step(pixels, circle, encoding=encoding, sigma=sigma * factor,
                                        passes=SENSITIVITY_PASSES, grid_px=RIM_SELECT_GRID_PX)[0])
        except ProcessingError:
            return float("nan"), float("nan")
    low, high = fits
    return 0.5 * float(np.hypot(high.cx - low.cx, high.cy - low.cy)), 0.5 * abs(high.r - low.r)
