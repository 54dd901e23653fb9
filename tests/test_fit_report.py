"""The appearance error (report.appearance_error): 4x4 block means, one shared exposure, sRGB."""

import numpy as np
import pytest

from afhfit.fit.figures import convergence_figure
from afhfit.fit.report import appearance_error, appearance_rmse, format_table, light_scores, summary


def scene_images(seed=0, size=32):
    """A smooth positive reference with a noisy texture, a hair mask covering its middle."""
    rng = np.random.default_rng(seed)
    rows, cols = np.mgrid[0:size, 0:size] / size
    base = 0.2 + 0.6 * np.exp(-((rows - 0.4) ** 2 + (cols - 0.6) ** 2) / 0.05)
    reference = base[..., None] * np.array([0.9, 0.6, 0.35]) * rng.uniform(0.5, 1.5, (size, size, 3))
    mask = np.zeros((size, size), bool)
    mask[4:28, 6:30] = True
    return reference, mask


def independent_appearance_rmse(render, reference, mask):
    """The definition written out again: exposure from the full-resolution reference's 99th
    percentile (brightest channel, masked), 4x4 means, clip, sRGB, RMSE over fully masked blocks."""
    exposure = 1.0 / np.percentile(reference[mask].max(axis=-1), 99.0)
    size = reference.shape[0] // 4

    def shown(image):
        means = image.reshape(size, 4, size, 4, 3).mean(axis=(1, 3)) * exposure
        x = np.clip(means, 0.0, 1.0)
        return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)

    blocks = mask.reshape(size, 4, size, 4).mean(axis=(1, 3)) >= 0.5
    return np.sqrt(np.mean((shown(render)[blocks] - shown(reference)[blocks]) ** 2))


def test_identical_images_have_no_appearance_error():
    reference, mask = scene_images()
    scores = appearance_error(reference, reference, mask)
    assert scores["appearance_rmse"] == 0.0
    assert scores["appearance_ssim"] == pytest.approx(1.0)


@pytest.mark.parametrize("factor", [0.5, 1.3])
def test_a_uniform_exposure_change_matches_the_definition(factor):
    reference, mask = scene_images(1)
    scores = appearance_error(factor * reference, reference, mask)
    assert scores["appearance_rmse"] == pytest.approx(independent_appearance_rmse(factor * reference, reference, mask), rel=1e-9)
    assert scores["appearance_rmse"] > 0.02
    assert scores["appearance_ssim"] < 1.0


def test_the_shared_exposure_makes_it_independent_of_the_pair_s_overall_exposure():
    reference, mask = scene_images(2)
    render = reference * np.random.default_rng(3).uniform(0.7, 1.3, reference.shape)
    first = appearance_error(render, reference, mask)
    scaled = appearance_error(40.0 * render, 40.0 * reference, mask)
    assert scaled["appearance_rmse"] == pytest.approx(first["appearance_rmse"], rel=1e-9)
    assert scaled["appearance_ssim"] == pytest.approx(first["appearance_ssim"], rel=1e-9)


def test_blocks_with_a_clipped_pixel_are_left_out():
    reference, mask = scene_images(4)
    render = reference.copy()
    render[9, 10] *= 50.0  # wrong only where the reference is clipped
    clipped = np.zeros(mask.shape, bool)
    clipped[9, 10] = True
    assert appearance_error(render, reference, mask)["appearance_rmse"] > 0.01
    assert appearance_error(render, reference, mask & ~clipped, clipped)["appearance_rmse"] == 0.0


def test_scores_table_and_summary_carry_the_appearance_error():
    reference, mask = scene_images(5)
    rows = [{"name": name, "split": split, **light_scores(f * reference, reference, mask)}
            for name, split, f in (("a", "train", 1.1), ("b", "heldout", 0.8), ("c", "heldout", 1.0))]
    means = summary(rows)
    assert means["heldout"]["appearance_rmse"] == pytest.approx((rows[1]["appearance_rmse"] + rows[2]["appearance_rmse"]) / 2)
    assert "appear." in format_table(rows, means).splitlines()[0]


def test_convergence_figure_draws_the_appearance_error():
    traces = [{"solver": "lm", "iterations": [{"time": 0.1, "loss": 2.0}, {"time": 0.2, "loss": 1.0}],
               "heldout": [{"time": 0.1, "error": 0.5, "appearance": 0.08}, {"time": 0.2, "error": 0.4, "appearance": 0.06}]}]
    figure = convergence_figure(traces)
    appearance_axis = figure.axes[2]
    assert list(appearance_axis.lines[0].get_ydata()) == [0.08, 0.06]


def test_the_traces_appearance_rmse_is_the_reports():
    """report.appearance_rmse (what a fit records per heldout scoring, without SSIM) is the
    appearance_rmse of appearance_error, on the same blocks and exposure."""
    rng = np.random.default_rng(3)
    reference = rng.uniform(0.0, 2.0, (32, 32, 3))
    render = reference * rng.uniform(0.7, 1.3, (32, 32, 1))
    mask = rng.uniform(size=(32, 32)) < 0.8
    clipped = rng.uniform(size=(32, 32)) < 0.05
    expected = appearance_error(render, reference, mask, clipped)["appearance_rmse"]
    assert expected > 0.01
    assert appearance_rmse(render, reference, mask, clipped) == expected
