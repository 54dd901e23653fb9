"""The ``afhfit`` command line. See CONTRACT.md, "Command line".

Exit status: 0 success; 2 bad input or usage (an :class:`InputError` or an argparse error), as
one line ``afhfit: error: <message>`` on stderr; 1 anything else (one line, and the traceback
with ``--debug``). Commands build each output completely before writing it, and every writer is
atomic, so a failed command leaves no half-written file.

Subcommands whose code lives in other packages (fit, eval, study) are imported only when run.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import traceback
from pathlib import Path

from .errors import InputError

PROG = "afhfit"
SHADER_NAMES = ("afc", "research", "production")


class UsageError(InputError):
    """A command line argparse rejected."""


class CommandUnavailable(Exception):
    """A subcommand whose implementing module is not part of this installation."""


class _Parser(argparse.ArgumentParser):
    """argparse, but an error is raised (and reported in one line by :func:`main`), not printed with the usage."""

    def error(self, message):
        raise UsageError(f"{message} (see '{self.prog} --help')")


# ---------------------------------------------------------------- commands


def run_fit(args) -> int:
    return lazy_command("afhfit.fit", "fit_command")(args)


def run_eval(args) -> int:
    return lazy_command("afhfit.fit.report", "eval_command")(args)


def run_study(args) -> int:
    return lazy_command("afhfit.fit.study", "study_command")(args)


def run_render(args) -> int:
    """Render every light of the scene with the preset: ``DIR/<light>.exr``, linear RGBA; with
    ``--passes`` also ``DIR/passes/<light>.exr`` (:func:`pass_channels`)."""
    from .io.images import write_exr_channels, write_image
    from .io.presets import load_preset
    from .scene import load_scene

    scene = load_scene(args.scene)
    preset = load_preset(args.preset)
    out = output_directory(args.out)
    # every image is in memory before the first file is written
    if args.passes:
        images, passes = lazy_command("afhfit.render", "render_and_passes")(scene, preset)
    else:
        images, passes = lazy_command("afhfit.render", "render")(scene, preset), {}
    for name, image in images.items():
        write_image(out / f"{name}.exr", image)
        print(out / f"{name}.exr")
    if passes:
        folder = output_directory(out / "passes")
        for name, light_passes in passes.items():
            write_exr_channels(folder / f"{name}.exr", pass_channels(light_passes))
            print(folder / f"{name}.exr")
    return 0


def pass_channels(passes: dict) -> dict:
    """{"direct": (H, W, 3), ..., "A": (H, W)} -> the EXR channels {"direct.R": (H, W), ..., "A": ...}."""
    channels = {f"{name}.{channel}": image[..., k] for name, image in passes.items() if name != "A"
                for k, channel in enumerate("RGB")}
    return {**channels, "A": passes["A"]}


def run_export(args) -> int:
    from .io.presets import export_preset, load_preset

    export_preset(load_preset(args.preset), args.to)
    print(args.to)
    return 0


def run_lobes(args) -> int:
    from .io.presets import load_preset
    from .plots import plot_lobes

    plot_lobes(load_preset(args.preset), args.out)
    print(args.out)
    return 0


def lazy_command(module: str, function: str):
    """``module.function``, imported now; CommandUnavailable if this installation lacks it."""
    try:
        loaded = importlib.import_module(module)
    except ModuleNotFoundError as e:
        if e.name is None or not (module == e.name or module.startswith(e.name + ".")):
            raise  # the module is there but something it imports is missing
        loaded = None
    if not callable(getattr(loaded, function, None)):
        raise CommandUnavailable(f"{module}.{function} is not part of this installation")
    return getattr(loaded, function)


def output_directory(path: str | Path) -> Path:
    """``path`` as an existing directory (created if need be), or an InputError naming it."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(f"{path}: --out must be a directory, and this is a file")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"{path}: cannot create the output directory ({e.strerror})") from None
    return path


# ---------------------------------------------------------------- parser


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog=PROG, description="Fit the artist-friendly hair shader (Sadeghi et al. 2010) to reference images.")
    parser.add_argument("--debug", action="store_true", help="print the traceback of an unexpected error")
    debug = _Parser(add_help=False)
    debug.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=argparse.SUPPRESS)
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    fit = commands.add_parser("fit", parents=[debug], help="fit a shader to the scene's train lights")
    fit.add_argument("scene", metavar="SCENE", help="scene file (TOML)")
    fit.add_argument("--out", required=True, metavar="DIR", help="output directory")
    fit.add_argument("--shader", choices=SHADER_NAMES, default=None, help="shader to fit (default: the scene's, afc)")
    fit.add_argument("--solver", default=None, metavar="NAME", help="optimiser (default: the scene's [fit] setting)")
    fit.set_defaults(run=run_fit)

    render = commands.add_parser("render", parents=[debug], help="render every light with a preset")
    render.add_argument("scene", metavar="SCENE", help="scene file (TOML)")
    render.add_argument("--preset", required=True, metavar="PRESET", help="preset file (JSON, TOML or USD)")
    render.add_argument("--out", required=True, metavar="DIR", help="output directory: DIR/<light>.exr")
    render.add_argument("--passes", action="store_true",
                        help="also write DIR/passes/<light>.exr: direct, multiple and per-lobe RGB, and A")
    render.set_defaults(run=run_render)

    evaluate = commands.add_parser("eval", parents=[debug], help="score a preset against the references")
    evaluate.add_argument("scene", metavar="SCENE", help="scene file (TOML)")
    evaluate.add_argument("--preset", required=True, metavar="PRESET", help="preset file (JSON, TOML or USD)")
    evaluate.add_argument("--out", default=None, metavar="DIR", help="also write the report and renders here")
    evaluate.set_defaults(run=run_eval)

    export = commands.add_parser("export", parents=[debug], help="convert a preset to JSON, TOML or USD")
    export.add_argument("preset", metavar="PRESET", help="preset file (JSON, TOML or USD)")
    export.add_argument("--to", required=True, metavar="FILE", help="output file: .json, .toml, .usda, .usd or .usdc")
    export.set_defaults(run=run_export)

    lobes = commands.add_parser("lobes", parents=[debug], help="plot a preset's scattering lobes")
    lobes.add_argument("preset", metavar="PRESET", help="preset file (JSON, TOML or USD)")
    lobes.add_argument("--out", required=True, metavar="FILE", help="output image (.png, .pdf, .svg)")
    lobes.set_defaults(run=run_lobes)

    study = commands.add_parser("study", parents=[debug], help="run the fitting study on a scene")
    study.add_argument("scene", metavar="SCENE", help="scene file (TOML)")
    study.add_argument("--out", required=True, metavar="DIR", help="output directory")
    study.set_defaults(run=run_study)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status."""
    argv = sys.argv[1:] if argv is None else argv
    debug = "--debug" in argv
    try:
        args = build_parser().parse_args(argv)
        return int(args.run(args) or 0)
    except InputError as e:
        _error(str(e))
        return 2
    except KeyboardInterrupt:
        _error("interrupted")
        return 1
    except Exception as e:  # noqa: BLE001 - the command line's last resort: one line, exit 1
        if debug:
            traceback.print_exc()
        message = str(e) if isinstance(e, CommandUnavailable) else f"{type(e).__name__}: {e}"
        _error(message + ("" if debug or isinstance(e, CommandUnavailable) else " (run with --debug for the traceback)"))
        return 1


def _error(message: str) -> None:
    print(f"{PROG}: error: {' '.join(message.split())}", file=sys.stderr)
