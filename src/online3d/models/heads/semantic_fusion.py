"""Prediction fusion for semantics (paper 4.1): per-frame point scores, max-merged per voxel.

The fused scene is a sparse grid of ``voxel_size`` (paper: 2 cm) voxels; each holds the
channel-wise maximum of the class scores of every point that fell into it, plus the mean
position and colour of those points. Its size grows with the observed *area*, not with the
stream length. Keys are kept sorted so an update costs a binary search and one merge.
"""

from __future__ import annotations

from typing import Any

import torch

from online3d.sparse import coords_to_keys


class SemanticFusion:
    """Scene-level semantic map.

    Args:
        num_classes: score channels.
        voxel_size: fusion voxel edge, metres.
    """

    def __init__(self, num_classes: int, voxel_size: float = 0.02) -> None:
        self.num_classes = num_classes
        self.voxel_size = voxel_size
        self.reset()

    def reset(self) -> None:
        self.keys = torch.zeros((0,), dtype=torch.int64)
        self.scores = torch.zeros((0, self.num_classes))
        self.sums = torch.zeros((0, 6), dtype=torch.float64)  # xyz + rgb sums
        self.counts = torch.zeros((0,), dtype=torch.int64)

    def __len__(self) -> int:
        return int(self.keys.shape[0])

    @torch.no_grad()
    def update(self, points: torch.Tensor, scores: torch.Tensor, colors: torch.Tensor) -> None:
        """Add one frame.

        Args:
            points: (P, 3) world metres.
            scores: (P, C) class scores (probabilities).
            colors: (P, 3) float RGB in [0, 1].
        """
        points, scores, colors = points.cpu(), scores.detach().float().cpu(), colors.cpu()
        vox = torch.floor(points / self.voxel_size).to(torch.int64)
        keys = coords_to_keys(vox)
        uk, inv = torch.unique(keys, return_inverse=True)
        c = self.num_classes
        frame_scores = torch.full((len(uk), c), float("-inf")).scatter_reduce(
            0, inv.view(-1, 1).expand(-1, c), scores, reduce="amax", include_self=False
        )
        frame_sums = torch.zeros((len(uk), 6), dtype=torch.float64).index_add(
            0, inv, torch.cat([points, colors], 1).double()
        )
        frame_counts = torch.bincount(inv, minlength=len(uk))
        pos = torch.searchsorted(self.keys, uk)
        found = torch.zeros(len(uk), dtype=torch.bool)
        if len(self.keys):
            clamped = pos.clamp(max=len(self.keys) - 1)
            found = self.keys[clamped] == uk
            rows = clamped[found]
            self.scores[rows] = torch.maximum(self.scores[rows], frame_scores[found])
            self.sums[rows] += frame_sums[found]
            self.counts[rows] += frame_counts[found]
        new = ~found
        if bool(new.any()):
            keys_all = torch.cat([self.keys, uk[new]])
            order = torch.argsort(keys_all)
            self.keys = keys_all[order]
            self.scores = torch.cat([self.scores, frame_scores[new]])[order]
            self.sums = torch.cat([self.sums, frame_sums[new]])[order]
            self.counts = torch.cat([self.counts, frame_counts[new]])[order]

    def points(self) -> torch.Tensor:
        """(M, 3) float32 mean position of the points of each voxel."""
        return (self.sums[:, :3] / self.counts[:, None]).float()

    def colors(self) -> torch.Tensor:
        """(M, 3) float32 mean colour in [0, 1]."""
        return (self.sums[:, 3:] / self.counts[:, None]).float()

    def labels(self) -> torch.Tensor:
        """(M,) int64 fused label (argmax of the max-merged scores)."""
        return self.scores.argmax(1) if len(self) else torch.zeros((0,), dtype=torch.int64)

    def labels_at(self, points: torch.Tensor) -> torch.Tensor:
        """Fused label of arbitrary points (-1 where their voxel was never observed)."""
        keys = coords_to_keys(torch.floor(points.cpu() / self.voxel_size).to(torch.int64))
        if len(self) == 0:
            return torch.full((len(points),), -1, dtype=torch.int64)
        pos = torch.searchsorted(self.keys, keys).clamp(max=len(self.keys) - 1)
        hit = self.keys[pos] == keys
        lab = self.labels()[pos]
        return torch.where(hit, lab, torch.full_like(lab, -1))

    def state_dict(self) -> dict[str, Any]:
        return {
            "keys": self.keys.clone(), "scores": self.scores.clone(),
            "sums": self.sums.clone(), "counts": self.counts.clone(),
        }  # fmt: skip

    def load_state_dict(self, state: dict[str, Any]) -> None:
        n = len(state["keys"])
        if state["scores"].shape != (n, self.num_classes):
            raise ValueError(
                f"semantic fusion state: scores {tuple(state['scores'].shape)} do not fit "
                f"{n} voxels x {self.num_classes} classes"
            )
        self.keys = state["keys"].clone()
        self.scores = state["scores"].clone()
        self.sums = state["sums"].clone()
        self.counts = state["counts"].clone()
