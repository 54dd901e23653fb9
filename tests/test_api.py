"""The public Python API (CONTRACT.md, "Python API"): cheap import, names, scattering, and
``afhfit.render`` / ``afhfit.fit`` being both subpackages and functions."""

import importlib
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import afhfit

REPO = Path(__file__).resolve().parents[1]


def test_import_is_cheap():
    code = "import sys, afhfit; print(sorted(m for m in ('jax', 'OpenImageIO', 'pxr', 'matplotlib') if m in sys.modules))"
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0 and result.stdout.strip() == "[]", result.stderr


def test_public_names():
    for name in afhfit.__all__:
        assert getattr(afhfit, name) is not None
    assert afhfit.load_preset is importlib.import_module("afhfit.io.presets").load_preset
    with pytest.raises(AttributeError):
        afhfit.no_such_name


def test_scattering_broadcasts():
    preset = afhfit.default_preset()
    f = afhfit.scattering(preset, np.zeros((4, 1)), np.linspace(-1.0, 1.0, 5), 0.3)
    assert f.shape == (4, 5, 3)
    assert afhfit.scattering(preset, 0.0, 0.0, 0.0).shape == (3,)


def test_scattering_is_eq_12_with_glints_in_the_middle():
    from afhfit.shading import afc, geometry, shader_for

    preset = afhfit.default_preset()
    rng = np.random.default_rng(1)
    theta_i, theta_r, phi = rng.uniform(-1.4, 1.4, 50), rng.uniform(-1.4, 1.4, 50), rng.uniform(-math.pi, math.pi, 50)
    expected = afc.pseudo_scattering(preset.params.single, geometry(theta_i, theta_r, phi, 0.0, 0.5))  # (3, 50)
    np.testing.assert_allclose(afhfit.scattering(preset, theta_i, theta_r, phi), np.moveaxis(expected, 0, -1), rtol=1e-6)
    assert shader_for("afc", preset.params).single  # the default preset has every lobe


def test_r_lobe_peaks_where_theta_h_is_the_shift():
    values = dict(afhfit.default_preset().values, tt_intensity=0.0, trt_intensity=0.0)
    only_r = afhfit.Preset("afc", _params(values))
    theta_h = np.radians(np.linspace(-30.0, 30.0, 601))
    f = np.asarray(afhfit.scattering(only_r, theta_h, theta_h, 0.0))[:, 1]  # theta_d = 0
    assert np.degrees(theta_h[np.argmax(f)]) == pytest.approx(values["r_shift"], abs=0.1)
    assert f.max() == pytest.approx(values["r_intensity"], rel=1e-4)  # unit-height lobe, N'_R(0) = 1, white


def _params(values):
    from afhfit.shading import SHADERS

    return SHADERS["afc"].params_from_values(values, "test")


@pytest.mark.parametrize("name", ["render", "fit"])
def test_subpackage_is_also_the_function(name, monkeypatch):
    package = importlib.import_module(f"afhfit.{name}")
    assert getattr(afhfit, name) is package and callable(package)
    monkeypatch.setattr(package, name, lambda *args, **kwargs: ("called", args, kwargs), raising=False)
    assert getattr(afhfit, name)(1, shader="afc") == ("called", (1,), {"shader": "afc"})
