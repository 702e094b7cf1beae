"""Clip rendering and encoding in a process of its own (see :mod:`prefrl_nb.session.child`).

The child owns the :class:`prefrl_nb.media.render.ClipRenderer`, made and used in its main
thread, so the renderer's one-thread rule holds by construction. Segments go over the
pipe (they are a few kilobytes of simulator state); MP4 bytes come back.
"""

from __future__ import annotations

import threading
from typing import Any

from prefrl_nb.data.segments import Segment
from prefrl_nb.session.child import Child


class ClipProcess:
    """Renders query pairs in a child process, with the same result as ``render_pair``.

    Args:
        env_id: Gymnasium id of the environment.
        width, height: Clip size in pixels.
        env_kwargs: Extra arguments for ``gymnasium.make``.
    """

    def __init__(
        self, env_id: str, *, width: int, height: int, env_kwargs: dict[str, Any] | None = None,
    ) -> None:
        self._args = (env_id, width, height, dict(env_kwargs or {}))
        self._child = self._start()
        self.restarts = 0
        """Times the child died and was started again."""

    def _start(self) -> Child:
        return Child("prefrl-clips", "clip rendering", _ClipMaker, self._args)

    def render_pair(
        self, left: Segment, right: Segment, fps: int, stop: threading.Event | None = None,
    ) -> tuple[bytes, bytes] | None:
        """(left MP4, right MP4); None when ``stop`` was set first.

        Raises:
            prefrl_nb.media.render.ClipsUnavailable: this environment cannot be rendered here.
            prefrl_nb.session.child.ChildError: rendering failed otherwise, or the child died.
        """
        from prefrl_nb.media.render import ClipsUnavailable
        from prefrl_nb.session.child import ChildError

        try:
            done, payload = self._child.call((left, right, fps), stop)
        except ChildError:
            if self._child.alive():
                raise  # the renderer raised: its traceback is in the message
            # The child died (software GL has crashed it, rarely, on its first pair): the
            # clips are only pictures of stored segments, so start a new one and try once
            # more; a second death is reported.
            self._child.close()
            self._child = self._start()
            self.restarts += 1
            done, payload = self._child.call((left, right, fps), stop)
        if not done:
            return None
        kind, value = payload
        if kind == "unavailable":
            raise ClipsUnavailable(value)
        left_mp4, right_mp4 = value
        return left_mp4, right_mp4

    def close(self) -> None:
        self._child.close()


class _ClipMaker:
    """The child's side: one renderer, made on the first request."""

    def __init__(self, env_id: str, width: int, height: int, env_kwargs: dict[str, Any]) -> None:
        self.args = (env_id, width, height, env_kwargs)
        self.renderer: Any = None

    def __call__(self, request: tuple[Segment, Segment, int]) -> tuple[str, Any]:
        from prefrl_nb.media.pair import render_pair
        from prefrl_nb.media.render import ClipRenderer, ClipsUnavailable

        left, right, fps = request
        try:
            if self.renderer is None:
                env_id, width, height, env_kwargs = self.args
                self.renderer = ClipRenderer(env_id, width=width, height=height,
                                             env_kwargs=env_kwargs)
            return "ok", render_pair(self.renderer, left, right, fps)
        except ClipsUnavailable as err:
            return "unavailable", err.reason

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
