"""Plots of benchmark tables and latency curves (matplotlib, no global pyplot state)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from online3d.fileio import atomic_save
from online3d.optional import require
from online3d.viz.render import _out_path


def _check_series(values: object, n: int | None, what: str, positive: bool = False) -> list[float]:
    """Validate a list of numbers (None -> NaN); ``n`` None accepts any non-empty length."""
    ok = isinstance(values, list | tuple | np.ndarray) and len(values) == (n or len(values)) > 0
    if not ok:
        got = len(values) if hasattr(values, "__len__") else type(values).__name__
        raise ValueError(f"{what}: expected a list of {n or 'some'} numbers, got {got}")
    out = []
    for k, x in enumerate(values):
        try:
            f = math.nan if x is None else float(x)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{what}[{k}]: not a number: {x!r}") from e
        if math.isinf(f) or (positive and not math.isnan(f) and f <= 0):
            need = "a positive finite number (log axis)" if positive else "finite"
            raise ValueError(f"{what}[{k}]: must be {need}, got {f}")
        out.append(f)
    return out


def _save_figure(fig: object, path: str | Path) -> Path:
    """Save atomically (temporary sibling + rename): a kill never leaves a broken picture.

    The format follows the suffix of ``path`` (PNG without one), as ``savefig`` would."""
    out = _out_path(path)
    fmt = out.suffix[1:].lower() or "png"
    atomic_save(out, lambda tmp: fig.savefig(tmp, dpi=120, format=fmt))  # type: ignore[attr-defined]
    return out


def plot_benchmark(
    table: dict, path: str | Path, title: str | None = None, decimals: int = 1
) -> Path:
    """Grouped bar chart of the online benchmark: one bar group per setting, one bar per method.

    Args:
        table: ``{"columns": [setting, ...], "rows": {method: [value per column]},
            "metric": "mIoU"}``; a value of None (or NaN) leaves its bar out.
        path: output PNG.
        title: optional figure title.
        decimals: digits printed on the bars.
    """
    Figure = require("matplotlib.figure", "the benchmark plots").Figure

    if not isinstance(table, dict) or not {"columns", "rows"} <= table.keys():
        raise ValueError("plot_benchmark: table must be {'columns': [..], 'rows': {method: [..]}}")
    cols, rows = table["columns"], table["rows"]
    if not isinstance(cols, list | tuple) or not cols:
        raise ValueError("plot_benchmark: 'columns' must be a non-empty list of setting names")
    if not isinstance(rows, dict) or not rows:
        raise ValueError("plot_benchmark: 'rows' must be a non-empty dict method -> values")
    data = {
        str(m): _check_series(v, len(cols), f"plot_benchmark: rows[{m!r}]") for m, v in rows.items()
    }
    metric = str(table.get("metric", "value"))
    fig = Figure(figsize=(max(6.0, 1.1 * len(cols) * max(1, len(data)) * 0.45 + 2), 4.0))
    ax = fig.add_subplot()
    x = np.arange(len(cols))
    bw = 0.8 / len(data)
    for k, (method, vals) in enumerate(data.items()):
        bars = ax.bar(x - 0.4 + bw * (k + 0.5), vals, bw, label=method)
        text = ["" if math.isnan(v) else f"{v:.{decimals}f}" for v in vals]
        ax.bar_label(bars, labels=text, fontsize=7, padding=1)
    ax.set_xticks(x, [str(c) for c in cols])
    ax.set_ylabel(metric)
    ax.set_title(title or f"online benchmark: {metric}")
    ax.margins(y=0.12)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _save_figure(fig, path)


def plot_latency(results: dict, path: str | Path, title: str | None = None) -> Path:
    """Per-frame latency (ms, log axis) against the number of keyframes, one line per method.

    Args:
        results: ``{"keyframes": [10, 50, 200], "series": {method: [ms per keyframe count]}}``.
        path: output PNG.
    """
    Figure = require("matplotlib.figure", "the benchmark plots").Figure

    if not isinstance(results, dict) or "keyframes" not in results or "series" not in results:
        raise ValueError("plot_latency: need {'keyframes': [...], 'series': {name: [ms, ...]}}")
    kf = _check_series(results["keyframes"], None, "plot_latency: keyframes", positive=True)
    if any(math.isnan(k) for k in kf):
        raise ValueError("plot_latency: 'keyframes' must be numbers, not None")
    series = results["series"]
    if not isinstance(series, dict) or not series:
        raise ValueError("plot_latency: 'series' must be a non-empty dict method -> ms values")
    fig = Figure(figsize=(6.0, 4.0))
    ax = fig.add_subplot()
    for name, ms in series.items():
        vals = _check_series(ms, len(kf), f"plot_latency: series[{name!r}]", positive=True)
        ax.plot(kf, vals, marker="o", label=str(name))
    ax.set_yscale("log")
    ax.set_xlabel("keyframes in the stream")
    ax.set_ylabel("latency per frame (ms)")
    ax.set_title(title or "per-frame latency")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _save_figure(fig, path)


def plot_learning_curve(curve: dict, path: str | Path, title: str | None = None) -> Path:
    """Validation metric against training steps, one line per column, baselines dashed.

    Args:
        curve: ``{"steps": [s, ...], "rows": {column: [value per step]}, "metric": "mAP",
            "baselines": {label: {column: value}}, "train_loss": [loss or None per step],
            "xlabel": "training steps"}`` (``baselines``, ``train_loss`` and ``xlabel``
            optional: the single-view model as a dashed line per column in the same colour,
            the training loss in grey on a second axis). Steps spanning 8x or more are drawn
            on a log axis.
        path: output PNG.
    """
    Figure = require("matplotlib.figure", "the benchmark plots").Figure

    if not isinstance(curve, dict) or not {"steps", "rows"} <= curve.keys():
        raise ValueError("plot_learning_curve: curve must be {'steps': [..], 'rows': {..}}")
    steps = _check_series(curve["steps"], None, "steps", positive=True)
    fig = Figure(figsize=(6.4, 4.0))
    ax = fig.add_subplot(1, 1, 1)
    for k, (col, values) in enumerate(curve["rows"].items()):
        ys = _check_series(values, len(steps), f"rows[{col!r}]")
        colour = f"C{k}"
        ax.plot(steps, ys, "o-", color=colour, label=f"{col}")
        for base, per_col in (curve.get("baselines") or {}).items():
            if col in per_col and per_col[col] is not None:
                ax.axhline(float(per_col[col]), color=colour, ls="--", lw=1,
                           label=f"{col}: {base}")  # fmt: skip
    if len(steps) and max(steps) >= 8 * min(steps):
        ax.set_xscale("log", base=2)
    ax.set_xticks(steps, [str(int(s)) for s in steps])
    ax.set_xlabel(curve.get("xlabel", "stage-2 steps"))
    ax.set_ylabel(curve.get("metric", ""))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    loss = curve.get("train_loss")
    if loss is not None:
        if len(loss) != len(steps):
            raise ValueError(
                f"plot_learning_curve: train_loss has {len(loss)} values for {len(steps)} steps"
            )
        pairs = [(s, float(v)) for s, v in zip(steps, loss, strict=True) if v is not None]
        if pairs:
            twin = ax.twinx()
            twin.plot([s for s, _ in pairs], [v for _, v in pairs], "s:", color="0.45",
                      label="training loss")  # fmt: skip
            twin.set_ylabel("training loss (mean since the previous point)", color="0.45")
            twin.legend(fontsize=7, loc="upper right")
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return _save_figure(fig, path)
