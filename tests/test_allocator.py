"""The C allocator's settings (online3d.allocator): freed blocks stay mapped on glibc."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"

# Allocates, touches and frees a 64 MiB block five times and prints the minor page faults of
# the last four rounds. glibc maps a block that large afresh each time by default (above its
# largest dynamic mmap threshold, 32 MiB), so every round faults its pages in again: at least
# one fault per 2 MiB (numpy asks for huge pages on blocks this large), 4 KiB pages otherwise.
PROBE = r"""
import resource, sys
import numpy as np
if sys.argv[1] == "tune":
    from online3d.allocator import tune_allocator
    assert tune_allocator()
faults = []
for _ in range(5):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    block = np.ones(8 << 20)  # float64: 64 MiB, every page written
    del block
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(sum(faults[1:]))
"""


def _faults(mode: str, env: dict[str, str] | None = None) -> int:
    done = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True,
                          env={**os.environ, **(env or {})}, check=True)  # fmt: skip
    return int(done.stdout.strip())


@pytest.mark.skipif(not GLIBC, reason="the settings apply to glibc only")
def test_tuned_allocator_keeps_freed_blocks_mapped() -> None:
    plain, tuned = _faults("plain"), _faults("tune")
    assert plain >= 4 * 32  # the default: faulted in again every round
    assert tuned < plain / 10  # tuned: the block is reused from the heap


def test_opt_out_and_idempotence() -> None:
    code = ("from online3d.allocator import tune_allocator, allocator_tuned\n"
            "print(tune_allocator(), tune_allocator(), allocator_tuned())")  # fmt: skip
    off = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={**os.environ, "ONLINE3D_MALLOC": "default"}, check=True)  # fmt: skip
    assert off.stdout.split() == ["False", "False", "False"]
    on = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                        env={k: v for k, v in os.environ.items() if k != "ONLINE3D_MALLOC"},
                        check=True)  # fmt: skip
    assert on.stdout.split() == [str(GLIBC)] * 3


def test_perceiver_tunes_the_allocator() -> None:
    code = ("from online3d.allocator import allocator_tuned\n"
            "from online3d.perceiver import OnlinePerceiver\n"
            "from online3d.shipped import shipped_path\n"
            "OnlinePerceiver.from_checkpoint(shipped_path('semantic'), single_view=True)\n"
            "print(allocator_tuned())")  # fmt: skip
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=True)  # fmt: skip
    assert done.stdout.split()[-1] == str(GLIBC)
