"""Process-wide allocator settings for the torch workloads (training and inference)."""
from __future__ import annotations

import ctypes

__all__ = ["tune_malloc", "release_free_memory"]


def tune_malloc(arenas: int | None = None) -> None:
    """Keep freed memory in the process instead of returning it to the OS after every step.

    On these VMs glibc's default (large blocks are mmap'ed and unmapped each time) makes every
    training step page-fault its activations in again: measured 2.1 s -> 0.55 s per image for
    a BFNet training step. Harmless elsewhere; a no-op where glibc is absent.

    ``arenas``: at most this many malloc arenas (M_ARENA_MAX; None: glibc's default, one per
    thread up to 8 per core). A long-running service that must give memory back after a peak
    asks for 1, and asks before it starts threads: ``release_free_memory`` cannot return the
    free top of a thread's own arena (measured: 46 to 71 MB kept after one 4096x4096 image was
    decoded and run on a dispatcher thread, 0 to 1 MB with one arena, at the same speed)."""
    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt(-3, 1 << 30)  # M_MMAP_THRESHOLD
        libc.mallopt(-1, 1 << 34)  # M_TRIM_THRESHOLD
        libc.mallopt(-2, 1 << 28)  # M_TOP_PAD
        if arenas is not None:
            libc.mallopt(-8, int(arenas))  # M_ARENA_MAX
    except (OSError, AttributeError):
        pass


def release_free_memory() -> None:
    """Hand the heap's free pages back to the OS (glibc ``malloc_trim``): after a one-off peak,
    such as onnxruntime building a session (about 40 MB of scratch for BFNet, measured), the
    process's RSS drops to what it still uses. A no-op where glibc is absent."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
