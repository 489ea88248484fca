"""Sparse convolution: spconv 2.3.8 or spconv-triton on GPUs, a correct deterministic CPU path.

Importing this package chooses the backend (:mod:`online3d.sparse.backend`; read
``ONLINE3D_SPARSE_BACKEND`` once) and, with spconv, applies the CPU fixes of DESIGN.md
section 5.
"""

from online3d.sparse.conv import (
    SparseConv3d,
    SparseConvTensor,
    SparseConvTranspose3d,
    SparseInverseConv3d,
    SubMConv2d,
    SubMConv3d,
)
from online3d.sparse.tensor import (
    ALIGN,
    batch_index,
    broadcast_to_sites,
    coords_to_keys,
    global_pool,
    lookup,
    make_sparse,
    max_pool,
    world_coords,
)

__all__ = [
    "ALIGN",
    "SparseConv3d",
    "SparseConvTensor",
    "SparseConvTranspose3d",
    "SparseInverseConv3d",
    "SubMConv2d",
    "SubMConv3d",
    "batch_index",
    "broadcast_to_sites",
    "coords_to_keys",
    "global_pool",
    "lookup",
    "make_sparse",
    "max_pool",
    "world_coords",
]
