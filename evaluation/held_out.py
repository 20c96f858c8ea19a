"""The tables of docs/HELD_OUT.md from a folder of results (``evaluation/held_out.sh`` writes one).

The folder holds ``<set>_<name>.json`` reports of ``eval hpatches`` (``fp32`` for the float model, the anchors,
and INT8 models evaluated with ``--softmax ps ps-int8``; older reports say ``dpu``) and optionally
``fid_<references>_<name>.json`` reports of
``fidelity``. Three markdown tables come out: the means per set and configuration; each INT8 model against FP32
(and its ``ps-int8`` placement against ``ps``) per set and pooled over the sets, with the paired 95 % interval of
the difference (``evaluation/paired.py``: bootstrap over sequences, pooled sets keep their sequences apart), the
one-sided bound of the loss, a verdict per bar and the matches kept; every float model and anchor (fine-tuned
weights, SIFT, ORB) against FP32 the same way; and the FP32 keypoints kept per reference set.
"""

import json
from pathlib import Path
from typing import Dict, List, Optional, Sequence

from ..core.contract import placement_name
from ..core.errors import ConfigError
from .paired import compare

# the held-out sets (indoor_x: indoor photographs from outside shared/data, held_out.sh section 11), then the
# validation sets a recipe is chosen on (KITTI frames: never trained on, never reported as held out; section 10)
SETS = ("real", "outdoor_v", "outdoor_i", "indoor_v", "indoor_x", "kitti_v", "kitti_i", "val_indoor")
REFERENCES = ("real", "outdoor", "indoor", "indoor_x", "kitti")
# What the names of evaluation/held_out.sh stand for; other names are shown as they are.
LABELS = {
    "fp32": "FP32",
    "sift": "SIFT",
    "orb": "ORB",
    "ptq": "PTQ default",
    "ptq_bc": "PTQ + bias correction",
    "adaround": "PTQ + AdaRound",
    "qat8": "QAT INT8, defaults",
    "qat8_d4": "QAT INT8, distillation 4",
    "qat4": "QAT INT4, distillation 4",
    "qatfid": "QAT INT8, fidelity, 200 steps on whole 240x320 images (exploratory)",
    "qatfidc": "QAT INT8, fidelity, 400 steps on 240x320 crops at 480x640",
    "int4f120": "QAT INT4, fidelity, 120 steps on crops",
    "int4f300": "QAT INT4, fidelity, 300 steps on crops",
    "fidcount": "QAT INT8, fidelity + point count 1, cosine, 300 steps on crops",
    "q4c120": "QAT INT4, distillation 4, 120 steps",
    "q4c500": "QAT INT4, distillation 4, 500 steps",
    "q4c1000": "QAT INT4, distillation 4, 1000 steps (collapsed)",
    "ft150": "FP32 fine-tuned, 150 steps (CPU)",
    "optical": "FP32 fine-tuned on permissive images, 200 steps (CPU; shipped as `optical`)",
    "ptqopt": "PTQ from `optical`",
    "qatopt": "QAT INT8 from `optical`, fidelity, 175 steps on crops",
    "qatcos": "QAT INT8 from `optical`, fidelity, 175 steps on crops, cosine",
    "qat350": "QAT INT8 from `optical`, fidelity, 350 steps on crops, cosine",
    "qat350c": "the same, detector bias +2 codes (point count matched on the training images)",
    "qats1c": "the qat350c recipe (350 steps, --match-count) at --seed 1",
    "qats2c": "the qat350c recipe (350 steps, --match-count) at --seed 2",
    "qats3c": "the qat350c recipe (350 steps, --match-count) at --seed 3",
    "qats1": "the --seed 1 run exported without --match-count (no bias codes)",
    "qat350n": "qat350c with one bias code fewer (the nearest-count rule: 1 code)",
    "qats2": "qats2c with one bias code fewer (the nearest-count rule: no codes)",
    "soup123": "seeds 1-3 of the qat350c recipe averaged (no training)",
    "soup123m1": "soup123 with one detector bias code fewer",
    "qats3c700": "qats3c resumed to 700 steps, --match-count",
    "qatu0": "the qat350c recipe with --bias-fix-points unclipped (detector bias +1 code)",
    "qatu1": "qatu0's recipe at --seed 1",
    "qatm0": "the qat350c recipe with --matching-weight 1 (detector bias +1 code)",
    "adaopt": "PTQ + AdaRound from `optical`",
    "noise0": "FP32 (`optical`), every pixel moved by -1/0/+1 grey level (seed 0)",
    "in7": "FP32 (`optical`) on the int8 input grid at fix point 7",
    "shipped": "the shipped QAT model (the default of `--backend int8`)",
    "qatship": "the shipped QAT model (the default of `--backend int8`), re-targeted",
    "ptq240": "PTQ from `optical`, calibrated at 240x320",
}
MEANS = (
    ("keypoints", "kp", ".0f"),
    ("repeatability", "rep", ".3f"),
    ("localisation_error", "loc px", ".3f"),
    ("homography@1px", "H@1", ".3f"),
    ("homography@3px", "H@3", ".3f"),
    ("homography@5px", "H@5", ".3f"),
    ("MMA@3px", "prec@3 (pairs)", ".3f"),
    ("matching_precision", "pooled prec@3", ".3f"),
    ("matches", "matches", ".1f"),
)


