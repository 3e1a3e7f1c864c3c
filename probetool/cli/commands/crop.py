"""``probetool crop``: find the chrome ball, unwrap it into a mirror-ball map with a validity mask."""

from __future__ import annotations

from pathlib import Path

import click

from probetool.cli.common import ChainState, RunContext, parse_floats, record_output


@click.command("crop")
@click.argument("inputs", nargs=-1, type=click.Path(dir_okay=False))
@click.option("-o", "--output", type=click.Path(), default=None,
              help="Output image (EXR keeps HDR + alpha); a folder when several brackets are cropped.")
@click.option("--circle", "circle_text", metavar="CX,CY,R", default=None,
              help="The ball's silhouette in pixels (pixel centres at +0.5) instead of automatic detection.")
@click.option("--no-refine", is_flag=True, help="Use --circle exactly as given (default: refine it to sub-pixel).")
@click.option("--size", type=click.IntRange(8, 16384), default=None, help="Output map size N×N [default: the ball's diameter].")
@click.option("--margin", type=click.FloatRange(0.0, 100.0), default=0.75, show_default=True, metavar="PX",
              help="Mask this many source pixels inside the rim (the anti-aliased edge mixes in background).")
@click.option("--debug", "debug_png", type=click.Path(dir_okay=False), default=None, metavar="OVERLAY.png",
              help="Write a PNG overlay of the detected circle, edge points and confidence.")
@click.option("--camera", type=click.Choice(["ortho", "perspective"]), default="ortho", show_default=True,
              help="Unwrapping model: parallel view, or exact reflection with the camera at finite distance.")
@click.option("--focal-mm", type=float, default=None,
              help="Focal length (perspective model, and the direct view for --calibrate-reflectance) [default: EXIF FocalLength].")
@click.option("--sensor-mm", type=float, default=None,
              help="Sensor width [default: from EXIF FocalLengthIn35mmFilm].")
@click.option("--ball-mm", type=float, default=None, help="Ball diameter (with --distance-m, instead of the focal length).")
@click.option("--distance-m", type=float, default=None, help="Camera to ball-centre distance.")
@click.option("--reflectance", metavar="R|R,G,B", default="0.65", show_default=True, callback=lambda c, p, v: _reflectance(v),
              help="Chrome reflectance to divide by (at normal incidence with --fresnel), one value or one per channel.")
@click.option("--calibrate-reflectance", "calibrate_text", metavar="X,Y,W,H|auto", default=None,
              help="Measure the reflectance (per channel) instead: compare the ball's rim with the scene seen "
                   "directly in this region (image pixels; 'auto': the whole frame outside the ball). "
                   "Needs a linear HDR image and the focal length.")
@click.option("--fresnel", is_flag=True, help="Schlick Fresnel brightening toward the rim (metal).")
@click.option("--rim-mask", "rim_mask", type=click.FloatRange(0.0, 90.0), default=2.0, show_default=True, metavar="DEG",
              help="Drop directions within DEG of the blind cone (the grazing rim).")
@click.option("--fill", is_flag=True, help="Fill masked directions by smooth inpainting (alpha still marks them).")
@click.option("--two-view", is_flag=True, help="Merge two photos of the ball taken ~90° apart into one lat-long map.")
@click.option("--width", "latlong_width", type=click.IntRange(16, 16384), default=None,
              help="Lat-long width of the --two-view result [default: 2× the larger ball diameter, ≤ 4096].")
