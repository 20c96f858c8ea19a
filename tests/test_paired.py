"""The paired cluster bootstrap and the verdicts, on cases with a known answer."""

import numpy as np
import pytest

from superpoint_dpu.core.errors import ConfigError
from superpoint_dpu.evaluation.homography import homography_auc
from superpoint_dpu.evaluation.paired import check_metrics, compare, mean_interval, parse_bar, verdict


def _rows(values_a, values_b, per_sequence=1, key="precision@3px"):
    return [
        {
            "pair": f"s{i // per_sequence}/1-{i % per_sequence + 2}",
            "fp32": {key: a, "matches": 10},
            "int8": {key: b, "matches": 10},
        }
        for i, (a, b) in enumerate(zip(values_a, values_b))
    ]


def test_a_constant_shift_has_a_zero_width_interval():
    rng = np.random.default_rng(0)
    a = rng.uniform(0.2, 0.6, 50)
    (d,) = compare(_rows(a, a - 0.05), "fp32", "int8", ["prec@3"], {"prec@3": 0.02})
    assert d.difference == pytest.approx(-0.05) and d.low == pytest.approx(-0.05) and d.high == pytest.approx(-0.05)
    assert d.loss_bound == pytest.approx(0.05) and d.verdict == "outside" and d.sequences == 50


def test_the_interval_of_independent_pairs_is_the_normal_one():
    rng = np.random.default_rng(1)
    n, sigma = 400, 0.1
    a = rng.uniform(0.2, 0.6, n)
    b = a + rng.normal(-0.02, sigma, n)
    (d,) = compare(_rows(a, b), "fp32", "int8", ["prec@3"], resamples=4000)
    diff = b - a
    half = 1.96 * diff.std(ddof=1) / np.sqrt(n)
    assert d.difference == pytest.approx(diff.mean())
    assert (d.high - d.low) / 2 == pytest.approx(half, rel=0.1)
    assert d.loss_bound == pytest.approx(-diff.mean() + 1.645 * diff.std(ddof=1) / np.sqrt(n), abs=0.003)


def test_pairs_of_one_sequence_are_resampled_together():
    rng = np.random.default_rng(2)
    a = np.repeat(rng.uniform(0.2, 0.6, 80), 5)
    b = a + np.repeat(rng.normal(0.0, 0.1, 80), 5)  # five identical pairs per sequence: 80 independent values
    clustered = compare(_rows(a, b, per_sequence=5), "fp32", "int8", ["prec@3"])[0]
    naive = compare(_rows(a, b, per_sequence=1), "fp32", "int8", ["prec@3"])[0]
    once = compare(_rows(a[::5], b[::5]), "fp32", "int8", ["prec@3"])[0]
    assert clustered.sequences == 80 and naive.sequences == 400
    assert clustered.high - clustered.low == pytest.approx(once.high - once.low, rel=0.15)
    assert clustered.high - clustered.low > 1.8 * (naive.high - naive.low)  # about sqrt(5) wider


def test_pooled_precision_weights_pairs_by_their_matches():
    rows = [
        {"pair": "a/1-2", "x": {"precision@3px": 1.0, "matches": 90}, "y": {"precision@3px": 1.0, "matches": 10}},
        {"pair": "b/1-2", "x": {"precision@3px": 0.0, "matches": 10}, "y": {"precision@3px": 0.0, "matches": 90}},
    ]
    pooled, mean = compare(rows, "x", "y", ["pooled-prec@3", "prec@3"])
    assert (pooled.value_a, pooled.value_b) == (pytest.approx(0.9), pytest.approx(0.1))
    assert mean.value_a == mean.value_b == 0.5 and mean.difference == 0


def test_verdicts_and_bars():
    assert verdict(0.001, 0.015, 0.02) == "within"
    assert verdict(0.025, 0.04, 0.02) == "outside"
    assert verdict(0.01, 0.03, 0.02) == "undecided"
    assert parse_bar("prec@3=0.02, H@3=0.03") == {"prec@3": 0.02, "H@3": 0.03}
    with pytest.raises(ConfigError, match="unknown metric 'prec'"):
        parse_bar("prec=0.02")
    with pytest.raises(ConfigError, match="METRIC=LOSS"):
        parse_bar("H@3=high")
    with pytest.raises(ConfigError, match="no configuration 'int4'"):
        compare(_rows([0.1], [0.2]), "fp32", "int4")


