"""Rendering segments to frames: :class:`ClipRenderer` and :class:`ObservationClips`.

Segments hold no frames, only the simulator state of every step (MuJoCo ``qpos``/``qvel``,
classic control's ``state``, or the Atari emulator's serialized state). Rendering is the
expensive part, so only segments chosen for a query are rendered, later, by a
:class:`ClipRenderer` that lives in one worker thread: OpenGL contexts belong to the
thread that made them, and an environment created in one thread and rendered from another
gives black frames with no error. The renderer therefore checks the calling thread on every call.

Typical use, inside the clip worker thread (:func:`prefrl_nb.media.pair.render_pair`
encodes the two clips of a query)::

    with ClipRenderer("Hopper-v5") as renderer:
        left_mp4, right_mp4 = render_pair(renderer, left, right, fps=30)

Atari games are replayed: the emulator is restored to the state before each step and the
step's action is played for its 4 frames, so the person sees the colour screen, upscaled,
rather than the agent's 84×84 grey input (measured on Pong: ~14 KB of state a step and
~45 µs to record it, where capturing each colour frame at rollout time costs ~100 KB, or
~0.2 ms to compress it to ~1 KB). Other image observations have no state to restore, but
are pictures themselves: :class:`ObservationClips` shows them as they are.

Steps where the episode had failed (``seg.failed``) get a red border and tint
(:func:`prefrl_nb.media.frames.mark_failed`), so a labeller sees the fall even when the
environment keeps running (fixed-length episodes).
"""

from __future__ import annotations

import os

# (MUJOCO_GL=egl for headless MuJoCo is set by the package, see prefrl_nb/__init__.py.)
# Mesa's software renderer (llvmpipe, what EGL gives on a machine without a GPU) splits
# each frame over all cores; for clip-sized frames the syncing costs more than it gains
# (measured: Hopper 160×160, 176 → 267 frames/s with one thread), and it leaves the other
# cores to RL and to ffmpeg. Read when the GL driver loads; no effect on a real GPU.
os.environ.setdefault("LP_NUM_THREADS", "1")
# Classic control draws with pygame, whose init also opens audio and a video driver: on a
# server without a sound card or display that prints ALSA and XDG_RUNTIME_DIR errors into
# the notebook. Clips are silent and drawn off screen.
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # no display: no window to lose

import threading
from typing import Any

import gymnasium
import numpy as np
from gymnasium.envs.registration import load_env_creator

from prefrl_nb.data.segments import Segment
from prefrl_nb.envs.info import INFO_ABSORBING
from prefrl_nb.envs.make import ATARI_FRAME_SKIP, ale_state_bytes, is_atari, make_ale_game
from prefrl_nb.media.frames import fit_frame, mark_failed, observation_frame

ATARI_SCREEN = (160, 210)
"""(width, height) of the Atari screen."""
MAX_PLANE_QUADS = 16
"""Grid quads along a MuJoCo plane's side in clips (see ``ClipRenderer``)."""


