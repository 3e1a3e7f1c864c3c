"""Sampling an image along radial profiles through a circle: what the ball detector's edge
search (:mod:`probetool.ball_detect`) and its rim-step model (:mod:`probetool.rim_step`) read."""

from __future__ import annotations

import numpy as np

from probetool.circle_fit import Circle
from probetool.color import luminance as _luminance


def luminance(pixels: np.ndarray) -> np.ndarray:
    """Rec.709 luminance (probetool.color) of an H×W×C image, or an H×W grey one, in float32."""
    if pixels.ndim == 2:
        return pixels.astype(np.float32, copy=False)
    return _luminance(pixels, np.float32)


def as_float_pixels(pixels: np.ndarray) -> np.ndarray:
    """float32 pixels with only the channels :func:`luminance` reads: grey (H, W) or colour
    (H, W, 3); alpha and any further channels are dropped (OpenCV resizes at most four)."""
    pixels = np.asarray(pixels)
    if pixels.ndim == 3:
        pixels = pixels[..., :3] if pixels.shape[2] >= 3 else pixels[..., 0]
    return pixels if pixels.dtype == np.float32 else pixels.astype(np.float32)


def profile_samples(pixels: np.ndarray, circle: Circle, half_width: float, n_angles: int,
                     step: float = 0.5) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Luminance (linear in the pixels) sampled bilinearly along ``n_angles`` radial profiles
    crossing ``circle``, every ``step`` pixels within ±``half_width`` of its rim.

    Returns (luminance K×S, linear in the pixels; radii S, angles K, in-frame mask K×S).
    """
    import cv2

    h, w = pixels.shape[:2]
    radii = circle.r + np.arange(-half_width, half_width + 1e-9, step)
    radii = radii[radii > 0.5]
    angles = np.linspace(0.0, 2.0 * np.pi, n_angles, endpoint=False)
    ca, sa = np.cos(angles)[:, None], np.sin(angles)[:, None]
    xs = circle.cx + radii[None, :] * ca
    ys = circle.cy + radii[None, :] * sa
    inside = (xs >= 0.5) & (xs <= w - 0.5) & (ys >= 0.5) & (ys <= h - 0.5)
    # Sample from a region of interest only: the frame may be 24 MP.
    x0 = int(max(0, np.floor(xs.min()) - 2))
    y0 = int(max(0, np.floor(ys.min()) - 2))
    x1 = int(min(w, np.ceil(xs.max()) + 3))
    y1 = int(min(h, np.ceil(ys.max()) + 3))
    if x1 <= x0 or y1 <= y0:
        return np.zeros((n_angles, radii.size)), radii, angles, np.zeros((n_angles, radii.size), bool)
    roi = pixels[y0:y1, x0:x1]  # a view: OpenCV reads row-strided arrays without a copy
    mx = (xs - 0.5 - x0).astype(np.float32)  # OpenCV puts pixel centres at integers
    my = (ys - 0.5 - y0).astype(np.float32)
    sampled = cv2.remap(roi, mx, my, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    lum = luminance(sampled) if sampled.ndim == 3 else sampled
    return lum, radii, angles, inside
