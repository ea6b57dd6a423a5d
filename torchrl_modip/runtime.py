"""Process-level settings for fast CPU planning (called by the entry points, not by the library).

Why: a plan allocates and frees a few hundred activation buffers of ~1 MiB (every matmul and
fused kernel writes a fresh one; PyTorch has no caching allocator on CPU). glibc's malloc hands
buffers of that size back to the kernel when they are freed (``mmap`` chunks, or by trimming the
heap top), so the next plan takes a page fault for every 4 KiB page again. Measured with the
paper's planner budget on the 2-vCPU machine: 270 to 29,000 minor faults per plan depending on
the process's heap history, and plans 1.2–1.5× slower; with freed memory kept, 0 faults.
"""

from __future__ import annotations

import ctypes
import ctypes.util

__all__ = ["keep_freed_memory"]

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)
_MMAP_THRESHOLD_MAX = 32 * 1024 * 1024  # glibc's largest accepted value on 64-bit systems


def keep_freed_memory(trim_threshold: int = 1 << 30) -> bool:
    """Make glibc's malloc keep freed memory for reuse instead of returning it to the kernel.

    Allocations up to 32 MiB come from the heap, and up to ``trim_threshold`` bytes of free
    heap are kept. Larger allocations, such as replay buffers, are still mapped and unmapped on
    their own. Returns ``False`` where the C library is not glibc (macOS, musl: nothing is
    changed) or refuses a value.
    """
    name = ctypes.util.find_library("c")
    try:
        mallopt = ctypes.CDLL(name).mallopt
    except (OSError, AttributeError, TypeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    trim = min(trim_threshold, 2**31 - 1)  # an int, as mallopt takes it
    kept = mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_MAX)
    return bool(kept and mallopt(_M_TRIM_THRESHOLD, trim))
