"""``bake``: plan the pipeline a capture needs, skip what the scene does not need, cache the rest.

A capture (bracket photographs, a folder of them, an HDR photo of a ball, or an environment
map) becomes a *plan*: an ordered list of :class:`Step` objects, each one stage command run
on files (merge → crop → cube → sh → prefilter → lut), so a bake does exactly what the
stage commands do alone. Each step has a key: the SHA-256 of its stage name, probetool's
version, its arguments and its inputs (file contents for the capture, the upstream step's
key for intermediate files). A step whose key and outputs are already in the bundle is
skipped; changing one parameter changes that step's key and those downstream of it only.

Bundle layout: assets are named ``<stage>-<key8>.<ext>`` so that a new run never
overwrites a file the current manifest points to; ``manifest.json`` is written last
(atomically), and only then are assets no manifest refers to removed. A killed run leaves
the previous bundle valid. The BRDF LUT does not depend on the environment: it is kept
in a per-user cache (``$PROBETOOL_CACHE_DIR``, else ``$XDG_CACHE_HOME/probetool``, else
``~/.cache/probetool``) keyed by its parameters and copied into each bundle.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from probetool import __version__
from probetool.errors import InputError

LDR_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff")
HDR_EXTENSIONS = (".exr", ".hdr", ".pfm", ".ktx2", ".tif", ".tiff")
RAW_EXTENSIONS = (".dng", ".cr2", ".cr3", ".nef", ".arw", ".raf", ".orf", ".rw2", ".pef", ".srw", ".kdc", ".3fr", ".iiq")
MANIFEST = "manifest.json"


@dataclass
class BakeOptions:
    """What to bake. ``roughness`` limits the specular chain to that range (plus neighbours)."""

    size: int = 256
    levels: int | None = None
    roughness: tuple[float, float] | None = None
    diffuse_only: bool = False
    no_diffuse: bool = False
    sh_order: int = 2
    lut_size: int = 128
    quality: str = "default"
    source_mapping: str | None = None
    scene: str | None = None
    force: bool = False
    cache_dir: Path | None = None


@dataclass
class Capture:
    """One capture to bake: ``kind`` is 'brackets', 'photo' (an HDR with a ball in it) or 'environment'."""

    name: str
    kind: str
    files: list[Path]
    mapping: str | None = None
    notes: list[str] = field(default_factory=list)
    error: str | None = None  # set when a capture of a batch could not even be classified


@dataclass
class Step:
    stage: str
    argv: list[str]
    outputs: dict[str, Path]
    inputs: list[Path]
    key: str = ""
    run: bool = True
    reason: str = ""
    summary: dict[str, Any] = field(default_factory=dict)
    seconds: float = 0.0


@dataclass
class SceneNeeds:
    """What a scene's materials need from the probe."""

    roughness: tuple[float, float] | None
    diffuse: bool
    specular: bool
    materials: int
    reason: str


# ----------------------------------------------------------------------------- captures


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def _is_integer_image(path: Path) -> bool:
    from probetool.image_io import read_image_info

    return read_image_info(path)["sample_type"] in ("uint8", "uint16")


def classify_files(files: Sequence[Path], name: str, source_mapping: str | None = None) -> Capture:
    """Decide what a set of files is: brackets (LDR or RAW frames), an HDR photo, or an environment."""
    files = sorted(Path(f) for f in files)
    missing = [str(f) for f in files if not f.exists()]
    if missing:
        raise InputError(f"{missing[0]}: no such file")
    raws = [f for f in files if f.suffix.lower() in RAW_EXTENSIONS]
    ldr = [f for f in files if f.suffix.lower() in LDR_EXTENSIONS and _is_integer_image(f)]
    notes: list[str] = []
    if raws or ldr:
        frames = raws or ldr
        ignored = [f.name for f in files if f not in frames]
        if ignored:
            notes.append(f"ignored non-bracket files: {', '.join(ignored)}")
        return Capture(name=name, kind="brackets", files=frames, notes=notes)
    hdr = [f for f in files if f.suffix.lower() in HDR_EXTENSIONS]
    if not hdr:
        raise InputError(f"{name}: no bracket images or HDR file found")
    if len(hdr) > 1:
        raise InputError(f"{name}: {len(hdr)} HDR files and no brackets; give one probe per capture")
    probe = hdr[0]
    mapping = source_mapping or _environment_mapping(probe)
    if mapping in (None, "photo"):
        return Capture(name=name, kind="photo", files=[probe], notes=notes)
    return Capture(name=name, kind="environment", files=[probe], mapping=mapping, notes=notes)


