"""What the renderers of ``render_readme.py`` share: where the JSON lies, reading it, percent."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def load(name: str) -> dict[str, Any]:
    """A saved result under ``benchmarks/results``."""
    return json.loads((RESULTS / name).read_text())


def pct(x: float | None) -> str:
    """A fraction as a percent with one decimal ("-" for None)."""
    return "-" if x is None else f"{100 * x:.1f}"
