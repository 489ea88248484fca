"""Helpers shared by the test modules."""

from __future__ import annotations

import os
from collections.abc import Callable

import pytest
import torch

from online3d.data.frame import Frame
from online3d.data.preprocess import PreprocessConfig, collate, preprocess_frame
from online3d.models.heads.fcaf3d import candidate_scores
from online3d.models.perception.detector import Detector


@pytest.fixture(scope="session", autouse=True)
def _private_cache(tmp_path_factory):
    """Disk caches (reconstructed scenes) go to a temporary folder, never the user's home."""
    old = os.environ.get("ONLINE3D_CACHE")
    os.environ["ONLINE3D_CACHE"] = str(tmp_path_factory.mktemp("online3d-cache"))
    yield
    if old is None:
        os.environ.pop("ONLINE3D_CACHE", None)
    else:
        os.environ["ONLINE3D_CACHE"] = old


def kth_candidate_score(detector: Detector, frame: Frame, pre: PreprocessConfig,
                        k: int = 30) -> float:  # fmt: skip
    """The score of the k-th best (location, class) candidate box of one frame, seen without
    memory. An untrained head scores every candidate near 0.005, and all ~20k of a frame would
    make the per-class NMS the whole test: a box threshold at this score keeps tens of them."""
    with torch.no_grad():
        out = detector(collate([preprocess_frame(frame, pre)]), None)
    scores = torch.cat(candidate_scores(out.levels)).flatten()
    return float(torch.topk(scores, k).values[-1])


@pytest.fixture(scope="session")
def top_candidate_score() -> Callable[..., float]:
    """:func:`kth_candidate_score`, for test modules."""
    return kth_candidate_score


def randomise_batch_norms_2d(module: torch.nn.Module, gen: torch.Generator) -> None:
    """Give every BatchNorm2d of ``module`` non-trivial affine parameters and running
    statistics (so that a folded or hand-written norm differs from the identity)."""
    for m in module.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            n = m.num_features
            with torch.no_grad():
                m.weight.copy_(torch.rand(n, generator=gen) + 0.5)
                m.bias.copy_(torch.randn(n, generator=gen) * 0.1)
                m.running_mean.copy_(torch.randn(n, generator=gen) * 0.1)
                m.running_var.copy_(torch.rand(n, generator=gen) + 0.5)


@pytest.fixture(scope="session")
def randomise_bn() -> Callable[[torch.nn.Module, torch.Generator], None]:
    """:func:`randomise_batch_norms_2d`, for test modules."""
    return randomise_batch_norms_2d
