"""Find a chrome ball in a photograph, to sub-pixel accuracy.

Pipeline (all vectorised; cost is dominated by one downscale of the frame):

1. **Coarse candidates.** The frame is downscaled (area average; by an integer factor for
   frames four or more times larger, the one pass over a 24 MP frame) so that its longer side
   is at most ``work_size`` pixels; its log-luminance, stretched to 8 bits, goes to
   OpenCV's Hough circle transform (``HOUGH_GRADIENT_ALT`` and ``HOUGH_GRADIENT``, whose
   Canny/Sobel stage is the gradient of the log-luminance) — Yuen et al., "Comparative
   study of Hough transform methods for circle finding", IVC 8(1), 1990. Working in log
   luminance makes the chrome's reflectance step (log 0.65 ≈ −0.43 at the rim) the same
   size everywhere, however bright the scene is around the ball.
2. **Edge points.** For each candidate, log-luminance is sampled at full resolution (from
   the luminance of a region around it, :func:`luminance_region`, made once) along
   ``K`` radial profiles (``cv2.remap``, bilinear) through the candidate rim; on each
   profile the edge is the extremum of the smoothed radial derivative, located to
   sub-pixel precision by a parabola through the three samples around it.
3. **Circle fit** (:mod:`probetool.circle_fit`). Algebraic fit first (Kåsa), then the
   geometric fit by Gauss–Newton with Tukey-biweight IRLS weights. Profiles are re-sampled
   around the new circle with a narrower window and the fit repeated.
4. **Rim-step model** (the chosen candidate only; :mod:`probetool.rim_step`). The rim is
   found again on full-resolution profiles of *linear* luminance by fitting a blurred step to
   each, with one blur width σ for the ball; maximum-gradient edges (step 2) sit 0.3–0.5 px
   inside the rim on average, on the reflected rings just inside it. A linear (HDR) winner
   with fewer than 80 % inliers is also refitted with an edge search that reaches further
   toward each edge's brighter side (a defocused ball before a far brighter window, whose
   log-domain edges lie pixels inside the rim), and that fit replaces it when its rim-step
   model holds clearly more profiles (:func:`_rim_step_or_bright_side`).
5. **Confidence** ∈ [0, 1]: inlier fraction of the edge points (|residual| ≤ 1 px +
   0.5 % r) × a contrast factor (median edge step in log units)
   × an interior-structure factor (a ball mirrors a whole environment, so its interior
   has structure; a painted dark disc has none). Plates seen at an angle (ellipses) fail
   the inlier test, dark discs the structure test; round highlights reflected inside the
   ball are dropped because they lie inside a larger plausible circle. A winner with fewer
   than 80 % inliers (part of the rim plus an arc of a reflected ring) is refined again from
   circles 4 % larger, smaller and shifted (below 60 %, also from circles shifted 8 % in eight
   directions: a wrong circle through the boundary of a clipped reflection on one side and a
   background edge on the other); a restart replaces it only when it scores
   clearly higher *and* fits the same ball (:func:`_best_of_restarts`). Last, the winner is
   probed for a well-supported circle enclosing it within about 6 % of r, which replaces it:
   a faint rim just outside a strong reflected ring (:func:`_outer_circle`).

Known limits (measured in ``docs/benchmarks/crop.md``): the edge points come out about
0.5 % of r small on textured environments even when refinement starts on the exact circle.
The outermost fraction of a pixel of a mirror ball reflects directions within a few degrees
of the grazing ray (angle α at depth δ = r·α²/8), often as dark as the background beside it,
so the strongest edge is the first bright reflected feature a few tenths of a pixel inside
the silhouette; the rim-step model removes most of that (−0.06 % from the exact circle).
Pixel conventions are not the cause: on a uniform environment (a pure step) the edge points
land on the truth to 0.02 px. The rim-step model's own limits are in :mod:`probetool.rim_step`.
On 8-bit frames of a dark ball against a background clipped nearly all round, the edge
points lie where the log-luminance is steepest, toward the dark side by more than the ±1 px
in which they are re-located on linear luminance (1.3–2.3 px inside on balls of r ≈ 50 px),
and few profiles keep unclipped background for the rim-step model (26–83 of about 200), so
σ comes out at its floor (0.5–0.6 px for a 1.5 px blur) and the rim ends 0.2–1.6 px inside.
Merging the brackets first (HDR) removes both the clipping and this bias.

Three of the four orthographic HDR benchmark captures with a centre error above 1 px are
blurred balls (σ ≈ 1.5 px) whose rim is invisible along a large arc: a dark reflection
against an equally dark background, or a smooth ramp with no step. There the profiles'
strongest edges are reflected features 2–4 px inside, and a circle moved toward the visible
arc and shrunk by the same amount passes through both the true arc and those inner edges, so
the geometric fit cannot tell them apart (the rim-step model drifts there even when started
on the exact circle). In the fourth a background edge of the other polarity lies 9 px
outside such an arc and the outermost-edge rule takes it (7 px off; requiring half the
profile's strongest derivative instead of a tenth fixes it but raises the median centre
error by 0.06 px and the size-range p95 by 0.37 px). The detector is also sensitive to tiny
changes of the image on a few captures: relative perturbations of 1e-6 move about 15 of the 98 HDR
benchmark captures by more than 0.05 px, one by 1–2 px (discrete choices: which profiles set
the blur estimate and the rim line, the best of the rim-step starts;
measured in the benchmark), so per-capture differences of a few tenths of a pixel between
two versions of the detector can be noise rather than a change in accuracy.

Coordinates: continuous image coordinates with the top-left corner of the frame at (0, 0)
and x to the right, y down, so pixel (row i, column j) has its centre at (j + ½, i + ½)
(the texel convention of ``docs/conventions.md``). ``r`` is the silhouette radius in pixels.
"""

from __future__ import annotations

import copy
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from probetool.circle_fit import Circle, fit_circle_algebraic, fit_circle_geometric, sector_jackknife
from probetool.errors import InputError, ProcessingError
from probetool.log import info, warn
from probetool.radial_profiles import as_float_pixels, luminance, profile_samples
from probetool.rim_step import DISPLAY_CLIP, apply_rim_step, blur_sensitivity, step_fit_scale


WORK_SIZE = 768
"""Longer side of the downscaled image the Hough transform and the ranking run on."""

INTEGER_FACTOR_FROM = 4
"""Frames at least this many times larger than WORK_SIZE are downscaled by an integer factor."""

MIN_CONFIDENCE = 0.35
"""Candidates scoring below this are not accepted as a ball."""

LIN_SIGMA_PX = 0.0
"""Smoothing (pixels) of the linear profile before sub-pixel edge location."""

LIN_WINDOW_PX = 1.0
"""Half-width (pixels) around the log-domain peak searched on the linear profile."""

BRIGHT_REACH_PER_LOG = 0.8
"""With ``bright_reach`` (see :func:`edge_candidates`): pixels the linear search extends toward
an edge's brighter side per log unit of its step."""

BRIGHT_REACH_PX = 6.0
"""With ``bright_reach``: the most the linear search extends toward the brighter side (pixels)."""

CONTRAST_FULL = 0.43
"""Median rim step (log units of linear luminance) from which the contrast factor of the
confidence is 1: the chrome's reflectance alone, |log 0.65|. A background circle of weaker
contrast (0.26 in one perspective capture of the benchmark) no longer outscores the ball."""

DISPLAY_GAMMA = 2.2
"""Log steps of display-encoded (sRGB) values are about this much smaller than linear ones."""

STRUCTURE_FULL = 0.5
"""Interior spread (log units, 10–90 %) from which the structure factor of the confidence is 1."""

MIN_RIM_STEP = 0.15
"""Smallest log-luminance step taken for the rim (a 0.65 reflectance alone gives 0.43)."""

LOCAL_STEP = True
"""Linear (HDR) pixels: the rim's step is measured between its neighbouring edges
(:func:`_local_steps`), so the outer edge of a thin band reflected at the rim counts. On
8-bit display frames it made the 95th percentiles worse (benchmark, 2026-12), as
quantised dark regions add small edges that cut the window short."""

RANSAC_SUPPORT = 0.65
"""A rim hypothesis is kept if it has this fraction of the best hypothesis's support."""

MAX_RESIDUAL_SCALE_PX = 0.35
"""Cap of the robust residual scale after the first pass (Tukey cut-off 4.685× this)."""

