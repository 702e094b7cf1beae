"""A session's labels read by the imitation library, in imitation's own virtual
environment: its ``PreferenceDataset`` from a labels file, and its reward trainer fit on
it; the same file read by Hugging Face ``datasets`` there."""

from __future__ import annotations

import ast
import json
import os
import subprocess
from pathlib import Path
from typing import Any, cast

import pyarrow.parquet as pq
import pytest

from bench.vs_imitation import _MARKER, REQUIREMENTS, TORCH, VENV
from prefrl_nb.data.store import PreferenceDB
from tests.labels_for_tests import cartpole_session

REPO = Path(__file__).resolve().parent.parent
ADAPTER = REPO / "prefrl_nb" / "data" / "labels_format.py"
PYTHON = VENV / "bin" / "python"
MADE = (VENV / _MARKER).is_file() and (VENV / _MARKER).read_text() == "\n".join(
    [TORCH, *REQUIREMENTS]) + "\n"  # as ensure_venv() checks it: made, and made for these
needs_venv = pytest.mark.skipif(
    not MADE,
    reason=f"imitation's venv {VENV.relative_to(REPO)} is missing or was made from other "
           "requirements; make it (a few minutes, once) with: "
           "python -c 'from bench.vs_imitation import ensure_venv; ensure_venv()'",
)

TRAIN = """
import json, sys
import numpy as np
from prefrl_nb.data.labels_format import to_preference_dataset
ours = sorted(m for m in sys.modules if m.startswith("prefrl_nb"))
dataset = to_preference_dataset(sys.argv[1])
import gymnasium as gym
from imitation.algorithms import preference_comparisons as pc
from imitation.data.types import TrajectoryWithRew
from imitation.rewards.reward_nets import BasicRewardNet
from imitation.util import logger

env = gym.make("CartPole-v1")
net = BasicRewardNet(env.observation_space, env.action_space, hid_sizes=(8,))
model = pc.PreferenceModel(net)
loss = pc.CrossEntropyRewardLoss()
pairs = list(zip(dataset.fragments1, dataset.fragments2))
before = float(loss(pairs, dataset.preferences, model).loss)
log = logger.configure(sys.argv[2], ["csv"])
trainer = pc.BasicRewardTrainer(model, loss, rng=np.random.default_rng(0), batch_size=4,
                                epochs=30, lr=0.01, custom_logger=log)
trainer.train(dataset)
after = float(loss(pairs, dataset.preferences, model).loss)
print(json.dumps({
    "ours": ours, "size": len(dataset), "preferences": dataset.preferences.tolist(),
    "dtype": str(dataset.preferences.dtype),
    "with_rewards": all(isinstance(f, TrajectoryWithRew) for pair in pairs for f in pair),
    "obs": [[len(a.obs), len(a.acts), len(b.obs), len(b.acts)] for a, b in pairs],
    "last_obs": [a.obs[-1].tolist() for a, _ in pairs],
    "infos": sorted(pairs[0][0].infos[0]), "before": before, "after": after,
}))
"""


def run_in_venv(code: str, *args: str, cwd: Path) -> dict[str, Any]:
    # Only the venv's packages and this checkout's prefrl_nb: none of our dependencies.
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.update(PYTHONPATH=str(REPO), HF_DATASETS_CACHE=str(cwd / "hf"), TQDM_DISABLE="1",
               HF_HUB_OFFLINE="1")
    done = subprocess.run([str(PYTHON), "-c", code, *args], capture_output=True, text=True,
                          env=env, cwd=cwd, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    return cast(dict[str, Any], json.loads(done.stdout.splitlines()[-1]))


@pytest.fixture(scope="module")
def labels(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("labels")
    with PreferenceDB(cartpole_session(folder / "s.sqlite")) as db:
        return db.export_parquet(folder / "labels.parquet")


def test_the_adapter_needs_nothing_of_prefrl_nb_but_itself() -> None:
    imported = set()
    for node in ast.walk(ast.parse(ADAPTER.read_text())):
        if isinstance(node, ast.Import):
            imported |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            imported.add(node.module.split(".")[0])
    assert imported == {"__future__", "json", "os", "collections", "typing", "numpy",
                        "pyarrow", "imitation"}


@needs_venv
def test_imitation_trains_its_reward_model_on_a_session_s_labels(
    labels: Path, tmp_path: Path
) -> None:
    table = pq.read_table(labels)
    answers = table.column("label").to_pylist()
    mu = [m for m in table.column("mu").to_pylist() if m is not None]
    lengths = [len(x) for x, a in zip(table.column("left_obs").to_pylist(), answers,
                                      strict=True) if a != "cant_tell"]
    last = [x[-1] for x, a in zip(table.column("left_next_obs").to_pylist(), answers,
                                  strict=True) if a != "cant_tell"]
    got = run_in_venv(TRAIN, str(labels), str(tmp_path / "log"), cwd=tmp_path)
    # The package's lazy __init__ brings in nothing but the adapter: no torch of ours,
    # no gymnasium 1.x, no SB3 2.7 (the venv has imitation's older ones).
    assert got["ours"] == ["prefrl_nb", "prefrl_nb._lazy", "prefrl_nb._moved",
                           "prefrl_nb.data", "prefrl_nb.data.labels_format"]
    assert "cant_tell" in answers and "equal" in answers
    assert got["size"] == len(answers) - 1 == len(mu)  # "can't tell" left out
    # Pushed as float32, as push() demands; imitation keeps them in its float64 array.
    assert got["preferences"] == mu and 0.5 in mu and got["dtype"] == "float64"
    assert got["with_rewards"]
    assert got["obs"] == [[k + 1, k, k + 1, k] for k in lengths]  # k steps, k + 1 obs
    assert got["last_obs"] == last  # the final next_obs, bit for bit: not made up
    assert got["infos"] == ["prefrl_absorbing"]
    assert got["after"] < got["before"]  # imitation's trainer fit the labels


HF = """
import json, sys
import numpy as np
from datasets import Dataset
ds = Dataset.from_parquet(sys.argv[1]).with_format("numpy")
row = ds[0]
print(json.dumps({
    "rows": len(ds), "obs": list(row["left_obs"].shape), "dtype": str(row["left_obs"].dtype),
    "actions": list(row["left_actions"].shape), "label": str(row["label"]),
}))
"""


@needs_venv
def test_hugging_face_datasets_reads_the_file(labels: Path, tmp_path: Path) -> None:
    table = pq.read_table(labels)
    k = len(table.column("left_obs")[0])
    got = run_in_venv(HF, str(labels), cwd=tmp_path)
    assert got["rows"] == table.num_rows
    assert got["obs"] == [k, 4] and got["dtype"] == "float32" and got["actions"] == [k]
    assert got["label"] == table.column("label")[0].as_py()
