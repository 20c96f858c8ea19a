"""Paired comparisons of two configurations on the same pairs, with bootstrap intervals and verdicts against a bar.

Pairs made from one photograph (one sequence) are not independent: they share the scene, its texture and its
light. So the interval of a difference comes from a **paired cluster bootstrap over sequences**: each resample
draws as many sequences as there are, with replacement, keeps all the pairs of each drawn sequence, and computes
both configurations' statistic on that same resample; the 95 % interval is the 2.5th to 97.5th percentile of the
resampled differences (percentile bootstrap, RESAMPLES resamples, seeded). Each statistic is a ratio of sums over
pairs (a mean of a per-pair value, or a pooled ratio such as all correct matches / all matches), so a resample is a
weighted sum of per-sequence totals.

A **loss** is the difference in the worse direction (FP32 minus INT8 for a metric where higher is better, the
other way round for the localisation error). Against a bar b: "within" when the whole 95 % interval of the loss is
below b, "outside" when the whole interval is above b, "undecided" otherwise. The one-sided 95 % bound of the loss
is its 95th percentile over the resamples: the loss is below it with 95 % confidence.

AUC@3 and AUC@10 are derived from each pair's corner error (``homography.homography_auc``): continuous forms of
H@t that move with every pair's error under t, so small changes resolve where a pass/fail count cannot.

Rows are those of ``eval hpatches`` and ``fidelity`` (``{"pair": "SEQ/1-k", config: {metric: value}}``).
"""

import math
from dataclasses import asdict, dataclass
from typing import Callable, Dict, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from ..core.errors import ConfigError
from .homography import homography_auc

RESAMPLES = 2000


class Metric(NamedTuple):
    """How a metric reads one pair's entry: its value (None when the pair has none), the key of its weight (None for
    1), and whether higher is better."""

    value: Callable[[dict], Optional[float]]
    weight: Optional[str]
    higher: bool


def _read(key: str) -> Callable[[dict], Optional[float]]:
    return lambda entry: entry.get(key)


def _auc(threshold: float) -> Callable[[dict], float]:
    return lambda entry: homography_auc(entry.get("corner_error"), threshold)


METRICS: Dict[str, Metric] = {
    "rep": Metric(_read("repeatability"), None, True),
    "loc": Metric(_read("localisation_error"), None, False),
    "H@1": Metric(_read("homography@1px"), None, True),
    "H@3": Metric(_read("homography@3px"), None, True),
    "H@5": Metric(_read("homography@5px"), None, True),
    "prec@1": Metric(_read("precision@1px"), None, True),
    "prec@3": Metric(_read("precision@3px"), None, True),
    "pooled-prec@3": Metric(_read("precision@3px"), "matches", True),
    "matches": Metric(_read("matches"), None, True),
    "AUC@3": Metric(_auc(3.0), None, True),
    "AUC@10": Metric(_auc(10.0), None, True),
}


@dataclass
class PairedDifference:
    """``b`` against ``a`` on one metric: both statistics, the difference b - a with its 95 % interval, the loss's
    one-sided 95 % bound, and the verdict against ``bar`` (None without one)."""

    metric: str
    a: str
    b: str
    value_a: float
    value_b: float
    difference: float
    low: float
    high: float
    loss_bound: float
    pairs: int
    sequences: int
    bar: Optional[float] = None
    verdict: Optional[str] = None

    def to_dict(self) -> dict:
        return asdict(self)


def sequence_of(pair: str) -> str:
    """The sequence of a pair name "SEQ/1-k"."""
    return pair.rsplit("/", 1)[0]


def parse_bar(text: Optional[str]) -> Dict[str, float]:
    """``"prec@3=0.02,H@3=0.03"`` -> {"prec@3": 0.02, "H@3": 0.03}; ConfigError naming what is wrong."""
    if not text:
        return {}
    bars = {}
    for item in text.split(","):
        name, _, value = item.partition("=")
        name = name.strip()
        if name not in METRICS:
            raise ConfigError(f"--bar: unknown metric {name!r}; the metrics are {', '.join(METRICS)}")
        try:
            bars[name] = float(value)
        except ValueError:
            raise ConfigError(f"--bar: {item!r} is not METRIC=LOSS such as prec@3=0.02") from None
        if not bars[name] >= 0:
            raise ConfigError(f"--bar: the bar of {name} must be a loss >= 0, got {value}")
    return bars


def check_metrics(names: Sequence[str]) -> List[str]:
    """``names`` as a list, or a ConfigError naming the unknown ones and the known ones."""
    unknown = [m for m in names if m not in METRICS]
    if unknown:
        raise ConfigError(f"--metrics: unknown {', '.join(unknown)}; the metrics are {', '.join(METRICS)}")
    return list(names)


def _totals(rows: Sequence[dict], config: str, metric: str, groups: Dict[str, int]) -> Tuple[np.ndarray, np.ndarray]:
    """Per-sequence sums of the metric's value x weight and of the weight (pairs without a value count 0)."""
    measure = METRICS[metric]
    num, den = np.zeros(len(groups)), np.zeros(len(groups))
    for row in rows:
        entry = row[config]
        value = measure.value(entry)
        if value is None or not math.isfinite(float(value)):
            continue
        weight = 1.0 if measure.weight is None else float(entry[measure.weight])
        g = groups[sequence_of(row["pair"])]
        num[g] += float(value) * weight
        den[g] += weight
    return num, den


