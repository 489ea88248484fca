"""Site lookups and submanifold kernel maps without spconv (CPU and GPU alike, pure torch).

A 3D submanifold convolution reads, for every site ``o`` and kernel offset ``k``, the input
at ``o + (k - centre) * dilation``. Its kernel map is therefore one ``(N, K)`` table of site
rows. :class:`SiteIndex` answers "which row holds this ``(batch, x, y, z)``?" for many
queries at once:

- a **dense index volume** over the sites' bounding box (one int64 row per cell) where that
  box is small enough (:data:`DENSE_CELLS`): filling it is O(cells + sites), each query O(1);
- otherwise the same cell numbers **sorted**: O(sites log sites) to build, O(log sites) per
  query.

Both give the same rows. A region (``lo``, ``hi``) restricts the index to the sites inside
it, so a query set that lives in a small part of a large site set (the frame's voxels inside
the point memory) costs what the region holds, not the whole set.
"""

from __future__ import annotations

import functools
import itertools

import torch

DENSE_CELLS = 1 << 23
"""Largest bounding box (cells, batch items included) indexed by a dense volume (64 MiB of
int64); larger boxes use sorted keys."""


class SiteIndex:
    """Row lookup of a set of unique sparse sites.

    Args:
        coords: (Q, 4) integer ``(batch, x, y, z)`` sites, unique (grid or world voxels).
        lo, hi: optional (3,) int64 inclusive corners of a region: only the sites inside it
            are indexed (queries outside it are absent).
        margin: empty cells added to the dense volume on every spatial side, so that
            :meth:`neighbours` of sites inside the box at offsets up to ``margin`` need no
            bounds test.
        dense_cells: the dense-volume budget (tests force either mode with it).
    """

    def __init__(
        self,
        coords: torch.Tensor,
        lo: torch.Tensor | None = None,
        hi: torch.Tensor | None = None,
        margin: int = 0,
        dense_cells: int = DENSE_CELLS,
    ) -> None:
        coords = coords.to(torch.int64)
        self.size = len(coords)
        self._rows: torch.Tensor | None = None  # None: the identity (no region filter)
        if lo is not None and hi is not None and self.size:
            lo = lo.to(coords.device, torch.int64)
            hi = hi.to(coords.device, torch.int64)
            inside = ((coords[:, 1:] >= lo) & (coords[:, 1:] <= hi)).all(1)
            self._rows = torch.nonzero(inside).squeeze(1)
            coords = coords[self._rows]
        self.margin = margin
        self._volume: torch.Tensor | None = None
        self._keys: torch.Tensor | None = None
        if len(coords) == 0:
            return
        pad = torch.tensor([0, margin, margin, margin], dtype=torch.int64, device=coords.device)
        self._box_lo = coords.min(0).values
        self._box_hi = coords.max(0).values
        self._lo = self._box_lo - pad
        self._extent = self._box_hi + pad - self._lo + 1  # (4,) batch, x, y, z
        e = self._extent.tolist()
        cells = e[0] * e[1] * e[2] * e[3]  # Python ints: no overflow
        if cells >= 1 << 62:
            raise ValueError(f"SiteIndex: the sites' bounding box {e} is too large to index")
        self._strides = torch.tensor([e[1] * e[2] * e[3], e[2] * e[3], e[3], 1],
                                     dtype=torch.int64, device=coords.device)  # fmt: skip
        cell = ((coords - self._lo) * self._strides).sum(1)
        if cells <= dense_cells:  # each cell holds its site's row, or ``size``
            volume = torch.full((cells,), self.size, dtype=torch.int64, device=coords.device)
            rows = torch.arange(len(coords), device=coords.device)
            volume[cell] = rows if self._rows is None else self._rows
            self._volume = volume
        else:  # the same cell numbers, sorted
            self._order = torch.argsort(cell)
            self._keys = cell[self._order]

    def rows(self, coords: torch.Tensor) -> torch.Tensor:
        """Row of each query site, ``size`` where absent.

        Args:
            coords: (..., 4) integer ``(batch, x, y, z)`` queries (any leading shape).

        Returns:
            (...) int64 rows into the ``coords`` the index was built from.
        """
        shape = coords.shape[:-1]
        q = coords.reshape(-1, 4).to(torch.int64)
        absent = torch.full((len(q),), self.size, dtype=torch.int64, device=q.device)
        if self._volume is None and self._keys is None:
            return absent.view(shape)
        rel = q - self._lo
        ok = ((rel >= 0) & (rel < self._extent)).all(1)
        cell = torch.where(ok, (rel * self._strides).sum(1), 0)
        if self._volume is not None:
            return torch.where(ok, self._volume[cell], absent).view(shape)
        pos = torch.searchsorted(self._keys, cell).clamp_(max=len(self._keys) - 1)
        found = ok & (self._keys[pos] == cell)
        local = self._order[pos]
        row = local if self._rows is None else self._rows[local]
        return torch.where(found, row, absent).view(shape)

    def neighbours(self, out_coords: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
        """Rows of ``out_coords[n] + offsets[k]``: (N, K) int64, ``size`` where absent.

        The fast path (a dense volume, every output site inside the indexed sites' box and
        offsets within ``margin``) is one gather of (N, K) cells; otherwise :meth:`rows`.
        """
        out_coords = out_coords.to(torch.int64)
        reach = int(offsets[:, 1:].abs().max().item()) if len(offsets) else 0
        if (
            self._volume is None
            or reach > self.margin
            or len(out_coords) == 0
            or bool((out_coords.min(0).values < self._box_lo).any())
            or bool((out_coords.max(0).values > self._box_hi).any())
        ):
            return self.rows(out_coords[:, None, :] + offsets[None])
        base = ((out_coords - self._lo) * self._strides).sum(1)
        delta = (offsets.to(torch.int64) * self._strides).sum(1)
        return self._volume[base[:, None] + delta[None]]

    @property
    def dense(self) -> bool:
        """Whether lookups read a dense volume (else sorted keys)."""
        return self._volume is not None


def kernel_offsets(
    kernel_size: int | tuple[int, int, int], dilation: int | tuple[int, int, int], device=None
) -> torch.Tensor:
    """(K, 4) int64 ``(0, dx, dy, dz)`` offsets of an odd kernel, in spconv's weight order
    (``k = (i * ky + j) * kz + l``, offset ``((i, j, l) - centre) * dilation``).

    The tensor is built once per kernel, dilation and device and shared by every caller
    (every layer asks for it on every frame): read it, never write into it.
    """
    ks = (kernel_size,) * 3 if isinstance(kernel_size, int) else tuple(kernel_size)
    ds = (dilation,) * 3 if isinstance(dilation, int) else tuple(dilation)
    if any(k % 2 == 0 for k in ks):
        raise ValueError(f"kernel_offsets: submanifold kernels must be odd, got {ks}")
    where = "cpu" if device is None else str(torch.device(device))
    return _offsets(tuple(int(k) for k in ks), tuple(int(d) for d in ds), where)


@functools.lru_cache(maxsize=256)
def _offsets(ks: tuple[int, ...], ds: tuple[int, ...], device: str) -> torch.Tensor:
    rows = [[0, *((o - k // 2) * d for o, k, d in zip(idx, ks, ds, strict=True))]
            for idx in itertools.product(*(range(k) for k in ks))]  # fmt: skip
    return torch.tensor(rows, dtype=torch.int64, device=device)


def submanifold_table(
    coords: torch.Tensor,
    kernel_size: int | tuple[int, int, int],
    dilation: int | tuple[int, int, int] = 1,
    out_coords: torch.Tensor | None = None,
    index: SiteIndex | None = None,
) -> torch.Tensor:
    """Kernel map of a 3D submanifold convolution: ``(N, K)`` input rows, ``len(coords)``
    (the row of an appended zero) where the neighbour is absent.

    Args:
        coords: (Q, 4) integer ``(batch, x, y, z)`` unique input sites.
        kernel_size / dilation: the layer's (odd kernel).
        out_coords: (N, 4) output sites (default ``coords``: the layer's own outputs).
        index: a prebuilt :class:`SiteIndex` of ``coords`` (shared by layers on these sites).

    Returns:
        (N, K) int64; column ``k`` is kernel offset ``k`` of :func:`kernel_offsets`.
    """
    out = coords if out_coords is None else out_coords
    offsets = kernel_offsets(kernel_size, dilation, device=coords.device)
    if index is None:
        index = SiteIndex(coords, margin=int(offsets[:, 1:].abs().max().item()))
    return index.neighbours(out, offsets)
