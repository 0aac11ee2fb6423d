"""glibc malloc tuned for a process that handles one image-sized frame after another.

glibc returns freed memory at the top of its heap to the kernel once more than the trim
threshold is free (128 KiB, raised by its dynamic tuning only as far as the largest mmapped
block freed so far), and maps blocks above the mmap threshold afresh. A frame's buffers
(decoded images, masks, PNG bytes: 0.3-1 MB each) are freed at the end of the frame and
asked for again by the next one, so each frame faults fresh zero pages in. Pinning both
thresholds where the dynamic tuning ends (mmap above 32 MiB, trim above 64 MiB) keeps up to
64 MiB of freed memory mapped for the next frame. Setting any MALLOC_*_ variable (Dask's
nanny sets MALLOC_TRIM_THRESHOLD_) turns that tuning off, which maps every image afresh.
"""

from __future__ import annotations

import ctypes

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)
MMAP_ABOVE, TRIM_ABOVE = 32 << 20, 64 << 20
MALLOC_ENV = ("MALLOC_TRIM_THRESHOLD_", "MALLOC_MMAP_THRESHOLD_", "MALLOC_TOP_PAD_")


def reuse_freed_buffers() -> bool:
    """Pin this process's malloc thresholds (mmap above 32 MiB, trim above 64 MiB); False
    where there is no glibc. Idempotent; it lasts for the process."""
    try:
        libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_ABOVE)) and bool(
        mallopt(M_TRIM_THRESHOLD, TRIM_ABOVE)
    )
