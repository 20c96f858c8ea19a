"""`eval tables`: the tables of docs/HELD_OUT.md from a folder of reports, on synthetic reports with known answers."""

import json

import pytest

from superpoint_dpu.cli import main
from superpoint_dpu.evaluation.held_out import discover, tables

KEYS = (
    "keypoints",
    "repeatability",
    "localisation_error",
    "homography@1px",
    "homography@3px",
    "homography@5px",
    "MMA@3px",
    "matching_precision",
    "matches",
)


def _entry(h3, prec3, matches):
    return {"homography@3px": h3, "precision@3px": prec3, "matches": matches}


def _report(path, configs):
    """configs: name -> list of per-pair entries over sequences s0..s3 (two pairs each)."""
    rows = []
    for k in range(8):
        rows.append({"pair": f"s{k // 2}/1-{k % 2 + 2}", **{c: e[k] for c, e in configs.items()}})
    means = {c: {key: 0.5 for key in KEYS} for c in configs}
    path.write_text(json.dumps({"rows": rows, "means": means}))


def test_tables_pair_int8_with_fp32_and_pool_the_sets(tmp_path, capsys):
    for s in ("real", "indoor_v"):
        _report(tmp_path / f"{s}_fp32.json", {"torch ps": [_entry(1.0, 0.8, 100)] * 8})
        # INT8: H@3 lost on every pair, precision the same, 90 matches of 100 (ps-int8, which an older report
        # names dpu: 95)
        _report(
            tmp_path / f"{s}_ptq.json", {"int8 ps": [_entry(0.0, 0.8, 90)] * 8, "int8 dpu": [_entry(1.0, 0.8, 95)] * 8}
        )
        _report(tmp_path / f"{s}_sift.json", {"sift": [_entry(1.0, 0.9, 300)] * 8})
        _report(tmp_path / f"{s}_qat4.json", {"int8 ps": [_entry(1.0, 0.7, 100)] * 8})  # one placement only
    _report(tmp_path / "outdoor_v_ptq.json", {"int8 ps": [_entry(0.0, 0.8, 90)] * 8})  # no FP32 for this set
    sets, int8, anchors = discover(tmp_path)
    assert sets == ["real", "indoor_v"] and int8 == ["ptq", "qat4"] and anchors == ["sift"]
    text = tables(tmp_path, {"prec@3": 0.02, "H@3": 0.03})
    assert "| real | PTQ default, `ps` | 0 | 0.500 | 0.500 |" in text and "| indoor_v | SIFT |" in text
    assert (
        "| pooled | PTQ default, `ps` | +0.000 [+0.000, +0.000] | 0.000 | within | "
        "-1.000 [-1.000, -1.000] | 1.000 | outside | 90% [90%, 90%] |"
    ) in text
    assert "| pooled | PTQ default, `ps-int8` vs `ps` | +0.000 [+0.000, +0.000] | 0.000 | within | +1.000" in text
    assert "| pooled | QAT INT4, distillation 4, `ps` | -0.100 [-0.100, -0.100]" in text
    assert "QAT INT4, distillation 4, `ps-int8`" not in text
    assert "| pooled | SIFT | 1.000 | +0.000 [+0.000, +0.000] | 0.900 | +0.100 [+0.100, +0.100] |" in text
    assert main(["eval", "tables", str(tmp_path)]) == 0
    assert "verdict" not in capsys.readouterr().out  # no bars given, no verdict column


def test_tables_need_fp32_reports(tmp_path, capsys):
    assert main(["eval", "tables", str(tmp_path)]) == 2
    assert "no <set>_fp32.json" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:  # a missing folder: argparse's error, before any work
        main(["eval", "tables", str(tmp_path / "nothing")])
    assert exc.value.code == 2 and "does not exist" in capsys.readouterr().err


def test_the_kept_table_tells_indoor_x_from_indoor(tmp_path):
    _report(tmp_path / "real_fp32.json", {"torch ps": [_entry(1.0, 0.8, 100)] * 8})
    for name, kept in (("fid_indoor_shipped", 0.894), ("fid_indoor_x_shipped", 0.848)):
        report = {
            "images": 41,
            "keypoints": {
                "fp32_within_1px": kept,
                "fp32_within_3px": 0.9,
                "int8_within_1px": 0.8,
                "int8_within_3px": 0.9,
            },
            "descriptor_cosine": {"median": 0.987},
        }
        (tmp_path / f"{name}.json").write_text(json.dumps(report))
    lines = [line for line in tables(tmp_path).splitlines() if line.startswith("| indoor")]
    assert len(lines) == 2
    assert lines[0].startswith("| indoor (41) | the shipped QAT model") and "0.894" in lines[0]
    assert lines[1].startswith("| indoor_x (41) | the shipped QAT model") and "0.848" in lines[1]


def test_tables_take_other_metrics_such_as_the_homography_auc(tmp_path, capsys):
    fp32 = [{**_entry(1.0, 0.8, 100), "corner_error": 1.5}] * 8  # AUC@3 0.5
    int8 = [{**_entry(1.0, 0.8, 100), "corner_error": 2.4}] * 8  # AUC@3 0.2: the same H@3, a worse estimate
    _report(tmp_path / "real_fp32.json", {"torch ps": fp32})
    _report(tmp_path / "real_ptq.json", {"int8 ps": int8})
    text = tables(tmp_path, {"AUC@3": 0.1}, ["H@3", "AUC@3"])
    assert "AUC@3 difference [95 %] | loss bound | verdict (0.1)" in text
    assert (
        "| real | PTQ default, `ps` | +0.000 [+0.000, +0.000] | 0.000 | -0.300 [-0.300, -0.300] | 0.300 | outside"
        in text
    )
    assert main(["eval", "tables", str(tmp_path), "--metrics", "AUC@10"]) == 0
    assert "AUC@10 difference" in capsys.readouterr().out
    assert main(["eval", "tables", str(tmp_path), "--metrics", "AUC@4"]) == 2
    assert "unknown AUC@4" in capsys.readouterr().err
