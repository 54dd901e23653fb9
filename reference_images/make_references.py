"""Make the path-traced reference images: Mitsuba 3's ``hair`` BSDF (Chiang et al. 2016).

    # one EXR per light of the scene file, plus settings.json beside them (the README.md there is written by hand)
    python reference_images/make_references.py render configs/userstudy.toml --hair blond \\
        --spp 1024 --max-depth 32 --seed 0 --out reference_images/userstudy --noise-light front

    # two renders of other seeds averaged, weighted by their samples (and their noise measured)
    python reference_images/make_references.py merge reference_images/userstudy /tmp/seed1 --out reference_images/userstudy

    # the same images as photographs: over a backdrop, camera gains, sensor noise, clipped at
    # full scale, 8-bit sRGB JPEG without alpha, and a matte (configs/photo.toml fits them)
    python reference_images/make_references.py photo reference_images/brown --out reference_images/photo \
        --exposure 0.9 --white-balance 1.1 1.0 0.85 --background 0.12 0.14 0.17 --noise 0.004 --quality 90 --seed 0

The hair BSDF's parameters live here, not in the scene file (its keys are the afhfit ones).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import OpenImageIO as oiio

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout, not installed

from afhfit.errors import InputError  # noqa: E402
from afhfit.groom import load_groom  # noqa: E402
from afhfit.io.atomic import atomic_output, write_text_atomic  # noqa: E402
from afhfit.reference import BLOND_HAIR, BROWN_HAIR, relative_rmse, render_reference, select_variant  # noqa: E402
from afhfit.reference.mitsuba import CURVE_SHAPE, MAX_SPANS_PER_SHAPE, POLYLINE_PIECES, curve_files, groom_digest  # noqa: E402
from afhfit.scene import load_scene  # noqa: E402

HAIR = {"blond": BLOND_HAIR, "brown": BROWN_HAIR}


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)

    render = commands.add_parser("render", help="path-trace every light of a scene file")
    render.add_argument("scene", type=Path, help="scene file (TOML)")
    render.add_argument("--hair", choices=sorted(HAIR), required=True, help="Mitsuba hair BSDF preset")
    render.add_argument("--spp", type=int, default=1024, help="samples per pixel")
    render.add_argument("--max-depth", type=int, default=32, help="longest path (Mitsuba max_depth)")
    render.add_argument("--seed", type=int, default=0)
    render.add_argument("--out", type=Path, required=True, help="folder for <light>.exr and settings")
    render.add_argument("--lights", nargs="+", help="only these lights (default: all)")
    render.add_argument("--width", type=int, help="override the camera's width (tests, previews)")
    render.add_argument("--height", type=int, help="override the camera's height")
    render.add_argument("--variant", help="Mitsuba variant (default: llvm_ad_rgb if it runs, else scalar_rgb)")
    render.add_argument("--noise-light", help="render this light a second time (seed + 1) to measure the noise")

    merge = commands.add_parser("merge", help="average two folders of renders of the same scene, weighted by their samples")
    merge.add_argument("first", type=Path, help="folder holding <light>.exr and settings.json")
    merge.add_argument("second", type=Path, help="another such folder: same scene, hair, depth and size, another seed")
    merge.add_argument("--out", type=Path, required=True, help="folder for the merged <light>.exr and settings (may be FIRST)")

    photo = commands.add_parser("photo", help="turn a folder of reference EXRs into photograph-like JPEGs and a matte")
    photo.add_argument("source", type=Path, help="folder holding <light>.exr")
    photo.add_argument("--out", type=Path, required=True)
    photo.add_argument("--exposure", type=float, default=1.0, help="camera gain")
    photo.add_argument("--white-balance", type=float, nargs=3, default=[1.0, 1.0, 1.0], help="per-channel camera gains")
    photo.add_argument("--background", type=float, nargs=3, default=[0.0, 0.0, 0.0],
                       help="the backdrop's linear RGB as the camera records it")
    photo.add_argument("--noise", type=float, default=0.0, help="sensor noise: standard deviation, linear, per channel")
    photo.add_argument("--quality", type=int, default=90, help="JPEG quality (1-100)")
    photo.add_argument("--seed", type=int, default=0, help="for the sensor noise")
    return parser.parse_args(argv)


def write_image(path: Path, pixels: np.ndarray, spec: oiio.ImageSpec) -> None:
    """Write with OpenImageIO, whole or not at all (afhfit.io.atomic.atomic_output)."""
    with atomic_output(path) as partial:
        out = oiio.ImageOutput.create(str(partial))
        if out is None or not out.open(str(partial), spec):
            raise OSError(f"{path}: cannot write ({oiio.geterror()})")
        ok = out.write_image(pixels)
        out.close()
        if not ok:
            raise OSError(f"{path}: cannot write ({oiio.geterror()})")


def write_exr(path: Path, rgba: np.ndarray) -> None:
    """Linear RGBA as half-float EXR, ZIP compressed (A = coverage, RGB premultiplied as rendered)."""
    height, width, _ = rgba.shape
    spec = oiio.ImageSpec(width, height, 4, "half")
    spec.channelnames = ("R", "G", "B", "A")
    spec.alpha_channel = 3
    spec.attribute("compression", "zip")
    spec.attribute("oiio:ColorSpace", "lin_rec709")
    write_image(path, np.ascontiguousarray(rgba, dtype=np.float32), spec)


def read_rgba(path: Path) -> np.ndarray:
    image = oiio.ImageBuf(str(path))
    if image.has_error:
        raise InputError(f"{path}: cannot read ({image.geterror()})")
    pixels = image.get_pixels(oiio.FLOAT)
    if pixels.shape[-1] != 4:
        raise InputError(f"{path}: expected RGBA, got {pixels.shape[-1]} channels")
    return pixels


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """The sRGB transfer function (IEC 61966-2-1), on values clipped to [0, 1]."""
    x = np.clip(linear, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055)


def hair_statistics(rgba: np.ndarray) -> dict:
    """Exposure summary over the hair (alpha > 0.5): robust peak, median, coverage."""
    hair = rgba[..., 3] > 0.5
    if not hair.any():
        return {"hair_pixels": 0}
    brightest = rgba[hair, :3].max(axis=-1)
    return {
        "hair_pixels": int(hair.sum()),
        "peak_p99": float(np.percentile(brightest, 99)),
        "max": float(brightest.max()),
        "median": float(np.median(brightest)),
    }


def block_mean(rgba: np.ndarray, size: int) -> np.ndarray:
    """Average over ``size`` x ``size`` pixel blocks (a coarser pyramid level); edges cropped."""
    height, width = (rgba.shape[0] // size) * size, (rgba.shape[1] // size) * size
    blocks = rgba[:height, :width].reshape(height // size, size, width // size, size, -1)
    return blocks.mean(axis=(1, 3))


def noise_by_scale(first: np.ndarray, second: np.ndarray, sizes=(1, 2, 4, 8, 16)) -> dict:
    """relative_rmse between two renders at several block sizes: the noise left at each scale."""
    return {str(k): round(relative_rmse(block_mean(first, k), block_mean(second, k)), 5)
            for k in sizes if min(first.shape[:2]) // k >= 4}


def timed_render(scene, groom, light, settings: dict, seed: int, curves: tuple[Path, ...]):
    """(image, wall seconds, CPU seconds of this process: every render thread)."""
    wall, cpu = time.perf_counter(), time.process_time()
    image = render_reference(scene, groom, light, seed=seed, curves=curves, **settings)
    return image, time.perf_counter() - wall, time.process_time() - cpu


def select_lights(scene, names: list[str] | None):
    if not names:
        return scene.lights
    known = {light.name: light for light in scene.lights}
    missing = [n for n in names if n not in known]
    if missing:
        raise InputError(f"{scene.path}: no light named {', '.join(missing)} (have: {', '.join(known)})")
    return tuple(known[n] for n in names)


def render_command(args: argparse.Namespace) -> dict:
    import mitsuba as mi

    scene = load_scene(args.scene)
    lights = select_lights(scene, args.lights)
    variant = select_variant(args.variant)
    bsdf = {k: v for k, v in HAIR[args.hair].items() if k != "type"}
    width, height = args.width or scene.camera.width, args.height or scene.camera.height
    render_settings = {"bsdf": bsdf, "spp": args.spp, "max_depth": args.max_depth,
                       "width": width, "height": height, "variant": variant}

    start = time.perf_counter()
    groom = load_groom(scene.groom)
    curves = curve_files(groom)
    groom_seconds = time.perf_counter() - start
    print(f"groom: {groom.n_strands} strands, {groom.n_points} points ({groom_seconds:.1f} s)", flush=True)

    args.out.mkdir(parents=True, exist_ok=True)
    settings = {
        "scene": os.path.relpath(scene.path.resolve(), args.out.resolve()),
        "scene_name": scene.name,
        "renderer": {"mitsuba": mi.__version__, "variant": variant, "integrator": "path",
                     "sampler": "independent", "rfilter": "box", "hide_emitters": True,
                     "shape": f"{CURVE_SHAPE} along the groom's polylines (afhfit.reference.mitsuba.polyline_bspline, "
                              f"{POLYLINE_PIECES} pieces per segment), {len(curves)} shapes of at most "
                              f"{MAX_SPANS_PER_SHAPE} spans"},
        "bsdf": {"type": "hair", **bsdf},
        "hair": args.hair,
        "spp": args.spp,
        "max_depth": args.max_depth,
        "seed": args.seed,
        "width": width,
        "height": height,
        "file_format": "OpenEXR RGBA half float, ZIP; linear Rec.709; A = coverage; RGB premultiplied",
        "groom": {"source": scene.groom.path, "strands": groom.n_strands, "points": groom.n_points,
                  "digest": groom_digest(groom)},
        "machine": {"cpu": _cpu_name(), "cores_visible": os.cpu_count(), "python": platform.python_version()},
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "lights": {},
    }
    images = {}
    for light in lights:
        image, wall, cpu = timed_render(scene, groom, light, render_settings, args.seed, curves)
        write_exr(args.out / f"{light.name}.exr", image)
        images[light.name] = image
        settings["lights"][light.name] = {
            "split": light.split,
            "direction": [round(float(v), 6) for v in light.direction],
            "irradiance": [float(v) for v in light.irradiance],
            "seconds_wall": round(wall, 1),
            "seconds_cpu": round(cpu, 1),
            **hair_statistics(image),
        }
        print(f"{light.name}: {wall:.1f} s wall, {cpu:.1f} s CPU, {hair_statistics(image)}", flush=True)

    if args.noise_light:
        light = select_lights(scene, [args.noise_light])[0]
        first = images.get(light.name)
        if first is None:
            first, *_ = timed_render(scene, groom, light, render_settings, args.seed, curves)
        second, wall, cpu = timed_render(scene, groom, light, render_settings, args.seed + 1, curves)
        between = relative_rmse(first, second)
        settings["noise"] = {
            "light": light.name,
            "seeds": [args.seed, args.seed + 1],
            "relative_rmse_between_renders": round(between, 5),
            "relative_rmse_per_render": round(between / np.sqrt(2.0), 5),
            "relative_rmse_between_by_block_size": noise_by_scale(first, second),
            "definition": "RMSE of RGB over pixels with alpha > 0.5 in both, divided by their mean RGB",
            "seconds_wall": round(wall, 1),
        }
        print(f"noise ({light.name}): relative RMSE between two seeds {between:.4f}", flush=True)

    merge_settings(args.out, settings)
    return settings


MERGED_MUST_AGREE = ("scene_name", "bsdf", "max_depth", "width", "height")
# The groom is compared by what the camera sees of it, not by its digest: the digest hashes the
# arrays' bits, and the procedural wig generated on 2026-12-21 and on 2026-12-24 by the same code
# hashed differently while its coverage differed by exactly the samples' noise (0.98x of it).
COVERAGE_NOISE_LIMIT = 1.5  # squared coverage differences over their binomial expectation


def coverage_agreement(one: np.ndarray, two: np.ndarray, spp_1: int, spp_2: int) -> float:
    """sum (A_1 - A_2)^2 over its expectation for one coverage p per pixel, each render's A the
    share of its samples that hit hair: sum p (1 - p) (1/spp_1 + 1/spp_2), p their weighted mean.
    About 1 for renders of the same groom, more where any fibre moved."""
    p = (spp_1 * one[..., 3] + spp_2 * two[..., 3]) / (spp_1 + spp_2)
    expected = float(np.sum(p * (1.0 - p))) * (1.0 / spp_1 + 1.0 / spp_2)
    return float(np.sum((one[..., 3] - two[..., 3]) ** 2)) / max(expected, 1e-30)


def merge_command(args) -> dict:
    """Average the renders of two folders, light by light, weighted by their samples per pixel:
    an image of spp_1 + spp_2 samples. Their difference measures the noise: with each render's
    variance c / spp, the appearance error between them (fit/report.py's, at the first's
    exposure) is sqrt(c (1/spp_1 + 1/spp_2)), so the merged image's own is
    sqrt(c / (spp_1 + spp_2)), recorded per light in settings.json."""
    from afhfit.fit.report import appearance_error

    first, second = (read_settings(folder) for folder in (args.first, args.second))
    groom_1, groom_2 = ({k: v for k, v in settings["groom"].items() if k != "digest"} for settings in (first, second))
    if groom_1 != groom_2:
        raise InputError(f"{args.second / 'settings.json'}: groom {groom_2} differs from {args.first / 'settings.json'}'s {groom_1}")
    for key in MERGED_MUST_AGREE:
        if first.get(key) != second.get(key):
            raise InputError(f"{args.second / 'settings.json'}: {key} differs from {args.first / 'settings.json'}'s: not renders of the same image")
    shared = seeds(first) & seeds(second)
    if shared:
        raise InputError(f"{args.second / 'settings.json'}: seed {sorted(shared)[0]} is the first's too: the same samples twice")
    lights = list(first["lights"])
    if sorted(lights) != sorted(second["lights"]):
        raise InputError(f"{args.second / 'settings.json'}: lights {sorted(second['lights'])}, the first's are {sorted(lights)}")
    spp_1, spp_2 = first["spp"], second["spp"]
    images = {}
    merged = {**first, "spp": spp_1 + spp_2, "seed": sorted(seeds(first) | seeds(second)),
              "merged_from": [{"folder": str(f), "spp": s["spp"], "seed": s["seed"], "date": s.get("date"),
                               "groom_digest": s["groom"].get("digest")}
                              for f, s in ((args.first, first), (args.second, second))],
              "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
              "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]), "lights": {}}
    merged.pop("noise", None)  # measured on the first's samples only
    for name in lights:
        one, two = (read_rgba(folder / f"{name}.exr") for folder in (args.first, args.second))
        if one.shape != two.shape:
            raise InputError(f"{args.second / (name + '.exr')}: {two.shape[1]}x{two.shape[0]}, the first's is {one.shape[1]}x{one.shape[0]}")
        agreement = coverage_agreement(one, two, spp_1, spp_2)
        if agreement > COVERAGE_NOISE_LIMIT:
            raise InputError(f"{args.second / (name + '.exr')}: its coverage differs from the first's by {agreement:.2f}x "
                             "the samples' noise: not the same groom")
        images[name] = (spp_1 * one + spp_2 * two) / (spp_1 + spp_2)
        mask = (one[..., 3] > 0.5) & (two[..., 3] > 0.5)
        between = appearance_error(two[..., :3], one[..., :3], mask)["appearance_rmse"]
        per_sample = between**2 / (1.0 / spp_1 + 1.0 / spp_2)
        merged["lights"][name] = {
            **first["lights"][name],
            "seconds_wall": round(first["lights"][name]["seconds_wall"] + second["lights"][name]["seconds_wall"], 1),
            "seconds_cpu": round(first["lights"][name]["seconds_cpu"] + second["lights"][name]["seconds_cpu"], 1),
            **hair_statistics(images[name]),
            "noise": {"appearance_rmse_between": round(between, 5), "coverage_difference_over_noise": round(agreement, 3),
                      "appearance_rmse_merged": round(float(np.sqrt(per_sample / (spp_1 + spp_2))), 5),
                      "relative_rmse_between_by_block_size": noise_by_scale(one, two)},
        }
        print(f"{name}: appearance error between the two {between:.4f}, the merged image's own about "
              f"{merged['lights'][name]['noise']['appearance_rmse_merged']:.4f}", flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    for name, image in images.items():  # only once every light has been read and checked
        write_exr(args.out / f"{name}.exr", image)
    write_settings(args.out, merged)
    return merged


def read_settings(folder: Path) -> dict:
    """A folder of renders' settings.json."""
    path = folder / "settings.json"
    if not path.exists():
        raise InputError(f"{path}: missing (not a folder of renders)")
    return json.loads(path.read_text())


