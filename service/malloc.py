"""Keep the memory a request frees for the next one, instead of handing it back to the kernel.

A registration allocates tens of megabytes of short-lived arrays (a table at top_k=3: 27
correspondence sets, each with its pairs in the forms RANSAC reads). glibc's malloc serves
allocations above its mmap threshold (128 KiB, rising as such blocks are freed) with fresh
pages from the kernel and trims the top of its heap once more than twice that is free. So
request after request the same megabytes went back to the kernel and came back as new pages,
and a new page costs a fault: 1.5-3.8 us per 4 KiB on the target machine (scratch), about 1 ms
per MiB. A table at top_k=3 took 8,800 such faults per request (35 MiB); with the thresholds
below, none after its first request.

The cost is memory the process keeps after its largest request: the heap's free top up to
TRIM_THRESHOLD (each of glibc's per-thread arenas keeps its own). Set in the processes that
serve or measure requests (the API app, `corsair eval`, the benchmarks); elsewhere (glibc
absent, another libc) it does nothing.
"""

import ctypes
import logging
import sys

log = logging.getLogger(__name__)

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)
MMAP_THRESHOLD = 32 * 2**20  # glibc's largest: blocks above it still get their own mapping
TRIM_THRESHOLD = 512 * 2**20  # free memory at the heap's top kept, per arena


def keep_freed_memory() -> bool:
    """Raise glibc's mmap and trim thresholds for this process; whether they were set."""
    done = set_thresholds(MMAP_THRESHOLD, TRIM_THRESHOLD)
    if not done:
        log.debug("mallopt refused the thresholds; freed memory goes back to the kernel")
    return done


def set_thresholds(mmap_threshold: int, trim_threshold: int, trim_now: bool = False) -> bool:
    """glibc's mmap and trim thresholds (bytes) for this process; trim_now: also hand the
    heap's free top back to the kernel at once. False where there is no glibc to take them."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None)  # the process's own C library
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    done = mallopt(_M_MMAP_THRESHOLD, mmap_threshold) == 1
    done = mallopt(_M_TRIM_THRESHOLD, trim_threshold) == 1 and done
    if trim_now and hasattr(libc, "malloc_trim"):
        libc.malloc_trim.argtypes, libc.malloc_trim.restype = (ctypes.c_size_t,), ctypes.c_int
        libc.malloc_trim(0)
    return done
