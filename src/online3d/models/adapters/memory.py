"""The point voxel memory of one backbone level (paper section 3.2, DESIGN.md section 2).

The memory is a set of voxels on the level's world grid, each with a feature vector and the
timestamp of the newest frame that touched it. Per frame t:

1. the level's features V_t (one row per voxel of the frame) are merged in: voxels present in
   both take the channel-wise max (``merge_rule="max"``, the paper's voxel max-pooling) or the
   frame's feature (``"replace"``, the paper's ablation without max-pooling), new voxels are
   inserted, touched voxels get timestamp t;
2. when the memory holds more than ``max_voxels``, voxels older than ``t - l + 1`` are dropped
   (the paper's dequeue). If that is not enough (a very large fresh view), the oldest voxels
   are dropped until ``max_voxels`` remain, so the size is a hard bound;
3. the neighbour query returns all memory voxels inside the axis-aligned box of V_t enlarged
   ``s`` times about its centre.

Every operation is batched: coordinates carry a batch column, so B independent streams (the
clips of one training batch) share one memory object without mixing. Features keep their
autograd history inside a training clip (gradients flow through the memory).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch

from online3d.sparse.kernel_map import SiteIndex

MERGE_RULES = ("max", "replace")
"""How a voxel present in memory and in the frame is merged: channel-wise max, or the frame's."""


