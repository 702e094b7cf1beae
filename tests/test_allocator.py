"""One malloc arena for a pixel session's threads."""

from __future__ import annotations

import ctypes.util
import os
import subprocess
import sys

import pytest

_HEAPS = """
import ctypes, ctypes.util, os, sys, tempfile, threading
from prefrl_nb.session.allocator import share_one_arena
if sys.argv[1] == "share":
    assert share_one_arena()
keep = []
def work():
    keep.append([bytearray(4096) for _ in range(200)])  # from the thread's arena
threads = [threading.Thread(target=work) for _ in range(4)]
for t in threads: t.start()
for t in threads: t.join()
libc = ctypes.CDLL(ctypes.util.find_library("c"))
libc.fopen.restype = ctypes.c_void_p
path = tempfile.mktemp()
f = libc.fopen(path.encode(), b"w")
libc.malloc_info(0, ctypes.c_void_p(f))
libc.fclose(ctypes.c_void_p(f))
print(open(path).read().count("<heap nr="))
"""


def _heaps(mode: str) -> int:
    out = subprocess.run([sys.executable, "-c", _HEAPS, mode], capture_output=True, text=True,
                         env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    assert out.returncode == 0, out.stderr
    return int(out.stdout.split()[-1])


@pytest.mark.skipif(not os.path.exists("/proc/self/maps") or ctypes.util.find_library("c") is None,
                    reason="one malloc arena for all threads is a setting of glibc's malloc "
                           "(mallopt M_ARENA_MAX), read from /proc/self/maps: Linux with "
                           "glibc only; elsewhere share_one_arena returns False and changes "
                           "nothing")
def test_threads_that_allocate_after_share_one_arena_take_the_main_one() -> None:
    assert _heaps("own") > 1  # each thread an arena of its own, as glibc does by default
    assert _heaps("share") == 1
