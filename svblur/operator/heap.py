"""Keep the C heap from returning (and re-faulting) the engine's buffers on every call.

glibc serves an allocation below its *mmap threshold* from the heap and one above it by a fresh
``mmap``; the threshold starts at 128 KiB and rises to the size of each larger mmapped block that
is freed (up to ``DEFAULT_MMAP_THRESHOLD_MAX``, 32 MiB on 64-bit), and the heap's free top is
returned to the kernel (``brk`` down) whenever it exceeds the *trim threshold*, twice the mmap
threshold. The operator's buffers are each a few MiB but a call holds several at once: in a process
whose largest freed block was one of them, every call ends with more free top than the trim
threshold, the heap is trimmed and the next call faults its 10-30 MB in again, which the kernel
zero-fills (measured at 1024², grid 8, K 31, one thread: 3-8 k minor faults per call, the adjoint
44 ms instead of 30 ms; ``docs/operator.md``, "Page faults").

:func:`settle_heap` puts the process once in the state of one that has freed a 31 MiB block: the
mmap threshold at 31 MiB, the trim threshold at 62 MiB, so buffers below 31 MiB are reused from the
heap and a call's working set is kept between calls. The block is allocated and freed, never
touched (no page is faulted in). It is what any process that has freed such a tensor is in
already (a training loop, a loaded image), changes nothing on other C libraries (musl, macOS), nor
where the thresholds were set explicitly (``MALLOC_MMAP_THRESHOLD_``, ``mallopt``: glibc then keeps
them fixed), and costs one ``mmap``/``munmap`` pair. Its price: up to 62 MiB of freed memory may
stay in the process (resident) instead of going back to the kernel at once.
"""
from __future__ import annotations

import os
import sys

import torch

__all__ = ["settle_heap", "SETTLE_BYTES"]

#: Size of the block :func:`settle_heap` allocates and frees: just under glibc's 32 MiB ceiling of
#: the dynamic mmap threshold (a larger block would not raise it).
SETTLE_BYTES = 31 << 20

_settled = False


def _is_glibc() -> bool:
    try:
        return os.confstr("CS_GNU_LIBC_VERSION").startswith("glibc")  # type: ignore[union-attr]
    except (AttributeError, ValueError, OSError):
        return False


def settle_heap() -> None:
    """Raise glibc's dynamic mmap and trim thresholds once per process (see the module notes).

    A no-op after the first call, off Linux/glibc and on 32-bit builds (whose ceiling is 512 KiB).
    """
    global _settled
    if _settled:
        return
    _settled = True
    if not sys.platform.startswith("linux") or sys.maxsize <= 2**32 or not _is_glibc():
        return
    # (a storage, not torch.empty: the deterministic mode would fill an empty tensor, touching it)
    block = torch.UntypedStorage(SETTLE_BYTES, device="cpu")  # mapped, never touched
    del block
