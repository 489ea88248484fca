"""Render the result tables of README.md and docs/*.md from the saved benchmark JSON (the only
source of figures).

Every table between ``<!-- results:NAME -->`` and ``<!-- /results:NAME -->`` in README.md or a
page of ``docs/`` is produced here from ``benchmarks/results/*.json``;
``tests/test_readme_results.py`` fails when a page and the JSON disagree. After re-running a
benchmark:

    .venv/bin/python benchmarks/render_readme.py          # rewrite the tables of every page
    .venv/bin/python benchmarks/render_readme.py --check  # exit 1 if a page is out of date

Rows from ``benchmarks/results/legacy/`` (measured before per-row provenance was recorded;
their configs are kept, their weights are not) are marked with a dagger.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from render_common import RESULTS, ROOT, load, pct  # noqa: E402
from render_speed import (  # noqa: E402
    bf16_accuracy,
    speed_commits,
    speed_steps,
    speed_variants,
    steady_ab,
    training_speed,
    training_speed_now,
)
from render_training import (  # noqa: E402
    ablations_sv120ft,
    adapter_norms_detection,
    clip16_detection,
    curve_det_offline120,
    curve_det_stage2_sv6000,
    curve_det_sv,
    curve_det_sv30ft,
    curve_det_sv120,
    curve_det_sv120ft,
    curve_detection,
    curve_inst_stage2_sv3000,
    curve_inst_sv,
    curve_semseg,
    curve_semseg_offline120,
    curve_semseg_stage2_sv3k,
    curve_semseg_sv,
    curve_semseg_sv3k,
    curve_semseg_sv120,
    recipe2_semseg,
    rooms120_semseg,
    sensor_profiles,
    sensor_shift,
    trainset_semseg,
)

LEGACY_MARK = " †"
BLOCK = re.compile(
    r"(<!-- results:(?P<name>[\w-]+) -->\n)(?P<body>.*?)(<!-- /results:(?P=name) -->)", re.S
)



def _rows(new: str, legacy: str | None) -> list[tuple[str, dict[str, Any], dict[str, Any], bool]]:
    """(name, method entry, results by column, is_legacy) of a benchmark's new + legacy rows."""
    out = []
    for path, is_legacy in ((new, False), (legacy, True)):
        if path is None or not (RESULTS / path).is_file():
            continue
        d = load(path)
        for m in d["methods"]:
            out.append((m["name"], m, d["results"][m["name"]], is_legacy))
    return out


def _online_table(new: str, legacy: str | None, a: str, b: str) -> str:
    rows = _rows(new, legacy)
    cols = list(rows[0][2].keys()) if rows else []
    width = max(len(n) + len(LEGACY_MARK) for n, *_ in rows) + 2
    head = "method".ljust(width) + "".join(f"{c:>14}" for c in cols)
    lines = ["```", head, "-" * len(head)]
    for name, _m, res, leg in rows:
        label = name + (LEGACY_MARK if leg else "")
        cells = "".join(f"{pct(res[c][a]) + ' / ' + pct(res[c][b]):>14}" for c in cols)
        lines.append(label.ljust(width) + cells)
    mark = "; † measured in an earlier session: config kept, weights not" if legacy else ""
    lines.append(f"({a} / {b}, %{mark})")
    lines.append("```")
    return "\n".join(lines)


def online_semseg() -> str:
    return _online_table("online_semseg.json", None, "mIoU", "mAcc")


def online_detection() -> str:
    return _online_table("online_detection.json", None, "mAP@0.25", "mAP@0.5")


PREVIOUS = "previous/online_{}_synth_val.json"
"""The main tables as measured on data/synth_val before the fidelity fixes (issue 23)."""


def previous_semseg() -> str:
    return _online_table(PREVIOUS.format("semseg"), "legacy/online_semseg_stop8.json", "mIoU",
                         "mAcc")  # fmt: skip


def previous_detection() -> str:
    return _online_table(PREVIOUS.format("detection"), "legacy/online_detection_stop8.json",
                         "mAP@0.25", "mAP@0.5")  # fmt: skip


def previous_instance() -> str:
    return _online_table(PREVIOUS.format("instance"), None, "AP@0.25", "AP@0.5")


def _sv(path: str) -> tuple[str, dict[str, Any]]:
    d = load(path)
    m = next(m for m in d["methods"] if m["kind"] == "sv")
    return m["name"], d["results"][m["name"]]["1 seq"]


