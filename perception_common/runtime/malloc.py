"""Process-wide allocator settings for the torch workloads (training and inference)."""
from __future__ import annotations

import ctypes


def tune_malloc() -> None:
    """Keep freed memory in the process instead of returning it to the OS after every step.

    On these VMs glibc's default (large blocks are mmap'ed and unmapped each time) makes every
    training step page-fault its activations in again: measured 2.1 s -> 0.55 s per image for
    a BFNet training step. Harmless elsewhere; a no-op where glibc is absent."""
    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt(-3, 1 << 30)  # M_MMAP_THRESHOLD
        libc.mallopt(-1, 1 << 34)  # M_TRIM_THRESHOLD
        libc.mallopt(-2, 1 << 28)  # M_TOP_PAD
    except (OSError, AttributeError):
        pass