def _order(name: str):
    """Sort key: the names of LABELS in their order, then the others alphabetically."""
    names = list(LABELS)
    return (names.index(name) if name in names else len(names), name)


def _load(folder: Path, name: str) -> Dict:
    return json.loads((folder / f"{name}.json").read_text())


def discover(folder: Path):
    """(sets, int8 model names, anchor names) that have a report for every set with an FP32 report."""
    sets = [s for s in SETS if (folder / f"{s}_fp32.json").is_file()]
    if not sets:
        raise ConfigError(f"{folder} holds no <set>_fp32.json report (sets: {', '.join(SETS)})")
    names = sorted({p.stem[len(s) + 1 :] for s in sets for p in folder.glob(f"{s}_*.json")} - {"fp32"})
    complete = [n for n in names if all((folder / f"{s}_{n}.json").is_file() for s in sets)]
    int8 = [n for n in complete if any(c.startswith("int8 ") for c in _load(folder, f"{sets[0]}_{n}")["means"])]
    return sets, sorted(int8, key=_order), sorted((n for n in complete if n not in int8), key=_order)


def label(name: str) -> str:
    return LABELS.get(name, name)


def _placement(config: str) -> str:
    """The placement of a report's "BACKEND PLACEMENT" key, by its canonical name (reports may say dpu)."""
    return placement_name(config.split(" ", 1)[-1])


def _rows(folder: Path, sets, models) -> List[dict]:
    """Per pair (named "SET:SEQ/1-k", so pooled sets keep their sequences apart): FP32 and every INT8 placement."""
    out = []
    for s in sets:
        reports = {m: {r["pair"]: r for r in _load(folder, f"{s}_{m}")["rows"]} for m in ["fp32"] + list(models)}
        for pair, r32 in reports["fp32"].items():
            row = {"pair": f"{s}:{pair}", "fp32": next(v for v in r32.values() if isinstance(v, dict))}
            for m in models:
                for config, v in reports[m].get(pair, {}).items():
                    if isinstance(v, dict):
                        row[f"{m} {_placement(config)}"] = v
            out.append(row)
    return out


def means_table(folder: Path) -> List[str]:
    sets, int8, anchors = discover(folder)
    lines = ["| set | configuration | " + " | ".join(h for _, h, _ in MEANS) + " |", "|---" * (len(MEANS) + 2) + "|"]
    for s in sets:
        for m in ["fp32"] + int8 + anchors:
            for config, v in _load(folder, f"{s}_{m}")["means"].items():
                name = f"{label(m)}, `{_placement(config)}`" if m in int8 else label(m)
                lines.append(f"| {s} | {name} | " + " | ".join(format(v[k], f) for k, _, f in MEANS) + " |")
    return lines


def paired_table(
    folder: Path, bars: Optional[Dict[str, float]] = None, metrics: Sequence[str] = ("prec@3", "H@3")
) -> List[str]:
    sets, int8, _ = discover(folder)
    bars = bars or {}
    metrics = list(metrics)
    head = (
        "| set | INT8 model, placement | "
        + " | ".join(
            f"{m} difference [95 %] | loss bound | verdict ({bars[m]:g})"
            if m in bars
            else f"{m} difference [95 %] | loss bound"
            for m in metrics
        )
        + " | matches kept [95 %] |"
    )
    lines = [head, "|---" * (head.count("|") - 1) + "|"]
    groups = [(s, [s]) for s in sets] + ([("pooled", sets)] if len(sets) > 1 else [])
    for name, members in groups:
        rows = _rows(folder, members, int8)
        for m in int8:
            for placement, reference in (("ps", "fp32"), ("ps-int8", "fp32"), ("ps-int8", f"{m} ps")):
                if not all(c in rows[0] for c in (reference, f"{m} {placement}")):
                    continue  # a model evaluated with one placement only
                diffs = {d.metric: d for d in compare(rows, reference, f"{m} {placement}", metrics + ["matches"], bars)}
                cells = []
                for metric in metrics:
                    d = diffs[metric]
                    cells.append(
                        f"{d.difference:+.3f} [{d.low:+.3f}, {d.high:+.3f}] | {d.loss_bound:.3f}"
                        + (f" | {d.verdict}" if metric in bars else "")
                    )
                k = diffs["matches"]
                kept = (
                    f"{k.value_b / k.value_a:.0%} [{(k.value_a + k.low) / k.value_a:.0%}, "
                    f"{(k.value_a + k.high) / k.value_a:.0%}]"
                )
                what = f"{label(m)}, `{placement}`" + ("" if reference == "fp32" else " vs `ps`")
                lines.append(f"| {name} | {what} | " + " | ".join(cells) + f" | {kept} |")
    return lines if len(lines) > 2 else []