def sv_semseg() -> str:
    name, r = _sv("online_semseg.json")
    lines = [f"{name}, whole streams (`online_semseg.json`, column `1 seq`):", "",
             "| class | IoU | Acc |", "|---|---:|---:|"]  # fmt: skip
    for c, iou in r["IoU"].items():
        lines.append(f"| {c} | {pct(iou)} | {pct(r['Acc'].get(c))} |")
    lines.append(f"| **mean** | **{pct(r['mIoU'])}** | **{pct(r['mAcc'])}** |")
    return "\n".join(lines)


def sv_detection() -> str:
    d = load("online_detection.json")
    name, r = _sv("online_detection.json")
    classes = d["classes"]
    lines = [f"{name}, whole streams (`online_detection.json`, column `1 seq`):", "",
             "| | " + " | ".join(classes) + " | **mAP** |",
             "|---|" + "---:|" * (len(classes) + 1)]  # fmt: skip
    for t in ("0.25", "0.5"):
        ap = " | ".join(pct(x) for x in r[f"AP@{t}"])
        lines.append(f"| AP@{t} | {ap} | **{pct(r[f'mAP@{t}'])}** |")
    return "\n".join(lines)


def memory(path: str = "bench_memory.json") -> str:
    d = load(path)
    lines = ["| frames | step (median) | p90 | / frame " + str(d["latency"][0]["frame"]) +
             " | memory voxels per level | fused scene voxels | RSS |",
             "|---:|---:|---:|---:|---|---:|---:|"]  # fmt: skip
    by_frame = {r["frame"]: r for r in d["rows"]}
    for r in d["latency"]:
        mem = " / ".join(f"{v:,}" for v in by_frame[r["frame"]]["memory_voxels"].values())
        lines.append(
            f"| {r['frame']:,} | {r['median_ms']:.0f} ms | {r['p90_ms']:.0f} ms | "
            f"{r['ratio_to_first']:.2f} | {mem} | {r['fused_voxels']:,} | {r['rss_mib']:.0f} MiB |"
        )
    cap = d.get("max_scene_voxels")
    lines.append("")
    lines.append(
        f"({d['frames']:,} frames, {d['points']:,} points per frame, N_max {d['n_max']['0']:,} "
        f"per level, fused-map cap {'none' if cap is None else f'{cap:,}'}; point memory "
        f"bounded: {d['bounded']}; RSS over the second half {d['rss_growth_second_half_mib']:+.0f}"
        f" MiB; commit {d['provenance']['git']['commit'][:10]})"
    )
    return "\n".join(lines)


def online_instance() -> str:
    return _online_table("online_instance.json", None, "AP@0.25", "AP@0.5")


def previous_instance_sv1000() -> str:
    return _online_table("previous/online_instance_sv1000.json", None, "AP@0.25", "AP@0.5")


