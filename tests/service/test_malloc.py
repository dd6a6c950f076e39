"""Freed memory stays in the process for the next request (service/malloc.py)."""

import json
import platform
import subprocess
import sys

import pytest

glibc = pytest.mark.skipif(
    not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc",
    reason="mallopt's thresholds are glibc's",
)

# A request's pattern: many blocks of a few hundred KiB alive at once, all freed at its end.
# Page faults of each of four such "requests", in a fresh interpreter.
_REQUESTS = """
import json, resource, sys
import numpy as np
from service.malloc import keep_freed_memory
kept = keep_freed_memory() if sys.argv[1] == "keep" else False
faults = []
for _ in range(4):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    blocks = [np.ones(300 * 1024 + 8 * i, np.uint8) for i in range(40)]
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    del blocks
print(json.dumps({"kept": kept, "faults": faults}))
"""


def _requests(mode: str) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", _REQUESTS, mode], capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout)


@glibc
def test_the_next_request_reuses_the_pages_the_last_one_freed():
    pages = 40 * 300 * 1024 // 4096
    default, kept = _requests("default"), _requests("keep")
    assert not default["kept"] and kept["kept"]
    # glibc's defaults hand the blocks back at each end and fault them in again each time.
    assert min(default["faults"][1:]) > pages // 2, default
    assert max(kept["faults"][1:]) < pages // 10, kept
