"""The precompute cache (afhfit/render/cache.py): a damaged, foreign or outdated entry is reported
once, recomputed and overwritten, and the images equal those of a clean cache exactly."""

import re
import shutil

import numpy as np
import pytest

from afhfit.groom.mitsuba import write_mitsuba_curves
from afhfit.groom.strands import Groom
from afhfit.io.presets import default_preset
from afhfit.render import render
from afhfit.render.cache import FORMAT_VERSION, Cache, checksum
from afhfit.scene import scene_from_dict

DAMAGED = re.compile(r"^afhfit: cache entry (\S+) is damaged \((.+)\); recomputing$")


@pytest.fixture
def scene(tmp_path, monkeypatch):
    """A 60-strand groom (file) under two lights, 24x20, cached under tmp_path/cache."""
    monkeypatch.setenv("AFHFIT_CACHE", str(tmp_path / "cache"))
    rng = np.random.default_rng(1)
    n = 60
    roots = rng.uniform(-0.5, 0.5, (n, 3)) * [1, 0, 1] + [0, 0.5, 0]
    s = np.linspace(0, 1, 5)[None, :, None]
    points = (roots[:, None] + s * [0, -1.0, 0] + s**2 * rng.normal(0, 0.15, (n, 1, 3))).reshape(-1, 3)
    write_mitsuba_curves(Groom(points.astype(np.float32), np.full(len(points), 0.01, np.float32),
                               np.arange(0, len(points) + 1, 5)), tmp_path / "groom.txt")
    return scene_from_dict({
        "camera": {"origin": [0, 0, 5], "target": [0, 0, 0], "up": [0, 1, 0], "fov": 30.0, "width": 24, "height": 20},
        "groom": {"path": "groom.txt"},
        "light": [{"name": "key", "direction": [0.3, -0.4, -1.0]}, {"name": "rim", "direction": [-0.2, 0.3, 1.0]}],
        "render": {"shadow_resolution": 32},
    }, tmp_path / "scene.toml")


def entries(directory):
    """{"fragments": path, "counts": [path, path]} of the cache (sorted, so fixed per scene)."""
    return {"fragments": next(directory.glob("fragments-*.npz")), "counts": sorted(directory.glob("counts-*.npz"))}


def reported(stderr: str) -> list[tuple[str, str]]:
    """(path, why) of each 'damaged' line; every line about the cache must be one of them."""
    lines = [line for line in stderr.splitlines() if "cache entry" in line]
    matches = [DAMAGED.match(line) for line in lines]
    assert all(matches), stderr
    return [m.groups() for m in matches]


def truncate(path, other):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def foreign(path, other):
    shutil.copyfile(other, path)


def garbage(path, other):
    path.write_bytes(np.random.default_rng(7).bytes(path.stat().st_size))


def outdated(path, other):
    """What the cache wrote before its entries checked themselves: the arrays alone."""
    with np.load(path) as data:
        arrays = {name: data[name] for name in data.files if not name.startswith("__")}
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def tampered(path, other):
    """Valid zip and metadata, one array value changed: only the checksum can tell."""
    with np.load(path) as data:
        arrays = {name: data[name] for name in data.files}
    name = "counts" if "counts" in arrays else "weight"
    arrays[name] = arrays[name].copy()
    arrays[name].flat[len(arrays[name].flat) // 2] += 1
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def incomplete(path, other):
    """A well-formed entry of the right kind and key that lacks an array (a layout changed
    without a new FORMAT_VERSION)."""
    kind, key = path.stem.split("-", 1)
    with np.load(path) as data:
        arrays = {name: data[name] for name in data.files if not name.startswith("__")}
    arrays.pop("counts" if kind == "counts" else "weight")
    Cache(path.parent).save_arrays(kind, key, **arrays, leftover=np.zeros(1))


WHY = {truncate: "unreadable", foreign: "foreign", garbage: "unreadable", outdated: "outdated", tampered: "checksum",
       incomplete: "no array"}


@pytest.mark.parametrize("damage", list(WHY), ids=lambda f: f.__name__)
@pytest.mark.parametrize("which", ["fragments", "counts"])
def test_a_damaged_entry_is_reported_once_recomputed_and_renders_the_same(scene, tmp_path, capsys, damage, which):
    preset = default_preset("afc")
    clean = render(scene, preset)
    directory = tmp_path / "cache" / "render"
    files = entries(directory)
    assert reported(capsys.readouterr().err) == []
    target = files["fragments"] if which == "fragments" else files["counts"][0]
    other = files["counts"][1] if which == "counts" else files["counts"][0]  # another key's (or kind's) entry
    damage(target, other)

    again = render(scene, preset)
    (path, why), = reported(capsys.readouterr().err)
    assert path == str(target) and why.startswith(WHY[damage]), why
    for name in clean:
        np.testing.assert_array_equal(again[name], clean[name])

    # overwritten with a good entry: read silently, nothing left beside it
    assert entries(directory) == files and len(list(directory.iterdir())) == 3
    third = render(scene, preset)
    assert reported(capsys.readouterr().err) == []
    for name in clean:
        np.testing.assert_array_equal(third[name], clean[name])


def test_arrays_round_trip_with_their_dtypes_and_metadata(tmp_path):
    cache = Cache(tmp_path)
    arrays = {"counts": np.arange(6, dtype=np.float32).reshape(2, 3), "ids": np.arange(4, dtype=np.int32),
              "note": np.array('{"a": 1}'), "empty": np.zeros((0, 3), np.float64)}
    cache.save_arrays("direct", "abc", **arrays)
    loaded = cache.load_arrays("direct", "abc")
    assert sorted(loaded) == sorted(arrays)
    for name, array in arrays.items():
        assert loaded[name].dtype == array.dtype and loaded[name].shape == array.shape
        np.testing.assert_array_equal(loaded[name], array)
    with np.load(cache.path("direct", "abc")) as data:
        assert int(data["__format__"]) == FORMAT_VERSION
        assert (str(data["__kind__"]), str(data["__key__"])) == ("direct", "abc")
        assert str(data["__checksum__"]) == checksum(arrays)
    assert cache.load_arrays("direct", "other") is None  # absent: None, and nothing reported
    assert [p.name for p in tmp_path.iterdir()] == ["direct-abc.npz"]  # no temporary file left


def test_checksum_sees_values_dtypes_shapes_and_names():
    base = {"a": np.arange(4, dtype=np.float32)}
    variants = [{"a": np.arange(4, dtype=np.float64)}, {"a": np.arange(4, dtype=np.float32).reshape(2, 2)},
                {"b": np.arange(4, dtype=np.float32)}, {"a": np.arange(1, 5, dtype=np.float32)}]
    assert checksum(base) == checksum({"a": np.arange(4, dtype=np.float32)})
    assert len({checksum(base), *(checksum(v) for v in variants)}) == 1 + len(variants)


def test_reserved_names_are_refused(tmp_path):
    with pytest.raises(ValueError, match="__"):
        Cache(tmp_path).save_arrays("counts", "k", __key__=np.zeros(1))


def test_an_unwritable_cache_is_reported_and_the_work_goes_on(tmp_path, capsys):
    (tmp_path / "file").write_text("not a directory")
    Cache(tmp_path / "file").save_arrays("counts", "k", counts=np.zeros(3))
    line, = capsys.readouterr().err.splitlines()
    assert line.startswith(f"afhfit: cannot write cache entry {tmp_path / 'file' / 'counts-k.npz'}")
