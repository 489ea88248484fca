"""Device selection, autocast settings, moving a step's data, and the step loader."""

from __future__ import annotations

import dataclasses
import os
import shutil
import subprocess
from pathlib import Path

import pytest
import torch

from online3d.data.preprocess import Batch
from online3d.train.device import check_amp, move, resolve_device
from online3d.train.loader import iterate_steps


def test_cpu_and_bad_devices():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device(" CPU ") == torch.device("cpu")
    with pytest.raises(ValueError, match="not a device"):
        resolve_device("tpu")


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_cuda_without_cuda_says_what_to_install():
    with pytest.raises(ValueError, match="sees no CUDA device") as e:
        resolve_device("cuda", where="cfg train.device")
    assert "cfg train.device" in str(e.value) and "--device cpu" in str(e.value)


def test_spconv_build_is_reported():
    """The CUDA build is told from the CPU wheel by its distribution name, as spconv says."""
    from online3d.sparse.backend import installed

    assert installed().spconv_cuda == (not _spconv_cpu_only())


def _spconv_cpu_only() -> bool:
    from spconv.core_cc.csrc.sparse.all import SpconvOps

    return bool(SpconvOps.is_cpu_only_build())


def test_amp_settings():
    assert check_amp("none") is None
    assert check_amp("bf16") == torch.bfloat16 and check_amp("fp16") == torch.float16
    with pytest.raises(ValueError, match="use none, bf16 or fp16"):
        check_amp("fp8")


@dataclasses.dataclass
class _Item:
    x: torch.Tensor
    name: str


def test_move_reaches_every_tensor():
    """Nested lists / tuples / dicts / dataclasses and a Batch, moved to the meta device (a
    device every torch has); on the CPU the object is returned as it is."""
    batch = Batch(torch.zeros(4, 3), torch.zeros(4, 3), torch.zeros(4, dtype=torch.int64),
                  torch.zeros(1, 2, 2, 3, dtype=torch.uint8), torch.eye(3)[None],
                  torch.eye(4)[None], None, torch.zeros(4, dtype=torch.int64), 1)  # fmt: skip
    data = [(batch, [torch.ones(2)]), {"a": _Item(torch.ones(1), "n"), "k": 3}]
    assert move(data, torch.device("cpu")) is data
    out = move(data, torch.device("meta"))
    b, targets = out[0]
    assert b.points.is_meta and b.instances.is_meta and b.labels is None and b.size == 1
    assert targets[0].is_meta and isinstance(out[0], tuple)
    assert out[1]["a"].x.is_meta and out[1]["a"].name == "n" and out[1]["k"] == 3