def _environment_mapping(path: Path) -> str | None:
    """The mapping of an HDR file if it is an environment map; None if it is a photo of a ball.

    Read from the header only (the plan of an up-to-date bundle must stay cheap): the
    file's ``envmap`` tag, else the aspect rules of :func:`probetool.maps.mapping_from_shape`;
    an untagged image of no environment shape is a photo to crop.
    """
    if path.suffix.lower() == ".ktx2":
        return "cube"
    from probetool.image_io import read_image_info
    from probetool.maps import canonical_mapping, mapping_from_shape

    info = read_image_info(path)
    w, h = info["width"], info["height"]
    tag = info["metadata"].get("envmap")
    if tag is None and w != h and w != 2 * h:
        from probetool.cube_io import layout_of_shape

        if layout_of_shape(w, h) is None:
            return None
    try:
        tag = canonical_mapping(tag) if tag else None
    except InputError:
        tag = None
    return mapping_from_shape(w, h, tag, str(path))[0]


def find_captures(paths: Sequence[str | os.PathLike], source_mapping: str | None = None) -> list[Capture]:
    """Expand CAPTURE arguments: files form one capture; a folder is one capture, or a batch of
    captures when it holds only sub-folders."""
    paths = [Path(p) for p in paths]
    files = [p for p in paths if not p.is_dir()]
    folders = [p for p in paths if p.is_dir()]
    captures: list[Capture] = []
    if files:
        name = files[0].parent.name or files[0].stem if len(files) > 1 else files[0].stem
        captures.append(classify_files(files, name, source_mapping))
    for folder in folders:
        entries = sorted(p for p in folder.iterdir() if not p.name.startswith("."))
        subdirs = [p for p in entries if p.is_dir()]
        images = [p for p in entries if p.is_file() and p.suffix.lower() in LDR_EXTENSIONS + HDR_EXTENSIONS + RAW_EXTENSIONS]
        if images:
            captures.append(classify_files(images, folder.resolve().name, source_mapping))
        elif subdirs:
            for sub in subdirs:
                try:
                    captures.extend(find_captures([sub], source_mapping))
                except InputError as exc:  # one bad capture of a batch is reported, not fatal
                    captures.append(Capture(name=sub.resolve().name, kind="invalid", files=[], error=str(exc)))
        else:
            raise InputError(f"{folder}: no images in this folder")
    names = [c.name for c in captures]
    for dup in {n for n in names if names.count(n) > 1}:
        for i, c in enumerate(c for c in captures if c.name == dup):
            c.name = f"{dup}-{i + 1}"
    return captures


# ----------------------------------------------------------------------------- scene needs