def atari_clip_size(width: int, height: int) -> tuple[int, int]:
    """(width, height) of Atari clips: the screen at the largest whole scale that fits
    ``width`` × ``height``, and at least 2× (320×420), so that every pixel stays sharp."""
    scale = max(2, min(width // ATARI_SCREEN[0], height // ATARI_SCREEN[1]))
    return ATARI_SCREEN[0] * scale, ATARI_SCREEN[1] * scale


class ClipsUnavailable(RuntimeError):
    """No clips can be shown for this environment or segment.

    The message is written for the person at the workbench, who then goes on with a
    synthetic teacher; :attr:`reason` holds the same text.
    """

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class RendererThreadError(RuntimeError):
    """A :class:`ClipRenderer` was used from a thread other than the one that created it."""


class ClipRenderer:
    """Renders segments of one environment to frames, in the thread that created it.

    MuJoCo environments are restored step by step with ``set_state(qpos, qvel)`` and
    rendered with the environment's own default camera, but with fast settings: no
    shadows, reflections or multisampling, coarser tessellation, one llvmpipe thread
    (Hopper at 160×160 in software: ~230–260 frames/s; with shadows and reflections
    ~70). For locomotion envs the camera follows the robot horizontally, keeping the
    env's framing, so a walker that runs off stays in the picture (unless ``env_kwargs``
    chooses a camera). Classic-control environments are restored through ``env.unwrapped.state``,
    rendered by their own pygame code and fitted into the clip size without distortion.

    Args:
        env_id: Gymnasium id of the environment the segments come from.
        width: clip width in pixels.
        height: clip height in pixels.
        env_kwargs: extra keyword arguments for ``gymnasium.make``.

    Raises:
        ClipsUnavailable: the environment cannot render ``rgb_array`` frames, or
            rendering fails here (no OpenGL for MuJoCo).
    """

    def __init__(
        self,
        env_id: str,
        *,
        width: int = 160,
        height: int = 160,
        env_kwargs: dict[str, Any] | None = None,
    ) -> None:
        if width < 2 or height < 2:
            raise ValueError(f"clip size must be at least 2×2 pixels, got {width}×{height}")
        self.env_id = env_id
        self.width = int(width)
        self.height = int(height)
        self._thread = threading.current_thread()
        self._closed = False
        self._viewer: Any = None  # MuJoCo's offscreen viewer, made on the first render
        kwargs = dict(env_kwargs or {})
        # A camera the caller chose is used as is; otherwise the view follows the robot.
        camera_keys = {"camera_id", "camera_name", "default_camera_config"}
        self._user_camera = bool(camera_keys & set(kwargs))
        self._follow: int | None = None  # MuJoCo body the camera follows, if any
        self._lookat0 = np.zeros(2)  # camera look-at (x, y) and the body's COM (x, y) ...
        self._com0 = np.zeros(2)  # ... at reset: the follow offset keeps the env's framing

        self.is_atari = is_atari(env_id)
        self.is_mujoco = False
        if self.is_atari:
            self.width, self.height = atari_clip_size(self.width, self.height)
            # The raw game, frame by frame: the renderer plays each step's frames itself
            # (without SB3's wrappers, whose import is torch's: ~150 MiB in the clip process).
            self.env = make_ale_game(env_id, render_mode="rgb_array", **kwargs).unwrapped
            self.env.reset(seed=0)
            return
        creator = _env_creator(env_id)
        modes = _render_modes(creator)
        if modes is not None and "rgb_array" not in modes:
            raise ClipsUnavailable(_no_rgb_reason(env_id, modes))
        self.is_mujoco = _is_mujoco(creator)
        if self.is_mujoco:
            kwargs.setdefault("width", self.width)
            kwargs.setdefault("height", self.height)
        from prefrl_nb.envs.make import route_mujoco_warnings

        route_mujoco_warnings()  # else MuJoCo writes MUJOCO_LOG.TXT beside the notebook
        self.env = gymnasium.make(env_id, render_mode="rgb_array", **kwargs)
        try:
            self.env.reset(seed=0)
            if modes is None and "rgb_array" not in self.env.metadata.get("render_modes", []):
                raise ClipsUnavailable(
                    _no_rgb_reason(env_id, self.env.metadata.get("render_modes", []))
                )
            try:
                if self.is_mujoco:
                    self._setup_fast_mujoco()
                frame = self.env.unwrapped.render()
            except Exception as err:
                # Typically no OpenGL for headless MuJoCo; the workbench goes on without clips.
                raise ClipsUnavailable(
                    f"{env_id} could not render a frame ({type(err).__name__}: {err}), so no "
                    "clips can be shown. Without a display, MuJoCo needs MUJOCO_GL=egl or "
                    f"osmesa (now {os.environ.get('MUJOCO_GL')!r}) set before it is first "
                    "imported; meanwhile answer with a synthetic teacher"
                ) from err
            if not isinstance(frame, np.ndarray) or frame.ndim != 3:
                raise ClipsUnavailable(
                    f"{env_id} returned no image from render() (got {type(frame).__name__}), "
                    "so no clips can be shown; answer with a synthetic teacher instead"
                )
        except BaseException:
            self.env.close()
            raise

    def _setup_fast_mujoco(self) -> None:
        import mujoco

        u: Any = self.env.unwrapped
        model = u.model
        # Read when the GL context is made (first render), so set them before it.
        quality = model.vis.quality
        quality.offsamples = 0  # no multisampling
        quality.shadowsize = 1024  # shadows are off; keep the unused shadow map small
        # Coarser capsules and spheres: invisible at clip size, ~10 % faster on llvmpipe.
        quality.numslices = min(quality.numslices, 12)
        quality.numstacks = min(quality.numstacks, 6)
        # A plane is drawn as a grid of quads at its third size's spacing, for lighting
        # only (the checker is a texture; collisions ignore the size): Hopper's floor,
        # 40 × 40 at 0.125, is 102,400 quads, two thirds of a frame's time in software.
        # At most 16 × 16 quads look the same (no pixel off by more than 1 of 255).
        for g in np.flatnonzero(model.geom_type == mujoco.mjtGeom.mjGEOM_PLANE):
            size = model.geom_size[g]  # a view: writes go to the model
            if size[0] > 0 and size[1] > 0:
                size[2] = max(size[2], 2 * max(size[0], size[1]) / MAX_PLANE_QUADS)
        u.render()  # creates the offscreen viewer with the env's camera
        self._viewer = u.mujoco_renderer.viewer
        flags = self._viewer.scn.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        if not self._user_camera:
            self._follow = _follow_body(model, u.mujoco_renderer.default_cam_config)
        if self._follow is not None:
            self._lookat0 = np.array(self._viewer.cam.lookat[:2])
            self._com0 = u.data.subtree_com[self._follow, :2].copy()

    def _check(self, what: str) -> None:
        if threading.current_thread() is not self._thread:
            raise RendererThreadError(
                f"ClipRenderer({self.env_id!r}).{what}() was called from thread "
                f"{threading.current_thread().name!r} but the renderer was created in "
                f"{self._thread.name!r}. OpenGL contexts belong to one thread (rendering "
                "from another gives black frames with no error): create the renderer in "
                "the thread that renders and call it only there"
            )
        if self._closed and what != "close":
            raise RuntimeError(f"ClipRenderer({self.env_id!r}) is closed; create a new one")

    def render(self, seg: Segment) -> np.ndarray:
        """Re-render every step of a segment.

        Args:
            seg: a segment from this renderer's environment, with ``qpos``/``qvel``
                (MuJoCo) or ``state`` (classic control) recorded per step.

        Returns:
            Frames, shape ``(k, height, width, 3)``, dtype uint8; frames of failed steps
            carry a red border and tint.

        Raises:
            RendererThreadError: called from another thread than the one that created it.
            ClipsUnavailable: the segment holds no state this environment can restore.
            ValueError: the segment comes from another environment.
        """
        self._check("render")
        if seg.env_id and seg.env_id != self.env_id:
            raise ValueError(
                f"segment comes from {seg.env_id!r} but this renderer renders "
                f"{self.env_id!r}; use a ClipRenderer for {seg.env_id!r}"
            )
        if self.is_atari:
            frames = self._render_atari(seg)
        elif self.is_mujoco:
            frames = self._render_mujoco(seg)
        else:
            frames = self._render_state(seg)
        if seg.failed is not None:
            frames = mark_failed(frames, np.asarray(seg.failed, dtype=bool))
        return frames

    def _render_mujoco(self, seg: Segment) -> np.ndarray:
        if seg.qpos is None or seg.qvel is None:
            raise ClipsUnavailable(
                f"this {self.env_id} segment has no recorded MuJoCo state (qpos/qvel), so "
                "it cannot be re-rendered and no clip can be shown; record segments with "
                "qpos/qvel (env.unwrapped.data.qpos.copy()) or answer with a synthetic teacher"
            )
        u: Any = self.env.unwrapped  # MujocoEnv: model, set_state
        nq, nv = u.model.nq, u.model.nv
        if seg.qpos.shape[1:] != (nq,) or seg.qvel.shape[1:] != (nv,):
            raise ValueError(
                f"segment qpos/qvel have shapes {seg.qpos.shape}/{seg.qvel.shape} but "
                f"{self.env_id} has nq={nq}, nv={nv}: the segment is from another environment"
            )
        # Another renderer closed in this thread can leave no context current.
        self._viewer.make_context_current()
        frames = np.empty((len(seg), self.height, self.width, 3), dtype=np.uint8)
        cam = self._viewer.cam
        for t in range(len(seg)):
            u.set_state(seg.qpos[t], seg.qvel[t])  # runs mj_forward: subtree_com is current
            if self._follow is not None:
                cam.lookat[:2] = self._lookat0 + u.data.subtree_com[self._follow, :2] - self._com0
            frames[t] = u.render()
        return frames

    def _render_atari(self, seg: Segment) -> np.ndarray:
        import ale_py

        if seg.state is None or seg.state.dtype != np.uint8:
            raise ClipsUnavailable(
                f"this {self.env_id} segment has no recorded emulator state, so it cannot be "
                "replayed and no clip can be shown; answer with a synthetic teacher"
            )
        u: Any = self.env
        scale = self.width // ATARI_SCREEN[0]
        absorbing = np.asarray(seg.infos.get(INFO_ABSORBING, np.zeros(len(seg)))) > 0.5
        frames = np.empty((len(seg), self.height, self.width, 3), dtype=np.uint8)
        last: np.ndarray | None = None
        for t in range(len(seg)):
            if absorbing[t] and last is not None:
                frames[t] = last  # the frozen state after a failure: its screen stays
                continue
            u.ale.restoreState(ale_py.ALEState(ale_state_bytes(seg.state[t])))
            # The state before the step, then the step's frames (one no-op frame shows a
            # frozen final state); the screen is not part of the state, so it is redrawn.
            action = 0 if absorbing[t] else int(seg.actions[t])
            for _ in range(1 if absorbing[t] else ATARI_FRAME_SKIP):
                u.step(action)
            screen = np.asarray(u.render())
            last = screen.repeat(scale, axis=0).repeat(scale, axis=1)
            frames[t] = last
        return frames

    def _render_state(self, seg: Segment) -> np.ndarray:
        u: Any = self.env.unwrapped
        if seg.state is None:
            raise ClipsUnavailable(
                f"this {self.env_id} segment has no recorded simulator state, so it cannot "
                "be re-rendered and no clip can be shown; record env.unwrapped.state with "
                "each step or answer with a synthetic teacher"
            )
        if not hasattr(u, "state"):
            raise ClipsUnavailable(
                f"{self.env_id} has no restorable 'state' attribute, so recorded segments "
                "cannot be re-rendered and no clips can be shown; answer with a synthetic "
                "teacher instead"
            )
        frames = np.empty((len(seg), self.height, self.width, 3), dtype=np.uint8)
        for t in range(len(seg)):
            u.state = np.array(seg.state[t])
            frames[t] = fit_frame(np.asarray(u.render()), self.height, self.width)
        return frames

    def close(self) -> None:
        """Close the environment and its GL context (in the renderer's own thread).

        Always close a renderer rather than dropping it: see the comment inside.
        """
        self._check("close")
        if self._closed:
            return
        self._closed = True
        if self._viewer is not None:
            # Free MuJoCo's GL objects now, in our own context. Left to the garbage
            # collector they are freed in whatever context is current then, and GL object
            # ids repeat across contexts: another renderer in this thread would lose its
            # framebuffer and render black frames with no error.
            self._viewer.make_context_current()
            self._viewer.con.free()
            self._viewer = None
        self.env.close()

    def __enter__(self) -> ClipRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _env_creator(env_id: str) -> Any:
    entry = gymnasium.spec(env_id).entry_point
    return load_env_creator(entry) if isinstance(entry, str) else entry


def _render_modes(creator: Any) -> list[str] | None:
    metadata = getattr(creator, "metadata", None)
    if isinstance(metadata, dict):
        return list(metadata.get("render_modes", []))
    return None  # unknown until the env exists


def _is_mujoco(creator: Any) -> bool:
    from gymnasium.envs.mujoco.mujoco_env import MujocoEnv

    return isinstance(creator, type) and issubclass(creator, MujocoEnv)


def _follow_body(model: Any, cam_config: dict[str, Any] | None) -> int | None:
    """The body a locomotion env's camera should follow, or ``None`` for a static view.

    Gymnasium ≥ 1.4 renders MuJoCo envs from a free camera that ignores ``trackbodyid``,
    so a hopper that hops 2 m leaves the picture. The models say what they mean to track:
    a camera named ``track`` (mode ``trackcom``, on the torso of Hopper, Walker2d,
    HalfCheetah, Ant, Humanoid, Swimmer) or ``trackbodyid`` > 0 in the env's camera
    config. InvertedPendulum, Reacher and Pusher have neither and keep their static view.
    """
    import mujoco

    cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "track")
    if cam_id >= 0:
        return int(model.cam_bodyid[cam_id])
    body = int((cam_config or {}).get("trackbodyid", -1))
    return body if 0 < body < model.nbody else None


def _no_rgb_reason(env_id: str, modes: list[str]) -> str:
    return (
        f"{env_id} cannot render images (its render modes are {modes or 'none'}, "
        "'rgb_array' is needed), so no clips can be shown; answer with a synthetic teacher "
        "or use an environment that renders"
    )


class ObservationClips:
    """Clips of image observations themselves, for pixel envs with no state to restore.

    The newest frame of each step's observation, scaled up without smoothing to fit the
    clip (pixel art stays sharp). Three channels are read as RGB; any other count as a
    stack of grey frames, the last one newest (channels are the smallest dimension, as
    for the reward model). Cheap, and bound to no thread.

    Args:
        width: clip width in pixels.
        height: clip height in pixels.
    """

    def __init__(self, *, width: int = 160, height: int = 160) -> None:
        self.width, self.height = int(width), int(height)

    def render(self, seg: Segment) -> np.ndarray:
        """Frames of a segment of image observations, shape ``(k, height, width, 3)``."""
        frames = np.stack([
            fit_frame(observation_frame(o), self.height, self.width, nearest=True)
            for o in seg.next_obs
        ])
        if seg.failed is not None:
            frames = mark_failed(frames, np.asarray(seg.failed, dtype=bool))
        return frames

    def close(self) -> None:
        pass