def test_the_evaluation_end_to_end_on_three_images(tmp_path, int8_model, weights_path, capsys):
    """The pipeline of the held-out evaluation in small: pairs made from three bundled images, eval hpatches for
    FP32 and INT8 (one run each), then eval compare with a bar."""
    import json

    from conftest import BOAT, DATA, INT8_SIZE

    from superpoint_dpu.cli import main

    images = [BOAT / "1.png", sorted((DATA / "tum_fr2_desk").glob("*.png"))[0], DATA / "icl_nuim_tum" / "rgb"]
    h, w = INT8_SIZE
    size = f"{h}x{w}"
    pairs = tmp_path / "pairs"
    assert (
        main(
            [
                "pairs",
                "make",
                *map(str, images[:2]),
                str(sorted(images[2].glob("*.png"))[0]),
                "--out",
                str(pairs),
                "--per-image",
                "2",
                "--size",
                size,
                "--kind",
                "both",
            ]
        )
        == 0
    )
    assert "wrote 12 pairs in 6 sequences" in capsys.readouterr().out
    for name, extra in (
        ("fp32", ["--backend", "torch", "--weights", str(weights_path)]),
        ("int8", ["--backend", "int8", "--model", str(int8_model.model)]),
    ):
        assert (
            main(
                [
                    "eval",
                    "hpatches",
                    str(pairs),
                    *extra,
                    "--size",
                    size,
                    "--means-only",
                    "--json",
                    str(tmp_path / f"{name}.json"),
                ]
            )
            == 0
        )
    capsys.readouterr()
    assert (
        main(
            [
                "eval",
                "compare",
                str(tmp_path / "fp32.json"),
                str(tmp_path / "int8.json"),
                "--a",
                "torch ps",
                "--b",
                "int8 ps",
                "--bar",
                "prec@3=0.02,H@3=0.03",
                "--json",
                str(tmp_path / "cmp.json"),
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "int8 ps vs torch ps: prec@3" in out and "(95 %, 6 sequences, 12 pairs)" in out
    verdicts = {d["metric"]: d["verdict"] for d in json.loads((tmp_path / "cmp.json").read_text())}
    assert set(verdicts) == {"prec@3", "H@3", "matches"} and verdicts["prec@3"] in ("within", "outside", "undecided")


def test_mean_interval_brackets_the_mean_and_narrows_with_more_images():
    rng = np.random.default_rng(3)
    few, many = rng.uniform(0.6, 1.0, 10), rng.uniform(0.6, 1.0, 400)
    for values in (few, many):
        low, high = mean_interval(values)
        assert low < values.mean() < high
    assert np.subtract(*mean_interval(many)[::-1]) < np.subtract(*mean_interval(few)[::-1]) / 3
    assert mean_interval([0.8, 0.8, 0.8]) == pytest.approx((0.8, 0.8))
    assert all(np.isnan(mean_interval([0.5])))


def test_the_homography_auc_is_the_area_under_the_recall_curve():
    rng = np.random.default_rng(3)
    errors = list(rng.exponential(2.5, 300)) + [None, float("inf"), float("nan")]
    finite = np.array([e if e is not None and np.isfinite(e) else np.inf for e in errors])
    for t in (3.0, 10.0):
        s = np.linspace(0.0, t, 200001)
        recall = (finite[None, :] <= s[:, None]).mean(axis=1)  # H@s on a fine grid
        area = np.mean([homography_auc(e, t) for e in errors])
        assert area == pytest.approx(recall.mean(), abs=1e-4)  # the mean of H@s over s in [0, t]
    assert homography_auc(None, 3.0) == 0.0 and homography_auc(0.0, 3.0) == 1.0 and homography_auc(4.0, 3.0) == 0.0


def test_the_auc_is_derived_from_each_pairs_corner_error():
    # b halves every error of a: H@3 sees only the pairs that cross 3 px, the AUC sees all of them
    errors = [0.5, 1.0, 2.0, 4.0, 5.0, None]
    rows = [
        {"pair": f"s{i}/1-2", "a": {"corner_error": e, "homography@3px": float(e is not None and e <= 3)}}
        for i, e in enumerate(errors)
    ]
    for i, e in enumerate(errors):
        half = None if e is None else e / 2
        rows[i]["b"] = {"corner_error": half, "homography@3px": float(half is not None and half <= 3)}
    auc, auc10, h3 = compare(rows, "a", "b", ["AUC@3", "AUC@10", "H@3"])
    expected = lambda es, t: np.mean([max(0.0, 1 - e / t) if e is not None else 0.0 for e in es])  # noqa: E731
    assert auc.value_a == pytest.approx(expected(errors, 3)) and auc.pairs == 6
    assert auc.value_b == pytest.approx(expected([None if e is None else e / 2 for e in errors], 3))
    assert auc10.difference == pytest.approx(sum(e / 20 for e in errors if e is not None) / 6)
    assert h3.difference == pytest.approx(2 / 6)  # 4 and 5 px cross the threshold
    with pytest.raises(ConfigError, match="unknown AUC@4.*AUC@3"):
        check_metrics(["AUC@4"])
