"""numba's njit as the project compiles with it: explicit signatures, cached, without the GIL.

- Explicit signatures compile a kernel when its module is imported (the service's start-up),
  never inside a request and its time budget; an array of another type or layout is then a
  TypeError instead of a silent second compilation.
- `cache=True` keeps the compiled code beside the source (or in NUMBA_CACHE_DIR): seconds to
  compile once, a fraction of a second to load after that. numba caches only where it can
  write; where it can write nowhere (a read-only install without a writable home) it refuses to
  cache at all, and the kernel is compiled in memory at every start instead of failing the
  import.
- `nogil`: concurrent requests run the kernels on separate cores.
"""

from numba import njit


def compiled(signature: str | list[str] | None = None):
    """Decorator: numba.njit(signature) with the options above (a list: one compiled version
    per signature)."""

    def decorate(func):
        try:
            return njit(signature, cache=True, nogil=True)(func)
        except RuntimeError as exc:
            if "cannot cache" not in str(exc):
                raise
            return njit(signature, cache=False, nogil=True)(func)

    return decorate