def _load(step: int, micro: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(step * 10 + micro)
    return {
        "step": torch.tensor(step),
        "micro": torch.tensor(micro),
        "x": torch.randn(3, generator=g),
    }


def test_workers_give_the_inline_batches_in_order():
    inline = list(iterate_steps(_load, 2, 6, accum=2))
    workers = list(iterate_steps(_load, 2, 6, accum=2, workers=2, seed=3))
    assert [(int(d["step"]), int(d["micro"])) for d in inline] == [
        (s, m) for s in range(2, 6) for m in (0, 1)
    ]
    assert len(workers) == len(inline)
    for a, b in zip(inline, workers, strict=True):
        assert all(torch.equal(a[k], b[k]) for k in a)
    assert list(iterate_steps(_load, 4, 4, workers=2)) == []


def test_command_line_overrides_the_config_train_settings():
    import argparse

    from online3d.config import ExperimentConfig
    from online3d.train.command import with_overrides

    cfg = ExperimentConfig()
    same = with_overrides(cfg, argparse.Namespace(device=None, amp=None, workers=None))
    assert same is cfg
    args = argparse.Namespace(device="cuda:1", amp="bf16", workers=3, grad_accum=2)
    tc = with_overrides(cfg, args).train
    assert (tc.device, tc.amp, tc.workers, tc.grad_accum) == ("cuda:1", "bf16", 3, 2)
    assert tc.steps == cfg.train.steps


@pytest.mark.skipif(shutil.which("nvidia-smi") is not None, reason="a GPU machine runs it whole")
def test_gpu_check_stops_with_a_clear_message_without_a_gpu(tmp_path):
    script = Path(__file__).resolve().parents[2] / "benchmarks" / "gpu_check.sh"
    env = {**os.environ, "GPU_CHECK_WORK": str(tmp_path), "PATH": "/usr/bin:/bin"}
    r = subprocess.run(["bash", str(script)], capture_output=True, text=True, env=env,
                       timeout=60)  # fmt: skip
    assert r.returncode == 2, r.stderr
    assert "no NVIDIA GPU here" in r.stderr
    assert not (tmp_path / "steps.tsv").read_text()  # nothing ran


@pytest.mark.skipif(shutil.which("nvidia-smi") is not None, reason="a GPU machine runs it whole")
def test_gpu_train_stops_with_a_clear_message_without_a_gpu(tmp_path):
    script = Path(__file__).resolve().parents[2] / "benchmarks" / "gpu_train.sh"
    env = {**os.environ, "GPU_TRAIN_WORK": str(tmp_path / "work"),
           "GPU_TRAIN_OUT": str(tmp_path / "out"), "PATH": "/usr/bin:/bin"}  # fmt: skip
    r = subprocess.run(["bash", str(script)], capture_output=True, text=True, env=env,
                       timeout=60)  # fmt: skip
    assert r.returncode == 2, r.stderr
    assert "no NVIDIA GPU here" in r.stderr
    assert not list((tmp_path / "out").iterdir())  # nothing written


def test_sync_batch_norm_converts_every_norm_over_processes(monkeypatch):
    """train.sync_bn: one process keeps the model as it is; over processes every batch norm
    (RowBatchNorm1d included) becomes a SyncRowBatchNorm with the same weights and statistics
    (on the CPU too: the synchronised norm runs on gloo)."""
    from online3d.config import ExperimentConfig, TrainConfig
    from online3d.models.norm import RowBatchNorm1d, SyncRowBatchNorm
    from online3d.train import distributed
    from online3d.train.distributed import DistContext, prepare_model

    cfg = ExperimentConfig(name="cfg", train=TrainConfig(sync_bn=True))
    net = torch.nn.Sequential(torch.nn.Linear(2, 2), RowBatchNorm1d(2), torch.nn.BatchNorm2d(3))
    with torch.no_grad():
        net[1].running_mean.fill_(0.25)
        net[1].weight.fill_(2.0)
    assert prepare_model(net, cfg) is net  # one process: nothing to synchronise
    monkeypatch.setattr(distributed, "_CONTEXT", DistContext(0, 2, 2))
    out = prepare_model(net, cfg)
    assert isinstance(out[1], SyncRowBatchNorm) and isinstance(out[2], SyncRowBatchNorm)
    assert float(out[1].running_mean[0]) == 0.25 and float(out[1].weight[0].detach()) == 2.0
    plain = torch.nn.Sequential(torch.nn.Linear(2, 2), RowBatchNorm1d(2), torch.nn.BatchNorm2d(3))
    plain.load_state_dict(out.state_dict())  # same keys and shapes: checkpoints load either way


def test_cuda_index_under_torchrun_is_refused_unless_it_is_the_local_rank(monkeypatch):
    """``--device cuda:N`` under torchrun would put every process on one GPU: refused, before
    any CUDA check, with the remedy; ``cuda`` means LOCAL_RANK's GPU."""
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("LOCAL_RANK", "1")
    with pytest.raises(ValueError, match="LOCAL_RANK") as e:
        resolve_device("cuda:0")
    assert "use --device cuda" in str(e.value) and "cuda:1" in str(e.value)
    if not torch.cuda.is_available():  # the matching index passes on to the CUDA checks
        with pytest.raises(ValueError, match="sees no CUDA device"):
            resolve_device("cuda:1")
    monkeypatch.setenv("WORLD_SIZE", "1")  # one process: any index
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="sees no CUDA device"):
            resolve_device("cuda:0")
