"""Where a session keeps its models: a folder beside the database, indexed in it."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from prefrl_nb.data.store import PreferenceDB

if TYPE_CHECKING:
    from prefrl_nb.reward.ensemble import RewardEnsemble


class NoPolicyError(RuntimeError):
    """The session has no saved policy yet; the message says what to do."""


@dataclass(frozen=True)
class Saved:
    """A checkpoint file written, to be indexed in the database (:meth:`Checkpoints.record`)."""

    kind: str
    """``policy`` or ``replay``."""
    path: str
    """As the index keeps it (see :meth:`Checkpoints.resolve`)."""
    timesteps: int


class Checkpoints:
    """The latest reward model and policy of a session, written atomically.

    Args:
        db: The session's database (holds the index of checkpoints).
        db_path: Its file; checkpoints go to ``<name>.ckpt/`` beside it, and paths in the
            index are relative to its folder, so a session folder can be moved whole.
        relative: Index paths relative to the folder (False: whole paths, for a session
            on a server, whose checkpoints are on the runner's machine).
    """

    def __init__(self, db: PreferenceDB, db_path: Path, *, relative: bool = True) -> None:
        self.db = db
        self.db_path = db_path
        self.folder = db_path.with_suffix(".ckpt")
        self._relative_paths = relative

    def resolve(self, path: str) -> Path:
        """A checkpoint path from the database (relative to the database's folder)."""
        p = Path(path)
        return p if p.is_absolute() else self.db_path.parent / p

    def _relative(self, path: Path) -> str:
        if not self._relative_paths:
            return str(path.resolve())
        try:
            return str(path.relative_to(self.db_path.parent))
        except ValueError:
            return str(path)

    def save_reward(self, ensemble: RewardEnsemble, labels: int, timesteps: int) -> None:
        import torch

        self.folder.mkdir(parents=True, exist_ok=True)
        path = self.folder / "reward_latest.pt"
        tmp = path.with_suffix(".tmp")
        torch.save(ensemble.state_dict(), tmp)
        os.replace(tmp, path)  # a crash mid-write never leaves a half file as "latest"
        self.db.add_checkpoint("reward", self._relative(path), timesteps, {"labels": labels})

    def latest_reward(self) -> dict[str, Any] | None:
        """The reward ensemble's saved state dict, or None."""
        import torch

        ref = self.db.latest_checkpoint("reward")
        if ref is None:
            return None
        state: dict[str, Any] = torch.load(self.resolve(ref["path"]), weights_only=True)
        return state

    def write_policy(self, model: Any) -> Saved:
        """The policy's file (its index in the database is :meth:`record`'s)."""
        return self._write_agent("policy", "zip", model.save, int(model.num_timesteps))

    def _write_agent(self, kind: str, suffix: str, save: Any, timesteps: int) -> Saved:
        self.folder.mkdir(parents=True, exist_ok=True)
        path = self.folder / f"{kind}_latest.{suffix}"
        tmp = self.folder / f"{kind}_tmp.{suffix}"
        save(tmp)
        os.replace(tmp, path)  # a crash mid-write never leaves a half file as "latest"
        return Saved(kind, self._relative(path), timesteps)

    def record(self, *saved: Saved | None) -> None:
        """Index checkpoint files written (None: nothing was) in the database."""
        for s in saved:
            if s is not None:
                self.db.add_checkpoint(s.kind, s.path, s.timesteps)

    def write_replay(self, model: Any) -> Saved | None:
        """An off-policy agent's replay buffer (its filled steps; None for PPO), beside the
        policy: a resumed agent trains on what it collected before. Its index is
        :meth:`record`'s."""
        if getattr(model, "replay_buffer", None) is None:
            return None
        return self._write_agent("replay", "pkl", model.save_replay_buffer,
                                 int(model.num_timesteps))

    def replay_path(self) -> Path | None:
        """The latest saved replay buffer, or None (none saved, or an on-policy agent)."""
        ref = self.db.latest_checkpoint("replay")
        return None if ref is None else self.resolve(ref["path"])

    def policy_path(self) -> Path | None:
        """The latest saved policy (an SB3 zip), or None before the first."""
        ref = self.db.latest_checkpoint("policy")
        return None if ref is None else self.resolve(ref["path"])

    def require_policy(self) -> Path:
        """Like :meth:`policy_path`, but a clear error when there is none."""
        path = self.policy_path()
        if path is None:
            raise NoPolicyError(
                f"the session {self.db_path} has no policy yet: start it (wb.start()) and "
                "let it train; a policy is saved when it stops, when it finishes and every "
                "Config.checkpoint_every seconds"
            )
        return path

    def save_progress(self, saved: dict[str, Any]) -> None:
        """The session's counters and series (``SessionState.saved()``), in ``meta``."""
        for key, value in saved.items():
            self.db.set_meta(key, value)


def session_rng(db: PreferenceDB, seed: int, stream: int, key: str) -> np.random.Generator:
    """Generator ``stream`` of a session's seed (0: queries, 1: fits), continued from the
    state its owner saved under ``key`` when the session is resumed."""
    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(2)[stream])
    saved = db.get_meta(key)
    if saved is not None:
        rng.bit_generator.state = saved
    return rng