def scene_needs(scene_path: str | os.PathLike) -> SceneNeeds:
    """Read a scene's materials: the roughness range they span and whether any has a diffuse term.

    Roughness per material is the factor times the range of the metallic-roughness texture's
    G channel (glTF 2.0); the diffuse term exists where base colour × (1 − metallic) > 0.
    Every glTF material has a specular lobe (F0 ≥ 0.04), so the specular chain is always
    needed, but only over the scene's roughness range.
    """
    from probetool.scene import load_mesh

    scene = load_mesh(scene_path)
    lows, highs, diffuse = [], [], False
    for m in scene.materials:
        r_lo = r_hi = float(m.roughness)
        met_lo = float(m.metallic)
        tex = m.metallic_roughness_texture
        if tex is not None and tex.ndim == 3 and tex.shape[2] >= 3:
            g, b = tex[..., 1], tex[..., 2]
            r_lo, r_hi = float(m.roughness * g.min()), float(m.roughness * g.max())
            met_lo = float(m.metallic * b.min())
        lows.append(r_lo)
        highs.append(r_hi)
        base = np.asarray(m.base_color, dtype=float)
        textured_base = m.base_color_texture is not None
        if met_lo < 1.0 and (textured_base or np.any(base > 0)):
            diffuse = True
    if not scene.materials:
        return SceneNeeds(None, True, True, 0, "scene has no materials: baking everything")
    rng = (max(0.0, min(lows)), min(1.0, max(highs)))
    reason = (f"{len(scene.materials)} material(s): roughness {rng[0]:.3g}…{rng[1]:.3g}, "
              f"{'some' if diffuse else 'no'} diffuse")
    return SceneNeeds(rng, diffuse, True, len(scene.materials), reason)


def needed_levels(roughness: tuple[float, float], levels: int) -> tuple[int, int]:
    """The first and last mip level whose roughness brackets ``roughness`` (plus a neighbour each side)."""
    from probetool.brdf import level_for_roughness

    lo = int(np.floor(float(level_for_roughness(roughness[0], levels)))) - 1
    hi = int(np.ceil(float(level_for_roughness(roughness[1], levels)))) + 1
    return max(lo, 0), min(hi, levels - 1)


# ----------------------------------------------------------------------------- planning


def user_cache_dir(override: Path | None = None) -> Path:
    if override is not None:
        return Path(override)
    if os.environ.get("PROBETOOL_CACHE_DIR"):
        return Path(os.environ["PROBETOOL_CACHE_DIR"])
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "probetool"


def _key(stage: str, argv: Sequence[str], inputs: Sequence[str]) -> str:
    payload = json.dumps({"stage": stage, "version": __version__, "argv": list(argv), "inputs": list(inputs)})
    return hashlib.sha256(payload.encode()).hexdigest()


def previous_manifest(bundle: Path) -> dict[str, Any]:
    path = bundle / MANIFEST
    if not path.exists():
        return {}
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def plan(capture: Capture, bundle: Path, options: BakeOptions) -> tuple[list[Step], list[str]]:
    """The steps that bake ``capture`` into ``bundle`` and notes on what is skipped and why."""
    notes = list(capture.notes)
    steps: list[Step] = []
    old = previous_manifest(bundle).get("provenance", {}).get("bake", {}).get("steps", {})
    needs = scene_needs(options.scene) if options.scene else None
    if needs:
        notes.append(f"scene {options.scene}: {needs.reason}")

    def add(stage: str, args: list[str], outputs: dict[str, str], inputs: list[Path], upstream: list[Step]) -> Step:
        content = [sha256_file(p) for p in inputs] + [s.key for s in upstream]
        key = _key(stage, args, content)
        named = {k: bundle / f"{stage}-{key[:10]}{ext}" for k, ext in outputs.items()}
        step = Step(stage=stage, argv=args, outputs=named, inputs=inputs, key=key)
        recorded = old.get(stage, {})
        if options.force:
            step.reason = "--force"
        elif recorded.get("key") != key:
            step.reason = "parameters or inputs changed" if recorded else "not built yet"
        elif not all(p.exists() for p in named.values()):
            step.reason = "output missing"
        else:
            step.run, step.reason = False, "up to date"
        steps.append(step)
        return step

    # 1. HDR radiance image.
    env_source: Path | None = None
    env_mapping = capture.mapping
    upstream: list[Step] = []
    if capture.kind == "brackets":
        merge = add("merge", ["--float"], {"image": ".exr"}, capture.files, [])
        upstream = [merge]
        photo: Path | None = merge.outputs["image"]
    elif capture.kind == "photo":
        photo = capture.files[0]
    else:
        photo = None
        env_source = capture.files[0]
    # 2. Find and unwrap the ball.
    if photo is not None:
        crop = add("crop", [], {"image": ".exr"}, [photo] if not upstream else [], upstream)
        upstream = [crop]
        env_source, env_mapping = crop.outputs["image"], "mirrorball"
    # 3. The environment as a float cube (the bundle's background and the source of the bakes).
    cube = add("cube", ["--from", env_mapping or "latlong", "--size", str(options.size), "--float"],
               {"cube": ".exr"}, [env_source] if not upstream else [], upstream)
    # 4. SH for the diffuse term.
    want_diffuse = not options.no_diffuse and (needs.diffuse if needs else True)
    if want_diffuse:
        add("sh", ["--order", str(options.sh_order)], {"sh": ".json"}, [], [cube])
    else:
        notes.append("sh: skipped (" + ("--no-diffuse" if options.no_diffuse else "no material has a diffuse term") + ")")
    # 5. The GGX specular chain, over the roughness the scene needs.
    if options.diffuse_only:
        notes.append("prefilter: skipped (--diffuse-only)")
    else:
        levels = options.levels or int(np.log2(options.size)) + 1
        args = ["--size", str(options.size), "--levels", str(levels), "--quality", options.quality]
        rng = options.roughness or (needs.roughness if needs else None)
        if rng is not None:
            first, last = needed_levels(rng, levels)
            args += ["--level-range", f"{first},{last}"]
            notes.append(f"prefilter: levels {first}…{last} of {levels} cover roughness {rng[0]:.3g}…{rng[1]:.3g}")
        add("prefilter", args, {"specular": ".ktx2"}, [], [cube])
    # 6. The BRDF LUT: environment-independent, from the per-user cache.
    if not options.diffuse_only or want_diffuse:
        add("lut", ["--size", str(options.lut_size)], {"lut": ".exr"}, [], [])
    return steps, notes


