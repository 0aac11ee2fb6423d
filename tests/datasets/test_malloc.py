"""datasets.malloc: a frame's freed buffers are reused by the next frame, not faulted in
again (what an export or a relabel worker does frame after frame)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

FRAMES = """
import sys
import numpy as np
from numpy._core.multiarray import _set_madvise_hugepage
from datasets.malloc import reuse_freed_buffers
_set_madvise_hugepage(False)  # a fault per page, where the kernel leaves it to madvise
pinned = reuse_freed_buffers() if sys.argv[1] == "pin" else None
def faults():
    return int(open("/proc/self/stat").read().rsplit(")", 1)[1].split()[7])
def frame():
    buffers = [np.ones(1 << 17) for _ in range(12)]  # twelve 1 MB images, every page touched
    del buffers
frame(); frame()  # the heap grows, glibc's dynamic thresholds settle
before = faults()
for _ in range(10):
    frame()
print(pinned, faults() - before)
"""


def test_freed_frame_buffers_are_reused_not_faulted_in_again():
    """Without the pin, glibc hands a frame's 12 MB back at the heap's top (more than twice
    its largest block is free) and the next frame faults every page in again; pinned, the
    memory stays mapped."""
    env = {"PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT)}  # no MALLOC_* variable
    got = {}
    for mode in ("pin", "none"):
        out = subprocess.run([sys.executable, "-c", FRAMES, mode], env=env, cwd=ROOT,
                             capture_output=True, text=True, check=True).stdout.split()  # fmt: skip
        got[mode] = (out[0], int(out[1]))
    assert got["pin"][0] == "True", got
    # 10 frames of 12 MB: ~30,000 faults of 4 kB pages when the memory goes back each time
    assert got["none"][1] >= 1000 and got["pin"][1] * 10 < got["none"][1], got
