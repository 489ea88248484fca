"""Where training runs: the device, mixed precision and moving a step's data there.

``train.device`` (or ``online3d train --device``) is ``cpu``, ``cuda`` or ``cuda:N``. Under
``torchrun`` on CUDA every process takes the GPU of its ``LOCAL_RANK`` (``cuda`` then means
"this process's GPU"; ``cuda:N`` is refused unless N is that GPU, since it would put every
process on one). A CUDA device needs a CUDA (or ROCm) build of torch and a sparse backend that
runs on it (spconv's CUDA build or spconv-triton, :mod:`online3d.sparse.backend`); both are
checked before anything is built, with an error that says what to install.

``train.amp`` is ``none``, ``bf16`` (autocast, no scaler) or ``fp16`` (autocast and a gradient
scaler). Autocast runs matrix products and convolutions in the low precision and keeps
reductions, losses and batch norm statistics in float32 (torch's own op lists); spconv's CUDA
kernels compute in float16 under any autocast, and the CPU sparse convolution
(:mod:`online3d.sparse.conv`) in the autocast dtype. The memories keep the dtype of the
features they are given.
"""

from __future__ import annotations

import dataclasses
import os
from contextlib import AbstractContextManager, nullcontext
from typing import Any

import torch

from online3d.sparse.backend import active_backend, gpu_ready, installed

AMP_DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16}


def resolve_device(requested: str, where: str = "train.device") -> torch.device:
    """The device a process trains on.

    Args:
        requested: ``cpu``, ``cuda`` or ``cuda:N``.
        where: names the setting in errors.

    Returns:
        ``torch.device``; ``cuda`` becomes ``cuda:LOCAL_RANK`` under torchrun (else
        ``cuda:0``), and that GPU is made the current one.

    Raises:
        ValueError: an unknown device, a CUDA device without CUDA torch or CUDA spconv, or a
            GPU index the machine does not have.
    """
    text = requested.strip().lower()
    if text == "cpu":
        return torch.device("cpu")
    if not text.startswith("cuda"):
        raise ValueError(f"{where}: {requested!r} is not a device; use cpu, cuda or cuda:N")
    local = os.environ.get("LOCAL_RANK")
    if text != "cuda" and local is not None and int(os.environ.get("WORLD_SIZE", "1")) > 1:
        try:
            index = int(text.split(":", 1)[1])
        except ValueError:
            raise ValueError(f"{where}: {requested!r} is not a device; use cuda:N") from None
        if index != int(local):
            raise ValueError(
                f"{where}: {requested!r} under torchrun would put every process on GPU {index}; "
                f"use --device cuda (each process takes the GPU of its LOCAL_RANK, here "
                f"cuda:{local})"
            )
    if not torch.cuda.is_available():
        build = "a CPU build" if torch.version.cuda is None else f"CUDA {torch.version.cuda}"
        raise ValueError(
            f"{where}: {requested!r} asked for, but torch {torch.__version__} ({build}) sees no "
            "CUDA device; on a GPU machine install a CUDA build of torch (see README, 'Training "
            "on GPUs'), or train with --device cpu"
        )
    missing = gpu_ready(active_backend(), installed())
    if missing is not None:
        raise ValueError(f"{where}: {requested!r} asked for, but {missing}")
    if text == "cuda":
        index = int(os.environ.get("LOCAL_RANK", "0"))
    else:
        try:
            index = int(text.split(":", 1)[1])
        except ValueError:
            raise ValueError(f"{where}: {requested!r} is not a device; use cuda:N") from None
    if index >= torch.cuda.device_count():
        raise ValueError(
            f"{where}: GPU {index} asked for, this machine has {torch.cuda.device_count()}"
            " (under torchrun, --nproc_per_node must not exceed the GPUs of a node)"
        )
    torch.cuda.set_device(index)
    return torch.device("cuda", index)


def check_amp(amp: str, where: str = "train.amp") -> torch.dtype | None:
    """The autocast dtype of ``train.amp`` (``None`` for ``none``)."""
    if amp == "none":
        return None
    if amp not in AMP_DTYPES:
        raise ValueError(f"{where}: {amp!r} unknown; use none, bf16 or fp16")
    return AMP_DTYPES[amp]


def autocast(device: torch.device, amp: str) -> AbstractContextManager[Any]:
    """The forward pass's autocast context for ``train.amp`` on ``device`` (a no-op for
    ``none``)."""
    dtype = check_amp(amp)
    if dtype is None:
        return nullcontext()
    return torch.autocast(device_type=device.type, dtype=dtype)


def grad_scaler(device: torch.device, amp: str) -> torch.amp.GradScaler:
    """A gradient scaler, active only for ``fp16`` (bf16 has float32's range)."""
    return torch.amp.GradScaler(device.type, enabled=check_amp(amp) == torch.float16)


def move(obj: Any, device: torch.device) -> Any:
    """``obj`` with every tensor in it on ``device``: tensors, objects with ``.to(device)``
    (a :class:`online3d.data.preprocess.Batch`), dataclasses, lists, tuples and dicts
    (nested); anything else as it is. On the CPU nothing is copied."""
    if device.type == "cpu":
        return obj
    if isinstance(obj, torch.Tensor):
        return obj.to(device, non_blocking=True)
    if hasattr(obj, "to") and callable(obj.to) and not isinstance(obj, type):
        return obj.to(device)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.replace(
            obj, **{f.name: move(getattr(obj, f.name), device) for f in dataclasses.fields(obj)}
        )
    if isinstance(obj, list):
        return [move(x, device) for x in obj]
    if isinstance(obj, tuple):
        return tuple(move(x, device) for x in obj)
    if isinstance(obj, dict):
        return {k: move(v, device) for k, v in obj.items()}
    return obj
