"""Sparse convolution layers with spconv's API and weights, on the CPU and on any GPU.

The layer classes subclass the active backend's (:mod:`online3d.sparse.backend`: spconv, or
spconv-triton on a GPU machine without spconv's CUDA build). A GPU tensor runs the backend's
own kernels; a CPU tensor runs online3d's deterministic table convolution
(:mod:`online3d.sparse.cpu_conv`). Every backend keeps spconv's parameters and weight layout
``(C_out, *kernel, C_in)``, so a checkpoint trained on one device or backend runs on another.

Layer semantics (identical to spconv):
- ``SubMConv3d`` / ``SubMConv2d``: submanifold, output sites = input sites;
  ``out[o] += W[k] @ in[o + (k - centre) * dilation]``.
- ``SparseConv3d``: strided; with kernel 2 / stride 2 output site ``o`` gathers input sites
  ``2 o + k`` (``k`` in ``{0, 1}^3``).
- ``SparseInverseConv3d``: the exact inverse map of the strided layer with the same
  ``indice_key`` (output sites = that layer's input sites).
- ``SparseConvTranspose3d``: generative transposed conv, output sites ``s * i + k``.
"""

from __future__ import annotations

import numpy as np

from online3d.sparse.backend import active_backend, backend_module

BACKEND = active_backend()
"""``"spconv"`` or ``"spconv-triton"``: the library whose classes and GPU kernels run here."""
_sp = backend_module(BACKEND)

SparseConvTensor = _sp.SparseConvTensor


class _CpuConvMixin:
    """CPU tensors run :func:`online3d.sparse.cpu_conv.cpu_conv_forward`; GPU tensors the
    backend's own forward."""

    def forward(self, input: SparseConvTensor) -> SparseConvTensor:  # noqa: A002
        if input.features.device.type != "cpu":
            return super().forward(input)  # type: ignore[misc]
        from online3d.sparse.cpu_conv import cpu_conv_forward

        return cpu_conv_forward(self, input)


class SubMConv3d(_CpuConvMixin, _sp.SubMConv3d):
    """Submanifold 3D conv, ``(C_in -> C_out)``, kernel ``k``, optional dilation."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 3,
        dilation: int = 1,
        bias: bool = False,
        indice_key: str | None = None,
    ) -> None:
        super().__init__(
            in_channels, out_channels, kernel_size, dilation=dilation, bias=bias,
            indice_key=indice_key,
        )  # fmt: skip


class SubMConv2d(_CpuConvMixin, _sp.SubMConv2d):
    """Submanifold 2D conv (used by the 3D-to-2D adapter on projected memory)."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 3,
        dilation: int = 1,
        bias: bool = False,
        indice_key: str | None = None,
    ) -> None:
        super().__init__(
            in_channels, out_channels, kernel_size, dilation=dilation, bias=bias,
            indice_key=indice_key,
        )  # fmt: skip


class SparseConv3d(_CpuConvMixin, _sp.SparseConv3d):
    """Strided (down-sampling) 3D conv; pass ``indice_key`` to allow an inverse layer."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 2,
        stride: int = 2,
        bias: bool = False,
        indice_key: str | None = None,
    ) -> None:
        super().__init__(
            in_channels, out_channels, kernel_size, stride=stride, bias=bias,
            indice_key=indice_key,
        )  # fmt: skip


class SparseInverseConv3d(_CpuConvMixin, _sp.SparseInverseConv3d):
    """Up-sampling onto the input sites of the strided layer with the same ``indice_key``."""

    def __init__(
        self, in_channels: int, out_channels: int, kernel_size: int, indice_key: str,
        bias: bool = False,
    ) -> None:  # fmt: skip
        super().__init__(in_channels, out_channels, kernel_size, indice_key=indice_key, bias=bias)


class SparseConvTranspose3d(_CpuConvMixin, _sp.SparseConvTranspose3d):
    """Generative transposed 3D conv: each input site spawns ``kernel^3`` output sites."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 2,
        stride: int = 2,
        bias: bool = False,
        indice_key: str | None = None,
    ) -> None:
        super().__init__(
            in_channels, out_channels, kernel_size, stride=stride, bias=bias,
            indice_key=indice_key,
        )  # fmt: skip


def kernel_volume(kernel_size: int, ndim: int = 3) -> int:
    return int(np.prod([kernel_size] * ndim))
