"""Direction lookups in 2-D environment images (lat-long), shared by every stage that reads them.

These are point lookups (one bilinear tap per direction). Footprint-filtered conversions
between whole maps live in :mod:`probetool.maps`.
"""

from __future__ import annotations

import numpy as np

from probetool import sphere

_REMAP_WIDTH = 4096  # OpenCV remap needs map sides < 32767: lookups go in rows of this width


def remap_points(image: np.ndarray, x: np.ndarray, y: np.ndarray, border: int | None = None) -> np.ndarray:
    """Bilinear lookup of 1-D pixel-coordinate arrays (texel centres at integers) in an (H, W, C)
    image with OpenCV ``remap``: (n, C) float32. Any number of points and channels.

    The points are viewed (not copied) as rows of ``_REMAP_WIDTH`` plus a short last row,
    and OpenCV writes straight into the result, so the only per-point work is OpenCV's.
    """
    import cv2

    border = cv2.BORDER_REPLICATE if border is None else border
    src = np.ascontiguousarray(image, dtype=np.float32)
    if src.ndim == 2:
        src = src[:, :, None]
    mx = np.ascontiguousarray(np.ravel(x), dtype=np.float32)
    my = np.ascontiguousarray(np.ravel(y), dtype=np.float32)
    n = mx.size
    chans = src.shape[2]
    out = np.empty((n, chans), dtype=np.float32)
    if n == 0:
        return out
    parts = [src] if chans <= 4 else [np.ascontiguousarray(src[:, :, c:c + 4]) for c in range(0, chans, 4)]
    full = n // _REMAP_WIDTH * _REMAP_WIDTH
    step = max(1, (1 << 22) // _REMAP_WIDTH) * _REMAP_WIDTH  # points per call (bounded temporaries)
    spans = [(lo, min(lo + step, full), _REMAP_WIDTH) for lo in range(0, full, step)]
    if full < n:
        spans.append((full, n, n - full))
    for c0, part in zip(range(0, chans, 4), parts):
        nc = part.shape[2]
        target = out if nc == chans else np.empty((n, nc), dtype=np.float32)
        for lo, hi, width in spans:
            shape = ((hi - lo) // width, width)
            res = cv2.remap(part, mx[lo:hi].reshape(shape), my[lo:hi].reshape(shape), interpolation=cv2.INTER_LINEAR,
                            dst=target[lo:hi].reshape(shape + (nc,)), borderMode=border, borderValue=0)
            if res.ndim == 2:  # one-channel results come back without the channel axis
                target[lo:hi, 0] = res.reshape(-1)
        if target is not out:
            out[:, c0:c0 + nc] = target
    return out


def resize_area(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """Box-filtered (OpenCV ``INTER_AREA``) resize of an (H, W, C) image to (height, width, C),
    any number of channels: OpenCV takes at most four at a time, except for integer factors."""
    import cv2

    src = image[:, :, None] if image.ndim == 2 else image
    chans = src.shape[2]
    integer = src.shape[1] % width == 0 and src.shape[0] % height == 0
    if chans <= 4 or integer:
        out = cv2.resize(src, (width, height), interpolation=cv2.INTER_AREA)
        return out.reshape(height, width, chans)
    out = np.empty((height, width, chans), dtype=src.dtype)
    for c in range(0, chans, 4):
        part = cv2.resize(np.ascontiguousarray(src[:, :, c:c + 4]), (width, height), interpolation=cv2.INTER_AREA)
        out[:, :, c:c + 4] = part.reshape(height, width, -1)
    return out


def sample_latlong(pixels: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Bilinear lookup of ``directions`` (…, 3) in a lat-long image (H, W, C): (…, C).

    Longitude wraps around; latitude clamps at the poles. Uses OpenCV ``remap`` on
    float32 maps (1/32-texel interpolation precision is OpenCV's own limit).
    """
    h, w = pixels.shape[:2]
    shape = directions.shape[:-1]
    u, v = sphere.direction_to_latlong(directions.reshape(-1, 3))
    x = (u * w - 0.5).astype(np.float32) + 1.0  # +1: the wrapped column on the left
    y = (v * h - 0.5).astype(np.float32)
    src = np.asarray(pixels, dtype=np.float32)
    if src.ndim == 2:
        src = src[:, :, None]
    src = np.concatenate([src[:, -1:], src, src[:, :1]], axis=1)
    return remap_points(src, x, y).reshape(*shape, src.shape[2])
