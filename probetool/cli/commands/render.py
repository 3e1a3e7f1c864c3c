"""``probetool render``: shade a mesh (or the look-dev spheres) with exactly the baked probe assets."""

from __future__ import annotations

from pathlib import Path

import click

from probetool.cli.commands.tonemap import post_options, post_settings
from probetool.cli.common import ChainState, RunContext, parse_floats, record_output


def _parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise click.BadParameter(f"expected WIDTHxHEIGHT, got '{text}'", param_hint="--size") from None
    if w < 1 or h < 1 or w * h > 1 << 26:
        raise click.BadParameter(f"size {w}x{h} out of range", param_hint="--size")
    return w, h


def _parse_background(text: str) -> tuple[str, tuple[float, float, float]]:
    if text in ("env", "transparent"):
        return text, (0.0, 0.0, 0.0)
    if text.startswith("color:"):
        rgb = parse_floats(text[len("color:"):], 3, "--background")
        return "color", tuple(rgb)
    raise click.BadParameter(f"expected env, color:R,G,B or transparent, got '{text}'", param_hint="--background")


def _split_specular(values: tuple[str, ...]) -> tuple[str, str | None]:
    from probetool.shading import SPECULAR_MODES

    mode, path = "split-sum", None
    for v in values:
        if v in SPECULAR_MODES:
            mode = v
        elif path is None:
            path = v
        else:
            raise click.BadParameter("give at most one specular cube file", param_hint="--specular")
    return mode, path


@click.command("render")
@click.argument("mesh", required=False, type=click.Path(dir_okay=False))
@click.option("-o", "--output", type=click.Path(dir_okay=False), help="Tone-mapped sRGB image (.png 8/16-bit).")
@click.option("--hdr", "hdr_output", type=click.Path(dir_okay=False), help="Also write the linear render (.exr) before tone mapping.")
@click.option("--probe", "manifest", type=click.Path(dir_okay=False), help="Bundle manifest written by bake.")
@click.option("--specular", "specular", multiple=True, metavar="CUBE|split-sum|fis",
              help="Prefiltered specular cube (.ktx2 or a cube layout), and/or the specular method: "
                   "split-sum (default) or fis (filtered importance sampling of the true GGX).")
@click.option("--sh", "sh_path", type=click.Path(dir_okay=False), help="SH coefficients JSON (sh stage).")
@click.option("--lut", "lut_path", type=click.Path(dir_okay=False), help="DFG LUT image (lut stage; layout as in a bundle).")
@click.option("--background-env", "background_path", type=click.Path(dir_okay=False), help="Environment cube seen behind the mesh.")
@click.option("--size", default="512x512", show_default=True, help="Image size WIDTHxHEIGHT.")
@click.option("--fov", type=float, default=35.0, show_default=True, help="Vertical field of view in degrees.")
@click.option("--azimuth", type=float, default=0.0, show_default=True, help="Orbit angle about +Y (0: camera on +Z looking along −Z).")
@click.option("--elevation", type=float, default=None, help="Orbit elevation in degrees [default: 15; 0 for --spheres].")
@click.option("--distance", type=float, default=None, help="Orbit distance (default: frame the bounding sphere).")
@click.option("--look-at", "look_at", default=None, metavar="X,Y,Z", help="Point the camera looks at (default: the mesh centre).")
@click.option("--camera", "camera_path", type=click.Path(dir_okay=False), help="Camera JSON: position, target, up, fov.")
@click.option("--base-color", default=None, metavar="R,G,B", help="Override the base colour (linear).")
@click.option("--metallic", type=click.FloatRange(0.0, 1.0), default=None, help="Override metallic.")
@click.option("--roughness", type=click.FloatRange(0.0, 1.0), default=None, help="Override perceptual roughness.")
@click.option("--spheres", is_flag=True, help="Render the look-dev grid (roughness 0→1; dielectric and metal rows) instead of a mesh.")
@click.option("--spp", type=click.IntRange(1, 1024), default=1, show_default=True,
              help="Samples per pixel (anti-aliasing, box filter). 1 is the pixel centre; "
                   "spp = 2^m places them as a per-pixel Owen-scrambled Sobol (0, m, 2)-net; other counts "
                   "take the first spp Sobol points, scrambled per pixel (not a net).")
@click.option("--ao", is_flag=True, help="Ray-traced ambient and specular occlusion from the mesh itself.")
@click.option("--ao-samples", type=click.IntRange(1, 1024), default=16, show_default=True, help="Occlusion rays per hit (each of AO and SO).")
@click.option("--shadows", is_flag=True,
              help="With --specular fis: trace every specular sample, cosine samples of the diffuse term and each "
                   "bright point source against the mesh (self-shadowing; cannot be combined with --ao).")
@click.option("--shadow-samples", type=click.IntRange(1, 4096), default=64, show_default=True,
              help="Cosine-distributed shadow rays per hit for the diffuse term of --shadows.")
