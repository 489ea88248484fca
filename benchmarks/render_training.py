"""Renderers of the training pages' blocks (learning curves, the sensor shift); registered in
``render_readme.py``."""

from __future__ import annotations

from pathlib import Path

from render_common import RESULTS, load, pct


def curve_detection() -> str:
    return _curve("curve_detection.json", "mAP@0.25")


def curve_semseg() -> str:
    return _curve("curve_semseg.json", "mIoU")


def _sv_curve(path: str, metrics: tuple[str, ...]) -> str:
    """A single-view / offline learning curve: one row per scored step, the first column's
    metrics and the mean training loss since the previous point, then the references."""
    d = load(path)
    col = d["protocol"]["columns"][0]
    head = " / ".join(metrics)
    lines = [f"| training steps | {head} (%), `{col}` | training loss (mean since the previous "
             "point) |", "|---:|---:|---:|"]  # fmt: skip
    for p in d["points"]:
        loss = p.get("train_loss")
        cells = " / ".join(pct(p["metrics"][m][col]) for m in metrics)
        lines.append(f"| {p['step']:,} | {cells} | {'' if loss is None else f'{loss:.2f}'} |")
    for name, b in d["baselines"].items():
        cells = " / ".join(pct(b["metrics"][m][col]) for m in metrics)
        lines.append(f"| {name} | {cells} | |")
    return "\n".join(lines)


def curve_det_sv() -> str:
    return _sv_curve("curve_det_sv.json", ("mAP@0.25", "mAP@0.5"))


def curve_semseg_sv() -> str:
    return _sv_curve("curve_semseg_sv.json", ("mIoU",))


def curve_semseg_sv3k() -> str:
    return _sv_curve("curve_semseg_sv3k.json", ("mIoU",))


def curve_semseg_sv120() -> str:
    return _sv_curve("curve_semseg_sv120.json", ("mIoU",))


def curve_det_sv120() -> str:
    return _sv_curve("curve_det_sv120.json", ("mAP@0.25", "mAP@0.5"))


def curve_det_sv120ft() -> str:
    return _sv_curve("curve_det_sv120ft.json", ("mAP@0.25", "mAP@0.5"))


def curve_det_sv30ft() -> str:
    return _sv_curve("curve_det_sv30ft.json", ("mAP@0.25", "mAP@0.5"))


def curve_semseg_offline120() -> str:
    return _sv_curve("curve_semseg_offline120.json", ("mIoU",))


def curve_det_offline120() -> str:
    return _sv_curve("curve_det_offline120.json", ("mAP@0.25", "mAP@0.5"))


def _curve(path: str, metric: str) -> str:
    d = load(path)
    cols = d["protocol"]["columns"]
    lines = [
        "| model | stage-2 steps | " + " | ".join(f"{metric} {c}" for c in cols) + " |",
        "|---|---|" + "---|" * len(cols),
    ]
    for name, b in d["baselines"].items():
        lines.append(f"| {name} | | " + " | ".join(pct(b["metrics"][metric][c]) for c in cols)
                     + " |")  # fmt: skip
    run = Path(d["protocol"]["run"]).name
    for p in d["points"]:
        lines.append(
            f"| `{run}` | {p['step']} | "
            + " | ".join(pct(p["metrics"][metric][c]) for c in cols)
            + " |"
        )
    return "\n".join(lines)


def _by_run(path: str, metric: str, column: str = "1 seq") -> dict[tuple[str, str], tuple]:
    """(run, kind) -> (row name, metric on ``column``) of a saved benchmark."""
    d = load(path)
    return {(m["run"], m["kind"]): (m["name"], d["results"][m["name"]][column][metric])
            for m in d["methods"]}  # fmt: skip


SENSOR_TABLES = (
    ("semantics", "mIoU", ("previous/online_semseg_sv3k.json", "online_semseg.json",
                           "sensor_finetune_semseg_kinect.json"),
     ("sensor_stereo_semseg.json", "sensor_finetune_semseg_stereo.json")),
    ("detection", "mAP@0.25", ("previous/online_detection_sv6000.json", "online_detection.json"),
     ("sensor_stereo_detection.json",)),
)  # fmt: skip


def sensor_shift() -> str:
    """Whole-stream scores of the same models on the validation streams as the default
    (``kinect``) sensor records them and as the ``stereo`` profile does; rows present in
    both."""
    lines = ["| task | model | `synth_val12` (kinect) | `synth_val12_stereo` | change |",
             "|---|---|---:|---:|---:|"]  # fmt: skip
    for task, metric, kinect_files, stereo_files in SENSOR_TABLES:
        kinect, stereo = {}, {}
        for f in kinect_files:
            if (RESULTS / f).is_file():
                kinect.update(_by_run(f, metric))
        for f in stereo_files:
            if (RESULTS / f).is_file():
                stereo.update(_by_run(f, metric))
        for key, (name, value) in stereo.items():
            if key not in kinect:
                continue
            a = kinect[key][1]
            lines.append(f"| {task} ({metric}) | {name} | {pct(a)} | {pct(value)} | "
                         f"{100 * (value - a):+.1f} |")  # fmt: skip
    return "\n".join(lines)


