"""Merge benchmark tables measured in separate processes into one, rows in a chosen order.

Two ``online3d benchmark --append`` runs on one table cannot overlap (the second refuses to
overwrite what the first wrote), and ``--append`` puts new rows last. Measure the rows into
separate ``--out`` files side by side instead (``--threads 1`` each on two cores), then:

    .venv/bin/python benchmarks/merge_tables.py --into benchmarks/results/online_semseg \\
        --part /tmp/sv --part /tmp/online --order "MkNet-SV" "MkNet-SV + adapters" "MkNet offline"

Every part must share the table's protocol (task, scenes, points, columns; checked by the same
rule as ``--append``); each row keeps the provenance its own run recorded. A part's row with
the name of a row already in the table replaces it. The table text and the PNGs are redrawn.
Semantic, detection and instance tables.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from online3d.eval import detection_benchmark, instance_benchmark  # noqa: E402
from online3d.eval.benchmark import format_benchmark, merge_results, save_result  # noqa: E402
from online3d.eval.detection_benchmark import format_detection_benchmark, plot_metrics  # noqa: E402
from online3d.eval.instance_benchmark import format_instance_benchmark  # noqa: E402

# task -> (table text, {metric: PNG name tag}), the files `online3d benchmark` writes
TABLES = {
    "semseg": (format_benchmark, {"mIoU": ""}),
    "detection": (format_detection_benchmark, detection_benchmark.PLOTS),
    "instance": (format_instance_benchmark, instance_benchmark.PLOTS),
}


def ordered(result: dict, order: list[str]) -> dict:
    """``result`` with its rows (``methods`` and ``results``) in ``order``; rows not named
    keep their place after the named ones."""
    names = [m["name"] for m in result["methods"]]
    unknown = [n for n in order if n not in names]
    if unknown:
        raise SystemExit(f"--order names rows the table does not have: {unknown}; it has {names}")
    rank = {n: i for i, n in enumerate(order)}
    methods = sorted(result["methods"], key=lambda m: rank.get(m["name"], len(order)))
    out = dict(result)
    out["methods"] = methods
    out["results"] = {m["name"]: result["results"][m["name"]] for m in methods}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--into", type=Path, required=True, help="the table (path without suffix)")
    ap.add_argument("--part", type=Path, action="append", default=[],
                    help="a separately measured table to merge in (repeat)")  # fmt: skip
    ap.add_argument("--order", nargs="*", default=[], help="row names, first to last")
    args = ap.parse_args()
    path = args.into.with_suffix(".json")
    result = json.loads(path.read_text())
    task = result.get("task")
    if task not in TABLES:
        raise SystemExit(f"{path}: only semantic, detection and instance tables, got task "
                         f"{task!r}")  # fmt: skip
    for part in args.part:
        part_path = part.with_suffix(".json")
        result = merge_results(result, json.loads(part_path.read_text()), str(part_path))
    result = ordered(result, args.order)
    table_of, plots = TABLES[task]
    result["table"] = table_of(result)
    save_result(args.into, result)
    pngs = plot_metrics(result, args.into, plots)
    print(result["table"])
    print(f"wrote {path} and {', '.join(str(p) for p in pngs)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
