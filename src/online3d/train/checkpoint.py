"""Checkpoints: a run folder with ``config.json`` + ``model.safetensors`` (+ resume state).

Layout of a run folder::

    config.json         the ExperimentConfig as plain JSON (schema_version inside)
    model.safetensors   model weights (state_dict keys; loads after code moves)
    train_state.pt      optimiser / scheduler / RNG state and the step (for --resume)
    log.jsonl           one JSON object per logged step
    metrics.json        evaluation results (written by `online3d eval`)

Every file is written to a temporary name in the same folder, flushed and renamed, so a kill
at any moment leaves either the old or the new file, never a broken one.
"""

from __future__ import annotations

import io
import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save

from online3d.config import ExperimentConfig, load_experiment, replace, save_experiment, to_dict

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
STATE_NAME = "train_state.pt"


class CheckpointError(ValueError):
    """A run folder or weights file that cannot be used."""


def atomic_write(path: str | Path, write: Callable[[io.BufferedWriter], None]) -> None:
    """Write a file via a temporary sibling + fsync + rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_weights(
    model: torch.nn.Module, path: str | Path, metadata: dict[str, str] | None = None
) -> None:
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    blob = save(tensors, metadata=metadata)
    atomic_write(path, lambda f: f.write(blob))


def save_run(
    run_dir: str | Path,
    model: torch.nn.Module,
    config: ExperimentConfig,
    train_state: dict[str, Any] | None = None,
) -> Path:
    """Write config, weights and (optionally) the resume state of a run."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write(
        run_dir / CONFIG_NAME,
        lambda f: f.write((json.dumps(to_dict(config), indent=2) + "\n").encode()),
    )
    save_weights(model, run_dir / WEIGHTS_NAME, {"name": config.name, "task": config.task})
    if train_state is not None:
        buf = io.BytesIO()
        torch.save(train_state, buf)
        atomic_write(run_dir / STATE_NAME, lambda f: f.write(buf.getvalue()))
    return run_dir


def resolve_run(path: str | Path) -> Path:
    """The run folder of ``path`` (a run folder, its weights file or its config)."""
    p = Path(path)
    if p.is_file():
        p = p.parent
    if not (p / CONFIG_NAME).is_file() or not (p / WEIGHTS_NAME).is_file():
        raise CheckpointError(
            f"{path}: not a checkpoint; expected a run folder with {CONFIG_NAME} and "
            f"{WEIGHTS_NAME} (written by `online3d train`)"
        )
    return p


def load_config(path: str | Path) -> ExperimentConfig:
    return load_experiment(resolve_run(path) / CONFIG_NAME)


ADAPTER_PREFIX = "adapters."
"""Weights of the memory-based adapters; everything else is the single-view model."""


def single_view_config(cfg: ExperimentConfig, run_dir: str | Path) -> ExperimentConfig:
    """``cfg`` with the adapters removed (``single_view`` loading or export of an online run).

    Raises ``ValueError`` for an online run trained without ``train.adapters_only``: its stage 2
    changed the single-view weights too, so it holds no single-view model.
    """
    net = cfg.model if cfg.task == "semseg" else cfg.detector
    if net.adapters is None:
        return cfg
    if not cfg.train.adapters_only:
        raise ValueError(
            f"{run_dir}: its stage 2 also trained the single-view network "
            "(train.adapters_only false), so it holds no single-view model; use the stage-1 run"
        )
    net = replace(net, adapters=None)
    return replace(cfg, model=net) if cfg.task == "semseg" else replace(cfg, detector=net)


TRAINING_ONLY_PREFIXES = ("aux_head.",)
"""Weights that exist only while training (the 2D auxiliary head); skipped when absent."""


def load_weights(
    model: torch.nn.Module,
    path: str | Path,
    allow_missing_prefix: str | None = None,
    drop_prefix: str | None = None,
) -> list[str]:
    """Load safetensors weights into ``model``.

    Args:
        allow_missing_prefix: keys of the model starting with this prefix may be absent from
            the file (an SV checkpoint loaded into an online model: ``"adapters."``).
            Training-only weights in the file (``TRAINING_ONLY_PREFIXES``) are skipped when
            the model has no such module.
        drop_prefix: weights in the file starting with this prefix are ignored (the
            single-view model of an online checkpoint: ``"adapters."``).

    Returns:
        the model keys that kept their initial values.
    """
    try:
        state = load_file(str(path))
    except Exception as e:  # safetensors raises several types for broken files
        raise CheckpointError(f"{path}: cannot read weights ({e})") from e
    if drop_prefix is not None:
        state = {k: v for k, v in state.items() if not k.startswith(drop_prefix)}
    own = model.state_dict().keys()
    state = {k: v for k, v in state.items() if k in own or not k.startswith(TRAINING_ONLY_PREFIXES)}
    result = model.load_state_dict(state, strict=False)
    bad_missing = [
        k
        for k in result.missing_keys
        if allow_missing_prefix is None or not k.startswith(allow_missing_prefix)
    ]
    if bad_missing or result.unexpected_keys:
        raise CheckpointError(
            f"{path}: weights do not fit the model: missing {bad_missing[:5]}"
            f"{'...' if len(bad_missing) > 5 else ''}, unexpected {result.unexpected_keys[:5]}"
        )
    return list(result.missing_keys)


def load_train_state(run_dir: str | Path) -> dict[str, Any] | None:
    p = Path(run_dir) / STATE_NAME
    if not p.is_file():
        return None
    return torch.load(p, map_location="cpu", weights_only=False)


def write_config(config: ExperimentConfig, run_dir: str | Path) -> None:
    Path(run_dir).mkdir(parents=True, exist_ok=True)
    save_experiment(config, Path(run_dir) / CONFIG_NAME)
