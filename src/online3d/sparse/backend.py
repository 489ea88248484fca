"""Which library provides the sparse convolutions: spconv or spconv-triton.

Every layer of :mod:`online3d.sparse.conv` keeps spconv 2.x's parameters and weight layout
``(C_out, *kernel, C_in)`` whichever library runs it, so a checkpoint trained with one runs
with the other. What runs a layer depends on where its input is:

- a **CPU** tensor always runs online3d's table convolution over spconv's kernel maps
  (:mod:`online3d.sparse.cpu_conv`, DESIGN.md section 5): it needs ``spconv`` (the CPU wheel
  or a CUDA build);
- a **GPU** tensor runs the backend's kernels: spconv's CUDA build (``spconv-cu12x``) where it
  is installed, else ``spconv-triton`` (pure Python over Triton, which every CUDA and ROCm
  build of torch brings). On ROCm only spconv-triton can run.

``ONLINE3D_SPARSE_BACKEND`` (``auto``, ``spconv`` or ``triton``) forces the choice; it is read
once, when :mod:`online3d.sparse` is first imported. Nothing here imports either library, so
the choice can be made (and tested) for any installed set.
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.metadata
import importlib.util
import os
import re
from types import ModuleType

import torch

ENV_VAR = "ONLINE3D_SPARSE_BACKEND"
CHOICES = ("auto", "spconv", "triton")
SPCONV = "spconv"
TRITON = "spconv-triton"
CPU_INSTALL = "pip install spconv==2.3.8"
GPU_INSTALL = "pip install spconv-triton"


@dataclasses.dataclass(frozen=True)
class Installed:
    """The sparse libraries a Python environment has (found without importing them).

    Attributes:
        spconv: ``import spconv`` would work (CPU wheel or CUDA build).
        spconv_cuda: that spconv is a CUDA build (an installed ``spconv-cuNNN``).
        triton: ``spconv_triton`` and ``triton`` are both importable.
    """

    spconv: bool
    spconv_cuda: bool
    triton: bool


def _has_module(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):  # a broken or half-removed install
        return False


def installed() -> Installed:
    """What this environment has, from its import paths and installed distributions."""
    cuda_dist = any(
        re.fullmatch(r"spconv[-_]cu\d+", (d.metadata["Name"] or "").lower())
        for d in importlib.metadata.distributions()
    )
    spconv = _has_module("spconv")
    return Installed(spconv=spconv, spconv_cuda=spconv and cuda_dist,
                     triton=_has_module("spconv_triton") and _has_module("triton"))  # fmt: skip


def gpu_kind() -> str:
    """``cpu`` (no usable GPU), ``cuda`` or ``rocm``, of this torch on this machine."""
    if not torch.cuda.is_available():
        return "cpu"
    return "rocm" if getattr(torch.version, "hip", None) else "cuda"


def choose_backend(gpu: str, have: Installed, override: str | None = None) -> str:
    """The library whose layer classes (and GPU kernels) online3d uses.

    Args:
        gpu: ``cpu``, ``cuda`` or ``rocm`` (:func:`gpu_kind`).
        have: the installed libraries (:func:`installed`).
        override: ``auto`` / None, ``spconv`` or ``triton`` (``ONLINE3D_SPARSE_BACKEND``).

    Returns:
        ``"spconv"`` or ``"spconv-triton"``. With ``auto``: on a CUDA GPU spconv's CUDA build,
        else spconv-triton, else spconv (which then refuses GPU tensors with an install hint);
        on ROCm spconv-triton; without a GPU spconv, else spconv-triton (whose classes then
        serve the CPU path only if spconv is installed too).

    Raises:
        ValueError: an unknown override, or an override whose library is not installed.
        ImportError: neither library is installed.
    """
    choice = (override or "auto").strip().lower()
    if choice not in CHOICES:
        raise ValueError(f"{ENV_VAR}={override!r}: choose one of {', '.join(CHOICES)}")
    if choice == "spconv":
        if not have.spconv:
            raise ValueError(f"{ENV_VAR}=spconv but spconv is not installed: {CPU_INSTALL}")
        return SPCONV
    if choice == "triton":
        if not have.triton:
            raise ValueError(
                f"{ENV_VAR}=triton but spconv-triton (and the triton that a CUDA or ROCm torch "
                f"brings) is not importable: {GPU_INSTALL}"
            )
        return TRITON
    if not (have.spconv or have.triton):
        raise ImportError(
            "no sparse-convolution library: install spconv for the CPU "
            f"({CPU_INSTALL}) or spconv-triton on a GPU machine ({GPU_INSTALL})"
        )
    if gpu == "rocm":
        return TRITON if have.triton else SPCONV
    if gpu == "cuda":
        if have.spconv_cuda or not have.triton:
            return SPCONV
        return TRITON
    return SPCONV if have.spconv else TRITON


_ACTIVE: str | None = None


def active_backend() -> str:
    """The backend of this process: chosen once from the environment and this machine."""
    global _ACTIVE
    if _ACTIVE is None:
        _ACTIVE = choose_backend(gpu_kind(), installed(), os.environ.get(ENV_VAR))
    return _ACTIVE


def backend_module(name: str) -> ModuleType:
    """The ``pytorch`` module of a backend (``spconv.pytorch`` or ``spconv_triton.pytorch``);
    spconv gets its CPU fixes applied first."""
    if name == SPCONV:
        from online3d.sparse._patch import patch_spconv

        patch_spconv()
        return importlib.import_module("spconv.pytorch")
    if name == TRITON:
        return importlib.import_module("spconv_triton.pytorch")
    raise ValueError(f"unknown sparse backend {name!r}: {SPCONV!r} or {TRITON!r}")


def gpu_ready(name: str, have: Installed) -> str | None:
    """None when backend ``name`` can run GPU tensors here, else what to install."""
    if name == TRITON:
        return None
    if have.spconv_cuda:
        return None
    return (
        f"the installed spconv is the CPU build and spconv-triton is not installed: "
        f"{GPU_INSTALL} (or the CUDA build of spconv, e.g. pip install spconv-cu126)"
    )