def box_voxel_bounds(coords: torch.Tensor, scale: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Integer corners of the voxels whose centres lie in the ``scale``-times enlarged box.

    The box of voxels ``coords`` (N, 3) spans ``[min, max + 1]``; enlarged about its centre
    ``c`` to half-size ``h`` it holds voxel ``v`` when ``|v + 0.5 - c| <= h`` on every axis,
    i.e. ``ceil(c - h - 0.5) <= v <= floor(c + h - 0.5)``.

    Returns:
        (3,) int64 ``lo`` and ``hi``, inclusive.
    """
    c = coords.to(torch.float64)
    lo, hi = c.min(0).values, c.max(0).values + 1.0
    centre, half = (lo + hi) / 2, (hi - lo) / 2 * scale
    return (
        torch.ceil(centre - half - 0.5).to(torch.int64),
        torch.floor(centre + half - 0.5).to(torch.int64),
    )


def _same(a: torch.Tensor, b: torch.Tensor) -> bool:
    return a is b or (a.shape == b.shape and a.dtype == b.dtype and a.device == b.device
                      and torch.equal(a, b))  # fmt: skip


@dataclass
class MergePlan:
    """What merging one frame's voxels does to a memory's coordinates and timestamps (the
    features aside). It depends only on the memory's voxels and timestamps, the frame's voxels,
    ``t`` and the bounds, so every memory in that state gets the same plan: the segmenter's
    and the detector's levels on one stream hold the same voxels.

    Attributes:
        before: the (coords, timestamps) it was made from.
        frame: (N, 4) the frame's voxels; t: the frame step; bounds: (max_voxels, queue_length).
        idx: rows (before the dequeue) of the frame's voxels already in the memory;
            ``old_at``, ``new_at``: the frame rows of those old and of the new voxels (in
            order).
        keep: (M + new,) bool rows kept by the dequeue, or None (all kept).
        rows: (N,) rows of the frame's voxels after the merge (-1: dropped at once);
            ``dropped``: whether any is -1.
        coords, timestamps: the memory's after the merge.
        derived: data derived from ``coords`` and ``frame`` (:meth:`PointMemory.derived`).
    """

    before: tuple[torch.Tensor, torch.Tensor]
    frame: torch.Tensor
    t: int
    bounds: tuple[int, int]
    idx: torch.Tensor
    keep: torch.Tensor | None
    rows: torch.Tensor
    coords: torch.Tensor
    timestamps: torch.Tensor
    old_at: torch.Tensor
    new_at: torch.Tensor
    dropped: bool
    derived: dict[Any, Any] = field(default_factory=dict)

    def fits(self, memory: PointMemory, frame: torch.Tensor, t: int) -> bool:
        """Whether merging ``frame`` at ``t`` into ``memory`` is this plan."""
        return (
            self.t == t
            and self.bounds == (memory.max_voxels, memory.queue_length)
            and _same(self.before[0], memory.coords)
            and _same(self.before[1], memory.timestamps)
            and _same(self.frame, frame)
        )


_PLANS: deque[MergePlan] = deque(maxlen=8)
"""The latest inference merge plans (one per level of one stream's models; each holds its
memory's coordinate tensors, which the memories replace, never write into)."""


class PointMemory:
    """Voxel memory of one level.

    Attributes:
        coords: (M, 4) int64 ``(batch, x, y, z)`` world voxel coordinates at the level's grid.
        features: (M, C) float.
        timestamps: (M,) int64 frame step of the newest update.

    Args:
        channels: C.
        max_voxels: the size bound N_max.
        queue_length: ``l``: voxels older than ``t - l + 1`` may be dequeued.
        merge_rule: one of :data:`MERGE_RULES`: ``"max"`` (default, the paper) keeps the
            channel-wise max of a voxel present in memory and in the frame; ``"replace"``
            keeps the frame's feature (the ablation "remove voxel maxpooling").
    """

    def __init__(
        self, channels: int, max_voxels: int, queue_length: int = 50, merge_rule: str = "max"
    ) -> None:
        if max_voxels < 1:
            raise ValueError(f"max_voxels must be positive, got {max_voxels}")
        if merge_rule not in MERGE_RULES:
            raise ValueError(
                f"memory merge_rule must be one of {list(MERGE_RULES)}, got {merge_rule!r}"
            )
        self.channels = channels
        self.max_voxels = max_voxels
        self.queue_length = queue_length
        self.merge_rule = merge_rule
        self.reset()

    def reset(self) -> None:
        """Forget everything (start of a new stream / clip)."""
        self.coords = torch.zeros((0, 4), dtype=torch.int64)
        self.features = torch.zeros((0, self.channels))
        self.timestamps = torch.zeros((0,), dtype=torch.int64)
        self._last_plan: MergePlan | None = None

    def __len__(self) -> int:
        return int(self.coords.shape[0])

    def merge(self, coords: torch.Tensor, features: torch.Tensor, t: int) -> torch.Tensor:
        """Merge a frame's voxels (by :attr:`merge_rule`) and tag them with ``t``.

        Args:
            coords: (N, 4) int64 unique ``(batch, x, y, z)`` voxels of frame t.
            features: (N, C) their features.
            t: the frame step.

        Returns:
            (N,) int64 row of every input voxel in the updated memory.
        """
        dev = features.device
        if self.features.device != dev or self.features.dtype != features.dtype:
            self.coords = self.coords.to(dev)
            self.features = self.features.to(device=dev, dtype=features.dtype)
            self.timestamps = self.timestamps.to(dev)
        coords = coords.to(device=dev, dtype=torch.int64)
        plan = self._plan(coords, t)
        merged = self.features
        if len(plan.idx):
            frame_old = features.index_select(0, plan.old_at)
            if self.merge_rule == "max":
                updated = torch.maximum(merged.index_select(0, plan.idx), frame_old)
            else:  # "replace": the frame's feature wins
                updated = frame_old
            merged = merged.index_copy(0, plan.idx, updated)
        merged = torch.cat([merged, features.index_select(0, plan.new_at)], dim=0)
        self.features = merged if plan.keep is None else merged[plan.keep]
        self.coords, self.timestamps = plan.coords, plan.timestamps
        self._last_plan = plan
        return plan.rows

    @property
    def dropped_last(self) -> bool:
        """Whether the last :meth:`merge` dropped some of its frame's voxels at once (rows
        -1: a frame larger than the memory bound); True when unknown."""
        plan = self._last_plan
        return plan is None or plan.coords is not self.coords or plan.dropped

    def _plan(self, coords: torch.Tensor, t: int) -> MergePlan:
        """The coordinate side of :meth:`merge`; in inference (no autograd) a plan made for
        another memory in the same state (the other model's level on the same stream) is
        reused instead of recomputed."""
        shared = not torch.is_grad_enabled()
        if shared:
            for plan in _PLANS:
                if plan.fits(self, coords, t):
                    return plan
        rows = self._rows_of(coords)
        old = rows >= 0
        old_at = torch.nonzero(old).squeeze(1)
        new_at = torch.nonzero(~old).squeeze(1)
        idx = rows.index_select(0, old_at)
        n_old, n_new = len(self), len(new_at)
        dev = coords.device
        coords_after = torch.cat([self.coords, coords.index_select(0, new_at)], dim=0)
        ts = self.timestamps.clone()
        ts[idx] = t
        ts = torch.cat([ts, torch.full((n_new,), t, dtype=torch.int64, device=dev)])
        out_rows = rows.clone()
        out_rows[new_at] = torch.arange(n_old, n_old + n_new, device=dev)
        keep = self._keep(t, ts)
        if keep is not None:
            new_index = torch.full((len(ts),), -1, dtype=torch.int64, device=dev)
            new_index[keep] = torch.arange(int(keep.sum()), device=dev)
            coords_after, ts, out_rows = coords_after[keep], ts[keep], new_index[out_rows]
        dropped = keep is not None and bool((out_rows < 0).any())
        plan = MergePlan((self.coords, self.timestamps), coords, t,
                         (self.max_voxels, self.queue_length), idx, keep, out_rows,
                         coords_after, ts, old_at, new_at, dropped)  # fmt: skip
        if shared:
            _PLANS.append(plan)
        return plan

    def _rows_of(self, coords: torch.Tensor) -> torch.Tensor:
        """(N,) memory row of each of the frame's unique voxels ``coords`` (N, 4), -1 where
        absent: the memory voxels are looked up in an index of the frame's box, so the cost is
        one pass over the memory, not a sort of it."""
        if len(self) == 0 or len(coords) == 0:
            return torch.full((len(coords),), -1, dtype=torch.int64, device=coords.device)
        index = SiteIndex(coords)
        frame_row = index.rows(self.coords)  # (M,), N where the memory voxel is not in the frame
        hit = frame_row < len(coords)
        rows = torch.full((len(coords),), -1, dtype=torch.int64, device=coords.device)
        rows[frame_row[hit]] = torch.nonzero(hit).squeeze(1)
        return rows

    def _keep(self, t: int, timestamps: torch.Tensor) -> torch.Tensor | None:
        """The dequeue: which rows of the merged memory (``timestamps`` (M,)) stay, or None
        when all do (at most ``max_voxels``)."""
        if len(timestamps) <= self.max_voxels:
            return None
        keep = timestamps >= t - self.queue_length + 1
        if int(keep.sum()) > self.max_voxels:
            # hard bound: keep the newest voxels (stable, so ties keep the earlier rows)
            order = torch.argsort(-timestamps, stable=True)[: self.max_voxels]
            keep = torch.zeros_like(keep)
            keep[order] = True
        return keep

    def neighbours(self, coords: torch.Tensor, scale: float) -> torch.Tensor:
        """Rows of memory voxels inside the ``scale``-times enlarged box of ``coords``.

        Args:
            coords: (N, 4) int64 voxels of the current frame (batch column first).
            scale: box enlargement factor ``s`` about the box centre.

        Returns:
            (Q,) int64 memory rows, sorted, boxes taken per batch item.
        """
        return self.derived(("neighbours", scale), coords,
                            lambda: self._neighbours(coords, scale))  # fmt: skip

    def derived(self, key: Any, frame: torch.Tensor | None, make: Callable[[], Any]) -> Any:
        """``make()``: data derived from the memory's voxels after the last merge and, unless
        ``frame`` is None, the frame's voxels ``frame`` (a neighbour query, a kernel map; with
        None, e.g. the memory's projection into a view), computed once per merge plan, so
        memories that share the plan (:meth:`merge`) share it too; ``key`` names it (with
        every parameter it depends on)."""
        plan = self._last_plan
        if plan is None or plan.coords is not self.coords:
            return make()
        if frame is not None and not _same(plan.frame, frame):
            return make()
        if key not in plan.derived:
            plan.derived[key] = make()
        return plan.derived[key]

    def _neighbours(self, coords: torch.Tensor, scale: float) -> torch.Tensor:
        if len(self) == 0 or len(coords) == 0:
            return torch.zeros((0,), dtype=torch.int64, device=self.coords.device)
        coords = coords.to(self.coords.device)
        xyz = self.coords[:, 1:]
        batch = coords[:, 0]
        if bool((batch == batch[0]).all()):  # one stream (inference): no split by batch item
            lo, hi = box_voxel_bounds(coords[:, 1:], scale)
            inside = (self.coords[:, 0] == batch[0]) & ((xyz >= lo) & (xyz <= hi)).all(1)
            return torch.nonzero(inside).squeeze(1)
        inside = torch.zeros(len(self), dtype=torch.bool, device=self.coords.device)
        for b in torch.unique(batch).tolist():
            lo, hi = box_voxel_bounds(coords[batch == b, 1:], scale)
            inside |= (self.coords[:, 0] == b) & ((xyz >= lo) & (xyz <= hi)).all(1)
        return torch.nonzero(inside).squeeze(1)

    def detach_(self) -> None:
        """Cut the autograd history (between training clips or in long streams)."""
        self.features = self.features.detach()

    def state_dict(self) -> dict[str, Any]:
        return {
            "coords": self.coords.detach().cpu().clone(),
            "features": self.features.detach().cpu().clone(),
            "timestamps": self.timestamps.detach().cpu().clone(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        coords, feats, ts = state["coords"], state["features"], state["timestamps"]
        if coords.ndim != 2 or coords.shape[1] != 4 or feats.shape != (len(coords), self.channels):
            raise ValueError(
                f"point memory state: coords {tuple(coords.shape)} / features "
                f"{tuple(feats.shape)} do not fit a memory of {self.channels} channels"
            )
        if ts.shape != (len(coords),):
            raise ValueError(f"point memory state: timestamps {tuple(ts.shape)} mismatch")
        self.coords = coords.to(torch.int64).clone()
        self.features = feats.clone()
        self.timestamps = ts.to(torch.int64).clone()
