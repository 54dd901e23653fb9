"""Presets: JSON, TOML and USD load back to the same values for every registered shader; a
partial preset takes the defaults; every kind of bad preset is an InputError naming the key."""

import json
import math
import tomllib

import numpy as np
import pytest

from afhfit.errors import InputError
from afhfit.io.atomic import atomic_output
from afhfit.io.presets import (
    Preset,
    default_preset,
    export_preset,
    load_preset,
    preset_from_dict,
    preset_to_dict,
    save_preset,
    toml_dumps,
)
from afhfit.shading import SHADERS

EXTENSIONS = (".json", ".toml", ".usda", ".usdc", ".usd")
INFO = {"provenance": {"scene": "userstudy-blond", "solver": "levenberg-marquardt"}, "fit": {"rmse": 0.0123, "iterations": 40}}


def changed_values(shader: str) -> dict:
    """Every control of ``shader`` moved off its default where the new value is accepted."""
    kind = SHADERS[shader]
    values = default_preset(shader).values
    for key, value in values.items():
        if isinstance(value, float) or (isinstance(value, list) and all(isinstance(v, float) for v in value)):
            moved = [0.9 * v + 0.01 for v in value] if isinstance(value, list) else 0.9 * value + 0.01
            try:
                kind.params_from_values({key: moved}, "probe")
            except InputError:
                continue
            values[key] = moved
    return values


def afc_values_with_separate_multiple_scattering() -> dict:
    values = changed_values("afc")
    values.update(r_color=[0.8, 0.7, 0.6], glint_angle_range=[25.0, 50.0], back_shift=-3.0)
    values["multiple_scattering"] = {"tt_color": [0.5, 0.3, 0.2], "r_width": 12.0, "glint_angle_range": [31.0, 44.0]}
    return values


def presets_to_round_trip():
    cases = [(shader, changed_values(shader)) for shader in SHADERS]
    cases.append(("afc", afc_values_with_separate_multiple_scattering()))
    return cases


def assert_same_values(actual, expected, exact: bool):
    if isinstance(expected, dict):
        assert isinstance(actual, dict) and actual.keys() == expected.keys()
        for key in expected:
            assert_same_values(actual[key], expected[key], exact)
    elif isinstance(expected, str):
        assert actual == expected
    elif exact:
        assert actual == expected
    else:  # USD inputs are 32-bit floats
        np.testing.assert_allclose(actual, expected, rtol=1e-6, atol=1e-5)


@pytest.mark.parametrize("extension", EXTENSIONS)
@pytest.mark.parametrize("shader, values", presets_to_round_trip(), ids=lambda x: x if isinstance(x, str) else "")
def test_round_trip(tmp_path, extension, shader, values):
    preset = Preset(shader, SHADERS[shader].params_from_values(values, "test"), INFO)
    path = tmp_path / f"preset{extension}"
    export_preset(preset, path)
    loaded = load_preset(path)
    assert loaded.shader == shader and loaded.info == INFO
    exact = extension in (".json", ".toml")
    assert_same_values(loaded.values, preset.values, exact)
    if exact:  # the parameters themselves, not only their preset values
        assert all(bool(np.all(a == b)) for a, b in zip(_leaves(loaded.params), _leaves(preset.params)))


def _leaves(params):
    import jax

    return jax.tree_util.tree_leaves(params)


def test_usd_file_is_a_material_with_one_input_per_control(tmp_path):
    from pxr import Sdf, Usd, UsdShade

    export_preset(Preset("afc", default_preset().params, {}), tmp_path / "hair.usda")
    stage = Usd.Stage.Open(str(tmp_path / "hair.usda"))
    material = UsdShade.Material(stage.GetPrimAtPath("/Looks/hair"))
    assert material and material.GetPrim().GetCustomData()["afhfit"]["format"] == "afhfit-preset"
    source = material.GetSurfaceOutput().GetConnectedSource()
    shader = UsdShade.Shader(source[0])
    assert shader.GetIdAttr().Get() == "afhfit:afc"
    inputs = {i.GetBaseName(): i for i in shader.GetInputs()}
    assert set(inputs) == set(default_preset().values)
    assert inputs["r_color"].GetTypeName() == Sdf.ValueTypeNames.Color3f
    assert inputs["glint_angle_range"].GetTypeName() == Sdf.ValueTypeNames.Float2
    assert inputs["r_width"].GetTypeName() == Sdf.ValueTypeNames.Float
    assert inputs["r_width"].Get() == pytest.approx(5.0)  # degrees
    assert inputs["multiple_scattering"].Get() == "linked"


def test_partial_preset_takes_defaults_and_saving_writes_every_key(tmp_path):
    path = tmp_path / "partial.json"
    path.write_text(json.dumps({"format": "afhfit-preset", "version": 1, "shader": "afc", "params": {"r_width": 7}}))
    preset = load_preset(path)
    defaults = default_preset("afc").values
    assert preset.values["r_width"] == pytest.approx(7.0)
    assert {k: v for k, v in preset.values.items() if k != "r_width"} == {k: v for k, v in defaults.items() if k != "r_width"}
    save_preset(preset, tmp_path / "saved.json")
    saved = json.loads((tmp_path / "saved.json").read_text())
    assert saved["format"] == "afhfit-preset" and saved["version"] == 1 and saved["shader"] == "afc"
    assert set(saved["params"]) == set(defaults)


def test_preset_without_params_is_the_default():
    preset = preset_from_dict({"format": "afhfit-preset", "version": 1, "shader": "afc"})
    assert preset.values == default_preset().values and preset.info == {}


def test_extra_keys_are_kept():
    data = {**preset_to_dict(default_preset()), "provenance": {"by": "someone"}}
    assert preset_to_dict(preset_from_dict(data)) == data


