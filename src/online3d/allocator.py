"""The C allocator's settings for this process (glibc on Linux; elsewhere nothing changes).

Every online step allocates and frees tensors of a few MiB (20k points x 32 channels is
2.5 MiB). With glibc's defaults such a block is either mapped afresh (above the dynamic mmap
threshold) or carved from the top of the heap that ``free`` then hands back to the kernel
(above the trim threshold), so the next frame page-faults the same memory in again: on this
project's 2-core CPU a bilinear gather of 20k rows ran 4-5x slower than from memory already
mapped, and the whole single-view step about 1.2x slower (``docs/benchmarks.md``, "The
allocator"). :func:`tune_allocator` asks glibc to keep freed memory in the process instead
(``mallopt``): blocks below ``MMAP_THRESHOLD`` come from the heap, and the heap is trimmed only
when more than ``TRIM_THRESHOLD`` is free at its top. The process's resident memory then stays
at its high-water mark instead of shrinking between frames; it is not larger than that peak.

``ONLINE3D_MALLOC=default`` leaves glibc's settings alone. This module imports nothing of the
package.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform

ENV_VAR = "ONLINE3D_MALLOC"
MMAP_THRESHOLD = 256 << 20  # bytes; blocks at least this large are mapped on their own
MMAP_THRESHOLD_FALLBACK = 32 << 20  # where glibc refuses the first (its older maximum)
TRIM_THRESHOLD = 1 << 30  # bytes free at the heap's top before it is handed back
TOP_PAD = 64 << 20  # bytes added to every heap extension
# glibc's mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3

_STATE: dict[str, bool] = {}


def tune_allocator() -> bool:
    """Apply the settings above once per process; True where they are in effect.

    False where the C library is not glibc, ``mallopt`` refused, or ``ONLINE3D_MALLOC`` is
    ``default``. Safe to call repeatedly and from any entry point (the perceivers, training,
    the command line call it).
    """
    if "applied" in _STATE:
        return _STATE["applied"]
    applied = False
    if os.environ.get(ENV_VAR, "").strip().lower() != "default" and _is_glibc():
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            # glibc releases before 2.35 cap the mmap threshold at 32 MiB on 64-bit systems
            mmap_ok = any(libc.mallopt(_M_MMAP_THRESHOLD, v) == 1
                          for v in (MMAP_THRESHOLD, MMAP_THRESHOLD_FALLBACK))  # fmt: skip
            trim_ok = libc.mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1
            pad_ok = libc.mallopt(_M_TOP_PAD, TOP_PAD) == 1
            applied = mmap_ok and trim_ok and pad_ok
        except (OSError, AttributeError):
            applied = False
    _STATE["applied"] = applied
    return applied


def allocator_tuned() -> bool:
    """Whether :func:`tune_allocator` has put its settings in effect in this process."""
    return _STATE.get("applied", False)


def _is_glibc() -> bool:
    return platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"