@click.option("--fis-samples", type=click.IntRange(1, 4096), default=256, show_default=True,
              help="GGX samples per sub-pixel pass for --specular fis (a pixel gets --spp times as many).")
@click.option("--diffuse", "diffuse_mode", type=click.Choice(["auto", "sh", "exact"]), default="auto", show_default=True,
              help="Irradiance for the diffuse term: the bundle's SH (as engines do), or the exact cosine "
                   "convolution of the mirror level (a 32² cube, built once); auto: exact with --specular fis, "
                   "SH with split-sum.")
@click.option("--multiscatter/--no-multiscatter", default=None,
              help="Multiple-scattering energy compensation (default: on when the LUT says it has it).")
@click.option("--background", "background", default="env", show_default=True, metavar="env|color:R,G,B|transparent",
              help="What misses see; transparent writes alpha for compositing.")
@post_options
def command(mesh, output, hdr_output, manifest, specular, sh_path, lut_path, background_path, size, fov, azimuth,
            elevation, distance, look_at, camera_path, base_color, metallic, roughness, spheres, spp, ao, ao_samples,
            shadows, shadow_samples, fis_samples, diffuse_mode, multiscatter, background, operator, exposure, bloom, aberration, key, white, bits):
    """Render MESH (OBJ/MTL, PLY, STL, glTF/GLB) lit by a baked probe, to an sRGB PNG.

    Assets come from a bundle (--probe), one by one (--specular --sh --lut
    [--background-env]), or, inside a chain, from the previous stages
    (specular, sh, lut artifacts and the environment cube). Specular is the
    split sum, or with --specular fis per-pixel filtered importance sampling of
    the true GGX. Diffuse uses the irradiance chosen by --diffuse: from the SH
    coefficients (the default with split-sum) or the exact cosine convolution
    of the mirror level (the default with fis); --shadows scales it by the
    traced visible fraction. The post chain is the one of ``probetool tonemap``.

    \b
    Examples:
      probetool render bunny.ply --probe bundle/manifest.json -o bunny.png
      probetool render helmet.glb --probe bundle/manifest.json -o helmet.png --size 1024x1024 --spp 4 --ao
      probetool render --spheres --probe bundle/manifest.json -o grid.png --specular fis --tonemap agx
      probetool render bunny.ply --probe bundle/manifest.json -o bunny.png --specular fis --shadows --spp 16
      probetool render bunny.ply --probe bundle/manifest.json -o b.png --hdr b.exr --base-color 0.9,0.9,0.9 --metallic 1 --roughness 0.3
      probetool render spot.obj --specular spec.ktx2 --sh sh.json --lut dfg.exr -o spot.png --background transparent
    """
    width, height = _parse_size(size)
    bg_mode, bg_color = _parse_background(background)
    spec_mode, spec_path = _split_specular(specular)
    base_rgb = parse_floats(base_color, 3, "--base-color") if base_color else None
    target = parse_floats(look_at, 3, "--look-at") if look_at else None
    if mesh is None and not spheres:
        raise click.UsageError("name a MESH file, or use --spheres")
    if mesh is not None and spheres:
        raise click.UsageError("give a MESH or --spheres, not both")
    if manifest and (spec_path or sh_path or lut_path or background_path):
        raise click.UsageError("--probe already names the assets; drop --specular/--sh/--lut/--background-env")
    if shadows and spec_mode != "fis":
        raise click.UsageError("--shadows needs --specular fis")
    if shadows and ao:
        raise click.UsageError("--shadows already shadows and occludes; drop --ao")
    post = post_settings(operator, exposure, bloom, aberration, key, white, bits)
    elevation_default = elevation is None
    elevation = 15.0 if elevation is None else elevation

    def process(state: ChainState, run: RunContext) -> dict:
        import numpy as np

        from probetool import camera as cammod
        from probetool import scene as scenemod
        from probetool import shading
        from probetool.image import HDRImage
        from probetool.image_io import provenance, write_image
        from probetool.tonemap import post_process, write_display

        if output is None and hdr_output is None:
            run.require_output(None, "render")
        assets = _gather_assets(state, manifest, spec_path, sh_path, lut_path, background_path)
        scene = scenemod.look_dev_spheres() if spheres else scenemod.load_mesh(mesh)
        if base_rgb is not None or metallic is not None or roughness is not None:
            scene.override_material(base_rgb, metallic, roughness)
        centre, radius = scene.bounding_sphere
        if camera_path:
            cam = cammod.camera_from_json(camera_path, width, height)
        else:
            used = scene.vertices[np.unique(scene.faces)]
            cam = cammod.orbit_camera(centre, radius, width, height, fov=fov, azimuth=azimuth,
                                      elevation=0.0 if spheres and elevation_default else elevation,
                                      distance=distance, target=None if target is None else np.asarray(target),
                                      box=np.stack([used.min(axis=0), used.max(axis=0)]), fit_box=spheres)
        dfg = _dfg(assets["lut"])
        ms = bool(getattr(dfg, "multiscatter", False)) if multiscatter is None else multiscatter
        probe = shading.ProbeSampler(assets["specular"], assets["sh"], dfg)
        settings = shading.RenderSettings(spp=spp, ao=ao, ao_samples=ao_samples, specular_occlusion_samples=ao_samples,
                                          background=bg_mode, background_color=bg_color,
                                          shading=shading.ShadingOptions(specular=spec_mode, multiscatter=ms,
                                                                         fis_samples=fis_samples,
                                                                         diffuse=diffuse_mode, shadows=shadows,
                                                                         shadow_diffuse_samples=shadow_samples))
        with run.progress(spp, "samples") as bar:
            result = shading.render_scene(scene, cam, probe, settings, assets.get("background"), progress=bar)
        if result.stats["hit_fraction"] == 0.0:
            from probetool.log import warn

            warn("the mesh is outside the view: no pixel hits it (check --look-at/--camera/--distance)")
        diffuse_source = settings.shading.diffuse_source()
        params = {"mesh": mesh, "spheres": spheres, "specular": spec_mode, "diffuse": diffuse_source,
                  "multiscatter": ms, "spp": spp, "ao": ao,
                  "background": background, "camera": cam.to_dict(), **post.as_dict()}
        if shadows:  # only when set, so that renders without --shadows keep their exact provenance
            params.update(shadows=True, shadow_samples=shadow_samples)
        transparent = bg_mode == "transparent"
        summary = {"mesh": mesh or "spheres", **scenemod.describe(scene), **result.stats,
                   "specular": spec_mode, "diffuse": diffuse_source, "multiscatter": ms, "ao": ao,
                   "shadows": shadows, "camera": cam.to_dict()}
        linear = result.rgba(premultiplied=True) if transparent else result.radiance
        if hdr_output:
            write_image(hdr_output, linear.astype(np.float32), attributes=provenance("render", params),
                        channels=("R", "G", "B", "A") if transparent else ("R", "G", "B"))
            record_output(state, summary, hdr_output)
        if output:
            straight = result.rgba(premultiplied=False) if transparent else result.radiance
            mask = (result.alpha > 0) if transparent else None
            encoded, post_stats = post_process(straight, post, mask=mask)
            write_display(output, encoded, post.bits, provenance("render", params))
            summary.update({f"post_{k}": v for k, v in post_stats.items()})
            record_output(state, summary, output)
        state.image = HDRImage(pixels=linear.astype(np.float32),
                               channels=("R", "G", "B", "A") if transparent else ("R", "G", "B"),
                               metadata={"encoding": "linear", "stage": "render"}, path=hdr_output)
        summary["message"] = (f"{width}×{height}, {spp} spp, {spec_mode}, {summary['triangles']} triangles, "
                              f"{100 * result.stats['hit_fraction']:.1f}% covered"
                              + "".join(f", wrote {o}" for o in summary.get("outputs", [])))
        return summary

    return process