# ----------------------------------------------------------------------------- running


def _stage_argv(step: Step, inputs: dict[str, Path]) -> list[str]:
    """The full command line of a step: stage, input file(s), options, output."""
    out = next(iter(step.outputs.values()))
    if step.stage == "merge":
        return ["merge", *map(str, step.inputs), *step.argv, "-o", str(out)]
    if step.stage == "lut":
        return ["lut", *step.argv, "-o", str(out)]
    return [step.stage, str(inputs["source"]), *step.argv, "-o", str(out)]


def run_stage(argv: list[str], settings=None) -> dict[str, Any]:
    """Run one stage command in-process on files; return its summary."""
    from probetool.cli import cli
    from probetool.cli.common import ChainState, RunContext, Settings

    name, *args = argv
    command = cli.commands[name]
    ctx = command.make_context(name, list(args))
    with ctx:
        stage_name, process = command.invoke(ctx)
    run = RunContext(settings=settings or Settings(quiet=True), stage=stage_name, index=0, count=1)
    return process(ChainState(), run) or {}


def execute(capture: Capture, bundle: Path, steps: list[Step], options: BakeOptions,
            report: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run the steps that are not up to date, then write the manifest and drop stale assets."""
    bundle.mkdir(parents=True, exist_ok=True)
    by_stage = {s.stage: s for s in steps}
    source_of = {"crop": "merge", "cube": "crop", "sh": "cube", "prefilter": "cube"}
    old = previous_manifest(bundle).get("provenance", {}).get("bake", {}).get("steps", {})
    for step in steps:
        if not step.run:
            step.summary = old.get(step.stage, {}).get("summary", {})
            continue
        upstream = by_stage.get(source_of.get(step.stage, ""))
        source = next(iter(upstream.outputs.values())) if upstream else (step.inputs[0] if step.inputs else None)
        if step.stage == "cube" and upstream is None:
            source = capture.files[0]
        if step.stage == "crop" and upstream is None:
            source = capture.files[0]
        start = time.perf_counter()
        if step.stage == "lut":
            step.summary = _cached_lut(step, options)
        else:
            step.summary = run_stage(_stage_argv(step, {"source": source}))
        step.seconds = time.perf_counter() - start
        if report:
            report(f"{capture.name}: {step.stage} ({step.seconds:.2f} s)")
    manifest_path = _write_bundle_manifest(capture, bundle, steps)
    _remove_stale_assets(bundle, steps)
    return {"capture": capture.name, "bundle": str(bundle), "manifest": str(manifest_path),
            "stages": {s.stage: {"run": s.run, "reason": s.reason, "seconds": round(s.seconds, 3)} for s in steps}}


def _cached_lut(step: Step, options: BakeOptions) -> dict[str, Any]:
    cache = user_cache_dir(options.cache_dir)
    cached = cache / f"lut-{step.key[:16]}.exr"
    summary: dict[str, Any] = {"cache": str(cached)}
    if not cached.exists():
        cache.mkdir(parents=True, exist_ok=True)
        summary.update(run_stage(["lut", *step.argv, "-o", str(cached)]))
        summary["cache_hit"] = False
    else:
        summary["cache_hit"] = True
    from probetool.atomic import atomic_output

    with atomic_output(step.outputs["lut"]) as temp:
        shutil.copyfile(cached, temp)
    return summary


def _write_bundle_manifest(capture: Capture, bundle: Path, steps: list[Step]) -> Path:
    from probetool import bundle as bundle_format

    by_stage = {s.stage: s for s in steps}
    rel = lambda p: os.path.relpath(p, bundle)  # noqa: E731
    entries: dict[str, Any] = {"specular": None, "sh": None, "lut": None, "background": None}
    if "cube" in by_stage:
        entries["background"] = {"path": rel(by_stage["cube"].outputs["cube"])}
    if "sh" in by_stage:
        entries["sh"] = {"path": rel(by_stage["sh"].outputs["sh"])}
    if "prefilter" in by_stage:
        entries["specular"] = _specular_entry(by_stage["prefilter"].outputs["specular"], rel)
    if "lut" in by_stage:
        entries["lut"] = _lut_entry(by_stage["lut"], rel)
    errors: dict[str, float] = {}
    for s in steps:
        for k, v in (s.summary or {}).items():
            if isinstance(v, (int, float)) and not isinstance(v, bool) and ("error" in k or "rmse" in k):
                errors[f"{s.stage}.{k}"] = float(v)
    provenance = {"bake": {"version": __version__, "capture": capture.name, "kind": capture.kind,
                           "inputs": {str(p): sha256_file(p) for p in capture.files},
                           "steps": {s.stage: {"key": s.key, "argv": s.argv, "summary": _jsonable(s.summary),
                                               "outputs": {k: rel(p) for k, p in s.outputs.items()}}
                                     for s in steps}}}
    manifest = bundle_format.Manifest(**entries, provenance=provenance, errors=errors)
    return bundle_format.write_manifest(bundle / MANIFEST, manifest)


def _specular_entry(path: Path, rel) -> dict[str, Any]:
    from probetool.ktx2 import read_ktx2

    cube = read_ktx2(path)
    return {"path": rel(path), "size": cube.size, "levels": cube.nlevels, "roughness": list(cube.roughness or [])}


def _lut_entry(step: Step, rel) -> dict[str, Any]:
    from probetool.image_io import read_image_info

    path = step.outputs["lut"]
    info = read_image_info(path)
    return {"path": rel(path), "size": info["width"], "channels": info["channels"]}


def _jsonable(value: Any) -> Any:
    try:
        from probetool.atomic import _json_default

        return json.loads(json.dumps(value, default=_json_default))
    except (TypeError, ValueError):
        return str(value)


def _remove_stale_assets(bundle: Path, steps: list[Step]) -> None:
    keep = {p.name for s in steps for p in s.outputs.values()} | {MANIFEST}
    stages = {s.stage for s in steps} | {"merge", "crop", "cube", "sh", "prefilter", "lut"}
    for path in bundle.iterdir():
        stage = path.name.split("-", 1)[0]
        if path.is_file() and stage in stages and path.name not in keep and not path.name.startswith("."):
            path.unlink()
