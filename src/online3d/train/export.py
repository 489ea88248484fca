"""``online3d export RUN DEST``: a compact copy of a run for shipping (config + fp16 weights).

Only what inference needs is kept: ``config.json`` and the weights, stored as float16
(halving the size; :func:`~online3d.train.checkpoint.load_weights` casts them back to the
model's dtype). Training-only weights (the 2D auxiliary head) are dropped.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

from safetensors.torch import load_file, save

from online3d.train.checkpoint import (
    CONFIG_NAME,
    TRAINING_ONLY_PREFIXES,
    WEIGHTS_NAME,
    atomic_write,
    resolve_run,
)


def export_run(run: str | Path, dest: str | Path, half: bool = True) -> Path:
    """Write ``dest/config.json`` and ``dest/model.safetensors`` from a run folder."""
    src = resolve_run(run)
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    state = load_file(str(src / WEIGHTS_NAME))
    out = {}
    for k, v in state.items():
        if k.startswith(TRAINING_ONLY_PREFIXES):
            continue
        out[k] = v.half() if half and v.is_floating_point() else v
    blob = save(out, metadata={"exported_from": src.name, "dtype": "float16" if half else "as-is"})
    atomic_write(dest / WEIGHTS_NAME, lambda f: f.write(blob))
    shutil.copyfile(src / CONFIG_NAME, dest / CONFIG_NAME)
    return dest


def run_export_command(args: Any) -> int:
    dest = export_run(args.run, args.dest, half=not args.full_precision)
    size = (dest / WEIGHTS_NAME).stat().st_size / 2**20
    print(f"exported {args.run} to {dest} ({size:.1f} MiB of weights)")
    return 0