def command(inputs, output, circle_text, no_refine, size, margin, debug_png, camera, focal_mm, sensor_mm, ball_mm,
            distance_m, reflectance, calibrate_text, fresnel, rim_mask, fill, two_view, latlong_width):
    """Find the chrome ball in INPUTS and unwrap it into a mirror-ball map.

    Detection is automatic (Hough candidates on the log-luminance gradient, then a
    sub-pixel robust circle fit to radial edge profiles) unless --circle is given. The
    output is a square mirror-ball map (envmap=mirrorball) in the ball's frame, divided
    by the reflectance, with an alpha channel marking the directions the ball really
    shows: the blind cone behind the ball, the grazing rim and parts cut by the frame
    are alpha 0. With --camera perspective every texel is looked up through the exact
    reflection of a camera at finite distance, so the result is the equivalent
    orthographic map. Several INPUTS (a bracket) are cropped with one detection, into
    the folder -o. In a chain without INPUTS, crop the previous stage's image and its
    'brackets' artifact (one detection for all).

    --calibrate-reflectance measures the chrome's reflectance per channel: the camera
    sees the scene around the ball directly, and the ball shows the same directions in
    its outermost pixels (just outside the blind cone). Each such ball pixel is traced
    through the unwrap model and compared with the mean of the direct view over its
    reflected footprint; R is the median ratio (Schlick F0 with --fresnel), after a
    photometric correction of the outline (the rim is so compressed that 0.1 px
    matters). R, its spread and the sample count go to the summary and the metadata.
    It assumes a distant scene (no parallax between camera and ball); pick a smooth,
    unclipped region.

    With --two-view the same camera model (--camera perspective, focal length, distance)
    is used for both views, so each view's blind cone and validity are exact.

    The ball is reported as "ball at X,Y ± U r R ± V px": U and V are standard errors
    of the centre and the radius (center_uncertainty_px, radius_uncertainty_px in
    --json), from the scatter of the rim over its sectors and from how far the circle
    moves when the rim's blur width is taken a little smaller or larger. A soft rim on
    a small ball is the least certain: refocus on the ball or fill more of the frame.
    On an 8-bit frame, a warning says when the background beside half the rim or more
    is clipped (clipped_background_fraction in --json): the rim cannot be located as
    precisely there, so detect on a darker bracket or on the merged HDR image.

    \b
    Examples:
      probetool crop hdr.exr -o ball.exr --debug overlay.png
      probetool crop shot.exr -o ball.exr --camera perspective --focal-mm 85 --sensor-mm 36
      probetool crop frames/*.jpg -o crops/
      probetool crop shot.exr -o ball.exr --calibrate-reflectance 40,30,200,120 --focal-mm 50 --sensor-mm 36
      probetool crop shot.exr -o ball.exr --camera perspective --calibrate-reflectance auto
      probetool crop front.exr side.exr --two-view -o probe_latlong.exr
      probetool crop front.exr side.exr --two-view --camera perspective --focal-mm 35 --sensor-mm 36 -o probe.exr
      probetool synth env.exr -o shots/ crop -o ball.exr
    """
    circle_values = parse_floats(circle_text, 3, "--circle") if circle_text else None
    region = _calibration_region(calibrate_text)
    if calibrate_text is not None:
        source = click.get_current_context().get_parameter_source("reflectance")
        if source is not None and source.name not in ("DEFAULT", "DEFAULT_MAP"):
            raise click.UsageError("--reflectance and --calibrate-reflectance exclude each other")
    camera_options = dict(camera=camera, focal_mm=focal_mm, sensor_mm=sensor_mm, ball_mm=ball_mm, distance_m=distance_m)

    def process(state: ChainState, run: RunContext) -> dict:
        from probetool import ball_detect, unwrap
        from probetool.errors import InputError
        from probetool.image_io import provenance, read_image, write_image

        params = {"camera": camera, "reflectance": unwrap.reflectance_record(reflectance), "fresnel": fresnel, "rim_mask_deg": rim_mask,
                  "margin_px": margin, "fill": fill, "size": size, "circle": circle_values, "refine": not no_refine}
        if two_view:
            if region is not None:
                raise click.UsageError("--two-view calibrates on the whole frame of each view: use "
                                       "--calibrate-reflectance auto")
            params["calibrate_reflectance"] = calibrate_text
            return _two_view(state, run, inputs, output, params, latlong_width, circle_values, camera_options,
                             calibrate=calibrate_text is not None)
        run.require_output(output)
        if inputs:
            images = [read_image(p) for p in inputs]
            reference = images[len(images) // 2]
            brackets = images if len(images) > 1 else []
        elif state.image is not None:
            reference = state.image
            brackets = list(state.artifacts.get("brackets") or [])
        else:
            raise click.UsageError("no input image: name a file, or chain after a stage that produces one")
        h, w = reference.height, reference.width
        for other in brackets:
            if (other.height, other.width) != (h, w):
                raise InputError(f"{other.path}: {other.width}×{other.height} differs from {w}×{h}; brackets must share one frame")

        if calibrate_text is not None and reference.metadata.get("encoding") == "display":
            raise InputError("--calibrate-reflectance needs a linear HDR image (merge the brackets first): "
                             "display-encoded values are not proportional to radiance")
        detection = _detect(reference, circle_values, no_refine)
        geom = unwrap.image_geometry(reference, detection, **camera_options)
        summary = {"ball": detection.summary(), "geometry": geom.to_metadata(),
                   "camera_reflection": unwrap.camera_reflection(geom)}
        calibration = None
        used_reflectance = reflectance
        if calibrate_text is not None:
            calibration, used_reflectance = _calibrate(reference, geom, region, fresnel, margin, focal_mm, sensor_mm)
            summary["reflectance_calibration"] = calibration.to_metadata()
            if any(calibration.geometry_correction_px):
                # The photometric fit places the outline better than the edge fit (it uses every rim
                # pixel's agreement with the direct view): unwrap with the corrected outline.
                geom = unwrap.shifted_geometry(geom, *calibration.geometry_correction_px)
                summary["geometry"] = geom.to_metadata()
                summary["geometry"]["corrected_by_calibration_px"] = list(calibration.geometry_correction_px)
            params["reflectance"] = list(used_reflectance)
            params["calibrate_reflectance"] = calibrate_text
        summary["reflectance"] = unwrap.reflectance_record(used_reflectance)
        kwargs = dict(size=size, reflectance=used_reflectance, fresnel=fresnel, rim_mask_deg=rim_mask, fill=fill,
                      edge_px=margin, calibration=calibration)
        attrs = provenance("crop", params)
        if debug_png:
            overlay = ball_detect.debug_overlay(reference.rgb(), detection,
                                                display_encoded=reference.metadata.get("encoding") == "display")
            record_output(state, summary, write_image(debug_png, overlay, sample_type="uint8", attributes=attrs))

        crops = [unwrap.crop_image(b, geom, **kwargs) for b in run.iterate(brackets, "cropping brackets")]
        if inputs and len(inputs) > 1:
            if output is not None:
                folder = Path(output)
                if folder.exists() and not folder.is_dir():
                    raise InputError(f"{folder}: several inputs need an output folder, not a file")
                for image, crop in zip(images, crops):
                    src = Path(image.path)
                    target = folder / f"{src.stem}_ball{src.suffix if crop.codes is not None else '.exr'}"
                    record_output(state, summary, _write(target, crop, attrs))
            state.artifacts["brackets"] = crops
            state.image = crops[len(crops) // 2]
        else:
            result = unwrap.crop_image(reference, geom, **kwargs)
            if output is not None:
                record_output(state, summary, _write(Path(output), result, attrs))
            state.image = result
            if brackets:
                state.artifacts["brackets"] = crops
            summary["unwrap"] = {k: result.metadata["ball"][k] for k in
                                 ("valid_fraction_of_disc", "outside_frame_fraction", "filled_texels", "reflectance_applied")}
            summary["size"] = result.width
        state.artifacts["ball"] = detection
        if brackets:
            summary["brackets_cropped"] = len(crops)
        c = detection.circle
        summary["message"] = (f"ball at {c.cx:.2f},{c.cy:.2f}{detection.uncertainty_text()}"
                              f" r {c.r:.2f}{detection.uncertainty_text('radius')} px"
                              f" (confidence {detection.confidence:.2f})"
                              + "".join(f", wrote {o}" for o in summary.get("outputs", [])))
        return summary

    return process


def _detect(image, circle_values, no_refine):
    import numpy as np

    from probetool import ball_detect
    from probetool.circle_fit import Circle

    encoding = "display" if image.metadata.get("encoding") == "display" else "linear"
    if circle_values is None:
        return ball_detect.detect_ball(image.rgb(), encoding=encoding)
    circle = Circle(*circle_values)
    ball_detect.check_circle(circle, image.width, image.height)
    if no_refine:
        return ball_detect.Detection(circle=circle, confidence=1.0, residual_rms=0.0, inlier_fraction=1.0, contrast=0.0,
                                     structure=0.0, frame_fraction=1.0, polarity=0.0,
                                     edge_points=np.zeros((0, 2)), inliers=np.zeros(0, bool), method="given")
    pixels = image.rgb()
    detection = ball_detect.refine_circle(pixels, circle, encoding=encoding)
    ball_detect.set_uncertainty(detection, pixels, encoding)
    ball_detect.note_clipped_background(detection, pixels, encoding)
    detection.method = "given+radial-fit"
    return detection


def _reflectance(text):
    """``--reflectance``: a number, or R,G,B, each in [0.01, 1]."""
    values = parse_floats(str(text), None, "--reflectance")
    if len(values) not in (1, 3) or not all(0.01 <= v <= 1.0 for v in values):
        raise click.BadParameter(f"expected one or three numbers in [0.01, 1], got '{text}'", param_hint="--reflectance")
    return values[0] if len(values) == 1 else tuple(values)


def _calibration_region(text):
    """``--calibrate-reflectance``: None (not asked), 'auto' → the whole frame, or X,Y,W,H."""
    if text is None or text.strip().lower() == "auto":
        return None
    values = parse_floats(text, 4, "--calibrate-reflectance")
    if not (values[2] > 0 and values[3] > 0):
        raise click.BadParameter(f"the region needs a positive width and height, got '{text}'",
                                 param_hint="--calibrate-reflectance")
    return tuple(values)


def _calibrate(image, geom, region, fresnel, margin, focal_mm, sensor_mm):
    """Run the reflectance calibration on ``image`` and return it with the reflectance to divide by."""
    import numpy as np

    from probetool import unwrap
    from probetool.log import info

    focal_px = geom.focal_px
    if focal_px is None:
        focal_px, _ = unwrap.focal_px_from_metadata(image.metadata, image.width, focal_mm, sensor_mm)
    cal = unwrap.calibrate_reflectance(image.rgb(), geom, region=region, focal_px=focal_px, fresnel=fresnel,
                                       edge_px=margin)
    used = unwrap.physical_reflectance(cal.reflectance)
    info("calibrated reflectance %s ± %s from %d ball pixels", np.round(cal.reflectance, 4).tolist(),
         np.round(cal.spread, 4).tolist(), cal.samples)
    return cal, used


def _write(path: Path, image, attrs: dict):
    import json

    from probetool.image_io import write_image

    ball = image.metadata["ball"]
    extra = {**attrs, "probetool:envmap": "mirrorball", "probetool:ball": json.dumps(ball, sort_keys=True, default=str)}
    if image.codes is not None and path.suffix.lower() in (".png", ".tif", ".tiff", ".jpg", ".jpeg"):
        sample_type = "uint16" if image.bits > 8 else "uint8"
        if path.suffix.lower() in (".jpg", ".jpeg"):
            sample_type = "uint8"
        return write_image(path, image, sample_type=sample_type, attributes=extra, exif=image.metadata)
    return write_image(path, image, attributes=extra, exif=image.metadata)


def _two_view(state, run, inputs, output, params, latlong_width, circle_values, camera_options, calibrate=False):
    from probetool import two_view
    from probetool.errors import InputError
    from probetool.image_io import provenance, read_image, write_image

    if len(inputs) != 2:
        raise click.UsageError("--two-view needs exactly two input images")
    if circle_values is not None:
        raise click.UsageError("--circle cannot be combined with --two-view (each view is detected on its own)")
    run.require_output(output)
    a, b = (read_image(p) for p in inputs)
    if calibrate and "display" in (a.metadata.get("encoding"), b.metadata.get("encoding")):
        raise InputError("--calibrate-reflectance needs linear HDR images (merge the brackets first)")
    result = two_view.merge_two_views(a, b, width=latlong_width, reflectance=params["reflectance"],
                                      fresnel=params["fresnel"], rim_mask_deg=params["rim_mask_deg"],
                                      edge_px=params["margin_px"], calibrate=calibrate, **camera_options)
    summary = result.summary()
    image = result.image
    if output is not None:
        attrs = {**provenance("crop", {**params, "two_view": True}), "probetool:envmap": "latlong"}
        record_output(state, summary, write_image(output, image, attributes=attrs))
    state.image = image
    state.artifacts["ball"] = result.detections
    summary["message"] = (f"rotation {summary['rotation_deg']} (yaw,pitch,roll), seam residual "
                          f"{summary['seam_residual']:.3f}" + "".join(f", wrote {o}" for o in summary.get("outputs", [])))
    return summary
