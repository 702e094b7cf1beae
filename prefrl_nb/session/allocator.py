"""How the session's process asks the C allocator for memory: one arena for its threads.

glibc's ``malloc`` gives each thread that allocates while another does an arena of its
own (up to 8 per core), and an arena keeps what its thread freed for that thread's next
allocations. A pixel session's threads each free tens of MiB at a time (the agent's
rollouts, the query thread's candidate segments and their scores, the fit thread's
models and normalization steps), so each arena grew to its own thread's peak: at the peak
of a Pong session with the paper's CNN, 470 MiB of the session process's 1,066 were free
memory held in arenas (``mallinfo2``). With one arena for all of them, what one thread
freed is what the next one takes: 721–744 MiB at the session's peak against 830–887 in
fresh processes (``bench.bench_pixel_memory``, docs/method.md's pixel section).
"""

from __future__ import annotations

import ctypes
import ctypes.util

M_ARENA_MAX = -8
"""``mallopt``'s parameter number for the most arenas (glibc's ``malloc.h``)."""

_shared = False


def share_one_arena() -> bool:
    """Let every thread of this process that has not allocated yet use the main arena
    (``mallopt(M_ARENA_MAX, 1)``), once. Nothing is computed differently; only where
    freed memory is kept. Threads that had arenas keep them.

    Returns:
        Whether the allocator took it (False where the C library is not glibc).
    """
    global _shared
    if not _shared:
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or None)
            _shared = bool(libc.mallopt(M_ARENA_MAX, 1))
        except (OSError, AttributeError):
            return False
    return _shared
