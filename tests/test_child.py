"""Child processes on real pipes: large requests and replies cross in few writes."""

from __future__ import annotations

import fcntl
import operator
import os

from prefrl_nb.child import Child


def test_a_child_echoes_a_payload_larger_than_its_pipes_and_its_pipes_are_widened() -> None:
    child = Child("prefrl-test", "echo", operator.itemgetter, (slice(None),))
    try:
        for fd in (child._out.fileno(), child._in.fileno()):
            assert fcntl.fcntl(fd, fcntl.F_GETPIPE_SZ) >= min(
                1 << 20, int(open("/proc/sys/fs/pipe-max-size").read()))
        payload = os.urandom(3_000_000)  # three times the widened pipe
        ok, out = child.call(payload)
        assert ok and out == payload
    finally:
        child.close()
