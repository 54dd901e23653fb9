"""The study's ranking (afhfit/fit/study.py): per light, the shaders ranked by error; shaders ordered
by their mean heldout rank."""

from afhfit.fit.study import format_study, ranks, study_summary


def result(shader, seconds, errors):
    splits = ["train", "train", "heldout", "heldout"]
    return {
        "shader": shader,
        "seconds": seconds,
        "lights": [{"name": f"l{k}", "split": split, "relative_rmse_coarse": e, "relative_rmse": e,
                    "appearance_rmse": e / 10 if k != 1 else None}  # None: a light with no hair pixel
                   for k, (split, e) in enumerate(zip(splits, errors))],
    }


RESULTS = [
    result("afc", 20.0, [0.3, 0.2, 0.4, 0.5]),
    result("research", 30.0, [0.2, 0.3, 0.6, 0.7]),
    result("production", 10.0, [0.4, 0.4, 0.5, 0.4]),
]


def test_ranks_per_light():
    assert ranks(RESULTS)["l0"] == {"afc": 2, "research": 1, "production": 3}
    assert ranks(RESULTS)["l3"] == {"afc": 2, "research": 3, "production": 1}


def test_shaders_ordered_by_mean_heldout_rank():
    summary = study_summary(RESULTS)
    assert [row["shader"] for row in summary] == ["afc", "production", "research"]
    afc = summary[0]
    assert afc["heldout_rank"] == 1.5 and afc["train_rank"] == 1.5
    assert abs(afc["heldout_error"] - 0.45) < 1e-12 and afc["seconds"] == 20.0
    assert abs(afc["heldout_appearance"] - 0.045) < 1e-12 and abs(afc["train_appearance"] - 0.03) < 1e-12
    table = format_study(RESULTS, summary)
    assert "heldout rank" in table and "heldout app." in table and table.index("afc") < table.index("research")
