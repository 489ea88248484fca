"""Prediction fusion for semantics (paper 4.1): per-frame point scores, max-merged per voxel.

The fused scene is a sparse grid of ``voxel_size`` (paper: 2 cm) voxels; each holds the
channel-wise maximum of the class scores of every point that fell into it, plus the mean
position and colour of those points. Its size grows with the observed *area*, not with the
stream length; ``max_voxels`` optionally bounds it (the voxels farthest from the camera go).

Cost per frame does not grow with the scene. Voxels live in rows, in order of arrival, stored
in fixed-size chunks; a key -> row hash index (:class:`~online3d.sparse.key_index.KeyIndex`)
finds a frame's voxels. An update copies only
the chunks the frame touches (copy on write), so a :class:`FusionSnapshot` (a tuple of chunk
references) is immutable and costs nothing to take: later frames never change it. Updates are
two-phase: :meth:`SemanticFusion.prepare` computes the next state without changing anything,
:meth:`SemanticFusion.commit` installs it (a few reference swaps), so a caller can make a whole
step all-or-nothing.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any

import torch

from online3d.sparse import coords_to_keys
from online3d.sparse.key_index import KeyIndex
from online3d.sparse.tensor import KEY_COORD_BITS

# saved states record how their voxel keys were packed; another packing is refused
KEY_LAYOUT = f"xyz{KEY_COORD_BITS}"

CHUNK_ROWS = 1024


@dataclass(frozen=True)
class FusionSnapshot:
    """An immutable view of the fused scene after some step.

    ``chunks`` hold ``(keys, scores, sums, counts)`` per chunk of :data:`CHUNK_ROWS` rows;
    ``rows`` of them are in use. The arrays are concatenated on first access only.
    """

    chunks: tuple[tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor], ...]
    rows: int
    num_classes: int

    def _cat(self, i: int, empty: torch.Tensor) -> torch.Tensor:
        if not self.chunks:
            return empty
        return torch.cat([c[i] for c in self.chunks])[: self.rows]

    @cached_property
    def keys(self) -> torch.Tensor:
        """(M,) int64 packed voxel keys, in row (arrival) order."""
        return self._cat(0, torch.zeros((0,), dtype=torch.int64))

    @cached_property
    def scores(self) -> torch.Tensor:
        """(M, C) float32 max-merged class scores."""
        return self._cat(1, torch.zeros((0, self.num_classes)))

    @cached_property
    def sums(self) -> torch.Tensor:
        """(M, 6) float64 sums of xyz (metres) and rgb of the voxel's points."""
        return self._cat(2, torch.zeros((0, 6), dtype=torch.float64))

    @cached_property
    def counts(self) -> torch.Tensor:
        """(M,) int64 number of points merged into each voxel."""
        return self._cat(3, torch.zeros((0,), dtype=torch.int64))

    def points(self) -> torch.Tensor:
        """(M, 3) float32 mean position (world metres) of the points of each voxel."""
        return (self.sums[:, :3] / self.counts[:, None]).float()

    def colors(self) -> torch.Tensor:
        """(M, 3) float32 mean colour in [0, 1]."""
        return (self.sums[:, 3:] / self.counts[:, None]).float()

    def labels(self) -> torch.Tensor:
        """(M,) int64 fused label (argmax of the max-merged scores)."""
        if self.rows == 0:
            return torch.zeros((0,), dtype=torch.int64)
        return self.scores.argmax(1)


@dataclass(frozen=True)
class FusionUpdate:
    """The result of :meth:`SemanticFusion.prepare`: the next state, not yet installed."""

    base: FusionSnapshot
    after: FusionSnapshot
    new_keys: torch.Tensor  # (n,) int64 keys of the new rows, in row order
    index: KeyIndex | None  # a whole new index (after a cap), else None