def _float_rows(folder: Path, sets, names) -> List[dict]:
    """Per pair: FP32 and each float model or anchor (a report with one configuration), keyed by its name."""
    out = []
    for s in sets:
        reports = {m: {r["pair"]: r for r in _load(folder, f"{s}_{m}")["rows"]} for m in ["fp32"] + list(names)}
        for pair, r32 in reports["fp32"].items():
            row = {"pair": f"{s}:{pair}", "fp32": next(v for v in r32.values() if isinstance(v, dict))}
            for m in names:
                if pair in reports[m]:
                    row[m] = next(v for v in reports[m][pair].values() if isinstance(v, dict))
            out.append(row)
    return out


def float_table(folder: Path) -> List[str]:
    """Each float model and anchor (other weights, SIFT, ORB) against FP32, per set and pooled: H@3, prec@3, rep."""
    sets, _, anchors = discover(folder)
    if not anchors:
        return []
    metrics = ["H@3", "prec@3", "rep"]
    head = "| set | model | " + " | ".join(f"{m} | difference to FP32 [95 %]" for m in metrics) + " |"
    lines = [head, "|---" * (head.count("|") - 1) + "|"]
    groups = [(s, [s]) for s in sets] + ([("pooled", sets)] if len(sets) > 1 else [])
    for name, members in groups:
        rows = _float_rows(folder, members, anchors)
        for m in anchors:
            diffs = {d.metric: d for d in compare(rows, "fp32", m, metrics)}
            cells = [
                f"{diffs[k].value_b:.3f} | {diffs[k].difference:+.3f} [{diffs[k].low:+.3f}, {diffs[k].high:+.3f}]"
                for k in metrics
            ]
            lines.append(f"| {name} | {label(m)} | " + " | ".join(cells) + " |")
    return lines


def _interval(keypoints: Dict) -> str:
    low, high = keypoints.get("fp32_within_1px_interval") or (None, None)
    return f" [{low:.3f}, {high:.3f}]" if low is not None else ""


def _reference(path: Path) -> str:
    """The reference set a fid_<reference>_<model>.json report is of: the longest name that fits (indoor_x, not
    indoor, for fid_indoor_x_shipped.json)."""
    return max((r for r in REFERENCES if path.stem.startswith(f"fid_{r}_")), key=len, default="")


def kept_table(folder: Path) -> List[str]:
    lines = [
        "| references | model | FP32 points with an INT8 point within 1 [95 % over the images] / 3 px (10th "
        "percentile at 1 px) | "
        "INT8 points with an FP32 point within 1 / 3 px | descriptor cosine (median) | with `ps-int8`: FP32 points "
        "kept within 1 px [95 %] / INT8 points with an FP32 point within 1 px |",
        "|---|---|---|---|---|---|",
    ]
    for r in REFERENCES:
        names = {p: p.stem[len(r) + 5 :] for p in folder.glob(f"fid_{r}_*.json") if p.is_file() and _reference(p) == r}
        for path in sorted(names, key=lambda p: _order(names[p])):
            report = json.loads(path.read_text())
            k, c = report["keypoints"], report["descriptor_cosine"]
            rows = report.get("stages", {}).get("rows", [])
            p10 = f" ({rows[-1]['keypoints_kept_p10']:.3f})" if rows else ""
            ps_int8 = report.get("keypoints_by_placement", {}).get("ps-int8")
            other = (
                f"{ps_int8['fp32_within_1px']:.3f}{_interval(ps_int8)} / {ps_int8['int8_within_1px']:.3f}"
                if ps_int8
                else ""
            )
            lines.append(
                f"| {r} ({report['images']}) | {label(names[path])} | {k['fp32_within_1px']:.3f}{_interval(k)} / "
                f"{k['fp32_within_3px']:.3f}{p10} | {k['int8_within_1px']:.3f} / {k['int8_within_3px']:.3f} | "
                f"{c['median']:.3f} | {other} |"
            )
    return lines if len(lines) > 2 else []


def tables(folder, bars: Optional[Dict[str, float]] = None, metrics: Sequence[str] = ("prec@3", "H@3")) -> str:
    """The markdown tables of the folder; ``metrics`` (evaluation/paired.py's names) are the paired table's."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ConfigError(f"{folder} is not a folder of results (evaluation/held_out.sh writes one)")
    parts = [means_table(folder), paired_table(folder, bars, metrics), float_table(folder), kept_table(folder)]
    return "\n\n".join("\n".join(p) for p in parts if p) + "\n"