def latency_instance() -> str:
    d = load("bench_latency_instance.json")
    lines = ["| keyframes seen | online step | TD3D-SV step | online / SV "
             "| instances (online / SV) | seg-feats memory voxels |",
             "|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
    for k, r in d["keyframes"].items():
        n, v = r["instances"], r["seg_memory_voxels"]
        lines.append(
            f"| {k} | {r['online_ms']:.0f} ms | {r['sv_ms']:.0f} ms | {r['online_over_sv']:.2f} "
            f"| {n['online']} / {n['sv']} | {v['online']} |"
        )
    return "\n".join(lines)


def _latency(path: str) -> str:
    d = load(path)
    sv = ", ".join(f"{r['what']}: {r['ms']:.0f} ms" for r in d["sv_steps"])
    lines = [f"`{path}` ({sv}):", "",
             "| keyframes seen | online step | SV step | offline re-processing | online / SV "
             "| offline / online |", "|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
    for k, r in d["keyframes"].items():
        lines.append(
            f"| {k} | {r['online_ms']:.0f} ms | {r['sv_ms']:.0f} ms | {r['offline_ms']:.0f} ms | "
            f"{r['online_over_sv']:.2f} | {r['offline_over_online']:.1f} |"
        )
    return "\n".join(lines)


def latency_semseg() -> str:
    return _latency("legacy/bench_latency_semseg_stop7.json")


def latency_detection() -> str:
    return _latency("legacy/bench_latency_detection_stop7.json")


def latency_detection_shipped() -> str:
    return _latency("legacy/bench_latency_detection_shipped_stop8.json")


def fuzz() -> str:
    d = load("bench_fuzz.json")
    cols = ("n", "skipped", "crashes", "state_changes", "wrongly_accepted", "wrongly_skipped")
    lines = ["| kind | expected | events | skipped | crashes | state changes | corrupt accepted "
             "| valid skipped |", "|---|---|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
    for kind, k in d["kinds"].items():
        lines.append(f"| {kind} | {k['expect']} | " + " | ".join(f"{k[c]:,}" for c in cols) + " |")
    t = d["total"]
    lines.append("| **total** | | " + " | ".join(f"**{t[c]:,}**" for c in cols) + " |")
    lines.append("")
    lines.append(
        f"({t['n']:,} events in {t['seconds']:.0f} s: {t['fps_overall']:.1f} events/s overall, "
        f"{t['ms_per_valid_frame']:.0f} ms per valid frame ({d['args']['num_points']:,} points, "
        f"{d['torch_threads']} torch thread(s)), "
        f"{t['ms_per_corrupt_event']:.1f} ms per corrupt event "
        f"including the state comparison; goal of 0 crashes and 0 state changes met: "
        f"{d['goal_met']}; commit {d['git_commit'][:10]})"
    )
    return "\n".join(lines)


def setup_demo() -> str:
    d = load("setup_demo.json")
    demo = d["demo"]
    on, sv = demo["methods"]["online"], demo["methods"]["single-view"]
    sc = demo["scene"]
    return (
        f"On this 2-core machine a fresh clone's set-up (`make venv`) took "
        f"{d['setup_seconds']:.0f} s and the demo (`make demo`: {demo['frames']} frames, both "
        f"tasks, online and single-view) {d['demo_seconds']:.0f} s "
        f"(`benchmarks/bench_setup.py` -> `benchmarks/results/setup_demo.json`; pip's cache "
        f"was warm). The demo's scene is one {sc['room_type']} with {sc['objects']} objects; on "
        f"it the online models score mIoU {pct(on['miou'])} (single-view "
        f"{pct(sv['miou'])}), mAP@0.25 {pct(on['map25'])} ({pct(sv['map25'])}) and mAP@0.5 "
        f"{pct(on['map50'])} ({pct(sv['map50'])}), median step {on['median_latency_ms']:.0f} "
        f"ms ({sv['median_latency_ms']:.0f} ms) with both tasks."
        + _setup_instances(demo["methods"])
        + (f" Its recording `out/demo/stream.rrd` is {d['rrd_bytes'] / 2**20:.1f} MiB."
           if "rrd_bytes" in d else "")
        + f" A single scene says little: the comparison to trust is the "
        f"{len(load('online_semseg.json')['scenes'])}-stream benchmark below."
    )


def _setup_instances(methods: dict) -> str:
    """The demo's instance figures, when it streamed the instance models too."""
    on, sv = methods.get("online instances"), methods.get("single-view instances")
    if on is None or sv is None:
        return ""
    return (
        f" It also streams the instance models (4 models in all): instance AP@0.25 "
        f"{pct(on['ap25'])} online, {pct(sv['ap25'])} TD3D-SV."
    )


def synth() -> str:
    d = load("bench_synth.json")
    return (
        f"`benchmarks/bench_synth.py` ({d['frames']} frames at {d['width']}x{d['height']}, all "
        f"files written, one {d['room_type']}): **{d['seconds']:.1f} s on this 2-core machine** "
        f"(target {d['target_s']:.0f} s; `benchmarks/results/bench_synth.json`)."
    )


def memory_scene_cap() -> str:
    return memory("bench_memory_scene_cap.json")


def stage2_speed() -> str:
    d = load("bench_stage2.json")
    cfgs = [json.loads((ROOT / r["config"]).read_text()) for r in d["rows"]]
    batches = "/".join(sorted({str(c["train"]["batch_size"]) for c in cfgs}))
    lengths = "/".join(sorted({str(c["data"]["clip_length"]) for c in cfgs}))
    lines = [
        f"Steps per second of stage-2 training (batch of {batches} clips of {lengths} "
        f"keyframes), median of {d['rounds']} rounds of {d['steps']} timed steps each "
        f"(after {d['warmup']} untimed), all {d['threads']} threads of this machine; the "
        f"baseline is the code of commit `{d['baseline_commit'][:7]}`, run alternately with "
        f"this code in the same session (`benchmarks/results/bench_stage2.json`):",
        "",
        "| config | variant | steps / s | speed-up (range over rounds) |",
        "|---|---|---|---|",
    ]
    for row in d["rows"]:
        for name, rate, ratio in speed_variants(row):
            lines.append(f"| `{Path(row['config']).stem}` | {name} | {rate} | {ratio} |")
    return "\n".join(lines)


def valset() -> str:
    d = load("valset_context.json")
    t = d["thresholds"]
    cols = ", ".join(f"{k} {v['sequences']}" for k, v in d["splits"].items())
    return (
        f"`{Path(d['provenance']['data']['path']).name}`: {d['scenes']} scenes, "
        f"{d['objects']} objects, {min(d['keyframes'])}-{max(d['keyframes'])} keyframes per "
        f"stream. Objects whose surface (5 cm voxels of the scene's ground truth) is covered to "
        f"at least 50 / 70 / 90 %: in the best single frame "
        f"{pct(t['0.5']['single_frame'])} / {pct(t['0.7']['single_frame'])} / "
        f"{pct(t['0.9']['single_frame'])} %, over the whole stream "
        f"{pct(t['0.5']['stream'])} / {pct(t['0.7']['stream'])} / {pct(t['0.9']['stream'])} "
        f"% (mean coverage {d['mean_single_frame']:.2f} vs {d['mean_stream']:.2f}). Sequences "
        f"per benchmark column: {cols} (`benchmarks/bench_valset.py` -> "
        f"`benchmarks/results/valset_context.json`)."
    )


def previous_detection_sv1500() -> str:
    return _online_table("previous/online_detection_sv1500.json", None, "mAP@0.25", "mAP@0.5")


def previous_semseg_sv2000() -> str:
    return _online_table("previous/online_semseg_sv2000.json", None, "mIoU", "mAcc")


def previous_detection_sv6000() -> str:
    return _online_table("previous/online_detection_sv6000.json", None, "mAP@0.25", "mAP@0.5")


def previous_semseg_sv3k() -> str:
    return _online_table("previous/online_semseg_sv3k.json", None, "mIoU", "mAcc")


def oracle_detection() -> str:
    """The ground-truth oracle rows of the detection benchmark."""
    d = load("oracle_detection.json")
    cols = d["columns"]
    lines = [
        "| oracle | " + " | ".join(cols) + " |",
        "|---|" + "---:|" * len(cols),
    ]
    for name, res in d["results"].items():
        cells = " | ".join(f"{pct(res[c]['mAP@0.25'])} / {pct(res[c]['mAP@0.5'])}" for c in cols)
        lines.append(f"| {name} | {cells} |")
    lines += ["", "(mAP@0.25 / mAP@0.5, %; `benchmarks/results/oracle_detection.json`)"]
    return "\n".join(lines)


def _budget(path: str, a: str, b: str) -> str:
    """Rows of one stage-2 budget (seeds, recipes, ablations), a row per method with its run."""
    d = load(path)
    cols = d["columns"]
    lines = [
        "| row | run | " + " | ".join(f"{a} / {b} {c}" for c in cols) + " |",
        "|---|---|" + "---|" * len(cols),
    ]
    for m in d["methods"]:
        res = d["results"][m["name"]]
        cfg = Path(m["run"]).name
        cells = " | ".join(f"{pct(res[c][a])} / {pct(res[c][b])}" for c in cols)
        lines.append(f"| {m['name']} | `{cfg}` | {cells} |")
    return "\n".join(lines)


def budget_detection() -> str:
    return _budget("budget_detection.json", "mAP@0.25", "mAP@0.5")


def budget_semseg() -> str:
    return _budget("budget_semseg.json", "mIoU", "mAcc")


LOOKALIKE_CLASSES = (
    "desk", "counter", "cabinet", "bookshelf", "refrigerator", "door", "window", "picture"
)  # fmt: skip
"""The look-alike groups' classes that occur in the validation scenes (no table does)."""


def lookalike_semseg() -> str:
    """Look-alike rows (their own models and data) beside the normal-data rows, whole streams:
    mIoU / mAcc and the IoU of the classes of the three look-alike groups."""
    la = load("lookalike_semseg.json")
    rows = [("look-alike", n, r["1 seq"]) for n, r in la["results"].items()]
    normal = load(PREVIOUS.format("semseg"))["results"]
    rows += [("normal", n, r["1 seq"]) for n, r in normal.items()]
    legacy = load("legacy/online_semseg_stop8.json")["results"]
    rows += [("normal", n + LEGACY_MARK, r["1 seq"]) for n, r in legacy.items() if "offline" in n]
    head = ["data", "row", "mIoU / mAcc", *LOOKALIKE_CLASSES]
    lines = ["| " + " | ".join(head) + " |", "|---|---|" + "---:|" * (len(head) - 2)]
    for data, name, res in rows:
        cells = [pct(res["IoU"][c]) for c in LOOKALIKE_CLASSES]
        lines.append(f"| {data} | {name} | {pct(res['mIoU'])} / {pct(res['mAcc'])} | "
                     + " | ".join(cells) + " |")  # fmt: skip
    lines += ["", f"(whole streams of the {len(la['scenes'])} validation scenes, %; the class "
              "columns are IoU; † an earlier session's run)"]  # fmt: skip
    return "\n".join(lines)


def val12_semseg() -> str:
    return _online_table("previous/val12_semseg.json", None, "mIoU", "mAcc")


def val12_detection() -> str:
    return _online_table("previous/val12_detection.json", None, "mAP@0.25", "mAP@0.5")


PAPER = ROOT / "benchmarks" / "facts" / "paper_table3.json"
TASK_TABLE = {"semseg": ("online_semseg.json", "mIoU"),
              "detection": ("online_detection.json", "mAP@0.25"),
              "instance": ("online_instance.json", "AP@0.25")}  # fmt: skip
TASK_TITLE = {"semseg": "Semantic segmentation", "detection": "3D object detection",
              "instance": "3D instance segmentation"}  # fmt: skip


def main_rows(d: dict[str, Any]) -> dict[str, str]:
    """The single-view, online and offline rows of a main table: the first row of each kind
    (for online, the first whose name says it is shipped)."""
    kinds = {m["kind"]: m["name"] for m in reversed(d["methods"])}
    shipped = [m["name"] for m in d["methods"] if m["kind"] == "online" and "shipped" in m["name"]]
    if shipped:
        kinds["online"] = shipped[0]
    return {k: kinds[k] for k in ("sv", "online", "offline") if k in kinds}


def _summary(task: str) -> str:
    path, metric = TASK_TABLE[task]
    d = load(path)
    paper = json.loads(PAPER.read_text())[task]
    cols = d["columns"]
    rows = main_rows(d)
    lines = [f"**{TASK_TITLE[task]}**, {metric} (%), `{path}`:", "",
             "| | " + " | ".join(cols) + " |", "|---|" + "---:|" * len(cols)]  # fmt: skip
    for kind in ("sv", "online", "offline"):
        if kind in rows:
            r = d["results"][rows[kind]]
            lines.append(f"| {rows[kind]} | " + " | ".join(pct(r[c][metric]) for c in cols) + " |")
    if "sv" in rows and "online" in rows:
        on, sv = d["results"][rows["online"]], d["results"][rows["sv"]]
        gain = [100 * (on[c][metric] - sv[c][metric]) for c in cols]
        lines.append("| online - single-view | " + " | ".join(f"{g:+.1f}" for g in gain) + " |")
        pg = [a - b for a, b in zip(paper["online"][metric], paper["sv"][metric], strict=True)]
        lines.append("| the paper's gain (ScanNet) | " + " | ".join(f"{g:+.1f}" for g in pg)
                     + " |")  # fmt: skip
        ratio = [100 * on[c][metric] / p for c, p in zip(cols, paper["online"][metric],
                                                          strict=True)]  # fmt: skip
        lines.append(f"| online / paper's {paper['online']['name']} | "
                     + " | ".join(f"{x:.2f}" for x in ratio) + " |")  # fmt: skip
    png = path.replace(".json", ".png")
    lines += ["", f"![{metric} per column](benchmarks/results/{png})"]
    return "\n".join(lines)


def summary_semseg() -> str:
    return _summary("semseg")


def summary_detection() -> str:
    return _summary("detection")


def summary_instance() -> str:
    return _summary("instance")


RENDERERS: dict[str, Callable[[], str]] = {
    "stage2_speed": stage2_speed,
    "valset": valset,
    "curve_detection": curve_detection,
    "curve_semseg": curve_semseg,
    "curve_det_sv": curve_det_sv,
    "curve_semseg_sv": curve_semseg_sv,
    "previous_detection_sv1500": previous_detection_sv1500,
    "previous_semseg_sv2000": previous_semseg_sv2000,
    "previous_semseg_sv3k": previous_semseg_sv3k,
    "previous_detection_sv6000": previous_detection_sv6000,
    "curve_semseg_sv3k": curve_semseg_sv3k,
    "curve_semseg_sv120": curve_semseg_sv120,
    "curve_det_sv120": curve_det_sv120,
    "curve_det_sv120ft": curve_det_sv120ft,
    "curve_det_sv30ft": curve_det_sv30ft,
    "curve_semseg_offline120": curve_semseg_offline120,
    "curve_det_offline120": curve_det_offline120,
    "ablations_sv120ft": ablations_sv120ft,
    "rooms120_semseg": rooms120_semseg,
    "steady_ab": steady_ab,
    "speed_commits": speed_commits,
    "speed_steps": speed_steps,
    "training_speed": training_speed,
    "training_speed_now": training_speed_now,
    "bf16_accuracy": bf16_accuracy,
    "sensor_shift": sensor_shift,
    "curve_inst_sv": curve_inst_sv,
    "curve_inst_stage2_sv3000": curve_inst_stage2_sv3000,
    "curve_det_stage2_sv6000": curve_det_stage2_sv6000,
    "curve_semseg_stage2_sv3k": curve_semseg_stage2_sv3k,
    "trainset_semseg": trainset_semseg,
    "recipe2_semseg": recipe2_semseg,
    "adapter_norms_detection": adapter_norms_detection,
    "clip16_detection": clip16_detection,
    "sensor_profiles": sensor_profiles,
    "budget_detection": budget_detection,
    "budget_semseg": budget_semseg,
    "lookalike_semseg": lookalike_semseg,
    "previous_semseg": previous_semseg,
    "previous_detection": previous_detection,
    "previous_instance": previous_instance,
    "val12_semseg": val12_semseg,
    "val12_detection": val12_detection,
    "oracle_detection": oracle_detection,
    "memory_scene_cap": memory_scene_cap,
    "synth": synth,
    "setup_demo": setup_demo,
    "fuzz": fuzz,
    "latency_semseg": latency_semseg,
    "latency_detection": latency_detection,
    "latency_detection_shipped": latency_detection_shipped,
    "online_semseg": online_semseg,
    "online_detection": online_detection,
    "online_instance": online_instance,
    "previous_instance_sv1000": previous_instance_sv1000,
    "latency_instance": latency_instance,
    "sv_semseg": sv_semseg,
    "sv_detection": sv_detection,
    "memory": memory,
    "summary_semseg": summary_semseg,
    "summary_detection": summary_detection,
    "summary_instance": summary_instance,
}


def render(readme: str, renderers: dict[str, Callable[[], str]] | None = None) -> str:
    """README text with every results block re-rendered (unknown block names are an error)."""
    renderers = RENDERERS if renderers is None else renderers

    def sub(m: re.Match[str]) -> str:
        name = m.group("name")
        if name not in renderers:
            raise KeyError(f"README results block {name!r} has no renderer in {__file__}")
        return m.group(1) + renderers[name]().rstrip("\n") + "\n" + m.group(4)

    return BLOCK.sub(sub, readme)


def pages() -> list[Path]:
    """README.md and the pages of docs/ (the files whose result blocks are rendered)."""
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="only check; exit 1 if out of date")
    ap.add_argument("--page", type=Path, action="append", default=None,
                    help="only this page (default: README.md and docs/*.md)")  # fmt: skip
    args = ap.parse_args()
    stale = []
    sys.path.insert(0, str(ROOT / "src"))
    from online3d.fileio import atomic_write_text

    for page in args.page or pages():
        text = page.read_text()
        new = render(text)
        if new == text:
            continue
        stale.append(page)
        if not args.check:
            atomic_write_text(page, new)
            print(f"rendered {len(BLOCK.findall(text))} result blocks into {page}")
    if args.check and stale:
        names = ", ".join(map(str, stale))
        print(f"{names}: result tables differ from benchmarks/results/*.json; run "
              "benchmarks/render_readme.py", file=sys.stderr)  # fmt: skip
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
