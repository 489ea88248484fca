"""Renderers of the speed blocks (the steady-state A/B runs, bfloat16's accuracy check);
registered in ``render_readme.py``."""

from __future__ import annotations

import json
import statistics
from pathlib import Path
from typing import Any

from render_common import RESULTS, ROOT, load, pct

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


SPEED_RUNS = (
    ("speed_issue25/commits_8867bee_run1.json", "1241afd"),
    ("speed_issue25/commits_8867bee_run2.json", "1241afd"),
    ("speed_issue25/commits_8867bee_run3.json", "9c6573c"),
    ("speed_issue25/commits_8867bee_run4.json", "11dbd02"),
    ("speed_issue25/commits_8867bee_run5.json", "11dbd02"),
)
"""``bench_commits.py`` runs against 8867bee (the commit before issue 25's first speed change),
in the order they ran, with the commit whose code (``src/``) was measured."""


def speed_commits() -> str:
    """Per run and window: the baseline's and this code's median steps, the speed-ups, this
    code's online / single-view ratio and its online drift."""
    lines = ["| run | code | keyframes | single-view: 8867bee / now (ms) | speed-up | online: "
             "8867bee / now (ms) | speed-up | now: online / SV, per keyframe | window medians |",
             "|---:|---|---|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
    drifts = []
    for run, (name, code) in enumerate(SPEED_RUNS, 1):
        d = load(name)
        for w, e in d["windows"].items():
            b, c = e["median_s"]["baseline"], e["median_s"]["current"]
            r = e["online_over_sv"]["current"]
            lines.append(
                f"| {run} | {code} | {w} | {1000 * b['sv']:.0f} / {1000 * c['sv']:.0f} "
                f"| **{e['speedup']['sv']:.2f}x** | {1000 * b['online']:.0f} / "
                f"{1000 * c['online']:.0f} | {e['speedup']['online']:.2f}x "
                f"| {r['per_keyframe_median']:.2f} | {r['window_medians']:.2f} |"
            )
        win = d["windows"]
        late, early = win["180-200"], win["1-20"]
        drift = late["median_s"]["current"]["online"] / early["median_s"]["current"]["online"]
        drifts.append(f"{drift:.2f}")
    first = load(SPEED_RUNS[0][0])
    cpu = first["provenance"].get("machine", {}).get("platform", "")
    lines += ["", f"(`benchmarks/results/{SPEED_RUNS[0][0].split('/')[0]}/`, "
              f"{first['keyframes']} keyframes, {first['points']:,} points, {first['threads']} "
              f"threads; the measured code's online drift, keyframes 180-200 over 1-20: "
              f"{', '.join(drifts)}; {cpu})"]  # fmt: skip
    return "\n".join(lines)


TRAIN_RUNS = ("speed_issue25/train_stage1_8867bee.json", "speed_issue25/train_stage2_8867bee.json")


def speed_variants(row: dict[str, Any]) -> list[tuple[str, str, str]]:
    """(variant, median steps per second, speed-up text) of one ``bench_stage2.py`` row."""
    out = []
    for variant, rates in row["steps_per_s"].items():
        sp = row["speedup"].get(variant)
        ratio = "1" if sp is None else f"**{sp['median']:.2f}x** ({sp['min']:.2f}-{sp['max']:.2f})"
        out.append((variant, f"{statistics.median(rates):.3f}", ratio))
    return out


def training_speed(runs: tuple[str, ...] = TRAIN_RUNS) -> str:
    """Steps per second of the stage-1 and stage-2 recipes, baseline against this code."""
    lines = ["| stage | config | variant | steps / s | speed-up (range over rounds) |",
             "|---:|---|---|---:|---|"]  # fmt: skip
    for name in runs:
        for row in load(name)["rows"]:
            stage = json.loads((ROOT / row["config"]).read_text())["train"]["stage"]
            cfg = Path(row["config"]).stem
            for variant, rate, ratio in speed_variants(row):
                lines.append(f"| {stage} | `{cfg}` | {variant} | {rate} | {ratio} |")
    d = load(runs[0])
    code = " / ".join(dict.fromkeys(load(name)["provenance"]["git"]["commit"][:7]
                                    for name in runs))  # fmt: skip
    counts = sorted({load(name)["rounds"] for name in runs})
    rounds = (str(counts[0]) if len(counts) == 1
              else " / ".join(str(load(name)["rounds"]) for name in runs) + " (by file)")
    lines += ["", f"(median of {rounds} rounds of {d['steps']} timed steps after "
              f"{d['warmup']}, {d['threads']} threads; the baseline is "
              f"`{d['baseline_commit'][:7]}`, run alternately with this code (`{code}`); "
              f"`benchmarks/results/{'`, `'.join(runs)}`)"]  # fmt: skip
    return "\n".join(lines)


TRAIN_RUNS_NOW = ("speed_issue25/train_stage0_8867bee_dec22b.json",
                  "speed_issue25/train_stage1_8867bee_dec22b.json",
                  "speed_issue25/train_stage2_8867bee_dec22b.json")  # fmt: skip
"""The same measurement at 11dbd02 (folded image norms, kernel maps shared in training), and
stage 0 (the offline recipes, ``--stage0``, 2 rounds) at 0619bd3, whose ``src/`` is 11dbd02's."""


def training_speed_now() -> str:
    return training_speed(TRAIN_RUNS_NOW)


SPEED_STEPS = (
    ("step0_74ec25f_vs_8867bee", "the code before this session (74ec25f)"),
    ("step1_allocator_vs_74ec25f", "+ the allocator's settings (became cd386f1)"),
    ("step2_keyindex_fold_vs_cd386f1",
     "+ the scene's hash index, folded batch norms (became 1c6dde5)"),
    ("step3_shared_maps_vs_1c6dde5", "+ shared kernel maps (became 1241afd)"),
    ("step4_image_folds_train_maps_vs_eaab3f7",
     "+ folded image norms, the stem pool, maps shared in training (11dbd02)"),
)
"""One ``bench_commits.py`` run per change, each against the commit before it; steps 1-3 ran
from the working tree that was then committed unchanged (their provenance says dirty); step 4
from a clean worktree of 11dbd02 against eaab3f7 (the shared voxelisation of 9c6573c and the
reviews in between are in its baseline)."""


def speed_steps() -> str:
    lines = ["| change | against | single-view speed-up: 1-20 / 180-200 / all | online "
             "speed-up: 1-20 / 180-200 / all |", "|---|---|---|---|"]  # fmt: skip
    for name, label in SPEED_STEPS:
        d = load(f"speed_issue25/{name}.json")
        sp = {k: [d["windows"][w]["speedup"][k] for w in ("1-20", "180-200", "all")]
              for k in ("sv", "online")}  # fmt: skip
        lines.append(f"| {label} | {d['baseline_commit'][:7]} | "
                     + " / ".join(f"{v:.2f}" for v in sp["sv"]) + " | "
                     + " / ".join(f"{v:.2f}" for v in sp["online"]) + " |")
    return "\n".join(lines)
