"""Hand the heap's free memory back to the OS between jobs (glibc ``malloc_trim``).

A job allocates and frees a few hundred MiB of NumPy/torch temporaries. glibc keeps freed heap
pages mapped unless they sit at the top of the heap, so a worker's resident memory after a job
depends on where the last live allocation happened to land, not on what it still holds: six
fresh warm workers of the same build measured 268-343 MiB of anonymous memory, the whole spread
in ``[heap]``. ``malloc_trim(0)`` releases the free pages inside the heap as well, so the resident
figure is the live one (what a memory budget and a leak check should see). Python has no portable
call for this and no maintained package wraps it, hence ctypes; on a libc without it (musl,
macOS) this is a no-op.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools


@functools.cache
def _malloc_trim() -> ctypes._CFuncPtr | None:
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        fn = ctypes.CDLL(name).malloc_trim
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_size_t]
    fn.restype = ctypes.c_int
    return fn


def release_free_heap() -> bool:
    """Return the heap's free pages to the OS; True when glibc's ``malloc_trim`` ran."""
    fn = _malloc_trim()
    if fn is None:
        return False
    fn(0)
    return True
