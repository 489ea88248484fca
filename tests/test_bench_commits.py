"""benchmarks/bench_commits.py's summary of per-keyframe step times."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _module():
    spec = importlib.util.spec_from_file_location("bench_commits",
                                                  ROOT / "benchmarks/bench_commits.py")  # fmt: skip
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_summary_windows_speedups_and_ratios() -> None:
    mod = _module()
    n = 200
    base = {"sv": [0.2] * n, "online": [0.4] * n}
    cur = {"sv": [0.1] * n, "online": [0.1 + 0.01 * (i >= 179) for i in range(n)]}
    cur["sv"][5] = None  # a skipped step is left out of the sv median and of its ratio
    out = mod.summarise({"baseline": base, "current": cur})["windows"]
    assert set(out) == {"1-20", "180-200", "all"}
    assert out["1-20"]["speedup"] == pytest.approx({"sv": 2.0, "online": 4.0})
    assert out["180-200"]["speedup"]["online"] == pytest.approx(0.4 / 0.11)
    late = out["180-200"]["online_over_sv"]["current"]
    assert late["per_keyframe_median"] == pytest.approx(1.1)
    assert late["window_medians"] == pytest.approx(1.1)
    assert out["1-20"]["online_over_sv"]["baseline"]["per_keyframe_median"] == pytest.approx(2.0)


def test_short_stream_has_only_the_windows_it_reaches() -> None:
    mod = _module()
    steps = {"baseline": {"sv": [1.0] * 30, "online": [2.0] * 30},
             "current": {"sv": [0.5] * 30, "online": [0.6] * 30}}  # fmt: skip
    out = mod.summarise(steps)["windows"]
    assert set(out) == {"1-20", "all"}
    assert out["all"]["online_over_sv"]["current"]["window_medians"] == pytest.approx(1.2)
