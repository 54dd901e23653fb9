"""afhfit.render.render: a scene and a preset in, one linear RGBA float32 image per light out."""

import numpy as np
import pytest

from afhfit.groom.mitsuba import write_mitsuba_curves
from afhfit.groom.strands import Groom
from afhfit.io.presets import default_preset
from afhfit.render import prepare_scene, render
from afhfit.scene import scene_from_dict


@pytest.fixture
def scene(tmp_path, monkeypatch):
    monkeypatch.setenv("AFHFIT_CACHE", str(tmp_path / "cache"))
    rng = np.random.default_rng(0)
    n = 60
    roots = rng.uniform(-0.5, 0.5, (n, 3)) * [1, 0, 1] + [0, 0.5, 0]
    s = np.linspace(0, 1, 5)[None, :, None]
    points = (roots[:, None] + s * [0, -1.0, 0]).reshape(-1, 3).astype(np.float32)
    write_mitsuba_curves(Groom(points, np.full(len(points), 0.01, np.float32), np.arange(0, len(points) + 1, 5)),
                         tmp_path / "groom.txt")
    return scene_from_dict({
        "camera": {"origin": [0, 0, 5], "target": [0, 0, 0], "up": [0, 1, 0], "fov": 30.0, "width": 24, "height": 20},
        "groom": {"path": "groom.txt"},
        "light": [{"name": "key", "direction": [0.3, -0.4, -1.0]}, {"name": "rim", "direction": [0, 0.2, 1.0]}],
        "render": {"shadow_resolution": 32},
    }, tmp_path / "scene.toml")


def test_render_gives_rgba_per_light(scene):
    images = render(scene, default_preset("afc"))
    assert set(images) == {"key", "rim"}
    alpha = np.asarray(prepare_scene(scene).alpha)
    for image in images.values():
        assert image.shape == (20, 24, 4) and image.dtype == np.float32
        assert np.isfinite(image).all()
        np.testing.assert_array_equal(image[..., 3], alpha)
        assert np.all(image[alpha == 0, :3] == 0)  # no hair, no light (black background)
    assert images["key"][..., :3].max() > 0


def test_render_only_the_lights_asked_for(scene):
    assert set(render(scene, default_preset("afc"), light_names=["rim"])) == {"rim"}