def sensor_profiles() -> str:
    """Missing depth and depth error by distance of each SynthRooms sensor profile."""
    d = load("sensor_profiles.json")
    bins = list(next(iter(d["results"].values()))["rms_error_mm"])
    lines = ["| profile | pixels without depth | " + " | ".join(f"RMS error {b}" for b in bins)
             + " |", "|---|---:|" + "---:|" * len(bins)]  # fmt: skip
    for name, r in d["results"].items():
        cells = " | ".join("-" if v is None else f"{v:.1f} mm" for v in r["rms_error_mm"].values())
        lines.append(f"| `{name}` | {100 * r['missing_depth']:.1f} % | {cells} |")
    sc, commit = d["scene"], d["git"]["commit"][:10]
    lines.append("")
    lines.append(f"(scene {sc['index']} of seed {sc['seed']}, frames "
                 f"{sc['frames_scored'][0]}-{sc['frames_scored'][-1]} every "
                 f"{sc['frames_scored'][1] - sc['frames_scored'][0]}; "
                 f"`benchmarks/results/sensor_profiles.json`, commit {commit})")  # fmt: skip
    return "\n".join(lines)


def curve_inst_sv() -> str:
    return _sv_curve("curve_inst_sv.json", ("AP@0.25", "AP@0.5"))


def curve_det_stage2_sv6000() -> str:
    return _curve("curve_det_stage2_sv6000.json", "mAP@0.25")


def curve_semseg_stage2_sv3k() -> str:
    return _curve("curve_semseg_stage2_sv3k.json", "mIoU")


def _score_table(path: str, a: str, b: str, note: str) -> str:
    """Rows of a benchmark JSON: ``a / b`` per column, then a provenance line."""
    d = load(path)
    cols = d["columns"]
    lines = ["| row | " + " | ".join(f"{a} / {b}, `{c}`" for c in cols) + " |",
             "|---|" + "---:|" * len(cols)]  # fmt: skip
    for name, res in d["results"].items():
        cells = " | ".join(f"{pct(res[c][a])} / {pct(res[c][b])}" for c in cols)
        lines.append(f"| {name} | {cells} |")
    lines += ["", f"({note}; `benchmarks/results/{path}`, %)"]
    return "\n".join(lines)


def trainset_semseg() -> str:
    d = load("trainset_semseg.json")
    where = f"the first {len(d['scenes'])} training scenes of `data/synth_train`"
    return _score_table("trainset_semseg.json", "mIoU", "mAcc", where)


def recipe2_semseg() -> str:
    return _score_table("recipe2_semseg.json", "mIoU", "mAcc",
                        "whole streams of `data/synth_val12`; MkNet-SV scores 48.4")  # fmt: skip


def adapter_norms_detection() -> str:
    return _score_table("adapter_norms_detection.json", "mAP@0.25", "mAP@0.5",
                        "whole streams and sequences of 10 keyframes of `data/synth_val12`; "
                        "the shipped detector and its FCAF3D-SV")  # fmt: skip


def clip16_detection() -> str:
    """The 16-keyframe-clip recipe beside the shipped detector's scores (read from
    ``adapter_norms_detection.json``, the same columns and data)."""
    ship = load("adapter_norms_detection.json")["results"][
        "online, adapter norms on running statistics (as benchmarked)"]
    cells = " and ".join(f"{pct(ship[c]['mAP@0.25'])} / {pct(ship[c]['mAP@0.5'])} (`{c}`)"
                         for c in load("clip16_detection.json")["columns"])  # fmt: skip
    return _score_table("clip16_detection.json", "mAP@0.25", "mAP@0.5",
                        "whole streams and sequences of 10 keyframes of `data/synth_val12`; "
                        f"the shipped 8-keyframe recipe scores {cells}")


def rooms120_semseg() -> str:
    return _score_table("rooms120_semseg.json", "mIoU", "mAcc", "whole streams and clips of "
                        "10 keyframes of `data/synth_val12`")  # fmt: skip


def curve_inst_stage2_sv3000() -> str:
    return _curve("curve_inst_stage2_sv3000.json", "AP@0.25")


ABLATION_REFERENCE = "MkNet-SV + adapters (adapters only, shipped)"


def ablations_sv120ft() -> str:
    """The module ablations on the shipped segmenter's MkNet-SV (``ablations_sv120ft_semseg.json``)
    beside the main table's single-view, shipped and seed-1 rows on the same columns, with each
    row's change from the shipped model (all adapters, seed 0)."""
    abl = load("ablations_sv120ft_semseg.json")
    main = load("online_semseg.json")
    cols = abl["columns"]
    ref = main["results"][ABLATION_REFERENCE]
    rows = [(m["name"], main["results"][m["name"]]) for m in main["methods"]
            if m["kind"] != "offline"] + [(m["name"], abl["results"][m["name"]])
                                         for m in abl["methods"]]  # fmt: skip
    lines = ["| model | " + " | ".join(f"mIoU `{c}`" for c in cols) + " | change from shipped |",
             "|---|" + "---:|" * (len(cols) + 1)]  # fmt: skip
    for name, r in rows:
        change = ", ".join(f"{100 * (r[c]['mIoU'] - ref[c]['mIoU']):+.1f}" for c in cols)
        lines.append(f"| {name} | " + " | ".join(pct(r[c]["mIoU"]) for c in cols) +
                     f" | {change} |")  # fmt: skip
    return "\n".join(lines)
