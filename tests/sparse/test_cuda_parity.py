"""The GPU path of the active sparse backend == online3d's CPU path, forward and backward,
for every layer type we use (same weights), and the same again under spconv-triton.

Needs a CUDA (or ROCm) device and a GPU backend (spconv's CUDA build or spconv-triton);
skipped visibly (``-ra``) elsewhere.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable

import pytest
import torch

from online3d.sparse import (
    SparseConv3d,
    SparseConvTensor,
    SparseConvTranspose3d,
    SparseInverseConv3d,
    SubMConv2d,
    SubMConv3d,
)
from online3d.sparse.backend import ENV_VAR, TRITON, active_backend, gpu_ready, installed

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device"),
]


def sites(n: int = 3000, size: int = 40, ndim: int = 3) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    c = torch.unique(torch.randint(0, size, (n, ndim), generator=g), dim=0)
    return torch.cat([torch.zeros(len(c), 1, dtype=torch.long), c], 1).int().contiguous()


def _grad_at(indices: torch.Tensor, channels: int) -> torch.Tensor:
    """An upstream gradient that depends only on each output site's coordinates, so both
    devices back-propagate the same signal whatever order their outputs come in."""
    c = indices.double()
    w = torch.arange(1, c.shape[1] + 1, dtype=torch.float64, device=c.device) * 0.731
    phase = (c * w).sum(1, keepdim=True)
    k = torch.arange(channels, dtype=torch.float64, device=c.device)
    return torch.sin(phase + 0.37 * k).float()


def _sorted(features: torch.Tensor, indices: torch.Tensor) -> torch.Tensor:
    key = indices.long().cpu()
    order = sorted(range(len(key)), key=lambda i: tuple(key[i].tolist()))
    return features.detach().cpu()[order]


def _both(build: Callable[[], list[torch.nn.Module]], idx: torch.Tensor, spatial: list[int],
          c_in: int) -> list[tuple[torch.Tensor, ...]]:  # fmt: skip
    missing = gpu_ready(active_backend(), installed())
    if missing is not None:
        pytest.skip(f"no GPU sparse backend: {missing}")
    torch.manual_seed(0)
    layers = build()
    f0 = torch.randn(len(idx), c_in, generator=torch.Generator().manual_seed(1))
    out = []
    for device in ("cpu", "cuda"):
        mods = [m.to(device) for m in layers]
        for m in mods:
            m.zero_grad()
        f = f0.to(device).requires_grad_(True)
        y = SparseConvTensor(f, idx.to(device), spatial, 1)
        for m in mods:
            y = m(y)
        (y.features * _grad_at(y.indices, y.features.shape[1])).sum().backward()
        out.append((_sorted(y.features, y.indices), f.grad.cpu(),
                    *[m.weight.grad.cpu() for m in mods]))  # fmt: skip
    return out


def _close(a: tuple[torch.Tensor, ...], b: tuple[torch.Tensor, ...]) -> None:
    names = ["output", "input gradient"] + [f"weight gradient {k}" for k in range(len(a) - 2)]
    for name, x, y in zip(names, a, b, strict=True):
        assert x.shape == y.shape, name
        tol = 1e-3 * max(1.0, float(x.abs().max()))
        assert torch.allclose(x, y, atol=tol, rtol=1e-3), f"{name}: {(x - y).abs().max()}"


@pytest.mark.parametrize("dilation", [1, 3])
def test_subm_strided_and_inverse_match_the_cpu_path(dilation):
    def build():
        return [SubMConv3d(16, 16, 3, dilation=dilation),
                SparseConv3d(16, 16, 2, 2, indice_key="d"),
                SparseInverseConv3d(16, 16, 2, indice_key="d")]  # fmt: skip

    cpu, gpu = _both(build, sites(), [40, 40, 40], 16)
    _close(cpu, gpu)


def test_subm_kernel_5_and_1x1_match_the_cpu_path():
    cpu, gpu = _both(lambda: [SubMConv3d(8, 12, 5), SubMConv3d(12, 4, 1, bias=True)],
                     sites(800, 20), [20, 20, 20], 8)  # fmt: skip
    _close(cpu, gpu)


def test_subm_2d_matches_the_cpu_path():
    cpu, gpu = _both(lambda: [SubMConv2d(6, 10, 3)], sites(500, 30, ndim=2), [30, 30], 6)
    _close(cpu, gpu)


def test_generative_transpose_matches_the_cpu_path():
    cpu, gpu = _both(lambda: [SparseConvTranspose3d(8, 4, 2, 2)], sites(300, 10),
                     [10, 10, 10], 8)  # fmt: skip
    _close(cpu, gpu)


@pytest.mark.skipif(
    active_backend() == TRITON or not installed().triton,
    reason="spconv-triton is not installed, or is already the backend",
)
def test_the_same_under_spconv_triton():
    """This file again in a process whose backend is forced to spconv-triton."""
    env = {**os.environ, ENV_VAR: "triton"}
    run = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                          __file__, "-k", "not spconv_triton"],
                         env=env, capture_output=True, text=True, timeout=900)  # fmt: skip
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-2000:]
    assert " passed" in run.stdout and "skipped" not in run.stdout, run.stdout[-3000:]
