"""The scene loader: valid files load with their defaults; every mistake is an InputError naming the key."""

import copy
import os

import numpy as np
import pytest

from afhfit.errors import InputError
from afhfit.scene import load_scene, scene_from_dict

SCENE = {
    "camera": {"origin": [0.0, 0.4, 9.0], "target": [0.0, -0.55, 0.0], "up": [0.0, 1.0, 0.0], "fov": 30.0,
               "width": 64, "height": 48},
    "groom": {"path": "groom.hair"},
    "light": [
        {"name": "front", "direction": [0.0, -0.25, -1.0], "irradiance": [3.0, 3.0, 3.0], "reference": "front.exr"},
        {"name": "side", "direction": [1.0, 0.0, 0.0], "split": "heldout"},
    ],
}

SCENE_TOML = """
name = "test-scene"
[camera]
origin = [0.0, 0.4, 9.0]
target = [0.0, -0.55, 0.0]
up = [0.0, 1.0, 0.0]
fov = 30.0
width = 64
height = 48
[groom]
path = "grooms/groom.hair"
[[light]]
name = "front"
direction = [0.0, -0.25, -1.0]
irradiance = [3.0, 3.0, 3.0]
reference = "refs/front.exr"
split = "train"
"""


def with_change(change):
    data = copy.deepcopy(SCENE)
    change(data)
    return data


def error_of(data) -> str:
    with pytest.raises(InputError) as info:
        scene_from_dict(data)
    return str(info.value)


def test_valid_scene_loads_with_defaults():
    scene = scene_from_dict(copy.deepcopy(SCENE))
    assert (scene.camera.width, scene.camera.height, scene.camera.fov) == (64, 48, 30.0)
    front, side = scene.lights
    np.testing.assert_allclose(front.direction, np.array([0.0, -0.25, -1.0]) / np.linalg.norm([0.0, -0.25, -1.0]))
    np.testing.assert_allclose(side.irradiance, [1.0, 1.0, 1.0])
    assert (front.split, side.split, side.reference, front.colorspace) == ("train", "heldout", None, None)
    assert [light.name for light in scene.lights_in("heldout")] == ["side"]
    assert scene.shader == "afc" and scene.render.antialias == 2


@pytest.mark.parametrize("change, named", [
    (lambda d: d.update(lihgt=[]), "lihgt"),
    (lambda d: d["camera"].update(fvo=30.0), "fvo"),
    (lambda d: d["light"][0].update(irradiance_scale=2.0), "irradiance_scale"),
    (lambda d: d.update(render={"antialais": 2}), "antialais"),
    (lambda d: d["groom"].update(pth="x.hair"), "pth"),
])
def test_unknown_key_is_named(change, named):
    assert f"'{named}'" in error_of(with_change(change))


@pytest.mark.parametrize("key", ["origin", "target", "up", "fov", "width", "height"])
def test_missing_camera_key_is_named(key):
    message = error_of(with_change(lambda d: d["camera"].pop(key)))
    assert "[camera]" in message and f"'{key}'" in message


def test_zero_light_direction():
    message = error_of(with_change(lambda d: d["light"][0].update(direction=[0.0, 0.0, 0.0])))
    assert "'front'.direction" in message and "zero" in message


def test_bad_split():
    message = error_of(with_change(lambda d: d["light"][1].update(split="test")))
    assert "'side'.split" in message and "'test'" in message


def test_duplicate_light_name():
    assert "'front'" in error_of(with_change(lambda d: d["light"][1].update(name="front")))


@pytest.mark.parametrize("change, named", [
    (lambda d: d["light"][0].update(name="front light"), "name"),
    (lambda d: d["light"][0].update(irradiance=[1.0, -1.0, 1.0]), "irradiance"),
    (lambda d: d["light"][0].update(colorspace="rec709"), "colorspace"),
    (lambda d: d["camera"].update(width=0), "width"),
    (lambda d: d["camera"].update(fov=180.0), "fov"),
    (lambda d: d["camera"].update(origin=[0.0, 0.0, 9.0], target=[0.0, 0.0, 0.0], up=[0.0, 0.0, -2.0]), "up"),
    (lambda d: d.update(light=[]), "[[light]]"),
    (lambda d: d.update(shader="marschner"), "shader"),
])
def test_bad_value_is_named(change, named):
    assert named in error_of(with_change(change))


def test_relative_paths_resolve_against_the_scene_folder(tmp_path, monkeypatch):
    folder = tmp_path / "scenes"
    folder.mkdir()
    (folder / "scene.toml").write_text(SCENE_TOML)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    scene = load_scene(os.path.relpath(folder / "scene.toml"))
    assert scene.name == "test-scene"
    assert (scene.lights[0].reference).resolve() == (folder / "refs" / "front.exr").resolve()
    assert os.path.realpath(scene.groom.path) == os.path.realpath(folder / "grooms" / "groom.hair")


def test_procedural_groom_is_not_a_path():
    scene = scene_from_dict(with_change(lambda d: d.update(groom={"path": "procedural:wig", "strands": 100})))
    assert scene.groom.path == "procedural:wig" and scene.groom.strands == 100


def test_file_errors_name_the_file(tmp_path):
    with pytest.raises(InputError, match="no such scene file"):
        load_scene(tmp_path / "missing.toml")
    broken = tmp_path / "broken.toml"
    broken.write_text("[camera\n")
    with pytest.raises(InputError, match="broken.toml: not valid TOML"):
        load_scene(broken)
