"""Bad input to `afhfit fit`: one clear InputError, raised before any slow work, nothing written."""

import numpy as np
import pytest

from afhfit.errors import InputError
from afhfit.fit import fit
from afhfit.io.images import write_image
from afhfit.scene import load_scene

SIZE = 16


def write_scene(folder, lights, fit_table="", size=SIZE):
    text = [
        "[camera]",
        "origin = [0.0, 0.4, 9.0]",
        "target = [0.0, -0.55, 0.0]",
        "up = [0.0, 1.0, 0.0]",
        "fov = 30.0",
        f"width = {size}",
        f"height = {size}",
        "[groom]",
        'path = "procedural:wig"',
        "strands = 200",
    ]
    for light in lights:
        text += ["[[light]]"] + [f"{key} = {value!r}".replace("'", '"') for key, value in light.items()]
    if fit_table:
        text += ["[fit]", fit_table]
    path = folder / "scene.toml"
    path.write_text("\n".join(text) + "\n")
    return path


def reference(folder, name, size=SIZE, value=0.1):
    image = np.full((size, size, 4), value, np.float32)
    image[..., 3] = 1.0
    write_image(folder / f"{name}.exr", image)
    return f"{name}.exr"


def light(name, split="train", reference=None):
    table = {"name": name, "direction": [0.0, -0.3, -1.0], "split": split}
    if reference is not None:
        table["reference"] = reference
    return table


def fails(scene_path, out, match):
    with pytest.raises(InputError, match=match):
        fit(load_scene(scene_path), out=out, progress=None)
    assert not out.exists(), "a failed fit must not write anything"


def test_missing_reference_file(tmp_path):
    scene = write_scene(tmp_path, [light("front", reference="nowhere.exr")])
    fails(scene, tmp_path / "out", "nowhere.exr: no such reference image")


def test_train_light_without_reference(tmp_path):
    scene = write_scene(tmp_path, [light("front")])
    fails(scene, tmp_path / "out", "train light 'front' has no reference")


def test_reference_of_the_wrong_size(tmp_path):
    scene = write_scene(tmp_path, [light("front", reference=reference(tmp_path, "front", size=SIZE + 2))])
    fails(scene, tmp_path / "out", r"18x18 pixels, but the camera is 16x16")


def test_reference_with_nan_pixels(tmp_path):
    image = np.full((SIZE, SIZE, 4), 0.1, np.float32)
    image[3, 5, 1] = np.nan
    write_image(tmp_path / "front.exr", image)
    scene = write_scene(tmp_path, [light("front", reference="front.exr")])
    fails(scene, tmp_path / "out", "NaN or infinite")


def test_no_train_light(tmp_path):
    scene = write_scene(tmp_path, [light("front", split="heldout", reference=reference(tmp_path, "front"))])
    fails(scene, tmp_path / "out", "a fit needs at least one")


def test_frozen_control_that_does_not_exist(tmp_path):
    scene = write_scene(tmp_path, [light("front", reference=reference(tmp_path, "front"))], 'freeze = ["r_shfit"]')
    fails(scene, tmp_path / "out", "unknown control 'r_shfit'")


def test_unknown_fit_key(tmp_path):
    scene = write_scene(tmp_path, [light("front", reference=reference(tmp_path, "front"))], "max_step = 3")
    fails(scene, tmp_path / "out", "unknown key 'max_step'")


def test_unknown_solver(tmp_path):
    scene = write_scene(tmp_path, [light("front", reference=reference(tmp_path, "front"))])
    with pytest.raises(InputError, match="unknown solver 'newton'"):
        fit(load_scene(scene), solver="lm,newton", out=tmp_path / "out", progress=None)
    assert not (tmp_path / "out").exists()
