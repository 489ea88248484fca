"""Renderers of the speed blocks (the steady-state A/B runs, bfloat16's accuracy check);
registered in ``render_readme.py``."""

from __future__ import annotations

import statistics
from typing import Any

from render_common import RESULTS, load, pct

STEADY_AB = [
    ("d95a673", "before", 1),
    ("9b68683", "after", 1),
    ("d95a673", "before", 2),
    ("9b68683", "after", 2),
]
"""The December 21 (evening) A/B of ``bench_steady.py``: (commit, label, run), in the order
they ran (``benchmarks/results/steady_runs/<commit>_run<run>.json``)."""


def _ratios(d: dict[str, Any], lo: int, hi: int) -> float:
    """Median over keyframes ``lo``..``hi`` (1-based, inclusive) of online / SV per frame."""
    on, sv = d["steps_ms"]["online"], d["steps_ms"]["sv"]
    return statistics.median(a / b for a, b in list(zip(on, sv, strict=False))[lo - 1 : hi])


def _adapters(d: dict[str, Any], model: str) -> float:
    w = d["windows"]["180-200"]["online"]
    return 1000 * sum(v for k, v in w.items() if k.startswith(f"{model}.adapter.") and v)


def steady_ab() -> str:
    lines = ["| commit | run | per-frame online / SV, median: all 200 | 1-20 | 180-200 | "
             "window medians at 180-200: online / SV (ms) | ratio | online drift 180-200 / 1-20 "
             "| adapters at 180-200, sem + det (ms) |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
    for commit, label, run in STEADY_AB:
        d = load(f"steady_runs/{commit}_run{run}.json")
        w = d["windows"]["180-200"]
        lines.append(
            f"| {commit} ({label}) | {run} | {_ratios(d, 1, 200):.2f} | {_ratios(d, 1, 20):.2f} "
            f"| {_ratios(d, 180, 200):.2f} | {1000 * w['online']['step']:.0f} / "
            f"{1000 * w['sv']['step']:.0f} | {w['ratio']:.2f} | {d['online_drift']:.2f} "
            f"| {_adapters(d, 'sem'):.1f} + {_adapters(d, 'det'):.1f} |"
        )
    return "\n".join(lines)


BF16_ROWS = [("semseg", "mIoU"), ("detection", "mAP@0.25")]


def _fp32_row(task: str, low: dict) -> tuple[str, str, dict]:
    """(file, row name, results) of the float32 row with the weights of the row ``low``: the
    main table's, or an earlier table's once the model is no longer shipped."""
    from online3d.shipped_info import row_weights  # the package, as render_readme.main finds it

    weights = row_weights(low)
    files = [f"online_{task}.json"] + sorted(
        str(p.relative_to(RESULTS)) for p in (RESULTS / "previous").glob(f"online_{task}_*.json"))
    for f in files:
        d = load(f)
        for m in d["methods"]:
            if row_weights(m) == weights:
                return f, m["name"], d["results"][m["name"]]
    raise SystemExit(f"bf16_{task}.json: no float32 row with weights {weights} in {files}")


def bf16_accuracy() -> str:
    """The shipped online models with the point adapters' bfloat16 GEMMs against the float32
    rows of the same weights (whole streams)."""
    lines = ["| model | metric, `1 seq` | float32 | bfloat16 GEMMs | difference |",
             "|---|---|---:|---:|---:|"]  # fmt: skip
    for task, metric in BF16_ROWS:
        bf16 = load(f"bf16_{task}.json")
        f, row, res = _fp32_row(task, bf16["methods"][0])
        fp32 = res["1 seq"][metric]
        low = next(iter(bf16["results"].values()))["1 seq"][metric]
        lines.append(f"| {row} (`{f}`) | {metric} | {pct(fp32)} | {pct(low)} "
                     f"| {100 * (low - fp32):+.4f} |")  # fmt: skip
    where = ", ".join(f"`{(RESULTS / f'bf16_{t}.json').relative_to(RESULTS.parent.parent)}`"
                      for t, _ in BF16_ROWS)  # fmt: skip
    return "\n".join(lines + ["", f"(%; {where})"])
