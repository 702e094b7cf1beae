"""Messages between a session's process and its children, over a pipe.

Messages cross the pipes pickled (protocol 5) with their large buffers out of band
(:func:`send`, :func:`recv`): a NumPy array is written to the pipe from where it lies and
read into memory of its own, so that neither process makes a copy of it on the way (a fit's
request and reply carry the reward model and its normalization window, 54 MiB of frames
with the paper's Atari net: through a plain ``Connection.send`` each crossing held three to
four copies of them at once).
"""

from __future__ import annotations

import os
import pickle
import struct
from multiprocessing.connection import Connection
from typing import Any

PIPE_BYTES = 1 << 20
"""Pipe capacity asked for (Linux's default is 64 KiB). A fit's request and reply are
~0.5–1.2 MB; through 64 KiB each took a dozen or more reads and writes, every one of them
a moment when the interpreter lock could pass from the agent's thread and back."""


def widen(fd: int, size: int = PIPE_BYTES) -> None:
    """Make the pipe of ``fd`` hold ``size`` bytes where the system lets it (Linux; no
    change elsewhere, or over ``/proc/sys/fs/pipe-max-size``)."""
    try:
        import fcntl

        fcntl.fcntl(fd, getattr(fcntl, "F_SETPIPE_SZ", 1031), size)
    except (ImportError, OSError):
        pass


def send(conn: Connection, obj: Any) -> None:
    """Send ``obj`` through ``conn``: its pickle, then the bytes of each buffer it holds
    out of band (:data:`pickle.PickleBuffer`: contiguous NumPy arrays), written from where
    they lie."""
    buffers: list[pickle.PickleBuffer] = []
    data = pickle.dumps(obj, protocol=5, buffer_callback=buffers.append)
    views = [b.raw() for b in buffers]
    conn.send_bytes(struct.pack(f"!{len(views) + 1}Q", len(views), *(v.nbytes for v in views)))
    conn.send_bytes(data)
    fd = conn.fileno()
    for view in views:
        while view.nbytes:
            view = view[os.write(fd, view):]


def recv(conn: Connection) -> Any:
    """What :func:`send` sent: each out-of-band buffer read straight into memory of its own,
    on which the unpickled arrays then lie (writable, as they were).

    Raises:
        EOFError, OSError: the other end is gone.
        Exception: the message cannot be unpickled here (every byte of it was read).
    """
    header = conn.recv_bytes()
    count = struct.unpack_from("!Q", header)[0]
    sizes = struct.unpack_from(f"!{count}Q", header, 8)
    data = conn.recv_bytes()
    fd = conn.fileno()
    buffers = []
    for size in sizes:
        buf = bytearray(size)
        view, got = memoryview(buf), 0
        while got < size:
            n = os.readv(fd, [view[got:]])
            if n == 0:
                raise EOFError("the pipe closed in the middle of a message")
            got += n
        buffers.append(buf)
    return pickle.loads(data, buffers=buffers)
