"""Which sparse backend a device, an installed set and the override give; the layers on
spconv-triton's classes (where it is importable) keep spconv's weights and CPU results."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch

from online3d.sparse import backend as B

NONE = B.Installed(spconv=False, spconv_cuda=False, triton=False)
CPU_WHEEL = B.Installed(spconv=True, spconv_cuda=False, triton=False)
CUDA_BUILD = B.Installed(spconv=True, spconv_cuda=True, triton=False)
TRITON_ONLY = B.Installed(spconv=False, spconv_cuda=False, triton=True)
CPU_WHEEL_AND_TRITON = B.Installed(spconv=True, spconv_cuda=False, triton=True)
ALL = B.Installed(spconv=True, spconv_cuda=True, triton=True)


@pytest.mark.parametrize(
    ("gpu", "have", "expected"),
    [
        ("cpu", CPU_WHEEL, B.SPCONV),
        ("cpu", CPU_WHEEL_AND_TRITON, B.SPCONV),
        ("cpu", TRITON_ONLY, B.TRITON),  # its classes; a CPU forward then asks for spconv
        ("cuda", CUDA_BUILD, B.SPCONV),
        ("cuda", ALL, B.SPCONV),  # spconv's CUDA build first where it is installed
        ("cuda", CPU_WHEEL_AND_TRITON, B.TRITON),
        ("cuda", TRITON_ONLY, B.TRITON),
        ("cuda", CPU_WHEEL, B.SPCONV),  # resolve_device then says to install spconv-triton
        ("rocm", ALL, B.TRITON),  # spconv's CUDA kernels cannot run on ROCm
        ("rocm", CPU_WHEEL, B.SPCONV),
    ],
)
def test_auto_choice(gpu, have, expected):
    assert B.choose_backend(gpu, have) == expected
    assert B.choose_backend(gpu, have, "auto") == expected
    assert B.choose_backend(gpu, have, " AUTO ") == expected


def test_override_wins_and_names_what_is_missing():
    assert B.choose_backend("cuda", ALL, "triton") == B.TRITON
    assert B.choose_backend("cuda", ALL, "spconv") == B.SPCONV
    assert B.choose_backend("cpu", CPU_WHEEL_AND_TRITON, "triton") == B.TRITON
    with pytest.raises(ValueError, match="spconv-triton.*pip install spconv-triton"):
        B.choose_backend("cuda", CUDA_BUILD, "triton")
    with pytest.raises(ValueError, match="spconv is not installed.*spconv==2.3.8"):
        B.choose_backend("cuda", TRITON_ONLY, "spconv")
    with pytest.raises(ValueError, match="choose one of auto, spconv, triton"):
        B.choose_backend("cpu", ALL, "cuda")
    with pytest.raises(ImportError, match="no sparse-convolution library"):
        B.choose_backend("cpu", NONE)


def test_gpu_readiness_says_what_to_install():
    assert B.gpu_ready(B.TRITON, TRITON_ONLY) is None
    assert B.gpu_ready(B.SPCONV, CUDA_BUILD) is None
    hint = B.gpu_ready(B.SPCONV, CPU_WHEEL)
    assert hint is not None and "pip install spconv-triton" in hint


def test_this_machine():
    have = B.installed()
    assert have.spconv  # the CPU install brings spconv
    assert B.gpu_kind() in ("cpu", "cuda", "rocm")
    if not torch.cuda.is_available():
        assert B.gpu_kind() == "cpu"
    if os.environ.get(B.ENV_VAR) in (None, "", "auto"):
        assert B.active_backend() == B.choose_backend(B.gpu_kind(), have)


def test_a_forced_backend_that_is_missing_stops_the_import_with_its_fix():
    if B.installed().triton:
        pytest.skip("spconv-triton is installed here")
    env = {**os.environ, B.ENV_VAR: "triton"}
    run = subprocess.run([sys.executable, "-c", "import online3d.sparse"], env=env,
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert run.returncode != 0
    assert "ONLINE3D_SPARSE_BACKEND=triton" in run.stderr
    assert "pip install spconv-triton" in run.stderr


TRITON_CPU_SCRIPT = """
import torch
import spconv.pytorch as spc
from online3d.sparse import SparseConv3d, SparseConvTensor, SparseInverseConv3d, SubMConv3d
from online3d.sparse.conv import BACKEND
import spconv_triton.pytorch as spt
assert BACKEND == "spconv-triton", BACKEND
assert issubclass(SubMConv3d, spt.SubMConv3d) and SparseConvTensor is spt.SparseConvTensor
torch.manual_seed(0)
c = torch.unique(torch.randint(0, 16, (400, 3)), dim=0)
idx = torch.cat([torch.zeros(len(c), 1, dtype=torch.long), c], 1).int().contiguous()
f = torch.randn(len(c), 8)
mods = [SubMConv3d(8, 8, 3), SparseConv3d(8, 8, 2, 2, indice_key="d"),
        SparseInverseConv3d(8, 8, 2, indice_key="d")]
y = SparseConvTensor(f, idx, [16, 16, 16], 1)
for m in mods:
    y = m(y)
torch.save({"y": y.features, "idx": y.indices, "f": f, "in": idx,
            "state": [m.state_dict() for m in mods]}, "out.pt")
"""

SPCONV_CPU_SCRIPT = """
import torch
from online3d.sparse import SparseConv3d, SparseConvTensor, SparseInverseConv3d, SubMConv3d
from online3d.sparse.conv import BACKEND
assert BACKEND == "spconv", BACKEND
o = torch.load("out.pt")
mods = [SubMConv3d(8, 8, 3), SparseConv3d(8, 8, 2, 2, indice_key="d"),
        SparseInverseConv3d(8, 8, 2, indice_key="d")]
for m, s in zip(mods, o["state"]):
    m.load_state_dict(s)
y = SparseConvTensor(o["f"], o["in"], [16, 16, 16], 1)
for m in mods:
    y = m(y)
assert torch.equal(y.indices, o["idx"]) and torch.allclose(y.features, o["y"], atol=1e-6)
print("same")
"""


@pytest.mark.skipif(not B.installed().triton, reason="spconv-triton is not importable here")
def test_triton_classes_run_the_cpu_path_and_share_spconv_weights(tmp_path):
    """Layers built on spconv-triton's classes take CPU tensors through online3d's table
    convolution, and their state dicts load into the spconv-built layers with equal results."""
    for script, backend in ((TRITON_CPU_SCRIPT, "triton"), (SPCONV_CPU_SCRIPT, "spconv")):
        env = {**os.environ, B.ENV_VAR: backend, "OMP_NUM_THREADS": "1"}
        run = subprocess.run([sys.executable, "-c", script], env=env, cwd=tmp_path,
                             capture_output=True, text=True, timeout=300)  # fmt: skip
        assert run.returncode == 0, run.stderr[-3000:]
    assert run.stdout.strip() == "same"
