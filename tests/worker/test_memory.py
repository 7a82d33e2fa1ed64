"""worker/memory.py: the heap's free pages go back to the OS after a job."""

from __future__ import annotations

import platform
from pathlib import Path

import numpy as np
import pytest

from worker.memory import release_free_heap


def _anon_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("RssAnon:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no RssAnon in /proc/self/status")


@pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="glibc only")
def test_free_heap_pages_below_a_live_block_are_released() -> None:
    # 128 MiB of 64 KiB blocks (below glibc's mmap threshold, so on the heap), then one block allocated
    # after them stays alive: it pins the heap's top, so free() alone cannot shrink the heap.
    blocks = [np.ones(8192) for _ in range(2048)]
    pin = np.ones(8192)
    del blocks
    before = _anon_mib()
    assert release_free_heap()
    after = _anon_mib()
    print(f"anonymous RSS {before:.0f} -> {after:.0f} MiB")
    assert before - after >= 100, (before, after)
    assert pin.sum() == 8192
