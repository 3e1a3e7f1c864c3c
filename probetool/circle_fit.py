"""Circles in the image plane and their least-squares fits to edge points.

* :func:`fit_circle_algebraic` — Kåsa (1976): linear least squares on x² + y² + Dx + Ey + F = 0.
  Closed-form and fast, but biased toward smaller circles on short or noisy arcs: a start.
* :func:`fit_circle_geometric` — min Σ wᵢ ρ(‖pᵢ − c‖ − r) by Gauss–Newton with Tukey-biweight
  IRLS weights (scale 1.4826·MAD; Chernov, *Circular and Linear Regression*, 2010, ch. 4).
* :func:`sector_jackknife` — the spread of a fit from leaving out one sector of the rim at a
  time: an error estimate that sees errors shared by neighbouring points.

Coordinates are continuous image coordinates, pixel (row i, column j) centred at (j + ½, i + ½)
(``docs/conventions.md``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from probetool.errors import ProcessingError


@dataclass(frozen=True)
class Circle:
    """A circle in continuous image coordinates (pixel centres at j + ½, i + ½)."""

    cx: float
    cy: float
    r: float

    def as_list(self) -> list[float]:
        return [float(self.cx), float(self.cy), float(self.r)]


def fit_circle_algebraic(points: np.ndarray, weights: np.ndarray | None = None) -> Circle:
    """Kåsa fit: weighted linear least squares on x² + y² + D·x + E·y + F = 0."""
    x, y = points[:, 0], points[:, 1]
    w = np.ones_like(x) if weights is None else weights
    mx, my = np.average(x, weights=w), np.average(y, weights=w)
    u, v = x - mx, y - my  # centred for conditioning
    a = np.stack([u, v, np.ones_like(u)], axis=1) * np.sqrt(w)[:, None]
    b = -(u * u + v * v) * np.sqrt(w)
    (d, e, f), _, rank, sv = np.linalg.lstsq(a, b, rcond=None)
    if rank < 3 or sv[-1] < 1e-9 * sv[0]:
        raise ProcessingError("degenerate edge points (collinear or too few): no circle fits them")
    cx, cy = -d / 2.0, -e / 2.0
    r2 = cx * cx + cy * cy - f
    if not r2 > 0:
        raise ProcessingError("degenerate edge points: no circle fits them")
    return Circle(cx + mx, cy + my, float(np.sqrt(r2)))


def _median(values: np.ndarray) -> float:
    """``np.median`` of a finite 1-D array (same value), without its overhead: it runs in every
    robust-fit iteration."""
    n = values.size
    middle = np.partition(values, [(n - 1) // 2, n // 2])
    return float(0.5 * (middle[(n - 1) // 2] + middle[n // 2]))


def mad_scale(residuals: np.ndarray) -> float:
    """Robust residual scale 1.4826·median(|r − median(r)|) (the MAD, consistent for a Gaussian)."""
    return 1.4826 * _median(np.abs(residuals - _median(residuals)))


def fit_circle_geometric(points: np.ndarray, start: Circle, weights: np.ndarray | None = None,
                         iterations: int = 30, robust: bool = True,
                         max_scale: float | None = None) -> tuple[Circle, np.ndarray]:
    """Geometric circle fit min Σ wᵢ ρ(‖pᵢ − c‖ − r) by Gauss–Newton with Tukey IRLS weights.

    The residual scale is 1.4826·MAD, capped at ``max_scale`` pixels: with a cap the fit is
    mode-seeking — it stays on the tight cluster of rim points near ``start`` instead of
    being dragged by a diffuse minority of inner edges.

    With the scale re-estimated every iteration the fit does not always converge in
    ``iterations`` (some cycle), but converging it did not help the rim-step circles: half
    steps after the tenth of 60 iterations gave HDR centre 0.161 / 1.006 → 0.175 / 1.128 px
    (median / p95) and 8-bit 0.225 / 1.558 → 0.245 / 1.761 px, as freezing the scale early
    did (benchmark, 2026-12).

    Returns the circle and the final per-point robust weights (0 for rejected points).
    """
    x, y = points[:, 0].astype(np.float64), points[:, 1].astype(np.float64)
    prior = np.ones_like(x) if weights is None else np.asarray(weights, dtype=np.float64)
    cx, cy, r = start.cx, start.cy, start.r
    robust_w = np.ones_like(x)
    for _ in range(iterations):
        dx, dy = x - cx, y - cy
        dist = np.maximum(np.hypot(dx, dy), 1e-12)
        res = dist - r
        if robust:
            scale = max(mad_scale(res), 0.05)
            if max_scale is not None:
                scale = min(scale, max_scale)
            t = res / (4.685 * scale)
            robust_w = np.where(np.abs(t) < 1.0, (1.0 - t * t) ** 2, 0.0)
        w = prior * robust_w
        if np.count_nonzero(w) < 3:
            break
        jac = np.stack([-dx / dist, -dy / dist, -np.ones_like(dist)], axis=1)
        wjac = jac * w[:, None]  # normal equations: the Jacobian's columns are unit-scale, 3×3
        try:
            step = np.linalg.solve(wjac.T @ jac, -(wjac.T @ res))
        except np.linalg.LinAlgError:  # all weight on one direction: no unique step
            break
        cx, cy, r = cx + step[0], cy + step[1], r + step[2]
        if np.abs(step).max() < 1e-7:
            break
    if not (np.isfinite([cx, cy, r]).all() and r > 0):
        raise ProcessingError("circle fit diverged")
    return Circle(float(cx), float(cy), float(abs(r))), robust_w


JACKKNIFE_SECTORS = 8
"""Sectors of the rim left out in turn by :func:`sector_jackknife`. 4 and 16 ranked the 98 HDR
benchmark captures' centre errors as well (rank correlation 0.52 and 0.51, against 0.51), but
with 16 fewer errors lay within twice the estimate (73 % against 85 %; benchmark, 2026-12)."""


def sector_jackknife(points: np.ndarray, circle: Circle, sectors: int = JACKKNIFE_SECTORS,
                     max_scale: float | None = None) -> tuple[float, float]:
    """Jackknife standard errors (centre, radius; pixels) of the robust geometric fit of ``points``
    about ``circle``, leaving out one of ``sectors`` equal angular sectors at a time:
    var = (n − 1)/n · Σₛ (θ₋ₛ − θ̄)² over the n sectors that hold points (Quenouille–Tukey
    delete-a-group jackknife; Efron & Tibshirani, *An Introduction to the Bootstrap*, 1993,
    ch. 11). The centre's error is √(var cx + var cy), the RMS distance to the truth of an
    unbiased fit.

    Leaving out whole sectors, not single points, keeps the errors that neighbouring points
    share — reflected detail biasing a stretch of the rim one way — which a residual-based
    rms/√N does not see. It cannot see an error the whole rim shares: a radius biased by a
    wrong blur width moves every point alike, so the radius error is understated. NaN when
    fewer than three sectors can be left out with at least 12 points remaining.
    """
    pts = np.asarray(points, dtype=np.float64)
    angle = np.arctan2(pts[:, 1] - circle.cy, pts[:, 0] - circle.cx)
    sector = np.minimum((((angle + np.pi) / (2.0 * np.pi)) * sectors).astype(int), sectors - 1)
    fits = []
    for k in np.unique(sector):
        keep = sector != k
        if np.count_nonzero(keep) < 12:
            continue
        try:
            fit, _ = fit_circle_geometric(pts[keep], circle, max_scale=max_scale)
        except ProcessingError:
            continue
        fits.append((fit.cx, fit.cy, fit.r))
    if len(fits) < 3:
        return float("nan"), float("nan")
    fits = np.asarray(fits)
    n = len(fits)
    var = (n - 1) / n * np.sum((fits - fits.mean(axis=0)) ** 2, axis=0)
    return float(np.sqrt(var[0] + var[1])), float(np.sqrt(var[2]))
