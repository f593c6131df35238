"""An Atari run in-process (issue 13): the CLI trains the CNN, its checkpoint restores it and
its optimiser, evaluation plays whole games greedily with their raw score and films them, and
the API's policy acts on frame stacks (the Ray + Zenoh path: tests/integration/test_atari.py)."""

from __future__ import annotations

import json
from pathlib import Path

import imageio_ffmpeg
import numpy as np
import pytest

import trulyppo_app
from trulyppo.config import TrainConfig
from trulyppo.errors import ConfigError
from trulyppo_app.cli import main as cli_main
from trulyppo_learner import checkpoint
from trulyppo_learner.core import Learner
from trulyppo_learner.evaluate import evaluate

ENV = "ALE/Breakout-v5"


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("atari") / "run"
    args = [
        "train", "--runtime", "inprocess", "--no-progress", "--metrics-port", "0",
        "--env", ENV, "--surrogate", "truly-ppo", "--actors", "1", "--steps-per-env", "64",
        "--epochs", "1", "--total-steps", "256", "--run-dir", str(d),
    ]  # fmt: skip
    assert cli_main(args) == 0
    return d


def test_the_atari_preset_is_what_the_run_used(run_dir: Path) -> None:
    cfg = trulyppo_app.load(run_dir).config
    assert cfg.engine == "autograd"
    assert not cfg.normalize_obs
    assert not cfg.normalize_reward
    assert cfg.surrogate_params == {"delta": 0.0008, "alpha": 20.0}
    recs = [json.loads(x) for x in (run_dir / "updates.jsonl").read_text().splitlines()]
    assert [r["update"] for r in recs] == [1]
    assert recs[0]["samples"] == 256


def test_eval_plays_whole_games_and_films_them(run_dir: Path, tmp_path: Path) -> None:
    plain = evaluate(run_dir, 1, 10_000)
    filmed = evaluate(run_dir, 1, 10_000, video_dir=tmp_path / "video")
    assert filmed.returns == plain.returns  # rendering does not touch the game
    assert float(plain.returns[0]).is_integer()  # a raw game score
    (path,) = filmed.videos
    assert path.name.startswith("ALE_Breakout-v5-")
    frames = imageio_ffmpeg.read_frames(str(path))
    meta = next(frames)
    assert meta["size"] == (160, 210)  # the full colour screen
    assert sum(1 for _ in frames) == filmed.lengths[0] + 1


def test_the_policy_acts_on_frame_stacks(run_dir: Path) -> None:
    policy = trulyppo_app.load(run_dir).policy()
    frames = np.random.default_rng(0).integers(0, 256, (3, 4, 84, 84), dtype=np.uint8)
    actions = policy.predict(frames)
    assert actions.shape == (3,)
    assert int(policy.predict(frames[1])) == int(actions[1])
    with pytest.raises(ConfigError, match="uint8"):
        policy.predict(frames.astype(np.float32))
    with pytest.raises(ConfigError, match=r"\[4, 84, 84\]"):
        policy.predict(frames[:, :3])


def test_the_checkpoint_restores_the_cnn_and_its_optimiser(run_dir: Path) -> None:
    """Save/load: a learner rebuilt from the checkpoint holds the trained CNN and Adam's
    moments (the torch engine's state in the engine-neutral {m, v, step} format)."""
    _, st = checkpoint.load_latest(run_dir)
    cfg = TrainConfig.from_mapping(st["config"])
    fresh = Learner(cfg, "restore")
    assert not np.array_equal(fresh.model.flat_numpy(), _flat(fresh, st["weights"]))
    fresh.load_state(st)
    np.testing.assert_array_equal(fresh.model.flat_numpy(), _flat(fresh, st["weights"]))
    opt = fresh.updater.optimizer_state()
    assert int(opt["step"]) == 4  # 1 epoch x 4 minibatches
    np.testing.assert_array_equal(opt["m"], st["optimizer"]["m"])
    np.testing.assert_array_equal(opt["v"], st["optimizer"]["v"])
    assert fresh.version == 1


def _flat(learner: Learner, weights: dict[str, np.ndarray]) -> np.ndarray:
    return np.concatenate([np.asarray(weights[k]).ravel() for k in learner.model.layout])
