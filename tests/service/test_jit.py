import numpy as np
import pytest
from numba import njit

from service.jit import compiled

SOURCE = "def total(values):\n    s = 0.0\n    for v in values:\n        s += v\n    return s\n"


def _without_a_file():
    namespace: dict = {}
    exec(SOURCE, namespace)  # no source file: nowhere numba could cache it
    return namespace["total"]


def test_a_kernel_that_cannot_be_cached_is_compiled_in_memory():
    """numba caches only beside a source file or in a folder it can write, and refuses to
    compile with cache=True where there is none (as on a read-only install without a
    writable home). The kernel must still compile and run, not fail its module's import."""
    with pytest.raises(RuntimeError, match="cannot cache"):
        njit("f8(f8[::1])", cache=True)(_without_a_file())
    total = compiled("f8(f8[::1])")(_without_a_file())
    assert total(np.arange(5.0)) == 10.0
    with pytest.raises(TypeError):  # still the explicit signature only
        total(np.arange(5))