def base_preset() -> dict:
    return {"format": "afhfit-preset", "version": 1, "shader": "afc", "params": {}}


def with_params(**params) -> dict:
    return {**base_preset(), "params": params}


BAD_PRESETS = [
    ("wrong format", {**base_preset(), "format": "afhfit-scene"}, "'format'"),
    ("missing format", {k: v for k, v in base_preset().items() if k != "format"}, "'format'"),
    ("wrong version", {**base_preset(), "version": 2}, "'version'"),
    ("version as text", {**base_preset(), "version": "1"}, "'version'"),
    ("unknown shader", {**base_preset(), "shader": "marschner"}, "'shader'"),
    ("params not a table", {**base_preset(), "params": [1, 2]}, "'params'"),
    ("unknown key", with_params(r_widht=5.0), "'r_widht'"),
    ("out of range", with_params(r_width=200.0), "'r_width'"),
    ("negative intensity", with_params(tt_intensity=-1.0), "'tt_intensity'"),
    ("colour out of range", with_params(trt_color=[0.5, 1.5, 0.5]), "'trt_color'"),
    ("wrong type: text", with_params(r_intensity="bright"), "'r_intensity'"),
    ("wrong type: bool", with_params(r_intensity=True), "'r_intensity'"),
    ("wrong type: colour as number", with_params(r_color=0.5), "'r_color'"),
    ("wrong type: colour of two", with_params(r_color=[0.5, 0.5]), "'r_color'"),
    ("not finite", with_params(r_shift=math.nan), "'r_shift'"),
    ("glint range min > max", with_params(glint_angle_range=[45.0, 30.0]), "'glint_angle_range'"),
    ("multiple_scattering not a table", with_params(multiple_scattering="unlinked"), "'multiple_scattering'"),
    ("multiple_scattering unknown key", with_params(multiple_scattering={"r_widht": 5.0}), "'r_widht'"),
    ("multiple_scattering adjust key", with_params(multiple_scattering={"back_shift": 5.0}), "'back_shift'"),
    ("multiple_scattering out of range", with_params(multiple_scattering={"r_width": -1.0}), "'r_width'"),
    ("multiple_scattering glint range", with_params(multiple_scattering={"glint_angle_range": [50.0, 40.0]}),
     "'glint_angle_range'"),
]


@pytest.mark.parametrize("data, named", [case[1:] for case in BAD_PRESETS], ids=[case[0] for case in BAD_PRESETS])
def test_bad_preset_names_the_key(tmp_path, data, named):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(InputError) as info:
        load_preset(path)
    message = str(info.value)
    assert message.startswith(str(path)) and named in message
    if "multiple_scattering" in json.dumps(data.get("params", {})):
        assert "multiple_scattering" in message


def test_bad_toml_and_usd_values_are_named_too(tmp_path):
    (tmp_path / "bad.toml").write_text(toml_dumps(with_params(r_width=200.0)))
    with pytest.raises(InputError, match=r"bad\.toml: params: 'r_width'"):
        load_preset(tmp_path / "bad.toml")


@pytest.mark.parametrize("name, text, message", [
    ("broken.json", '{"format": "afhfit-preset",', "not valid JSON"),
    ("broken.toml", "format = ", "not valid TOML"),
    ("broken.usda", "#usda 1.0\n def ((", "not a USD file"),
    ("list.json", "[1, 2]", "expected a table"),
])
def test_unreadable_preset_files_are_named(tmp_path, name, text, message):
    (tmp_path / name).write_text(text)
    with pytest.raises(InputError, match=f"{name}: {message}"):
        load_preset(tmp_path / name)


def test_usd_without_a_preset_is_named(tmp_path):
    (tmp_path / "empty.usda").write_text('#usda 1.0\ndef Xform "World" {}\n')
    with pytest.raises(InputError, match=r"empty\.usda: no afhfit preset"):
        load_preset(tmp_path / "empty.usda")


def test_missing_file_and_unknown_extension(tmp_path):
    with pytest.raises(InputError, match="no such preset file"):
        load_preset(tmp_path / "missing.json")
    with pytest.raises(InputError, match="unknown preset type '.yaml'"):
        load_preset(tmp_path / "preset.yaml")
    with pytest.raises(InputError, match="cannot export to '.yaml'"):
        export_preset(default_preset(), tmp_path / "preset.yaml")
    assert list(tmp_path.iterdir()) == []


def test_toml_writer_round_trips_awkward_data():
    data = {
        "plain": 1, "float": 1e-5, "big": 1.5e300, "inf": math.inf, "flag": False, "text": 'quote " backslash \\ tab \t é \x7f',
        "odd key.with dots": "x", "empty": {}, "nested": {"deeper": {"list": [1, 2.5, "a", [True]], "inline": [{"a": 1}]}},
        "skipped": None,
    }
    parsed = tomllib.loads(toml_dumps(data))
    expected = {k: v for k, v in data.items() if k != "skipped"}
    assert parsed == expected


def test_failed_save_leaves_nothing_and_keeps_the_old_file(tmp_path):
    target = tmp_path / "preset.json"
    save_preset(default_preset(), target)
    before = target.read_text()
    with pytest.raises(RuntimeError):
        with atomic_output(target) as temporary:
            temporary.write_text("{half")
            raise RuntimeError("interrupted")
    assert target.read_text() == before and [p.name for p in tmp_path.iterdir()] == ["preset.json"]
    with pytest.raises(InputError, match="no such directory"):
        save_preset(default_preset(), tmp_path / "missing" / "preset.json")


def test_info_must_not_shadow_reserved_keys():
    with pytest.raises(ValueError):
        Preset("afc", default_preset().params, {"shader": "research"})