def seeds(settings: dict) -> set:
    """The seeds a folder's renders were made with (one, or a list once merged)."""
    seed = settings.get("seed")
    return set(seed) if isinstance(seed, list) else {seed}


def merge_settings(folder: Path, settings: dict) -> None:
    """Write the folder's settings.json; lights rendered in an earlier run (``--lights``) keep their entries."""
    if (folder / "settings.json").exists():
        old = read_settings(folder)
        settings["lights"] = {**old.get("lights", {}), **settings["lights"]}
        if "noise" not in settings and "noise" in old:
            settings["noise"] = old["noise"]
    write_settings(folder, settings)


def write_settings(folder: Path, settings: dict) -> None:
    """The folder's settings.json, written whole or not at all."""
    write_text_atomic(folder / "settings.json", json.dumps(settings, indent=2) + "\n")


def photographed(rgba: np.ndarray, gain: np.ndarray, background: np.ndarray, noise: float,
                 rng: np.random.Generator) -> np.ndarray:
    """What a camera records of the rendered hair (RGB premultiplied by coverage A): its
    gains times the hair, over the backdrop, plus sensor noise, clipped at full scale:

        clip(gain * rgb + (1 - A) * background + noise, 0, 1)   (CONTRACT.md, "Photographs")
    """
    linear = gain * rgba[..., :3] + (1.0 - rgba[..., 3:4]) * background
    return np.clip(linear + rng.normal(0.0, noise, linear.shape), 0.0, 1.0)