class SemanticFusion:
    """Scene-level semantic map.

    Args:
        num_classes: score channels.
        voxel_size: fusion voxel edge, metres.
        max_voxels: optional bound on the fused voxels. When a frame takes the map above it,
            the voxels farthest from that frame's camera are dropped down to 90 % of the
            bound (so the trimming, which touches the whole map, runs rarely). ``None``: no
            bound (the map grows with the observed surface).
    """

    def __init__(
        self, num_classes: int, voxel_size: float = 0.02, max_voxels: int | None = None
    ) -> None:
        if max_voxels is not None and max_voxels < 1:
            raise ValueError(f"SemanticFusion: max_voxels must be >= 1 or None, got {max_voxels}")
        self.num_classes = num_classes
        self.voxel_size = voxel_size
        self.max_voxels = max_voxels
        self.reset()

    def reset(self) -> None:
        self._snap = FusionSnapshot((), 0, self.num_classes)
        self._index = KeyIndex()

    def __len__(self) -> int:
        return self._snap.rows

    # ------------------------------------------------------------------ read access
    def snapshot(self) -> FusionSnapshot:
        """The current scene as an immutable snapshot (O(1))."""
        return self._snap

    @property
    def keys(self) -> torch.Tensor:
        """(M,) int64 voxel keys in row order (not sorted)."""
        return self._snap.keys

    @property
    def scores(self) -> torch.Tensor:
        """(M, C) fused class scores (a concatenated copy; the map is not changed by it)."""
        return self._snap.scores

    def points(self) -> torch.Tensor:
        return self._snap.points()

    def colors(self) -> torch.Tensor:
        return self._snap.colors()

    def labels(self) -> torch.Tensor:
        return self._snap.labels()

    def voxel_keys(self, points: torch.Tensor) -> torch.Tensor:
        """(N,) int64 fusion-voxel key of each of ``points`` ((N, 3) world metres)."""
        vox = torch.floor(points.detach().cpu() / self.voxel_size).to(torch.int64)
        return coords_to_keys(vox)

    def rows_of(self, keys: torch.Tensor) -> torch.Tensor:
        """(Q,) int64 row of each voxel key, -1 where the voxel was never observed."""
        return self._index.lookup(keys)

    def labels_of_keys(self, keys: torch.Tensor) -> torch.Tensor:
        """(Q,) int64 fused label of each voxel key (-1 where never observed)."""
        rows = self.rows_of(keys)
        if len(self) == 0:
            return rows
        lab = self.labels()[rows.clamp(min=0)]
        return torch.where(rows >= 0, lab, torch.full_like(lab, -1))

    def labels_at(self, points: torch.Tensor) -> torch.Tensor:
        """Fused label of arbitrary points (-1 where their voxel was never observed)."""
        return self.labels_of_keys(self.voxel_keys(points))

    # ------------------------------------------------------------------ updates
    @torch.no_grad()
    def prepare(
        self,
        points: torch.Tensor,
        scores: torch.Tensor,
        colors: torch.Tensor,
        camera: torch.Tensor | None = None,
    ) -> FusionUpdate:
        """Compute the map after one more frame without changing this object.

        Args:
            points: (P, 3) world metres.
            scores: (P, C) class scores (probabilities).
            colors: (P, 3) float RGB in [0, 1].
            camera: (3,) camera centre, world metres (needed only with ``max_voxels``).

        Returns:
            A :class:`FusionUpdate` for :meth:`commit`.
        """
        c = self.num_classes
        points, colors = points.detach().cpu(), colors.detach().cpu()
        scores = scores.detach().float().cpu()
        if scores.ndim != 2 or scores.shape != (len(points), c):
            raise ValueError(
                f"SemanticFusion: scores {tuple(scores.shape)} do not fit {len(points)} points "
                f"x {c} classes"
            )
        uk, inv = torch.unique(self.voxel_keys(points), return_inverse=True)
        frame_scores = torch.full((len(uk), c), float("-inf")).scatter_reduce(
            0, inv.view(-1, 1).expand(-1, c), scores, reduce="amax", include_self=False
        )
        frame_sums = torch.zeros((len(uk), 6), dtype=torch.float64).index_add(
            0, inv, torch.cat([points, colors], 1).double()
        )
        frame_counts = torch.bincount(inv, minlength=len(uk))

        base = self._snap
        if len(uk) == 0:
            return FusionUpdate(base, base, uk, None)
        rows = self.rows_of(uk)
        new = rows < 0
        n_new = int(new.sum())
        rows[new] = torch.arange(base.rows, base.rows + n_new)
        new_keys = uk[new]
        chunk_of = rows // CHUNK_ROWS
        touched, tinv = torch.unique(chunk_of, return_inverse=True)
        stacked = [base.chunks[i] if i < len(base.chunks) else self._empty_chunk()
                   for i in touched.tolist()]  # fmt: skip
        sk, ss, su, sc = (torch.cat([s[j] for s in stacked]) for j in range(4))
        local = tinv * CHUNK_ROWS + rows % CHUNK_ROWS
        old = ~new
        lo, ln = local[old], local[new]
        ss[lo] = torch.maximum(ss[lo], frame_scores[old])
        ss[ln] = frame_scores[new]
        sk[ln] = uk[new]
        su.index_add_(0, local, frame_sums)
        sc.index_add_(0, local, frame_counts)
        chunks = list(base.chunks)
        for j, i in enumerate(touched.tolist()):
            sl = slice(j * CHUNK_ROWS, (j + 1) * CHUNK_ROWS)
            chunk = (sk[sl].clone(), ss[sl].clone(), su[sl].clone(), sc[sl].clone())
            if i < len(chunks):
                chunks[i] = chunk
            else:
                chunks.append(chunk)
        after = FusionSnapshot(tuple(chunks), base.rows + n_new, c)
        index = None
        if self.max_voxels is not None and after.rows > self.max_voxels:
            if camera is None:
                raise ValueError("SemanticFusion with max_voxels needs the camera centre")
            after, index = self._trimmed(after, camera.detach().cpu().double().view(3))
        return FusionUpdate(base, after, new_keys, index)

    def commit(self, update: FusionUpdate) -> None:
        """Install a prepared update (refused if the map changed since it was prepared)."""
        if update.base is not self._snap:
            raise RuntimeError("SemanticFusion.commit: the map changed since prepare()")
        if update.index is not None:
            self._index = update.index
        else:
            start = update.base.rows
            self._index.insert(update.new_keys, torch.arange(start, start + len(update.new_keys)))
        self._snap = update.after

    def update(
        self,
        points: torch.Tensor,
        scores: torch.Tensor,
        colors: torch.Tensor,
        camera: torch.Tensor | None = None,
    ) -> None:
        """Add one frame (:meth:`prepare` then :meth:`commit`); arguments as :meth:`prepare`."""
        self.commit(self.prepare(points, scores, colors, camera))

    def _empty_chunk(self) -> tuple[torch.Tensor, ...]:
        """Zeroed ``(keys, scores, sums, counts)`` arrays of one chunk."""
        return (
            torch.zeros((CHUNK_ROWS,), dtype=torch.int64),
            torch.zeros((CHUNK_ROWS, self.num_classes)),
            torch.zeros((CHUNK_ROWS, 6), dtype=torch.float64),
            torch.zeros((CHUNK_ROWS,), dtype=torch.int64),
        )

    def _trimmed(
        self, snap: FusionSnapshot, camera: torch.Tensor
    ) -> tuple[FusionSnapshot, KeyIndex]:
        assert self.max_voxels is not None
        keep_n = max(1, int(0.9 * self.max_voxels))
        dist = (snap.sums[:, :3] / snap.counts[:, None] - camera).norm(dim=1)
        keep = torch.sort(torch.argsort(dist, stable=True)[:keep_n]).values  # arrival order
        return self._from_arrays(
            snap.keys[keep], snap.scores[keep], snap.sums[keep], snap.counts[keep]
        )

    def _from_arrays(
        self, keys: torch.Tensor, scores: torch.Tensor, sums: torch.Tensor, counts: torch.Tensor
    ) -> tuple[FusionSnapshot, KeyIndex]:
        n = len(keys)
        chunks = []
        for s in range(0, n, CHUNK_ROWS):
            empty = self._empty_chunk()
            part = (keys, scores, sums, counts)
            m = min(CHUNK_ROWS, n - s)
            for e, p in zip(empty, part, strict=True):
                e[:m] = p[s : s + m]
            chunks.append(empty)
        index = KeyIndex.from_arrays(keys, torch.arange(n))
        return FusionSnapshot(tuple(chunks), n, self.num_classes), index

    # ------------------------------------------------------------------ persistence
    def state_dict(self) -> dict[str, Any]:
        s = self._snap
        return {
            "keys": s.keys.clone(), "scores": s.scores.clone(),
            "sums": s.sums.clone(), "counts": s.counts.clone(), "key_layout": KEY_LAYOUT,
        }  # fmt: skip

    def load_state_dict(self, state: dict[str, Any]) -> None:
        layout = state.get("key_layout", "xyz20")  # states before the layout was recorded
        if layout != KEY_LAYOUT:
            raise ValueError(
                f"semantic fusion state: voxel keys packed as {layout!r}, this version packs "
                f"{KEY_LAYOUT!r}; the saved stream cannot be resumed, start it again"
            )
        keys = torch.as_tensor(state["keys"]).to(torch.int64)
        n = len(keys)
        if state["scores"].shape != (n, self.num_classes):
            raise ValueError(
                f"semantic fusion state: scores {tuple(state['scores'].shape)} do not fit "
                f"{n} voxels x {self.num_classes} classes"
            )
        if state["sums"].shape != (n, 6) or state["counts"].shape != (n,):
            raise ValueError(
                f"semantic fusion state: sums {tuple(state['sums'].shape)} / counts "
                f"{tuple(state['counts'].shape)} do not fit {n} voxels"
            )
        if len(torch.unique(keys)) != n:
            raise ValueError("semantic fusion state: duplicate voxel keys")
        self._snap, self._index = self._from_arrays(
            keys,
            state["scores"].float(),
            state["sums"].to(torch.float64),
            state["counts"].to(torch.int64),
        )