def mean_interval(values: Sequence[float], level: float = 0.95, resamples: int = 2000, seed: int = 0):
    """(low, high): the percentile bootstrap interval of the mean of independent ``values`` (e.g. one per image)."""
    values = np.asarray(values, dtype=np.float64)
    if len(values) < 2:
        return (float("nan"), float("nan"))
    rng = np.random.default_rng(seed)
    means = values[rng.integers(0, len(values), (resamples, len(values)))].mean(axis=1)
    tail = 100 * (1 - level) / 2
    return float(np.percentile(means, tail)), float(np.percentile(means, 100 - tail))


def verdict(low: float, high: float, bar: float) -> str:
    """ "within" (the whole interval of the loss below the bar), "outside" (all above), else "undecided"."""
    if high < bar:
        return "within"
    if low > bar:
        return "outside"
    return "undecided"


def compare(
    rows: Sequence[dict],
    a: str,
    b: str,
    metrics: Sequence[str] = ("prec@3", "H@3"),
    bars: Optional[Dict[str, float]] = None,
    resamples: int = RESAMPLES,
    seed: int = 0,
) -> List[PairedDifference]:
    """``b`` against ``a`` on ``metrics`` over the same ``rows`` (see the module docstring)."""
    if not rows:
        raise ConfigError("no pairs to compare")
    missing = [c for c in (a, b) if c not in rows[0]]
    if missing:
        configs = [k for k, v in rows[0].items() if isinstance(v, dict)]
        raise ConfigError(
            f"no configuration {', '.join(map(repr, missing))} in these rows; they hold {', '.join(configs)}"
        )
    bars = bars or {}
    names = sorted({sequence_of(r["pair"]) for r in rows})
    groups = {name: i for i, name in enumerate(names)}
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, len(names), size=(resamples, len(names)))
    counts = np.zeros((resamples, len(names)))
    np.add.at(counts, (np.repeat(np.arange(resamples), len(names)), draws.ravel()), 1.0)
    out = []
    for metric in metrics:
        if metric not in METRICS:
            raise ConfigError(f"unknown metric {metric!r}; the metrics are {', '.join(METRICS)}")
        higher = METRICS[metric].higher
        num_a, den_a = _totals(rows, a, metric, groups)
        num_b, den_b = _totals(rows, b, metric, groups)
        with np.errstate(invalid="ignore", divide="ignore"):
            value_a, value_b = num_a.sum() / den_a.sum(), num_b.sum() / den_b.sum()
            diffs = (counts @ num_b) / (counts @ den_b) - (counts @ num_a) / (counts @ den_a)
        diffs = diffs[np.isfinite(diffs)]
        low, high = np.percentile(diffs, [2.5, 97.5]) if len(diffs) else (math.nan, math.nan)
        losses = -diffs if higher else diffs
        bound = float(np.percentile(losses, 95)) if len(losses) else math.nan
        loss_low, loss_high = (-high, -low) if higher else (low, high)
        bar = bars.get(metric)
        out.append(
            PairedDifference(
                metric,
                a,
                b,
                float(value_a),
                float(value_b),
                float(value_b - value_a),
                float(low),
                float(high),
                bound,
                len(rows),
                len(names),
                bar,
                None if bar is None else verdict(loss_low, loss_high, bar),
            )
        )
    return out


def format_differences(diffs: Sequence[PairedDifference]) -> List[str]:
    """One line per metric: the two values, the difference with its interval, the loss bound and the verdict."""
    lines = []
    for d in diffs:
        line = (
            f"{d.b} vs {d.a}: {d.metric:<13} {d.value_b:.3f} vs {d.value_a:.3f}, difference {d.difference:+.3f} "
            f"[{d.low:+.3f}, {d.high:+.3f}] (95 %, {d.sequences} sequences, {d.pairs} pairs); loss at most "
            f"{d.loss_bound:.3f} (one-sided 95 %)"
        )
        if d.verdict is not None:
            line += f"; bar {d.bar:g}: {d.verdict}"
        lines.append(line)
    return lines


def _report_rows(path) -> List[dict]:
    import json

    try:
        report = json.loads(open(path).read())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"cannot read the report {path}: {exc}") from None
    rows = report.get("rows") or report.get("pair_rows") if isinstance(report, dict) else None
    if not rows:
        raise ConfigError(f"{path} has no per-pair rows: give the JSON of `eval hpatches` or `fidelity --pairs`")
    return rows


def paired_rows(reports: Sequence, a: str, b: str) -> Tuple[List[dict], str, str]:
    """(rows, label of a, label of b) for ``compare``: the rows of one report, or the pairs two reports share
    (matched by pair name; ConfigError when they share none)."""
    if len(reports) == 1:
        return _report_rows(reports[0]), a, b
    if len(reports) != 2:
        raise ConfigError(f"give one or two reports, got {len(reports)}")
    first = {r["pair"]: r for r in _report_rows(reports[0])}
    second = {r["pair"]: r for r in _report_rows(reports[1])}
    shared = [p for p in first if p in second]
    if not shared:
        raise ConfigError(f"{reports[0]} and {reports[1]} share no pair: they were made on different pair sets")
    for config, rows, path in ((a, first, reports[0]), (b, second, reports[1])):
        if config not in rows[shared[0]]:
            held = [k for k, v in rows[shared[0]].items() if isinstance(v, dict)]
            raise ConfigError(f"{path} has no configuration {config!r}; it holds {', '.join(held)}")
    la, lb = (f"{a} (1st)", f"{b} (2nd)") if a == b else (a, b)
    return [{"pair": p, la: first[p][a], lb: second[p][b]} for p in shared], la, lb