def write_srgb_jpeg(path: Path, linear: np.ndarray, quality: int) -> None:
    """8-bit sRGB JPEG, no alpha."""
    height, width, _ = linear.shape
    spec = oiio.ImageSpec(width, height, 3, "uint8")
    spec.channelnames = ("R", "G", "B")
    spec.attribute("oiio:ColorSpace", "sRGB")
    spec.attribute("Compression", f"jpeg:{quality}")
    write_image(path, np.round(srgb_encode(linear) * 255.0).astype(np.uint8), spec)


def write_matte_png(path: Path, coverage: np.ndarray) -> None:
    """8-bit grey PNG, white = hair: coverage as stored values (data, no transfer function)."""
    height, width = coverage.shape
    spec = oiio.ImageSpec(width, height, 1, "uint8")
    spec.channelnames = ("Y",)
    write_image(path, np.round(np.clip(coverage, 0.0, 1.0) * 255.0).astype(np.uint8)[..., None], spec)


def photo_command(args: argparse.Namespace) -> dict:
    """One JPEG per EXR of ``args.source`` (photographed), and matte.png: the mean coverage of the
    renders (the groom and the camera are the same under every light)."""
    sources = sorted(args.source.glob("*.exr"))
    if not sources:
        raise InputError(f"{args.source}: no .exr files")
    if not args.exposure > 0 or min(args.white_balance) <= 0:
        raise InputError(f"--exposure and --white-balance must be positive, got {args.exposure}, {args.white_balance}")
    gain = args.exposure * np.asarray(args.white_balance)
    background = np.asarray(args.background)
    rng = np.random.default_rng(args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    coverages, lights = [], {}
    for source in sources:
        rgba = read_rgba(source)
        photo = photographed(rgba, gain, background, args.noise, rng)
        write_srgb_jpeg(args.out / f"{source.stem}.jpg", photo, args.quality)
        coverages.append(rgba[..., 3])
        hair = rgba[..., 3] > 0.5
        lights[source.stem] = {"clipped_hair_fraction": round(float(np.mean(photo[hair].max(axis=-1) >= 1.0)), 5)}
        print(f"{source.stem}.jpg: {lights[source.stem]}", flush=True)
    write_matte_png(args.out / "matte.png", np.mean(coverages, axis=0))
    settings = {
        "converted_from": os.path.relpath(args.source.resolve(), args.out.resolve()),
        "model": "clip(exposure * white_balance * rgb + (1 - A) * background + N(0, noise), 0, 1), sRGB, 8-bit JPEG",
        "exposure": args.exposure,
        "white_balance": list(args.white_balance),
        "background": list(args.background),
        "noise": args.noise,
        "jpeg_quality": args.quality,
        "seed": args.seed,
        "matte": "matte.png: 8-bit grey, mean alpha of the sources, stored linearly (white = hair)",
        "file_format": "JPEG 8-bit RGB, sRGB transfer function, no alpha",
        "images": [f"{s.stem}.jpg" for s in sources],
        "lights": lights,
        "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
    }
    (args.out / "settings.json").write_text(json.dumps(settings, indent=2) + "\n")
    return settings


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        if args.command == "render":
            render_command(args)
        elif args.command == "merge":
            merge_command(args)
        else:
            photo_command(args)
    except InputError as e:
        print(f"make_references: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
