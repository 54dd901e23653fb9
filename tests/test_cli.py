"""The command line: ``python -m afhfit`` as a user runs it, and ``main`` in-process for the rest.

Bad input exits 2 with one line on stderr and no traceback; other failures exit 1; no command
leaves an output file (or a temporary one) behind when it fails.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from afhfit import cli
from afhfit.io.images import read_image
from afhfit.io.presets import default_preset, load_preset, save_preset
from afhfit.shading import SHADERS

REPO = Path(__file__).resolve().parents[1]

SCENE = """
[camera]
origin = [0.0, 0.0, 5.0]
target = [0.0, 0.0, 0.0]
up = [0.0, 1.0, 0.0]
fov = 30.0
width = 8
height = 6
[[light]]
name = "front"
direction = [0.0, 0.0, -1.0]
[[light]]
name = "rim"
direction = [0.0, 0.0, 1.0]
split = "heldout"
"""


def afhfit(*args, cwd):
    """Run ``python -m afhfit ARGS`` in ``cwd``; returns the CompletedProcess."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))}
    return subprocess.run([sys.executable, "-m", "afhfit", *args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=300)


def assert_one_line_error(stderr: str, *fragments):
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("afhfit: error: "), stderr
    assert "Traceback" not in stderr
    for fragment in fragments:
        assert fragment in lines[0]


@pytest.fixture
def preset_file(tmp_path):
    path = tmp_path / "preset.json"
    save_preset(default_preset(), path)
    return path


# ---------------------------------------------------------------- as a user runs it


def test_export_to_usd(tmp_path, preset_file):
    result = afhfit("export", "preset.json", "--to", "hair.usda", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert load_preset(tmp_path / "hair.usda").shader == "afc"


def test_lobes_writes_a_png(tmp_path, preset_file):
    result = afhfit("lobes", "preset.json", "--out", "lobes.png", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "lobes.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lobes.png", "preset.json"]


def test_missing_preset_file(tmp_path):
    result = afhfit("export", "missing.json", "--to", "out.toml", cwd=tmp_path)
    assert result.returncode == 2
    assert_one_line_error(result.stderr, "missing.json", "no such preset file")
    assert list(tmp_path.iterdir()) == []


def test_bad_preset_key_leaves_no_output(tmp_path):
    (tmp_path / "bad.json").write_text(json.dumps(
        {"format": "afhfit-preset", "version": 1, "shader": "afc", "params": {"r_widht": 5.0}}))
    result = afhfit("export", "bad.json", "--to", "out.usda", cwd=tmp_path)
    assert result.returncode == 2
    assert_one_line_error(result.stderr, "bad.json", "'r_widht'")
    assert [p.name for p in tmp_path.iterdir()] == ["bad.json"]


@pytest.mark.parametrize("args, fragment", [
    (["frobnicate"], "invalid choice: 'frobnicate'"),
    ([], "required: COMMAND"),
    (["export", "preset.json"], "--to"),
])
def test_usage_errors(tmp_path, args, fragment):
    result = afhfit(*args, cwd=tmp_path)
    assert result.returncode == 2
    assert_one_line_error(result.stderr, fragment)


# ---------------------------------------------------------------- in-process


def test_help_exits_0(capsys):
    with pytest.raises(SystemExit) as info:
        cli.main(["--help"])
    assert info.value.code == 0 and "export" in capsys.readouterr().out


def test_render_writes_one_rgba_exr_per_light(tmp_path, preset_file, monkeypatch):
    (tmp_path / "scene.toml").write_text(SCENE)
    rendered = {"front": np.full((6, 8, 4), 0.25, np.float32), "rim": np.full((6, 8, 4), 0.5, np.float32)}
    monkeypatch.setattr(cli, "lazy_command", lambda module, function: lambda scene, preset: rendered)
    status = cli.main(["render", str(tmp_path / "scene.toml"), "--preset", str(preset_file), "--out", str(tmp_path / "out")])
    assert status == 0
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["front.exr", "rim.exr"]
    rgb, alpha = read_image(tmp_path / "out" / "rim.exr")
    np.testing.assert_array_equal(rgb, 0.5)
    np.testing.assert_array_equal(alpha, 0.5)


def test_unexpected_error_exits_1_with_traceback_only_when_debugging(tmp_path, preset_file, monkeypatch, capsys):
    (tmp_path / "scene.toml").write_text(SCENE)

    def broken_render(scene, preset):
        raise RuntimeError("the renderer fell over")

    monkeypatch.setattr(cli, "lazy_command", lambda module, function: broken_render)
    args = ["render", str(tmp_path / "scene.toml"), "--preset", str(preset_file), "--out", str(tmp_path / "out")]
    assert cli.main(args) == 1
    assert_one_line_error(capsys.readouterr().err, "RuntimeError: the renderer fell over")
    assert list((tmp_path / "out").iterdir()) == []
    assert cli.main(args + ["--debug"]) == 1
    assert "Traceback" in capsys.readouterr().err


def test_bad_scene_is_exit_2(tmp_path, preset_file, capsys):
    (tmp_path / "scene.toml").write_text(SCENE.replace("fov = 30.0", "fov = 30.0\nfocal = 50"))
    status = cli.main(["render", str(tmp_path / "scene.toml"), "--preset", str(preset_file), "--out", str(tmp_path / "out")])
    assert status == 2
    assert_one_line_error(capsys.readouterr().err, "scene.toml", "'focal'")
    assert not (tmp_path / "out").exists()


def test_out_that_is_a_file_is_exit_2(tmp_path, preset_file, capsys):
    (tmp_path / "scene.toml").write_text(SCENE)
    status = cli.main(["render", str(tmp_path / "scene.toml"), "--preset", str(preset_file), "--out", str(preset_file)])
    assert status == 2
    assert_one_line_error(capsys.readouterr().err, "must be a directory")


def test_missing_command_module_is_exit_1(capsys, monkeypatch):
    monkeypatch.setattr(cli, "run_fit", lambda args: cli.lazy_command("afhfit.no_such_module", "fit_command")(args))
    assert cli.main(["fit", "scene.toml", "--out", "out"]) == 1
    assert_one_line_error(capsys.readouterr().err, "afhfit.no_such_module.fit_command is not part of this installation")


def test_lazy_command_finds_or_refuses():
    assert cli.lazy_command("afhfit.io.presets", "load_preset") is load_preset
    with pytest.raises(cli.CommandUnavailable):
        cli.lazy_command("afhfit.io.presets", "no_such_function")
    with pytest.raises(cli.CommandUnavailable):
        cli.lazy_command("afhfit.io.no_such_module", "main")


@pytest.mark.parametrize("shader", sorted(set(SHADERS) - {"afc"}))
def test_lobes_for_the_other_shaders(tmp_path, shader, capsys):
    save_preset(default_preset(shader), tmp_path / "preset.json")
    assert cli.main(["lobes", str(tmp_path / "preset.json"), "--out", str(tmp_path / "lobes.svg")]) == 0
    assert (tmp_path / "lobes.svg").read_text().lstrip().startswith("<?xml")


def test_lobes_to_an_unknown_type_is_exit_2(tmp_path, preset_file, capsys):
    assert cli.main(["lobes", str(preset_file), "--out", str(tmp_path / "lobes.xyz")]) == 2
    assert_one_line_error(capsys.readouterr().err, "lobes.xyz")
    assert not (tmp_path / "lobes.xyz").exists()