def _dfg(lut):
    from probetool.bundle import as_dfg_function

    return as_dfg_function(lut)


def _gather_assets(state: ChainState, manifest, spec_path, sh_path, lut_path, background_path) -> dict:
    from probetool import bundle

    if manifest:
        loaded = bundle.load_assets(bundle.read_manifest(manifest))
        missing = loaded.missing()
        if missing:
            from probetool.errors import InputError

            raise InputError(f"{manifest}: the bundle has no {', '.join(missing)} asset(s), which render needs "
                             "(was it baked diffuse- or specular-only?)")
        return {"specular": loaded.specular, "sh": loaded.sh, "lut": loaded.lut, "background": loaded.background}
    assets = {"specular": state.artifacts.get("specular"), "sh": state.artifacts.get("sh"),
              "lut": state.artifacts.get("lut"), "background": state.cubemap}
    from probetool.errors import InputError

    for path in (spec_path, sh_path, lut_path, background_path):
        if path is not None and not Path(path).exists():
            raise InputError(f"{path}: no such file")
    if spec_path:
        assets["specular"] = bundle.read_cube_asset(Path(spec_path))
    if sh_path:
        assets["sh"] = bundle.read_sh_asset(Path(sh_path))
    if lut_path:
        assets["lut"] = bundle.read_lut_asset(Path(lut_path), {})
    if background_path:
        assets["background"] = bundle.read_cube_asset(Path(background_path))
    missing = [name for name in ("specular", "sh", "lut") if assets[name] is None]
    if missing:
        raise click.UsageError(f"no {', '.join(missing)} asset(s): use --probe MANIFEST, --specular/--sh/--lut, "
                               "or chain after the stages that make them")
    if getattr(assets["specular"], "roughness", None) is None:
        from probetool.log import warn

        warn("the specular cube records no roughness per level; assuming %s", "roughness = level / (levels − 1)")
    return assets