PARTIAL_PROFILES = True
"""Edge profiles that leave the frame are searched on their in-frame part (see edge_candidates)."""

SEARCH_FRACTION = 0.12
"""Initial half-width of the radial search window, as a fraction of the candidate radius."""

OUTERMOST = True
"""After the first pass take the outermost strong edge per profile (else the nearest)."""

LOCK_POLARITY = False
"""Follow the dominant rim polarity after the first pass (off: real rims change polarity)."""

CANDIDATE_STARTS = (1.0, 1.05)
"""Each Hough circle is refined on the work image from its radius times each of these, the more
confident fit kept: Hough circles of a blurred ball tend to sit inside its rim, where the
compressed reflection offers concentric decoys that a start on the rim's outer side avoids."""

CONFIDENT = 0.6
"""A work-image candidate this confident stops the search for more Hough candidates."""

FULL_RES_CANDIDATES = 3
"""How many candidates (best on the work image) are refined at full resolution."""

AMBIGUITY_RATIO = 0.85
"""A second distinct candidate scoring at least this fraction of the best one is reported."""



@dataclass
class Detection:
    """The result of :func:`detect_ball` (or of :func:`refine_circle` on a given circle).

    ``edge_points`` are the (x, y) sub-pixel edge points of the last fit, ``inliers`` their
    mask; ``residual_rms`` the RMS geometric residual of the inliers (pixels); ``polarity``
    the mean sign of the rim step (+1: darker inside everywhere, −1: brighter inside);
    ``frame_fraction`` the fraction of the circumference inside the frame (< 1: the ball is
    cut by the frame edge); ``candidates`` the other scored circles, best first;
    ``center_uncertainty_px`` and ``radius_uncertainty_px`` the standard errors (pixels) of the
    centre and the radius (:func:`set_uncertainty`, which :func:`detect_ball` calls);
    ``clipped_background_fraction`` the fraction of the rim whose background is clipped (8-bit
    frames only: :func:`note_clipped_background`).
    """

    circle: Circle
    confidence: float
    residual_rms: float
    inlier_fraction: float
    contrast: float
    structure: float
    frame_fraction: float
    polarity: float
    edge_points: np.ndarray = field(repr=False)
    inliers: np.ndarray = field(repr=False)
    method: str = "hough+radial-fit"
    seconds: float = 0.0
    rim_sigma_px: float | None = None
    center_uncertainty_px: float | None = None
    radius_uncertainty_px: float | None = None
    clipped_background_fraction: float | None = None
    candidates: list["Detection"] = field(default_factory=list, repr=False)

    def uncertainty_text(self, of: str = "center") -> str:
        """" ± u" (the uncertainty of the "center" or the "radius", pixels) for messages, or ""
        when there is none."""
        value = self.center_uncertainty_px if of == "center" else self.radius_uncertainty_px
        return "" if value is None else f" ± {value:.2f}"

    def summary(self) -> dict:
        """JSON-ready facts (no arrays)."""
        out = {k: v for k, v in asdict(self).items() if k not in ("edge_points", "inliers", "candidates", "circle")}
        out = {k: (round(v, 6) if isinstance(v, float) else v) for k, v in out.items()}
        out["center"] = [round(self.circle.cx, 4), round(self.circle.cy, 4)]
        out["radius"] = round(self.circle.r, 4)
        out["edge_points"] = int(len(self.edge_points))
        out["candidates"] = [{"center": [round(c.circle.cx, 2), round(c.circle.cy, 2)], "radius": round(c.circle.r, 2),
                              "confidence": round(c.confidence, 4)} for c in self.candidates]
        return out


# ----------------------------------------------------------------------------- helpers





def _safe_log(lum: np.ndarray, floor: float) -> np.ndarray:
    lum = np.where(np.isfinite(lum), lum, floor)
    return np.log(np.maximum(lum, floor))


def _log_floor(lum: np.ndarray) -> float:
    """A floor for log-luminance: well below the scene's typical level, above noise/zero."""
    stride = max(1, int(np.sqrt(lum.size / 250_000)))
    sub = lum[::stride, ::stride] if lum.ndim == 2 else lum.ravel()[::stride * stride]
    finite = sub[np.isfinite(sub)]
    if finite.size == 0:
        raise InputError("image has no finite pixels")
    high = float(np.percentile(finite, 99.0))
    if not high > 0:
        high = float(finite.max())
    if not high > 0:
        raise InputError("image is black: no ball can be found")
    return max(high * 1e-4, 1e-30)




