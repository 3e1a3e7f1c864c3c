"""Benchmark of ``crop``: ball detection accuracy and time on ``synth`` captures with known truth,
side by side with OpenCV's Hough circle transform alone (the peer), and the unwrap error of
the orthographic and perspective models against the true environment.

Captures are rendered by :mod:`probetool.synth` (exact anti-aliased outline) from the CC0
lat-long environments of the shared test data (or an analytic sky when it is absent),
then degraded like a photograph: optional defocus blur, shot/read noise, sRGB encoding and
8-bit quantisation. Detection sees the 8-bit frame.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from probetool.bench import pyplot
from probetool.errors import ProbeError

COMMAND = "probetool bench --only crop"


def _data_root() -> Path:
    return Path(__file__).resolve().parents[2].parent / "shared" / "data" / "equirect"


def environments() -> list[tuple[str, np.ndarray]]:
    """(name, lat-long radiance) pairs: the shared CC0 maps, else one analytic sky."""
    from probetool import sphere

    envs = []
    root = _data_root()
    if root.exists():
        from probetool.synth import read_environment
        from probetool.log import logger

        level = logger.level
        logger.setLevel(40)  # the lossy EXRs have a few tiny negatives; read_environment warns
        try:
            for path in sorted(root.glob("*/*.exr")) + sorted(root.glob("*/*.hdr")):
                env, _ = read_environment(path)
                envs.append((path.stem, env))
        finally:
            logger.setLevel(level)
    if not envs:
        d = sphere.latlong_texel_directions(256, 128)
        sky = 0.3 + 0.7 * np.clip(d[..., 1:2], 0, 1) * np.array([0.6, 0.8, 1.0]) + 0.05
        envs.append(("analytic", sky.astype(np.float32)))
    return envs


def make_capture(env: np.ndarray, rng: np.random.Generator, *, width: int = 1024, height: int = 768,
                 model: str = "ortho", radius: float | None = None, blur_px: float = 0.0, noise: bool = True,
                 yaw: float = 0.0, samples=(1, 2, 8), centre: tuple[float, float] | None = None) -> dict:
    """Render one frame with a ball placed at random (or at ``centre``); returns the
    8-bit-decoded frame, its linear radiance and the truth (centre, radius, geometry)."""
    from probetool import synth

    cam = synth.Camera(model=model, width=width, height=height, yaw_deg=yaw)
    r = float(radius if radius is not None else rng.uniform(0.06, 0.3) * min(width, height))
    margin = r + 2.0
    cx = rng.uniform(margin, width - margin) if width > 2 * margin else width / 2
    cy = rng.uniform(margin, height - margin) if height > 2 * margin else height / 2
    if centre is not None:
        cx, cy = map(float, centre)
    if model == "perspective":  # on the optical axis, where the outline is exactly a circle
        cx, cy = cam.principal_point
    ball = synth.make_ball(cam, (cx, cy), r)
    radiance, _ = synth.render_radiance(env, cam, ball, supersampling=synth.Supersampling(*samples),
                                        seed_key=(int(rng.integers(1 << 30)),))
    if blur_px > 0:
        import cv2

        radiance = cv2.GaussianBlur(radiance, (0, 0), blur_px)
    lum = radiance @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    x = radiance * np.float32(0.18 / max(float(np.median(lum)), 1e-12))
    if noise:
        x = x + rng.normal(0.0, 1.0, x.shape).astype(np.float32) * np.sqrt(np.clip(x, 0, 1) / 3000.0 + 0.002 ** 2)
    hdr = x.astype(np.float32)  # what a merge of the bracket gives: noisy but unclipped
    x = np.clip(x, 0.0, 1.0)
    srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    frame = np.rint(srgb * 255.0).astype(np.float32) / 255.0
    return {"frame": frame, "hdr": hdr, "radiance": radiance, "camera": cam, "ball": ball,
            "truth": (float(cx), float(cy), float(ball.radius_px))}


def hough_peer(frame: np.ndarray, min_r: float, max_r: float):
    """The peer: OpenCV's HOUGH_GRADIENT_ALT on the full-resolution 8-bit frame, best circle."""
    import cv2

    gray = cv2.cvtColor((frame * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)
    gray = cv2.GaussianBlur(gray, (0, 0), 1.0)
    c = cv2.HoughCircles(gray, cv2.HOUGH_GRADIENT_ALT, dp=1.5, minDist=min_r, param1=300, param2=0.8,
                         minRadius=int(min_r), maxRadius=int(max_r))
    if c is None:
        c = cv2.HoughCircles(gray, cv2.HOUGH_GRADIENT, dp=1, minDist=min_r, param1=100, param2=30,
                             minRadius=int(min_r), maxRadius=int(max_r))
    if c is None:
        return None
    x, y, r = c.reshape(-1, 3)[0]
    return float(x) + 0.5, float(y) + 0.5, float(r)


def detection_cases(quick: bool, model: str = "ortho") -> list[dict]:
    rng = np.random.default_rng(20261213 if model == "ortho" else 7)
    envs = environments()
    n = (12 if quick else 40) if model == "ortho" else (6 if quick else 18)
    cases = []
    for k in range(n):
        name, env = envs[k % len(envs)]
        blur = float(rng.choice([0.0, 0.0, 0.7, 1.5]))
        cases.append({"env": name, "capture": make_capture(env, rng, blur_px=blur, model=model), "blur": blur})
    return cases


SIZE_RANGE_PX = (100.0, 1500.0)
"""The issue's ball sizes (diameters, pixels) for the size-range table."""


def size_range_cases(quick: bool) -> list[dict]:
    """Captures over the issue's ball sizes: diameter log-uniform in SIZE_RANGE_PX, in a 4:3 frame
    whose height is max(768, 1.3 × diameter), at random positions, with the same environments,
    blur and noise as :func:`detection_cases`."""
    rng = np.random.default_rng(20261214)
    envs = environments()
    cases = []
    for k in range(12 if quick else 40):
        name, env = envs[k % len(envs)]
        blur = float(rng.choice([0.0, 0.0, 0.7, 1.5]))
        diameter = float(np.exp(rng.uniform(*np.log(SIZE_RANGE_PX))))
        height = int(max(768, np.ceil(1.3 * diameter / 8) * 8))
        cases.append({"env": name, "blur": blur, "capture": make_capture(env, rng, width=height * 4 // 3, height=height,
                                                                         radius=diameter / 2, blur_px=blur)})
    return cases


ABLATION = ("edge points only (no rim-step model), 8-bit", "edge points only (no rim-step model), HDR")


def _detect_rows(cases: list[dict], names: tuple[str, ...], ablation: tuple[str, ...] = ABLATION) -> dict:
    """Errors per method: ``names`` = (8-bit, HDR[, peer]); ``ablation`` the same detector
    without the final blurred-step rim model (the previous method), side by side. Each
    detection is also kept in ``case["found"][encoding, step_model]`` (the sensitivity row
    reuses the unperturbed HDR ones), its (centre, radius) uncertainty in ``case["uncertainty"]``
    and its clipped-background fraction in ``case["clipped"]``."""
    from probetool import ball_detect

    rows = {n: [] for n in (*names[:2], *ablation, *names[2:])}
    for case in cases:
        cap = case["capture"]
        cx, cy, r = cap["truth"]
        runs = [(names[0], cap["frame"], "display", True), (names[1], cap["hdr"], "linear", True)]
        runs += [(n, img, enc, False) for n, img, enc in zip(ablation, (cap["frame"], cap["hdr"]), ("display", "linear"))]
        for name, image, encoding, step_model in runs:
            t0 = time.perf_counter()
            try:
                det = ball_detect.detect_ball(image, encoding=encoding, step_model=step_model)
                found = (det.circle.cx, det.circle.cy, det.circle.r)
                spread = (det.center_uncertainty_px, det.radius_uncertainty_px)
                clipped = det.clipped_background_fraction
            except ProbeError:  # a miss counts as a miss, not a crash of the benchmark
                found, spread, clipped = None, (None, None), None
            rows[name].append(_errors(found, cx, cy, r, time.perf_counter() - t0))
            case.setdefault("found", {})[encoding, step_model] = found
            case.setdefault("uncertainty", {})[encoding, step_model] = spread
            case.setdefault("clipped", {})[encoding, step_model] = clipped
        if len(names) > 2:
            t1 = time.perf_counter()
            frame = cap["frame"]
            peer = hough_peer(frame, max(8.0, 0.03 * min(frame.shape[:2])), 0.55 * min(frame.shape[:2]))
            rows[names[2]].append(_errors(peer, cx, cy, r, time.perf_counter() - t1))
    return rows


FLOOR = ("probetool, rim-step stage from the true circle, 8-bit frame", "probetool, rim-step stage from the true circle, HDR")


def _floor_groups(groups: list[tuple[list[dict], dict]]) -> tuple[list[tuple[list[dict], dict]], int]:
    """The detector's last stage (:func:`~probetool.rim_step.rim_step_circle`) started on each
    capture's true circle instead of its edge-point circle, 8-bit and HDR: what the rim-step model
    gives when every earlier stage is perfect. Returns the groups of ``groups`` (cases, rows per
    ``FLOOR`` name) reduced to the captures where the model could be fitted on both, and how many
    captures were dropped."""
    from probetool.circle_fit import Circle
    from probetool.rim_step import rim_step_circle

    out, dropped = [], 0
    for cases, _ in groups:
        kept, rows = [], {n: [] for n in FLOOR}
        for case in cases:
            cap = case["capture"]
            cx, cy, r = cap["truth"]
            errors = []
            for image, encoding in ((cap["frame"], "display"), (cap["hdr"], "linear")):
                refined = rim_step_circle(image, Circle(cx, cy, r), encoding)
                if refined is None:
                    break
                c = refined[0]
                errors.append(_errors((c.cx, c.cy, c.r), cx, cy, r, 0.0))  # not timed: not a method
            if len(errors) < 2:
                dropped += 1
                continue
            kept.append(case)
            for name, e in zip(FLOOR, errors):
                rows[name].append(e)
        out.append((kept, rows))
    return out, dropped


PHOTOMETRIC = ("probetool, HDR + photometric outline (calibrate-reflectance auto)",
               "probetool, HDR + photometric outline, detected circle kept where the calibration refuses")


def _photometric_rows(cases: list[dict]) -> tuple[dict, dict]:
    """Detection refined by the reflectance calibration's photometric outline correction.

    The path of ``probetool crop --camera perspective --calibrate-reflectance auto`` with the
    capture's true focal length: :func:`~probetool.ball_detect.detect_ball` on the HDR frame,
    :func:`~probetool.unwrap.image_geometry` (line of sight fitted to the inlier edge points),
    :func:`~probetool.unwrap.calibrate_reflectance` on the whole frame, then the geometry's outline
    moved by its ``geometry_correction_px`` (dx, dy, dr) through
    :func:`~probetool.unwrap.shifted_geometry`, as the command reports it. Where the calibration
    refuses (too few rim pixels reflect the frame, disagreeing rim, unphysical R) the command
    fails: a miss in the first row, the uncorrected detection in the second. Time: detection +
    calibration. Returns (rows, counts of refusals by reason and of corrections applied).
    """
    from probetool import ball_detect, unwrap
    from probetool.image import HDRImage

    rows = {n: [] for n in PHOTOMETRIC}
    counts = {"corrected": 0, "refused": {}, "correction_px": [], "samples": [], "radius_ran": [], "radius_refused": []}
    for case in cases:
        cap = case["capture"]
        cx, cy, r = cap["truth"]
        cam = cap["camera"]
        t0 = time.perf_counter()
        try:
            det = ball_detect.detect_ball(cap["hdr"], encoding="linear")
        except ProbeError:  # a detection miss is a miss of both rows
            for name in PHOTOMETRIC:
                rows[name].append(_errors(None, cx, cy, r, time.perf_counter() - t0))
            continue
        c = det.circle
        detected = (c.cx, c.cy, c.r)
        try:
            image = HDRImage(pixels=cap["hdr"], metadata={})
            geom = unwrap.image_geometry(image, det, "perspective", focal_mm=cam.focal_mm, sensor_mm=cam.sensor_mm)
            cal = unwrap.calibrate_reflectance(image.rgb(), geom, focal_px=geom.focal_px, edge_px=unwrap.EDGE_PX)
            unwrap.physical_reflectance(cal.reflectance)
            dx, dy, dr = cal.geometry_correction_px
            corrected = unwrap.shifted_geometry(geom, dx, dy, dr).circle  # what the command reports
            found = (corrected.cx, corrected.cy, corrected.r)
            counts["corrected"] += 1
            counts["correction_px"].append(float(np.hypot(dx, dy)))
            counts["samples"].append(cal.samples)
            counts["radius_ran"].append(r)
        except ProbeError as exc:
            found = None
            reason = _refusal_reason(str(exc))
            counts["refused"][reason] = counts["refused"].get(reason, 0) + 1
            counts["radius_refused"].append(r)
        seconds = time.perf_counter() - t0
        rows[PHOTOMETRIC[0]].append(_errors(found, cx, cy, r, seconds))
        rows[PHOTOMETRIC[1]].append(_errors(found or detected, cx, cy, r, seconds))
    return rows, counts


def _photometric_text(hdr: list, photo_rows: dict, counts: dict, cases: list[dict]) -> str:
    """The measured verdict on the photometric refinement: per capture where it ran, and overall."""
    from probetool import unwrap

    n = len(cases)
    cam = cases[0]["capture"]["camera"]
    gamma = float(np.arctan(np.hypot(cam.width, cam.height) / 2.0 / cam.focal_px))
    base = np.array(hdr)
    strict, kept = np.array(photo_rows[PHOTOMETRIC[0]]), np.array(photo_rows[PHOTOMETRIC[1]])
    ran = np.isfinite(strict[:, 0])
    refused = ", ".join(f"{v} × {k}" for k, v in sorted(counts["refused"].items())) or "none"
    text = (f"The calibration corrected the outline on {counts['corrected']} of {n} captures "
            f"(refused: {refused}; it needs rim pixels, {unwrap.EDGE_PX:g} px or more inside the outline, that "
            f"reflect the frame's own field of view: with this lens the frame's half-diagonal is γ = "
            f"{np.degrees(gamma):.1f}°, so only about the outer r·γ²/8 ≈ {100 * gamma ** 2 / 8:.1f} % of r)")
    if counts["samples"]:
        text += (f"; where it ran it used {int(np.median(counts['samples']))} rim pixels at the median and moved the "
                 f"centre by {np.median(counts['correction_px']):.3f} px at the median")
    text += ". "
    for key, label in (("radius_ran", "It ran on balls of r"), ("radius_refused", "It refused on r")):
        if counts[key]:
            text += f"{label} = {', '.join(f'{v:.0f}' for v in sorted(counts[key]))} px. "
    if ran.any():
        b, c = base[ran], strict[ran]
        better_c = int(np.count_nonzero(c[:, 0] < b[:, 0]))
        better_r = int(np.count_nonzero(c[:, 1] < b[:, 1]))
        text += (f"On those {int(ran.sum())} captures, detection alone → corrected: centre error median "
                 f"{np.median(b[:, 0]):.3f} → {np.median(c[:, 0]):.3f} px (max {b[:, 0].max():.3f} → {c[:, 0].max():.3f}), "
                 f"radius error median {np.median(b[:, 1]):.3f} → {np.median(c[:, 1]):.3f} % "
                 f"(max {b[:, 1].max():.3f} → {c[:, 1].max():.3f}); the correction reduced the centre error on "
                 f"{better_c} and the radius error on {better_r} of them. ")
    stats = [(_stats(base[:, k]), _stats(kept[:, k])) for k in (0, 1)]
    clearly = all(new[0] < 0.8 * old[0] and new[1] < 0.8 * old[1] for old, new in stats)
    if clearly:
        text += ("Over all captures (detected circle kept where the calibration refuses) the corrected outline is "
                 "clearly better: median and p95 of both centre and radius error at least 20 % lower. Detection "
                 "defaults are unchanged: the correction needs a linear HDR frame, the focal length and rim pixels "
                 "that reflect the frame.")
    else:
        text += ("Over all captures (detected circle kept where the calibration refuses) the corrected outline is "
                 "not clearly better (criterion: median and p95 of both centre and radius error at least 20 % lower), "
                 "so detection defaults are unchanged.")
    return text


def _refusal_reason(message: str) -> str:
    if "usable" in message or "no ball pixel" in message:
        return "too few rim pixels reflect the frame"
    if "does not match" in message:
        return "rim disagrees with the direct view"
    if "not physical" in message:
        return "unphysical reflectance"
    return message.split(":")[0][:60]


def truth_check(cases: list[dict]) -> list[str]:
    """Where the inward radius bias comes from, measured: (1) balls in a *uniform* environment
    (the rim a pure 0.65 step) tell whether truth and detector share the pixel convention and
    whether a locator is biased on a pure step; (2) the textured captures refined from their
    *exact* circle tell how far the visible rim sits from the true silhouette."""
    from probetool import ball_detect as bd
    from probetool import rim_step
    from probetool.circle_fit import Circle
    from probetool.errors import ProcessingError

    lines = ["| capture | start | locator | radius err (px) | centre err (px) |", "|---|---|---|---:|---:|"]
    env = np.ones((64, 128, 3), np.float32)
    for noise in (False, True):
        for radius, blur in ((50.0, 0.0), (150.0, 0.0), (50.0, 0.7), (150.0, 1.5)):
            cap = make_capture(env, np.random.default_rng(1), width=480, height=360, radius=radius, blur_px=blur,
                               noise=noise)
            cx, cy, r = cap["truth"]
            start = Circle(cx + 0.4, cy - 0.3, r + 0.5)
            edges = bd.refine_circle(cap["hdr"], start, step_model=False).circle
            step = rim_step.refine_rim_step(cap["hdr"], start)[0]
            for name, c in (("edge points", edges), ("rim-step model", step)):
                lines.append(f"| uniform environment{', with the benchmark noise' if noise else ''}, r = {radius:.0f} px, "
                             f"blur {blur} px | truth + (0.4, −0.3, +0.5) px | "
                             f"{name} | {c.r - r:+.3f} | {np.hypot(c.cx - cx, c.cy - cy):.3f} |")
    for name, step_model in (("edge points", False), ("rim-step model", True)):
        signed, centre = [], []
        for case in cases:
            cx, cy, r = case["capture"]["truth"]
            try:
                if step_model:
                    c = rim_step.refine_rim_step(case["capture"]["hdr"], Circle(cx, cy, r))[0]
                else:
                    c = bd.refine_circle(case["capture"]["hdr"], Circle(cx, cy, r), step_model=False).circle
            except ProcessingError:
                continue
            signed.append(100.0 * (c.r - r) / r)
            centre.append(np.hypot(c.cx - cx, c.cy - cy))
        lines.append(f"| the {len(cases)} textured captures (HDR), median over {len(signed)} | exact truth | {name} | "
                     f"{np.median(signed):+.3f} % of r (signed) | {np.median(centre):.3f} |")
    return lines


def _table(rows: dict) -> tuple[list[str], dict]:
    lines = ["| method | centre err median (px) | p95 (px) | radius err median (%) | p95 (%) | misses | time median (s) |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    summary = {}
    for name, data in rows.items():
        arr = np.array(data)
        ce, re, dt = arr[:, 0], arr[:, 1], arr[:, 2]
        misses = int(np.count_nonzero(~np.isfinite(ce) | (ce > 0.5 * 46)))
        cm, cp = _stats(ce)
        rm, rp = _stats(re)
        summary[name] = (cm, rm, float(np.median(dt)))
        lines.append(f"| {name} | {cm:.3f} | {cp:.3f} | {rm:.3f} | {rp:.3f} | {misses} | {np.median(dt):.3f} |")
    return lines, summary


TARGETS = (0.25, 1.0, 0.2, 0.5)
"""The issue's targets: centre error (px) at the median and p95, radius error (%) at the median and p95."""


def _pooled(groups: list[tuple[list[dict], dict]], name: str) -> tuple[list[dict], list[tuple]]:
    """Every case of ``groups`` (sets of (cases, rows per method)) and its row of method ``name``."""
    return [c for cases, _ in groups for c in cases], [row for _, rows in groups for row in rows[name]]


def _conditions_table(groups: list[tuple[list[dict], dict]], names: tuple[str, str]) -> list[str]:
    """The probetool rows of every detection set pooled, then split by defocus blur and, at the largest
    blur, by ball radius: where the targets are met and where not."""
    pooled = {n: _pooled(groups, n)[1] for n in names}
    cases = _pooled(groups, names[0])[0]
    blur, radius = np.asarray([c["blur"] for c in cases]), np.asarray([c["capture"]["truth"][2] for c in cases])
    top = blur.max()
    splits = [(f"blur {b:g} px", blur == b) for b in np.unique(blur)]
    splits += [(f"blur {top:g} px, r < 150 px", (blur == top) & (radius < 150)),
               (f"blur {top:g} px, r ≥ 150 px", (blur == top) & (radius >= 150)), ("all", np.ones_like(blur, bool))]
    lines = ["| frames | captures | centre err median (px) | p95 (px) | radius err median (%) | p95 (%) | "
             "over 1 px | over 0.5 % | targets met |", "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for n in names:
        arr = np.asarray(pooled[n])
        for label, sel in splits:
            ce, re = arr[sel, 0], arr[sel, 1]
            stats = (*_stats(ce), *_stats(re))
            met = sum(v <= t for v, t in zip(stats, TARGETS))
            lines.append(f"| {n.removeprefix('probetool, ')} | {label} ({sel.sum()}) | {stats[0]:.3f} | {stats[1]:.3f} | "
                         f"{stats[2]:.3f} | {stats[3]:.3f} | {np.count_nonzero(ce > 1.0)} | "
                         f"{np.count_nonzero(re > 0.5)} | {met} of 4 |")
    return lines


def bootstrap_intervals(errors: np.ndarray, resamples: int = 2000, level: float = 0.9,
                        seed: int = 0) -> tuple[tuple[float, float], tuple[float, float]]:
    """``level`` intervals of the median and the 95th percentile of ``errors`` by the percentile
    bootstrap over its entries (Efron & Tibshirani, *An Introduction to the Bootstrap*, 1993,
    ch. 13): how far the table's statistics could move with another draw of as many captures."""
    errors = np.asarray(errors, float)
    picks = errors[np.random.default_rng(seed).integers(0, errors.size, (resamples, errors.size))]
    with np.errstate(invalid="ignore"):  # resamples with misses: inf − inf
        stats = np.stack([np.median(picks, axis=1), np.percentile(picks, 95, axis=1)])
        stats = np.where(np.isnan(stats), np.inf, stats)
        tails = 50.0 * (1.0 - level)
        low, high = np.percentile(stats, [tails, 100.0 - tails], axis=1)
    low, high = (np.where(np.isnan(v), np.inf, v) for v in (low, high))
    return (float(low[0]), float(high[0])), (float(low[1]), float(high[1]))


def _pooled_uncertainty(groups: list[tuple[list[dict], dict]], names: tuple[str, str]) -> str:
    """The sampling uncertainty of the "all" rows of :func:`_conditions_table`, as a sentence."""
    parts = []
    for n in names:
        arr = np.asarray(_pooled(groups, n)[1])
        items = []
        for column, unit, what in ((0, "px", "centre"), (1, "%", "radius")):
            (m_lo, m_hi), (p_lo, p_hi) = bootstrap_intervals(arr[:, column])
            median, p95 = _stats(arr[:, column])
            items.append(f"{what} median {median:.3f} [{m_lo:.3f}, {m_hi:.3f}] {unit}, "
                         f"p95 {p95:.2f} [{p_lo:.2f}, {p_hi:.2f}] {unit}")
        parts.append(f"{n.removeprefix('probetool, ')}: " + "; ".join(items))
    return ("Sampling uncertainty of the pooled rows (percentile bootstrap over the captures, 2000 resamples, "
            "90 % intervals): " + "; ".join(parts) + ". A target is clearly met or missed only where its interval "
            "lies wholly on one side of it.")


def _average_ranks(values: np.ndarray) -> np.ndarray:
    """Ranks 0…n−1 of ``values``, tied values sharing the mean of their ranks."""
    _, tie_group, counts = np.unique(np.asarray(values, float), return_inverse=True, return_counts=True)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    return (first + 0.5 * (counts - 1))[tie_group]


def rank_correlation(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman's ρ: the correlation of the ranks of ``a`` and ``b`` (ties share their mean rank;
    NaN when either is constant)."""
    ra, rb = _average_ranks(a), _average_ranks(b)
    if np.ptp(ra) == 0 or np.ptp(rb) == 0:
        return float("nan")
    return float(np.corrcoef(ra, rb)[0, 1])


def _uncertainty_calibration(groups: list[tuple[list[dict], dict]], names: tuple[str, str]) -> str:
    """How well the detections' reported uncertainties (``center_uncertainty_px``,
    ``radius_uncertainty_px``) predict their centre and radius errors over every capture of
    ``groups``, as a sentence."""
    parts = []
    for what, index in (("centre", 0), ("radius", 1)):
        for n, encoding in zip(names, ("display", "linear")):
            pairs = []
            for case, row in zip(*_pooled(groups, n)):
                error = row[0] if index == 0 else row[1] / 100.0 * case["capture"]["truth"][2]  # % → px
                spread = case["uncertainty"][encoding, True][index]
                if np.isfinite(error) and spread is not None:
                    pairs.append((error, spread))
            errors, spreads = np.asarray(pairs).T
            within = ", ".join(f"{100 * np.mean(errors <= k * spreads):.0f} % within {k}×" for k in (1, 2, 3))
            parts.append(f"{what}, {n.removeprefix('probetool, ')} ({errors.size} detections): rank correlation "
                         f"with the error {rank_correlation(errors, spreads):.2f}, error / uncertainty median "
                         f"{np.median(errors / spreads):.2f}, {within}")
    from probetool.rim_step import BLUR_SPREAD

    return ("Reported uncertainties (`center_uncertainty_px` and `radius_uncertainty_px`: the sector jackknife "
            f"of the final edge points and the circle's shift for a {100 * BLUR_SPREAD:.0f} % error of the rim's "
            "blur width, in quadrature) against the true errors, over the same captures: " + "; ".join(parts)
            + ". Were the errors Gaussian and the uncertainty their RMS (the centre's: of an isotropic 2-D "
            "error), 63 %, 98 % and 99.99 % of centre errors (Rayleigh: 1 − exp(−k²)) and 68 %, 95 % and 99.7 % "
            "of radius errors would lie within 1×, 2× and 3×.")


def _clipping_text(groups: list[tuple[list[dict], dict]], name: str) -> str:
    """The 8-bit detections (method ``name``) split by the clipped-background warning of
    :func:`~probetool.ball_detect.note_clipped_background`."""
    from probetool.ball_detect import CLIPPED_BACKGROUND_WARN

    cases, rows = _pooled(groups, name)
    values = [c["clipped"]["display", True] for c in cases]
    fraction = np.array([np.nan if v is None else v for v in values], dtype=float)
    radius = np.array([row[1] for row in rows])
    warned = fraction >= CLIPPED_BACKGROUND_WARN
    parts = []
    for label, sel in (("warned", warned), ("not warned", ~warned)):
        if sel.any():
            parts.append(f"{label} {sel.sum()}: radius error median {np.median(radius[sel]):.3f} %, "
                         f"{np.count_nonzero(radius[sel] > TARGETS[3])} over {TARGETS[3]:g} %")
    return (f"Clipped background (8-bit frames): the detector warns when the background beside at least "
            f"{100 * CLIPPED_BACKGROUND_WARN:.0f} % of the rim is clipped, where the rim-step model has only the ball's "
            "side of the step; " + "; ".join(parts) + ".")


def _errors(found, cx: float, cy: float, r: float, seconds: float) -> tuple[float, float, float]:
    if found is None:
        return np.inf, np.inf, seconds
    return float(np.hypot(found[0] - cx, found[1] - cy)), 100.0 * abs(found[2] - r) / r, seconds


def _stats(errors: np.ndarray) -> tuple[float, float]:
    """Median and 95th percentile; a miss is an infinite error, so a statistic that reaches one is inf."""
    with np.errstate(invalid="ignore"):  # interpolating between two misses: inf − inf
        stats = np.median(errors), np.percentile(errors, 95)
    return tuple(float(np.inf) if np.isnan(v) else float(v) for v in stats)


def run(quick: bool, out_dir: Path) -> str:
    out_dir = Path(out_dir)
    cases = detection_cases(quick)
    names = ("probetool, 8-bit frame", "probetool, HDR (as after merge)", "OpenCV HoughCircles, 8-bit frame")
    rows = _detect_rows(cases, names)
    size_cases = size_range_cases(quick)
    size_rows = _detect_rows(size_cases, names, ablation=())
    persp_cases = detection_cases(quick, "perspective")
    persp_rows = _detect_rows(persp_cases, ("probetool, 8-bit frame", "probetool, HDR (as after merge)"), ablation=())
    photo_rows, photo_counts = _photometric_rows(persp_cases)

    check = truth_check(cases)
    stability = _stability(cases[:4] if quick else cases + size_cases + persp_cases)
    big = _timing_24mp(quick)
    unwrap_rows = _unwrap_accuracy(quick)

    lines = ["## crop", "",
             f"Ball detection on {len(cases)} `synth` captures (1024×768, ortho ball r = 46…230 px at random "
             "positions, environments: the shared CC0/probe lat-long maps, defocus blur σ ∈ {0, 0.7, 1.5} px, "
             "shot + read noise, then either sRGB 8-bit (one bracket) or kept linear and unclipped (a merged HDR)). "
             "Truth: the exact outline from `synth` (pixel centres at j + ½ in both). A miss (no ball found) "
             "counts as an infinite error, a wrong object with its own (large) error. The 8-bit frame is detected "
             "with `encoding=\"display\"` (sRGB decoded, clipped samples censored in the rim-step fit). The "
             "*edge points only* rows are the same detector without its final blurred-step rim model (the "
             "previous method), run side by side.", "",
             ]
    table, summary = _table(rows)
    lines += table
    radii = [c["capture"]["truth"][2] for c in size_cases]
    lines += ["", f"The same over the issue's ball sizes: {len(size_cases)} captures with diameters "
              f"{SIZE_RANGE_PX[0]:.0f}–{SIZE_RANGE_PX[1]:.0f} px (log-uniform; here r = {min(radii):.0f}…{max(radii):.0f} px), "
              "each in a 4:3 frame of height max(768, 1.3 × diameter) px, balls anywhere in it (some within a few "
              "pixels of its edge):", ""]
    lines += _table(size_rows)[0]
    persp_table, persp_summary = _table({**persp_rows, **photo_rows})
    lines += ["", f"The same on {len(persp_cases)} perspective captures (50 mm on 36 mm, ball on the optical axis "
              "so that its outline is exactly a circle; here, unlike `synth`'s orthographic ball in a pinhole "
              "background, the rim reflects exactly what lies beside it, as in a real photograph), with the "
              "photometric outline correction of the reflectance calibration as a detection refinement "
              "(last two rows):", ""]
    lines += persp_table
    lines += ["", _photometric_text(persp_rows["probetool, HDR (as after merge)"], photo_rows, photo_counts, persp_cases)]
    total = len(cases) + len(size_cases) + len(persp_cases)
    lines += ["", f"All {total} captures of the three sets above by condition (blur as rendered, before the pixel "
              "footprint; the last column counts the four targets met).", ""]
    pooled = [(cases, rows), (size_cases, size_rows), (persp_cases, persp_rows)]
    lines += _conditions_table(pooled, names[:2])
    floor, dropped = _floor_groups(pooled)
    lines += ["", f"The same captures with the detector's last stage alone, the rim-step model started on the true "
              f"circle instead of the edge-point circle, as if every earlier stage were perfect ({total - dropped} "
              f"captures; on {dropped} the model could not be fitted on one of the two images and the start would be "
              "kept). What the detector misses beyond these rows is the earlier stages' (the start); what these "
              "rows miss is the rim model's.", ""]
    lines += _conditions_table(floor, FLOOR)
    lines += ["", _pooled_uncertainty(pooled, names[:2])]
    lines += ["", _uncertainty_calibration(pooled, names[:2])]
    lines += ["", _clipping_text(pooled, names[0])]
    ratio = summary[names[0]][2] / max(summary[names[2]][2], 1e-9)
    lines += ["", f"Speed ratio probetool / OpenCV Hough (median time, same run): {ratio:.2f}×. "
              f"Targets: centre ≤ {TARGETS[0]:g} px and radius ≤ {TARGETS[2]:g} % at the median, "
              f"≤ {TARGETS[1]:g} px / {TARGETS[3]:g} % at p95.", ""]
    lines += ["Where the inward radius bias comes from (pixel convention, pure-step bias, and the rim seen "
              "from the exact circle):", ""] + check + [
              "", "The pixel convention is shared (edge points land on the truth of a pure step). On the textured "
              "maps the edge points end inside the silhouette even when started *on the exact circle* (the "
              "second-last row): the outermost fraction of a pixel "
              "of a mirror ball reflects directions within a few degrees of the grazing ray (an angle α at depth "
              "δ = r·α²/8), which in these maps is often as dark as, or darker than, the background beside the ball, "
              "so the strongest edge is the first bright reflected feature, a few tenths of a pixel inside the "
              "silhouette, and that depth grows with r (a bias in per cent, not in pixels). The same happens in "
              "the perspective captures, where the rim reflects exactly what lies beside it. The rim-step model, "
              "which fits the step itself, removes most of that (last row). The rim-step model (one start, "
              "as the table runs it) is biased on a pure step where the edge points stay within 0.07 px, and the bias "
              "follows the blur width σ it is given: its window reaches only a fraction of a pixel inside the rim, so "
              "it fits mostly the step's outer tail, and a σ that is too large puts the step inward, one too small "
              "outward (noise-free, r = 150 px, blur 1.5 px: +0.82, +0.25, −0.09, −0.36 px at σ = 1.3, 1.5, 1.6, "
              "1.7; zero near √(1.5² + 0.5²) = 1.58, the pixel footprint and bilinear sampling adding about 0.5 px). "
              "σ is taken from the sharpest quarter of the profiles, because reflected detail and noise only widen "
              "an edge: on the textured and noisy captures this is what cut the inward bias (the median profile "
              "overstated σ by 0.2–1 px), but on a noise-free pure step it can fall below the true width (1.40 from "
              "this start: the +0.74 px above). A window symmetric about the rim is insensitive to σ on pure steps "
              "and a fixed window with a maximum-likelihood σ is unbiased there (±0.03 px), but both were worse on "
              "the textured maps, so the detector keeps the short inner window.", ""]
    lines += [f"Sensitivity: {stability['n']} HDR captures above, each detected again on {stability['copies']} copies "
              f"multiplied by 1 + {stability['relative']:g}·N(0, 1) per sample. The centre moves by "
              f"{stability['median']:.4f} px at the median, {stability['p90']:.3f} px at p90 and {stability['max']:.3f} px "
              f"at most; {stability['moved']} captures move by more than 0.05 px (discrete choices inside the "
              "detector: which profiles set the blur estimate and the rim line, the best of the rim-step "
              "starts). Per-capture differences of that size between two versions of the detector are not "
              "evidence either way.", ""]
    lines += [f"24 MP frame (6000×4000, ball r = {big['r']:.0f} px): detection {big['seconds']:.3f} s wall, "
              f"{big['cpu']:.3f} s CPU (median of {big['repeats']}; load average {_load():.1f} on this machine), centre error {big['centre_err']:.3f} px, radius error "
              f"{big['radius_err_pct']:.3f} %. Target ≤ 0.5 s. OpenCV HoughCircles (the peer above) on the same frame, "
              f"same run: {big['peer_seconds']:.2f} s wall, centre error {big['peer_centre_err']:.1f} px (time ratio "
              f"probetool / peer {big['seconds'] / big['peer_seconds']:.3f}).", ""]
    lines += ["Unwrap error against the true environment (relative RMSE over valid texels of a 256² "
              "mirror-ball map, truth circle given):", "",
              "| capture | model | rel. RMSE per texel | median rel. error | rel. RMSE of 8×8 block means | valid fraction of disc | time (s) |",
              "|---|---|---:|---:|---:|---:|---:|"]
    for row in unwrap_rows:
        lines.append(f"| {row['capture']} | {row['model']} | {row['rmse']:.4f} | {row['median']:.4f} | "
                     f"{row['block_rmse']:.4f} | {row['valid']:.3f} | {row['seconds']:.3f} |")
    lines += ["", "Per-texel errors are dominated by the photo being a low-pass view of the map (a ball "
              "pixel spans several environment texels, most near the rim); block means remove that."]
    plot = _plot({**rows, **{f"perspective: {k}": v for k, v in (("probetool, HDR", persp_rows[names[1]]),
                                                                     ("HDR + photometric outline", photo_rows[PHOTOMETRIC[1]]))}},
                 out_dir)
    if plot:
        lines += ["", f"Plot: `{plot.name}` (time against centre error per capture)."]
    lines += ["", f"Command: `{COMMAND}`" + (" (quick)" if quick else "")]
    return "\n".join(lines) + "\n"


def _stability(cases: list[dict], copies: int = 2, relative: float = 1e-6) -> dict:
    """Spread (max − min) of the detected centre over each HDR capture and ``copies`` copies of it
    multiplied by (1 + relative·N(0, 1)): how much of a per-capture difference is chaos."""
    from probetool import ball_detect

    spreads = []
    for k, case in enumerate(cases):
        hdr = case["capture"]["hdr"].astype(np.float32)
        rng = np.random.default_rng(k)
        centres = []
        for c in range(copies + 1):
            if c == 0 and ("linear", True) in case.get("found", {}):  # detected unperturbed already
                found = case["found"]["linear", True]
                centres.append(found[:2] if found is not None else (np.inf, np.inf))
                continue
            image = hdr if c == 0 else (hdr * (1.0 + relative * rng.standard_normal(hdr.shape))).astype(np.float32)
            try:
                circle = ball_detect.detect_ball(image).circle
                centres.append((circle.cx, circle.cy))
            except ProbeError:
                centres.append((np.inf, np.inf))
        centres = np.asarray(centres)
        found = np.isfinite(centres[:, 0])
        if found.all():
            spreads.append(np.linalg.norm(centres[:, None] - centres[None], axis=2).max())  # largest pairwise distance
        else:  # missed on every copy: no spread; on some: unbounded
            spreads.append(0.0 if not found.any() else np.inf)
    spreads = np.asarray(spreads)
    return {"n": len(cases), "copies": copies, "relative": relative, "median": float(np.median(spreads)),
            "p90": float(np.percentile(spreads, 90)), "max": float(spreads.max()),
            "moved": int(np.count_nonzero(spreads > 0.05))}


def _load() -> float:
    import os

    try:
        return os.getloadavg()[0]
    except OSError:
        return float("nan")


def _timing_24mp(quick: bool) -> dict:
    from probetool import ball_detect
    from probetool.synth import Camera, Supersampling, make_ball, render_radiance

    envs = environments()
    env = envs[0][1]
    cam = Camera(model="ortho", width=6000, height=4000)
    ball = make_ball(cam, (3210.3, 1890.6), 812.4)
    radiance, _ = render_radiance(env, cam, ball, supersampling=Supersampling(1, 1, 4))
    frame = np.clip(radiance / (4.0 * float(np.median(radiance))), 0, 1).astype(np.float32)
    times, cpu = [], []
    det = None
    for _ in range(1 if quick else 3):
        t, c0 = time.perf_counter(), time.process_time()
        det = ball_detect.detect_ball(frame)  # linear (a merged HDR's scale)
        times.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c0)
    c = det.circle
    t = time.perf_counter()  # OpenCV's Hough on the same frame, same run: a ratio that survives a slower machine
    peer = hough_peer(frame, 0.03 * 4000, 0.55 * 4000)
    peer_seconds = time.perf_counter() - t
    return {"r": ball.radius_px, "seconds": float(np.median(times)), "cpu": float(np.median(cpu)), "repeats": len(times),
            "peer_seconds": peer_seconds, "peer_centre_err": _errors(peer, 3210.3, 1890.6, ball.radius_px, 0.0)[0],
            "centre_err": float(np.hypot(c.cx - 3210.3, c.cy - 1890.6)),
            "radius_err_pct": 100.0 * abs(c.r - ball.radius_px) / ball.radius_px}


def unwrap_error(env: np.ndarray, cap: dict, model: str, size: int = 256) -> dict:
    """Relative RMSE of the unwrapped map against the environment seen in each texel's direction."""
    from probetool import sphere, unwrap
    from probetool.circle_fit import Circle
    from probetool.sampling import sample_latlong

    cam, ball = cap["camera"], cap["ball"]
    circle = Circle(*cap["truth"])
    if model == "ortho":
        geom = unwrap.ortho_geometry(circle, cam.width, cam.height)
    else:
        geom = unwrap.perspective_geometry(circle, cam.width, cam.height, focal_px=cam.focal_px)
    t = time.perf_counter()
    u = unwrap.unwrap_mirrorball(cap["radiance"], geom, size, reflectance=ball.reflectance)
    seconds = time.perf_counter() - t
    a, b = sphere.disc_pixel_coordinates(size, size)
    d, _ = sphere.mirrorball_to_direction(a, b)
    if model == "perspective":
        d_cam = d @ geom.ball_to_camera.T
    else:
        d_cam = d
    flat = (d_cam @ cam.rotation.T).reshape(-1, 3)
    # sample_latlong hands OpenCV one (N, 1) map, which must stay below 32767 rows
    truth = np.concatenate([sample_latlong(env, flat[i:i + 32000]) for i in range(0, len(flat), 32000)])
    truth = truth.reshape(size, size, -1)
    v = u.valid
    diff = u.pixels[..., :3][v] - truth[v]
    rmse = float(np.sqrt(np.mean(diff ** 2)) / np.sqrt(np.mean(truth[v] ** 2)))
    med = float(np.median(np.abs(diff).mean(axis=1) / np.maximum(truth[v].mean(axis=1), 1e-6)))
    # The photo is a low-pass view of the environment (a ball pixel spans several map texels),
    # so also compare 8×8-texel block means (valid texels only): model and geometry errors
    # survive the averaging, texture aliasing does not.
    b = 8
    k = size // b
    wv = v.astype(np.float64).reshape(k, b, k, b).sum(axis=(1, 3))
    got = (u.pixels[..., :3] * v[..., None]).reshape(k, b, k, b, 3).sum(axis=(1, 3))
    ref = (truth * v[..., None]).reshape(k, b, k, b, 3).sum(axis=(1, 3))
    full = wv == b * b
    block = float(np.sqrt(np.mean((got[full] - ref[full]) ** 2)) / np.sqrt(np.mean(ref[full] ** 2)))
    return {"rmse": rmse, "median": med, "block_rmse": block, "valid": float(u.info["valid_fraction_of_disc"]),
            "seconds": seconds}


def _unwrap_accuracy(quick: bool) -> list[dict]:
    from probetool import synth

    envs = environments()
    name, env = envs[min(1, len(envs) - 1)]
    rows = []
    rng = np.random.default_rng(7)
    for label, model, radius in (("ortho ball", "ortho", 200.0), ("perspective, close", "perspective", 330.0),
                                 ("perspective, far", "perspective", 50.0)):
        cam = synth.Camera(model=model, width=1024, height=768)
        ball = synth.make_ball(cam, cam.principal_point, radius)
        radiance, _ = synth.render_radiance(env, cam, ball, supersampling=synth.Supersampling(1, 3, 8),
                                            seed_key=(int(rng.integers(1 << 30)),))
        cap = {"radiance": radiance, "camera": cam, "ball": ball, "truth": (*cam.principal_point, ball.radius_px)}
        for m in (("ortho",) if model == "ortho" else ("perspective", "ortho")):
            r = unwrap_error(env, cap, m)
            d_over_r = ball.distance_m * 2000.0 / ball.diameter_mm
            rows.append({"capture": f"{label}, r = {radius:.0f} px" + ("" if model == "ortho" else f", D/R = {d_over_r:.1f}")
                         + f" [{name}]", "model": m, **r})
    return rows


def _plot(rows: dict, out_dir: Path) -> Path | None:
    plt = pyplot()
    if plt is None:
        return None
    out_dir.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(9, 4))
    for name, data in rows.items():
        arr = np.array(data)
        ok = np.isfinite(arr[:, 0])
        ax.scatter(arr[ok, 2], np.maximum(arr[ok, 0], 1e-3), label=name, s=14)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("detection time (s)")
    ax.set_ylabel("centre error (px)")
    ax.set_title("crop: ball detection on synth captures")
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8)
    fig.tight_layout()
    path = out_dir / "crop_detection.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