def work_image(pixels: np.ndarray, work_size: int) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Downscaled luminance and log-luminance of the frame (longer side ≤ ``work_size``; by the
    smallest integer factor that gets there for frames ≥ INTEGER_FACTOR_FROM × ``work_size``),
    the scale factor and the log floor."""
    import cv2

    pixels = as_float_pixels(pixels)
    h, w = pixels.shape[:2]
    factor = int(np.ceil(max(h, w) / work_size - 1e-9))
    scale = min(1.0, work_size / max(h, w))
    small = pixels
    if factor >= INTEGER_FACTOR_FROM and min(h, w) >= 2 * factor:
        # A large frame goes down by an integer factor k: each work pixel is the mean of a k×k
        # block (OpenCV's INTER_AREA fast path, 3× faster than a fractional factor on a 24 MP
        # frame); the last h mod k rows and w mod k columns are left out, so work pixel (i, j)
        # still covers exactly [k·j, k·(j + 1)) × [k·i, k·(i + 1)) and the scale is exactly 1/k.
        src = pixels[:h - h % factor, :w - w % factor]
        if not np.isfinite(src[::7, ::7]).all():
            src = np.nan_to_num(src, nan=0.0, posinf=0.0, neginf=0.0)
        small = cv2.resize(src, (src.shape[1] // factor, src.shape[0] // factor), interpolation=cv2.INTER_AREA)
        scale = 1.0 / factor
    elif scale < 1.0:
        size = (max(1, round(w * scale)), max(1, round(h * scale)))
        src = np.nan_to_num(pixels, nan=0.0, posinf=0.0, neginf=0.0) if not np.isfinite(pixels[::7, ::7]).all() else pixels
        small = cv2.resize(src, size, interpolation=cv2.INTER_AREA)
        scale = size[0] / w
    lum = luminance(small)
    floor = _log_floor(lum)
    return lum, _safe_log(lum, floor).astype(np.float32), scale, floor


def _to_uint8(log_lum: np.ndarray) -> np.ndarray:
    stride = max(1, int(np.sqrt(log_lum.size / 250_000)))
    lo, hi = np.percentile(log_lum[::stride, ::stride], [0.5, 99.5])
    if not hi > lo:
        hi = lo + 1.0
    return np.clip((log_lum - lo) * (255.0 / (hi - lo)), 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------- edge profiles




def edge_candidates(pixels: np.ndarray, circle: Circle, half_width: float, n_angles: int, floor: float,
                    step: float = 0.5, per_profile: int = 4, polarity: int = 0, strict_peaks: bool = False,
                    bright_reach: bool = False) -> dict:
    """Sub-pixel edge candidates on radial profiles through ``circle``'s rim.

    On each profile, candidates are the strongest local maxima (up to ``per_profile``, at
    least 25 % of the profile's maximum) of the radial derivative of smoothed
    log-luminance: a blurred step has its steepest point at the step, and an edge *inside*
    the ball (a reflected horizon) can be stronger than the rim, so the choice among them is
    left to the circle fit. Each is then located on *linear* luminance within ±LIN_WINDOW_PX — the
    steepest point of log(mix) of an anti-aliased step is pulled toward its darker side, the
    linear one is not — by a parabola through the three derivative samples around the peak.
    Profiles that leave the frame are dropped. ``polarity`` +1 (−1) keeps only edges that
    get brighter (darker) outward; 0 keeps both. The derivative's first and last two samples
    are never candidates; ``strict_peaks`` also keeps their neighbours from being one merely
    because the window ends there (by default a derivative that falls from the window's
    start has a peak at its third sample).

    ``bright_reach``: the linear search also extends toward each candidate's brighter side,
    by ``BRIGHT_REACH_PER_LOG`` px per log unit of its step (at most ``BRIGHT_REACH_PX``, and at
    most halfway to the next log-domain edge). Under defocus the steepest point of log(mix) of a
    step of contrast e^h lies about 0.38·h·σ toward its dark side (σ the blur: 1.5 σ at h = 4),
    beyond ±LIN_WINDOW_PX when a ball stands in front of a window.

    Returns ``radius`` (K×M, NaN where absent), ``strength`` (K×M, log units per pixel),
    ``step`` (K×M, log-luminance outside minus inside over ±3 px), ``local_step`` (the same
    between the neighbouring edges, :func:`_local_steps`), ``angles`` (K), and counts.
    """
    import cv2

    lum, radii, angles, inside = profile_samples(pixels, circle, half_width, n_angles, step)
    whole = inside.all(axis=1)
    # A profile that leaves the frame is kept where it is inside: past the border the samples
    # repeat the border pixel (no derivative, so no edge). Dropping it would leave the arc of a
    # large ball near the border unconstrained, and the fit would drift out of the frame there.
    keep = inside[:, np.argmin(np.abs(radii - circle.r))] if PARTIAL_PROFILES else whole
    m = per_profile
    if radii.size < 7 or not keep.any():
        empty = np.zeros((0, m))
        return {"radius": empty, "strength": empty, "step": empty, "local_step": empty, "angles": np.zeros(0),
                "in_frame": int(whole.sum()), "total": n_angles, "circle": circle}
    lin = lum[keep].astype(np.float32)
    prof = _safe_log(lin, floor)
    sigma = max(0.6 / step, 0.5)
    prof = cv2.GaussianBlur(prof, (0, 0), sigmaX=sigma, sigmaY=1e-3, borderType=cv2.BORDER_REPLICATE)
    signed = np.gradient(prof, axis=1) / step
    mag = np.abs(signed) if polarity == 0 else np.maximum(polarity * signed, 0.0)
    peak = np.zeros_like(mag, dtype=bool)
    if strict_peaks:  # against the real neighbours, before the window's ends are zeroed
        peak[:, 1:-1] = (mag[:, 1:-1] >= mag[:, :-2]) & (mag[:, 1:-1] > mag[:, 2:])
        peak[:, :2] = peak[:, -2:] = False
    mag[:, :2] = mag[:, -2:] = 0.0
    if not strict_peaks:
        peak[:, 1:-1] = (mag[:, 1:-1] >= mag[:, :-2]) & (mag[:, 1:-1] > mag[:, 2:])
    peak &= mag >= 0.25 * mag.max(axis=1, keepdims=True)
    ranked = np.where(peak, mag, -1.0)
    order = np.argsort(-ranked, axis=1)[:, :m]  # K×M column indices, strongest first
    rows = np.arange(mag.shape[0])[:, None]
    present = ranked[rows, order] > 0
    strength = np.where(present, mag[rows, order], 0.0)

    lin = cv2.GaussianBlur(lin, (0, 0), sigmaX=LIN_SIGMA_PX / step, sigmaY=1e-3, borderType=cv2.BORDER_REPLICATE) if LIN_SIGMA_PX > 0 else lin
    lin_signed = np.gradient(lin, axis=1)
    lin_mag = np.abs(lin_signed) if polarity == 0 else np.maximum(polarity * lin_signed, 0.0)
    lin_mag[:, :1] = lin_mag[:, -1:] = 0.0
    near = max(1, int(round(LIN_WINDOW_PX / step)))
    far = max(near, int(round(BRIGHT_REACH_PX / step))) if bright_reach else near
    offsets = np.arange(-far, far + 1)
    idx = np.clip(order[..., None] + offsets, 0, radii.size - 1)  # K×M×W
    win = lin_mag[rows[..., None], idx]
    span = max(2, int(round(3.0 / step)))  # the ±3 px over which a candidate's log step is measured
    if far > near:
        contrast = np.abs(prof[rows, np.clip(order + span, 0, radii.size - 1)]
                          - prof[rows, np.clip(order - span, 0, radii.size - 1)])
        own = np.minimum(far, near + np.round(BRIGHT_REACH_PER_LOG * contrast / step).astype(int))
        previous, following = _neighbouring_edges(peak, order)
        outward = signed[rows, order] > 0  # brighter outside
        up = np.where(outward, np.minimum(own, (following - order) // 2), near)
        down = np.where(outward, near, np.minimum(own, (order - previous) // 2))
        allowed = ((offsets <= np.maximum(up, near)[..., None]) & (offsets >= -np.maximum(down, near)[..., None]))
        win = np.where(allowed, win, -1.0)
    k = np.clip(np.take_along_axis(idx, np.argmax(win, axis=2)[..., None], axis=2)[..., 0], 1, radii.size - 2)
    # Centroid of the derivative above half its peak, within ±1 px: bilinear samples of a
    # box-filtered step have a flat-topped derivative, whose first maximum (or a parabola
    # through it) sits up to half a pixel inward of the edge; the centroid of the top is unbiased.
    cwin = np.clip(k[..., None] + np.arange(-2, 3)[None, None, :] * max(1, int(round(0.5 / step))), 0, radii.size - 1)
    vals = lin_mag[rows[..., None], cwin]
    peak_val = lin_mag[rows, k][..., None]
    wts = np.maximum(vals - 0.5 * peak_val, 0.0)
    r_edge = np.sum(wts * radii[cwin], axis=2) / np.maximum(np.sum(wts, axis=2), 1e-30)
    lo = np.clip(k - span, 0, radii.size - 1)
    hi = np.clip(k + span, 0, radii.size - 1)
    step_height = prof[rows, hi] - prof[rows, lo]
    local = _local_steps(prof, peak, order, span)
    return {"radius": np.where(present, r_edge, np.nan), "strength": strength, "step": step_height, "local_step": local,
            "angles": angles[keep], "in_frame": int(whole.sum()), "total": n_angles, "circle": circle}


def _neighbouring_edges(peak: np.ndarray, order: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sample index of the edge (``peak``, K×S) before and after each candidate (K×M columns
    ``order``): −S and 2S where there is none."""
    k, s = peak.shape
    cols = np.arange(s)
    last = np.maximum.accumulate(np.where(peak, cols, -s), axis=1)  # last edge at or before
    first = np.minimum.accumulate(np.where(peak, cols, 2 * s)[:, ::-1], axis=1)[:, ::-1]  # first at or after
    rows = np.arange(k)[:, None]
    before = np.concatenate([np.full((k, 1), -s), last[:, :-1]], axis=1)[rows, order]
    after = np.concatenate([first[:, 1:], np.full((k, 1), 2 * s)], axis=1)[rows, order]
    return before, after


def _local_steps(prof: np.ndarray, peak: np.ndarray, order: np.ndarray, span: int) -> np.ndarray:
    """Log step across each candidate (K×M columns ``order`` of profiles ``prof``), measured
    from halfway to the previous edge (``peak``) to halfway to the next, at most ``span``
    samples each side: the two edges of a ring a few pixels wide (a thin bright band
    reflected at the rim) each get their own step instead of cancelling in a fixed window."""
    s = prof.shape[1]
    rows = np.arange(prof.shape[0])[:, None]
    before, after = _neighbouring_edges(peak, order)
    lo = np.clip(np.maximum(order - span, (order + before) // 2), 0, s - 1)
    hi = np.clip(np.minimum(order + span, (order + after + 1) // 2), 0, s - 1)
    return prof[rows, hi] - prof[rows, lo]


def _candidate_points(e: dict) -> np.ndarray:
    """(K, M, 2) image positions of the edge candidates of :func:`edge_candidates`."""
    c = e["circle"]
    a = e["angles"][:, None]
    return np.stack([c.cx + e["radius"] * np.cos(a), c.cy + e["radius"] * np.sin(a)], axis=-1)


def _circles_through(p1: np.ndarray, p2: np.ndarray, p3: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Circumcircles of point triples (N×2 each): centres x, y and radii (NaN when collinear)."""
    ax, ay = p1[:, 0], p1[:, 1]
    bx, by = p2[:, 0] - ax, p2[:, 1] - ay
    cx, cy = p3[:, 0] - ax, p3[:, 1] - ay
    d = 2.0 * (bx * cy - by * cx)
    d = np.where(np.abs(d) > 1e-9, d, np.nan)
    b2, c2 = bx * bx + by * by, cx * cx + cy * cy
    ux = (cy * b2 - by * c2) / d
    uy = (bx * c2 - cx * b2) / d
    return ux + ax, uy + ay, np.hypot(ux, uy)


def outermost_edges(e: dict, min_fraction: float = 0.1, min_step: float = MIN_RIM_STEP,
                    local: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Per profile, the outermost candidate with a log step of at least ``min_step`` and at least
    ``min_fraction`` of the profile's strongest derivative: inside the rim the ball's
    reflection is compressed into rings parallel to it (often stronger edges than the rim
    itself), outside it the background is not. ``local``: the step is measured between the
    neighbouring edges (:func:`_local_steps`), not over a fixed ±3 px."""
    pts = _candidate_points(e)
    k = len(pts)
    strong = (np.isfinite(e["radius"]) & (np.abs(e["local_step" if local else "step"]) >= min_step)
              & (e["strength"] >= min_fraction * e["strength"].max(axis=1, keepdims=True)))
    j = np.argmax(np.where(strong, e["radius"], -np.inf), axis=1)
    chosen = pts[np.arange(k), j]
    chosen[~strong.any(axis=1)] = np.nan
    return chosen, j


def _ransac_support(e: dict, hx: np.ndarray, hy: np.ndarray, hr: np.ndarray, tol: float,
                    chunk: int = 128) -> np.ndarray:
    """For each circle (hx, hy, hr), the number of profiles of ``e`` with a candidate within
    ``tol`` of it (|‖p − c‖ − r| < tol), circles in chunks of ``chunk`` (bounded memory).

    Candidate j of profile k lies at p = s + tₖⱼ·uₖ on the ray from the profiles' centre s
    along uₖ, so with d = c − s, ‖p − c‖² = tₖⱼ² − 2tₖⱼ·(d·uₖ) + |d|², and the test is
    exactly |‖p − c‖² − (r² + tol²)| < 2r·tol (r > tol): one product d·uₖ per circle and
    profile, and no square root, instead of a distance per candidate (3× faster)."""
    c = e["circle"]
    t = e["radius"].astype(np.float32)  # K×M, NaN where absent (NaN fails the test)
    t_sq, t_twice = t * t, 2.0 * t
    ux, uy = np.cos(e["angles"]).astype(np.float32), np.sin(e["angles"]).astype(np.float32)
    score = np.empty(hx.size, np.int64)
    for s0 in range(0, hx.size, chunk):
        dx, dy, r = ((v[s0:s0 + chunk] - o).astype(np.float32)[:, None] for v, o in ((hx, c.cx), (hy, c.cy), (hr, 0.0)))
        along = dx * ux + dy * uy  # d·uₖ, circles × profiles
        middle, half_band = r * r + tol * tol - dx * dx - dy * dy, 2.0 * tol * r
        close = np.zeros(along.shape, bool)
        q = np.empty_like(along)
        for j in range(t.shape[1]):  # in place: the work is memory-bound
            np.multiply(t_twice[None, :, j], along, out=q)
            np.subtract(t_sq[None, :, j], q, out=q)
            q -= middle
            np.abs(q, out=q)
            close |= q < half_band
        score[s0:s0 + chunk] = np.count_nonzero(close, axis=1)
    return score


def select_edges(e: dict, start: Circle, tol: float, hypotheses: int = 1000, seed: int = 0) -> np.ndarray:
    """One edge point per profile (K×2, NaN where none): the candidate nearest to a consensus circle.

    The consensus circle is found by RANSAC (Fischler & Bolles, CACM 24(6), 1981) over
    triples of candidates from different profiles, scoring each hypothesis by the number of
    profiles that have a candidate within ``tol`` of it, restricted to circles near ``start``.
    """
    pts = _candidate_points(e)
    k, m = e["radius"].shape
    present = np.isfinite(e["radius"])
    rng = np.random.default_rng(seed)
    best = start
    if k >= 3 and hypotheses > 0:
        prof = rng.integers(0, k, size=(hypotheses, 3))
        # Uniform over each profile's candidates: the rim is often not the strongest edge.
        weights = present.astype(float) + 1e-12
        cum = np.cumsum(weights / weights.sum(axis=1, keepdims=True), axis=1)
        pick = (rng.random((hypotheses, 3, 1)) > cum[prof]).sum(axis=2).clip(0, m - 1)
        tri = pts[prof, pick]  # H×3×2
        hx, hy, hr = _circles_through(tri[:, 0], tri[:, 1], tri[:, 2])
        ok = (np.isfinite(hr) & (np.abs(hr - start.r) < 0.3 * start.r)
              & (np.hypot(hx - start.cx, hy - start.cy) < 0.3 * start.r))
        if ok.any():
            score = _ransac_support(e, hx[ok], hy[ok], hr[ok], tol)
            hx, hy, hr = hx[ok], hy[ok], hr[ok]
            # Reflections inside the rim are compressed into rings concentric with it, which
            # are circles too, and the rim itself may be invisible where ball and background
            # match: among well-supported hypotheses take the largest.
            near_best = score >= max(RANSAC_SUPPORT * score.max(), 0.2 * k)
            j = int(np.argmax(np.where(near_best, hr, -np.inf)))
            best = Circle(float(hx[j]), float(hy[j]), float(hr[j]))
    res = np.abs(np.hypot(pts[..., 0] - best.cx, pts[..., 1] - best.cy) - best.r)
    res = np.where(present, res, np.inf)
    j = np.argmin(res, axis=1)
    chosen = pts[np.arange(k), j]
    # Profiles with no candidate near the consensus (the rim invisible there) give no point.
    chosen[~(res[np.arange(k), j] <= 3.0 * tol)] = np.nan
    return chosen, j


def _interior_structure(log_small: np.ndarray, circle: Circle, scale: float) -> float:
    """Robust spread (log units) of the downscaled log-luminance inside 0.85 r of ``circle``."""
    h, w = log_small.shape
    cx, cy, r = circle.cx * scale, circle.cy * scale, circle.r * scale * 0.85
    x0, x1 = max(0, int(cx - r)), min(w, int(cx + r) + 1)
    y0, y1 = max(0, int(cy - r)), min(h, int(cy + r) + 1)
    if x1 <= x0 or y1 <= y0:
        return 0.0
    yy, xx = np.mgrid[y0:y1, x0:x1]
    inside = (xx + 0.5 - cx) ** 2 + (yy + 0.5 - cy) ** 2 <= r * r
    values = log_small[y0:y1, x0:x1][inside]
    if values.size < 4:
        return 0.0
    q10, q90 = np.percentile(values, [10, 90])
    return float(q90 - q10)


def refine_circle(pixels: np.ndarray, start: Circle, *, floor: float | None = None,
                  log_small: np.ndarray | None = None, scale: float | None = None,
                  search: float | None = None, passes: int = 3, encoding: str = "linear",
                  step_model: bool = True, origin: tuple[float, float] = (0.0, 0.0),
                  strict_peaks: bool = False, bright_reach: bool = False) -> Detection:
    """Sub-pixel refinement of a rough circle and its confidence score (see module docstring).

    ``search`` is the initial half-width (pixels) of the radial window around the rim
    (default max(4 px, 12 % r)); each pass narrows it to a few robust residual scales.
    With ``step_model`` the circle is then refined by :func:`apply_rim_step` (``encoding``:
    "linear" radiance, or "display" sRGB values of an LDR frame). ``origin`` is where
    ``pixels``' top-left corner lies in the frame ``log_small`` was made from (``pixels`` may
    be a region of the frame, see :func:`luminance_region`). ``strict_peaks`` and
    ``bright_reach``: see :func:`edge_candidates`.
    """
    pixels = as_float_pixels(pixels)
    if floor is None:
        floor = _log_floor(luminance(pixels[::4, ::4]) if pixels.ndim == 3 else pixels[::4, ::4])
    circle = start
    half = search if search is not None else max(4.0, SEARCH_FRACTION * start.r)
    result = None
    polarity = 0
    for p in range(passes):
        n_angles = int(np.clip(2.0 * np.pi * circle.r / 1.5, 90, 1440))
        e = edge_candidates(pixels, circle, half, n_angles, floor, polarity=polarity, strict_peaks=strict_peaks,
                            bright_reach=bright_reach)
        tol = 1.0 + 0.005 * circle.r
        if p == 0 or not OUTERMOST:
            pts, which = select_edges(e, circle, tol=max(0.75, 0.003 * circle.r), hypotheses=1000 if p == 0 else 0)
        else:
            pts, which = outermost_edges(e, local=LOCAL_STEP and encoding == "linear")
        rows = np.arange(len(pts))
        finite = np.isfinite(pts[:, 0])
        pts, which, rows = pts[finite], which[finite], rows[finite]
        if len(pts) < 12:
            raise ProcessingError("too few edge points inside the frame to fit the ball's rim")
        strength = e["strength"][rows, which]
        # Profiles whose edge is much weaker than typical are probably on a low-contrast stretch.
        prior = np.minimum(strength / max(np.median(strength), 1e-12), 2.0)
        try:
            algebraic = fit_circle_algebraic(pts, prior)
        except (ProcessingError, np.linalg.LinAlgError):
            algebraic = circle
        circle_new, _ = fit_circle_geometric(pts, algebraic if p == 0 else circle, prior,
                                             max_scale=MAX_RESIDUAL_SCALE_PX if p > 0 else None)
        if abs(circle_new.r - start.r) > 0.5 * start.r or np.hypot(circle_new.cx - start.cx, circle_new.cy - start.cy) > 0.5 * start.r:
            raise ProcessingError("circle fit wandered away from the candidate")
        circle = circle_new
        res = np.hypot(pts[:, 0] - circle.cx, pts[:, 1] - circle.cy) - circle.r
        inl = np.abs(res) <= tol
        result = (e, pts, res, inl, e["step"][rows, which])
        if p + 1 < passes:
            # Once most of the rim agrees on which side is darker, follow that side only: just
            # inside a ball the reflection is compressed and often has a stronger opposite edge.
            if LOCK_POLARITY and polarity == 0 and inl.any():
                mean_sign = float(np.mean(np.sign(result[4][inl])))
                polarity = int(np.sign(mean_sign)) if abs(mean_sign) >= 0.5 else 0
            rms = float(np.sqrt(np.mean(res[inl] ** 2))) if inl.any() else half
            half = float(np.clip(4.0 * rms + 2.5, 3.0, half))
    e, pts, res, inl, steps = result
    in_frame = e["in_frame"] / e["total"]
    # Profiles with no edge at all (saturated or featureless on both sides) carry no evidence.
    informative = max(int(np.count_nonzero(np.isfinite(e["radius"]).any(axis=1))), 1)
    inlier_fraction = min(1.0, float(np.count_nonzero(inl)) / informative)
    steps = steps[inl]
    polarity = float(np.mean(np.sign(steps))) if steps.size else 0.0
    contrast = float(np.median(np.abs(steps))) if steps.size else 0.0
    if log_small is None or scale is None:
        import cv2

        scale = min(1.0, 512.0 / max(pixels.shape[:2]))
        small = cv2.resize(pixels, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) if scale < 1 else pixels
        log_small = _safe_log(luminance(small), floor)
        origin = (0.0, 0.0)
    structure = _interior_structure(log_small, _shifted(circle, *origin), scale)
    # Edge polarity is not scored: a ball is brighter than its surroundings in places.
    # Display values are ≈ linear^(1/2.2): their log steps are 2.2× smaller.
    contrast_full = CONTRAST_FULL / (DISPLAY_GAMMA if encoding == "display" else 1.0)
    confidence = inlier_fraction * min(1.0, contrast / contrast_full) * min(1.0, structure / STRUCTURE_FULL)
    rms = float(np.sqrt(np.mean(res[inl] ** 2))) if inl.any() else float("inf")
    detection = Detection(circle=circle, confidence=float(confidence), residual_rms=rms,
                          inlier_fraction=inlier_fraction, contrast=contrast, structure=structure,
                          frame_fraction=float(in_frame), polarity=polarity, edge_points=pts, inliers=inl)
    return apply_rim_step(pixels, detection, encoding) if step_model else detection


# ----------------------------------------------------------------------------- detection


HOUGH_STAGES = ((1.5, 300, 0.75), (1.5, 120, 0.55), (1.0, 60, 0.4))
"""``HOUGH_GRADIENT_ALT`` (dp, Canny threshold, circularity) tried in turn, stricter first;
the first HOUGH_ALWAYS always, the others only while no candidate so far is confident."""

HOUGH_ALWAYS = 1
"""Hough stages always run. One is enough: the next one, on a weaker Canny threshold, cost
0.06 s at 24 MP (and the ranking of its candidates as much again) and runs only while no
candidate is confident."""


def hough_candidates(log_small: np.ndarray, min_radius: float, max_radius: float, stage: int = 0,
                     max_candidates: int = 12) -> list[Circle]:
    """Coarse circles (work-image pixels, continuous coordinates) from OpenCV's Hough transform
    (``HOUGH_GRADIENT_ALT``: Canny edges and Sobel directions of the 8-bit log-luminance)."""
    import cv2

    img = cv2.GaussianBlur(_to_uint8(log_small), (0, 0), 1.0)
    min_r = max(3, int(np.floor(min_radius)))
    max_r = max(min_r + 2, int(np.ceil(max_radius)))
    dp, canny, circularity = HOUGH_STAGES[stage]
    circles = cv2.HoughCircles(img, cv2.HOUGH_GRADIENT_ALT, dp=dp, minDist=max(min_r, 4), param1=canny,
                               param2=circularity, minRadius=min_r, maxRadius=max_r)
    found = [] if circles is None else [tuple(map(float, c)) for c in circles.reshape(-1, 3)[:max_candidates]]
    out: list[Circle] = []
    for x, y, r in found:
        c = Circle(x + 0.5, y + 0.5, r)
        if all(np.hypot(c.cx - o.cx, c.cy - o.cy) > 0.2 * o.r or abs(c.r - o.r) > 0.2 * o.r for o in out):
            out.append(c)
    return out


RESTART_BELOW = 0.8
"""A full-resolution fit whose inliers are fewer than this fraction of the informative profiles
is tried again from perturbed starts (:func:`_best_of_restarts`)."""

RESTART_MARGIN = 0.05
"""A restart replaces the fit only if its confidence is higher by this much (not by chance)."""

RESTARTS = ((1.0, 0.0, 0.0), (1.04, 0.0, 0.0), (0.96, 0.0, 0.0), (1.0, 0.04, 0.0), (1.0, -0.04, 0.0),
            (1.0, 0.0, 0.04), (1.0, 0.0, -0.04))
"""Restart circles (r factor, x shift, y shift; shifts as fractions of r) around a weak fit."""


WIDE_BELOW = 0.6
"""A fit with fewer inliers than this is restarted from :data:`WIDE_RESTARTS` as well."""

WIDE_RESTARTS = tuple((k, 0.08 * np.cos(a), 0.08 * np.sin(a)) for k in (0.96, 1.0) for a in np.arange(8) * np.pi / 4)
"""Restart circles shifted 8 % of r in eight directions, at the fit's radius and 4 % smaller:
on 8-bit frames a clipped reflection inside the ball can draw a circle through its own boundary
on one side and a background edge outside the ball on the other, whose basin the 4 % restarts
do not leave. Five 8-bit benchmark captures 4.6–15.6 px off (1.5–15 % of r) end 0.07–1.09 px
off; three others move 0.4–0.7 px the wrong way, and HDR captures do not change."""


def _best_of_restarts(pixels: np.ndarray, fit: Detection, **kwargs) -> Detection:
    """The most confident of ``fit`` and the fits from :data:`RESTARTS` around it.

    A weak fit (few inliers) has usually locked onto part of the rim plus an arc of a ring
    reflected just inside it, or a partial arc of a wrong circle: its RANSAC consensus won by
    a few profiles. Restarting the edge search from circles a few per cent larger, smaller
    and shifted lets the full rim win on the score (inlier fraction × contrast × structure);
    a fit with fewer than ``WIDE_BELOW`` inliers is also restarted from :data:`WIDE_RESTARTS`."""
    best = fit
    c = fit.circle
    starts = RESTARTS + (WIDE_RESTARTS if fit.inlier_fraction < WIDE_BELOW else ())
    for k, dx, dy in starts:
        start = Circle(c.cx + dx * c.r, c.cy + dy * c.r, c.r * k)
        try:
            d = refine_circle(pixels, start, search=max(3.0, 0.06 * c.r), step_model=False, **kwargs)
        except ProcessingError:
            continue
        same_ball = np.hypot(d.circle.cx - c.cx, d.circle.cy - c.cy) <= 0.15 * c.r and abs(d.circle.r - c.r) <= 0.15 * c.r
        if same_ball and d.confidence > best.confidence + RESTART_MARGIN:
            best = d
    return best


OUTER_PROBE = 0.03
"""Width (fraction of r, at least 2 px) of half the band outside the winner searched for a rim
enclosing it (:func:`_outer_circle`); 0: off."""

OUTER_INLIER_SLACK = 0.1
"""An enclosing circle replaces the winner with an inlier fraction down to this much lower than its."""

STRICT_PEAKS = True
"""The outer probe takes only edges that rise above their real neighbours (see
:func:`edge_candidates`): its band starts where the winner's own blurred edge is still
falling away, and that tail drew a consistent circle just inside the band's start."""


def _outer_circle(pixels: np.ndarray, fit: Detection, **kwargs) -> Detection:
    """``fit``, or a well-supported circle enclosing it just outside.

    A ball has many circular edges inside its silhouette (reflected rings) and none just
    outside it. Where the outermost pixels reflect something about as bright as the background
    beside the ball, the rim is a faint edge and a ring a few pixels inside it a strong one,
    which every stage before this prefers (its contrast scores higher). So the edge search is
    run once more on the band r + [g, g + 2w] outside the fit (g = max(1 px, 0.3 % r), w =
    max(2 px, ``OUTER_PROBE``·r): the band leaves the fit's own circle out), and of two nested
    circles that both fit most of the rim (inlier fraction at least RESTART_BELOW and within
    OUTER_INLIER_SLACK of the fit's), the outer one is the ball.
    """
    if OUTER_PROBE <= 0:
        return fit
    c = fit.circle
    gap, width = max(1.0, 0.003 * c.r), max(2.0, OUTER_PROBE * c.r)
    try:
        d = refine_circle(pixels, Circle(c.cx, c.cy, c.r + gap + width), search=width, step_model=False,
                          strict_peaks=STRICT_PEAKS, **kwargs)
    except ProcessingError:
        return fit
    o = d.circle
    nested = np.hypot(o.cx - c.cx, o.cy - c.cy) + c.r <= o.r + 1.0
    grown = gap < o.r - c.r <= gap + 2.0 * width
    supported = d.inlier_fraction >= max(fit.inlier_fraction - OUTER_INLIER_SLACK, RESTART_BELOW)
    if nested and grown and supported and d.confidence >= MIN_CONFIDENCE:
        return d
    return fit


BRIGHT_SUPPORT = 1.2
"""The bright-side alternative of :func:`_rim_step_or_bright_side` wins with at least this many
times the rim-step inlier profiles of the fit it competes with."""

BRIGHT_RMS_SLACK = 1.1
"""… and a rim-step residual RMS at most this many times that fit's."""


def _rim_step_or_bright_side(pixels: np.ndarray, fit: Detection, **kwargs) -> Detection:
    """``fit`` refined by :func:`apply_rim_step`, or, for a weak fit on linear (HDR) pixels
    (inliers fewer than RESTART_BELOW), the same from its edge search redone with
    ``bright_reach`` (see :func:`edge_candidates`) when that ends on clearly more rim profiles
    (``BRIGHT_SUPPORT``, ``BRIGHT_RMS_SLACK``).

    A ball in front of a far brighter background under defocus: on that side every log-domain
    edge lies pixels inside the rim, too far for the ±1 px linear search, and the circle fit
    trades that side against edges outside the ball on the other, a fit that the rim-step
    model, which converges only within about a pixel, cannot undo. The wider reach is not
    better in general (used on every HDR benchmark frame: centre error median 0.17 → 0.20 px,
    p95 1.05 → 1.14 px), so it is tried only on weak fits and judged by the rim-step model.
    The confidence stays ``fit``'s: it is the same candidate's score. Display-encoded frames
    are left out: their clipping bounds the contrast, and no 8-bit benchmark frame took the
    alternative (benchmark, 2026-12), so there it would only cost time."""
    refined = apply_rim_step(pixels, copy.copy(fit), kwargs["encoding"])
    if kwargs["encoding"] != "linear" or fit.inlier_fraction >= RESTART_BELOW:
        return refined
    c = fit.circle
    try:
        other = refine_circle(pixels, c, search=max(3.0, 0.06 * c.r), step_model=False, bright_reach=True, **kwargs)
    except ProcessingError:
        return refined
    if np.hypot(other.circle.cx - c.cx, other.circle.cy - c.cy) <= 0.5:
        return refined
    other = apply_rim_step(pixels, other, kwargs["encoding"])
    if (np.count_nonzero(other.inliers) >= BRIGHT_SUPPORT * np.count_nonzero(refined.inliers)
            and other.residual_rms <= BRIGHT_RMS_SLACK * refined.residual_rms):
        other.confidence = fit.confidence
        return other
    return refined


def luminance_region(pixels: np.ndarray, circle: Circle, margin: float = 0.3) -> tuple[np.ndarray, int, int]:
    """Luminance of the part of the frame within (1 + ``margin``)·r + 8 px of ``circle``, and the
    region's top-left corner (x0, y0): the full-resolution stages read only this, converted to
    luminance once (every profile is linear in the pixels, so luminance commutes with sampling)."""
    h, w = pixels.shape[:2]
    reach = (1.0 + margin) * circle.r + 8.0
    x0, y0 = max(0, int(np.floor(circle.cx - reach))), max(0, int(np.floor(circle.cy - reach)))
    x1, y1 = min(w, int(np.ceil(circle.cx + reach)) + 1), min(h, int(np.ceil(circle.cy + reach)) + 1)
    if x1 - x0 < 16 or y1 - y0 < 16:
        x0, y0, x1, y1 = 0, 0, w, h
    return np.ascontiguousarray(luminance(pixels[y0:y1, x0:x1])), x0, y0


def _shifted(item, dx: float, dy: float):
    """A circle or a detection (with its edge points and candidates) moved by (dx, dy) pixels."""
    if isinstance(item, Circle):
        return Circle(item.cx + dx, item.cy + dy, item.r)
    if dx == 0 and dy == 0:
        return item
    item.circle = _shifted(item.circle, dx, dy)
    item.edge_points = np.asarray(item.edge_points) + np.array([dx, dy])
    item.candidates = [_shifted(c, dx, dy) for c in item.candidates]
    return item


def _drop_nested(scored: list[Detection], min_confidence: float) -> list[Detection]:
    """Drop candidates lying inside a larger plausible one: round highlights and the compressed
    rings reflected *in* the ball are circles too, but a ball cannot sit inside a ball."""
    keep = []
    for d in scored:
        nested = any(o is not d and o.confidence >= min_confidence and o.circle.r > 1.2 * d.circle.r
                     and np.hypot(o.circle.cx - d.circle.cx, o.circle.cy - d.circle.cy) + d.circle.r <= 1.05 * o.circle.r
                     for o in scored)
        if not nested:
            keep.append(d)
    return keep


def rank_candidates(lum_small: np.ndarray, log_small: np.ndarray, floor: float, min_radius: float,
                    max_radius: float, encoding: str = "linear") -> list[Detection]:
    """Hough circles of the work image (radii in work-image pixels), each refined on it from the
    starts of ``CANDIDATE_STARTS`` (the most confident kept), stage after stage of
    ``HOUGH_STAGES`` until one is confident. A circle near an earlier one is a duplicate, and
    skipped, only if the earlier one's refinement stayed near it."""
    ranked: list[Detection] = []
    seen: list[Circle] = []
    confident = False
    for stage in range(len(HOUGH_STAGES)):
        for c in hough_candidates(log_small, min_radius, max_radius, stage):
            if any(_near(c, o) for o in seen):
                continue
            tries = []
            for factor in CANDIDATE_STARTS:
                start = Circle(c.cx, c.cy, c.r * factor)
                try:
                    tries.append(refine_circle(lum_small, start, floor=floor, log_small=log_small, scale=1.0,
                                               search=max(4.0, SEARCH_FRACTION * start.r), passes=2,
                                               step_model=False, encoding=encoding))
                except ProcessingError:
                    tries.append(None)
            if any(tries):
                ranked.append(max((d for d in tries if d is not None), key=lambda d: d.confidence))
            # Later Hough circles near this one are duplicates only if its refinement stayed near
            # it: one that wandered off leaves its neighbourhood open to another start.
            if not any(tries) or _near(ranked[-1].circle, c):
                seen.append(c)
            if tries[0] is not None and tries[0].confidence >= CONFIDENT:
                confident = True
        # Only a candidate's own (first) start may stop the search: a second start can lift a
        # small decoy to the CONFIDENT score and hide the ball the next stage would find.
        if stage >= HOUGH_ALWAYS - 1 and confident:
            break
    return ranked


def _near(a: Circle, b: Circle) -> bool:
    """Two circles within 10 % of ``b``'s radius in centre and in radius: the same candidate."""
    return bool(np.hypot(a.cx - b.cx, a.cy - b.cy) <= 0.1 * b.r and abs(a.r - b.r) <= 0.1 * b.r)


def detect_ball(pixels: np.ndarray, *, min_radius: float | None = None, max_radius: float | None = None,
                work_size: int = WORK_SIZE, min_confidence: float = MIN_CONFIDENCE, encoding: str = "linear",
                step_model: bool = True) -> Detection:
    """Find the chrome ball in an H×W(×C) image: Hough candidates, refinement, best score.

    ``min_radius``/``max_radius`` bound the silhouette radius in full-resolution pixels
    (default 3 % … 55 % of the shorter side, at least 8 px). Raises ProcessingError
    (suggesting ``--circle``) when no candidate scores ``min_confidence``; warns when a
    second distinct candidate scores nearly as well. The chosen circle is finally refined by
    the blurred-step rim model (:func:`apply_rim_step`) unless ``step_model`` is false;
    ``encoding`` says whether the pixels are linear radiance or display (sRGB) values.
    """
    start_time = time.perf_counter()
    if encoding not in ("linear", "display"):
        raise InputError(f"unknown pixel encoding {encoding!r} (linear or display)")
    pixels = as_float_pixels(pixels)
    if pixels.ndim not in (2, 3) or min(pixels.shape[:2]) < 16:
        raise InputError(f"image of shape {pixels.shape} is too small to hold a ball")
    h, w = pixels.shape[:2]
    lum_small, log_small, scale, floor = work_image(pixels, work_size)
    lo = max(8.0, 0.03 * min(h, w)) if min_radius is None else float(min_radius)
    hi = 0.55 * min(h, w) if max_radius is None else float(max_radius)
    if not hi > lo:
        raise InputError(f"radius bounds are empty (min {lo:g} px, max {hi:g} px)")
    # Rank the candidates on the work image, then refine the few best at full resolution.
    ranked = rank_candidates(lum_small, log_small, floor, lo * scale, hi * scale, encoding)
    ranked.sort(key=lambda d: d.confidence, reverse=True)
    ranked = _drop_nested(ranked, min_confidence)
    shortlist: list[Detection] = []
    for d in ranked:
        if len(shortlist) < FULL_RES_CANDIDATES and all(
                np.hypot(d.circle.cx - o.circle.cx, d.circle.cy - o.circle.cy) > 0.25 * o.circle.r
                or abs(d.circle.r - o.circle.r) > 0.25 * o.circle.r for o in shortlist):
            shortlist.append(d)
    scored: list[Detection] = []
    regions: dict[int, tuple[np.ndarray, int, int]] = {}  # id(detection) → its luminance ROI
    for d in shortlist:
        if scale == 1.0:
            full = d
            regions[id(full)] = (pixels, 0, 0)
        else:
            start = Circle(d.circle.cx / scale, d.circle.cy / scale, d.circle.r / scale)
            region = luminance_region(pixels, start)
            try:
                full = _shifted(refine_circle(region[0], _shifted(start, -region[1], -region[2]), floor=floor,
                                              log_small=log_small, scale=scale,
                                              search=max(3.0, 2.0 / scale, 2.0 * d.residual_rms / scale),
                                              step_model=False, encoding=encoding, origin=region[1:]),
                                region[1], region[2])
            except ProcessingError:
                continue
            regions[id(full)] = region
        if lo * 0.9 <= full.circle.r <= hi * 1.1:
            scored.append(full)
    scored.sort(key=lambda d: d.confidence, reverse=True)
    scored = _drop_nested(scored, min_confidence)
    distinct: list[Detection] = []
    for d in scored:
        if all(np.hypot(d.circle.cx - o.circle.cx, d.circle.cy - o.circle.cy) > 0.25 * o.circle.r
               or abs(d.circle.r - o.circle.r) > 0.25 * o.circle.r for o in distinct):
            distinct.append(d)
    region = regions.get(id(distinct[0])) if distinct else None
    if distinct and distinct[0].inlier_fraction < RESTART_BELOW:
        # Only the winner is restarted: the best of several tries would flatter a decoy too.
        x0, y0 = region[1], region[2]
        distinct[0] = _shifted(_best_of_restarts(region[0], _shifted(distinct[0], -x0, -y0), floor=floor,
                                                 log_small=log_small, scale=scale, encoding=encoding,
                                                 origin=(x0, y0)), x0, y0)
    if distinct:
        x0, y0 = region[1], region[2]
        distinct[0] = _shifted(_outer_circle(region[0], _shifted(distinct[0], -x0, -y0), floor=floor,
                                             log_small=log_small, scale=scale, encoding=encoding,
                                             origin=(x0, y0)), x0, y0)
    if not distinct or distinct[0].confidence < min_confidence:
        best = f" (best candidate: confidence {distinct[0].confidence:.2f} at {distinct[0].circle.cx:.0f},{distinct[0].circle.cy:.0f} r {distinct[0].circle.r:.0f})" if distinct else ""
        raise ProcessingError(f"no mirror ball found{best}; give its position with --circle CX,CY,R")
    best = distinct[0]
    if step_model:
        x0, y0 = region[1], region[2]
        best = _shifted(_rim_step_or_bright_side(region[0], _shifted(best, -x0, -y0), floor=floor, log_small=log_small,
                                                 scale=scale, encoding=encoding, origin=(x0, y0)), x0, y0)
    set_uncertainty(best, region[0], encoding, region[1:])
    note_clipped_background(best, region[0], encoding, region[1:])
    elapsed = time.perf_counter() - start_time
    best.candidates = distinct[1:]
    best.seconds = elapsed
    if len(distinct) > 1 and distinct[1].confidence >= AMBIGUITY_RATIO * best.confidence:
        o = distinct[1]
        warn("several balls look plausible: chose the one at %.0f,%.0f r %.0f (confidence %.2f) over %.0f,%.0f r %.0f (%.2f);"
             " use --circle to pick another", best.circle.cx, best.circle.cy, best.circle.r, best.confidence,
             o.circle.cx, o.circle.cy, o.circle.r, o.confidence)
    if best.frame_fraction < 0.999:
        warn("the ball is cut by the frame edge (%.0f%% of its rim is visible); the missing part is masked",
             100.0 * best.frame_fraction)
    info("ball at %.2f,%.2f%s r %.2f%s px (confidence %.2f, rms %.3f px, %.3f s)", best.circle.cx, best.circle.cy,
         best.uncertainty_text(), best.circle.r, best.uncertainty_text("radius"), best.confidence, best.residual_rms,
         elapsed)
    return best


def set_uncertainty(detection: Detection, pixels: np.ndarray, encoding: str = "linear",
                    origin: tuple[float, float] = (0.0, 0.0)) -> Detection:
    """``detection`` with ``center_uncertainty_px`` and ``radius_uncertainty_px`` set; ``pixels``
    the frame, or a region of it whose top-left corner lies at ``origin`` in the frame.

    Two independent parts, added in quadrature. (1) The sector jackknife
    (:func:`~probetool.circle_fit.sector_jackknife`) of the inlier edge points, refitted as the
    detector fitted them (the rim-step model's residual scale when it was used): errors that
    stretches of the rim share. (2) With the rim-step model, how far the circle moves for a
    ``BLUR_SPREAD`` error of the rim's blur width (:func:`~probetool.rim_step.blur_sensitivity`):
    an error the whole rim shares, which the edge points cannot show. Over the 98 benchmark
    captures, part (2) raised the share of centre errors within twice the centre uncertainty
    from 85 to 90 % (HDR) and from 80 to 84 % (8-bit), the rank correlations with the error
    staying 0.51 and 0.64; for the radius, where the jackknife alone had 58 and 57 % within
    twice (rank correlations 0.27 and 0.26), 94 and 86 % (0.42 and 0.48), for 9 ms more per
    detection (median 0.132 → 0.141 s, HDR; benchmark, 2026-12). Without part (2) — no
    rim-step model, or a refit that fails — the centre has part (1) alone and there is no
    radius uncertainty; with fewer than 24 inlier edge points neither is reported.
    """
    points = detection.edge_points[detection.inliers]
    detection.center_uncertainty_px = detection.radius_uncertainty_px = None
    if len(points) < 24:
        return detection
    sigma = detection.rim_sigma_px
    centre, radius = sector_jackknife(points, detection.circle,
                                      max_scale=MAX_RESIDUAL_SCALE_PX if sigma is None else step_fit_scale(sigma))
    shift = (float("nan"),) * 2
    if sigma is not None:
        shift = blur_sensitivity(pixels, _shifted(detection.circle, -origin[0], -origin[1]), sigma, encoding)
    if np.isfinite(shift[0]):
        centre = np.hypot(centre, shift[0])
    radius = np.hypot(radius, shift[1])  # NaN without the shift: the jackknife alone misses most of it
    detection.center_uncertainty_px = float(centre) if np.isfinite(centre) else None
    detection.radius_uncertainty_px = float(radius) if np.isfinite(radius) else None
    return detection


CLIPPED_BACKGROUND_WARN = 0.5
"""Warn when the background is clipped beside at least this fraction of the rim (8-bit frames).
Over the 98 8-bit benchmark frames, the 8 with half or more of the rim against clipped background
had radius errors of 0.55 % at the median (4 of them over 0.5 %), the other 90 0.10 %
(benchmark, 2026-12)."""

CLIPPED_BACKGROUND_BAND_PX = (2.0, 5.0)
"""Where the background beside the rim is read: this far outside the circle (pixels)."""


def clipped_background_fraction(pixels: np.ndarray, circle: Circle, n_angles: int = 180) -> float | None:
    """The fraction of the rim, among ``n_angles`` directions with background in the frame, where
    most of the background ``CLIPPED_BACKGROUND_BAND_PX`` outside ``circle`` is clipped (display
    luminance ≥ ``DISPLAY_CLIP``, what the rim-step model censors); None when no direction has
    background in the frame."""
    lo, hi = CLIPPED_BACKGROUND_BAND_PX
    lum, radii, _, in_frame = profile_samples(pixels, circle, hi, n_angles)
    band = (radii - circle.r >= lo) & (radii - circle.r <= hi)
    seen = in_frame[:, band].sum(axis=1)
    clipped = ((lum[:, band] >= DISPLAY_CLIP) & in_frame[:, band]).sum(axis=1)
    counted = seen > 0
    if not counted.any():
        return None
    return float(np.mean(clipped[counted] > 0.5 * seen[counted]))


def note_clipped_background(detection: Detection, pixels: np.ndarray, encoding: str = "linear",
                            origin: tuple[float, float] = (0.0, 0.0)) -> Detection:
    """``detection`` with ``clipped_background_fraction`` set (None on linear pixels), and a
    warning when it reaches ``CLIPPED_BACKGROUND_WARN``; ``pixels`` the frame, or a region of
    it whose top-left corner lies at ``origin``.

    Where the background beside the rim is clipped, the rim-step model has only the ball's
    side of the step, and the step's height, which trades against its position, is unknown:
    those profiles are left out (:mod:`probetool.rim_step`), and the circle rests on the rest
    of the rim, or on the edge points alone.
    """
    detection.clipped_background_fraction = None
    if encoding != "display":
        return detection
    fraction = clipped_background_fraction(pixels, _shifted(detection.circle, -origin[0], -origin[1]))
    detection.clipped_background_fraction = fraction
    if fraction is not None and fraction >= CLIPPED_BACKGROUND_WARN:
        warn("the background beside %.0f%% of the rim is clipped, so the circle is less certain there; "
             "detect on a darker bracket or on the merged HDR image", 100.0 * fraction)
    return detection


def check_circle(circle: Circle, width: int, height: int) -> None:
    """Reject a user-given circle that cannot be the ball in a width×height frame."""
    if not (np.isfinite([circle.cx, circle.cy, circle.r]).all() and circle.r > 0):
        raise InputError(f"circle {circle.as_list()} must have finite values and a positive radius")
    if not (0 <= circle.cx <= width and 0 <= circle.cy <= height):
        raise InputError(f"circle centre {circle.cx:g},{circle.cy:g} lies outside the {width}×{height} image")
    if circle.r > max(width, height):
        raise InputError(f"circle radius {circle.r:g} is larger than the {width}×{height} image")


# ----------------------------------------------------------------------------- debug overlay


def debug_overlay(pixels: np.ndarray, detection: Detection, max_size: int = 1600,
                  display_encoded: bool = False) -> np.ndarray:
    """An sRGB uint8-ready float image (H'×W'×3 in [0, 1]) showing the fit for a human.

    The frame is tone-mapped (exposure at the 99th percentile of luminance, sRGB curve;
    as is when ``display_encoded``) and
    downscaled to at most ``max_size``; drawn on it: the fitted circle (green), its centre,
    the edge points (cyan inliers, red outliers), the other candidates (yellow) and a caption
    with centre, radius, confidence and residual.
    """
    import cv2

    pixels = as_float_pixels(pixels)
    rgb = pixels if pixels.ndim == 3 else np.repeat(pixels[..., None], 3, axis=2)
    h, w = rgb.shape[:2]
    s = min(1.0, max_size / max(h, w))
    small = cv2.resize(rgb, None, fx=s, fy=s, interpolation=cv2.INTER_AREA) if s < 1 else rgb.copy()
    small = np.nan_to_num(small, nan=0.0, posinf=0.0, neginf=0.0)
    if display_encoded:  # already display values (an LDR photograph)
        srgb = np.clip(small, 0.0, 1.0)
    else:
        white = float(np.percentile(luminance(small), 99.0)) or 1.0
        x = np.clip(small / white, 0.0, 1.0)
        srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    canvas = np.ascontiguousarray((srgb * 255).astype(np.uint8)[..., ::-1])  # BGR for drawing
    shift = 4
    f = float(1 << shift)

    def pt(x, y):
        return (int(round((x * s - 0.5) * f)), int(round((y * s - 0.5) * f)))

    thick = max(1, int(round(max(canvas.shape[:2]) / 800)))
    for cand in detection.candidates:
        cv2.circle(canvas, pt(cand.circle.cx, cand.circle.cy), int(round(cand.circle.r * s * f)), (0, 220, 255), thick,
                   cv2.LINE_AA, shift)
    c = detection.circle
    for (x_, y_), ok in zip(detection.edge_points, detection.inliers):
        cv2.circle(canvas, pt(x_, y_), int(1.5 * f * thick), (255, 255, 0) if ok else (0, 0, 255), -1, cv2.LINE_AA, shift)
    cv2.circle(canvas, pt(c.cx, c.cy), int(round(c.r * s * f)), (0, 255, 0), thick, cv2.LINE_AA, shift)
    cv2.drawMarker(canvas, (int(round(c.cx * s - 0.5)), int(round(c.cy * s - 0.5))), (0, 255, 0),
                   cv2.MARKER_CROSS, max(8, int(12 * thick)), thick)
    caption = (f"centre {c.cx:.2f},{c.cy:.2f}{detection.uncertainty_text()}  "
               f"r {c.r:.2f}{detection.uncertainty_text('radius')} px  "
               f"confidence {detection.confidence:.2f}  rms {detection.residual_rms:.3f} px  "
               f"inliers {100 * detection.inlier_fraction:.0f}%")
    font_scale = max(0.45, canvas.shape[1] / 1800)
    (tw, th), base = cv2.getTextSize(caption, cv2.FONT_HERSHEY_SIMPLEX, font_scale, thick)
    cv2.rectangle(canvas, (0, 0), (min(canvas.shape[1] - 1, tw + 16), th + base + 12), (0, 0, 0), -1)
    cv2.putText(canvas, caption, (8, th + 6), cv2.FONT_HERSHEY_SIMPLEX, font_scale, (255, 255, 255), thick, cv2.LINE_AA)
    return canvas[..., ::-1].astype(np.float32) / 255.0
