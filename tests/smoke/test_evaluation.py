"""The paper's evaluation protocol (`--eval-every`, `--eval-episodes`, evals.jsonl,
trulyppo_eval_return) on real short Hopper-v5 runs."""

from __future__ import annotations

import json
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families
from tests.cli_runner import run_in_process
from tests.conftest import free_port
from tests.smoke.test_train_inprocess import SMALL, read_jsonl, without_timing

from trulyppo.config import build_config
from trulyppo.envs import make_env
from trulyppo.normalize import normalize_obs
from trulyppo.policy import NumpyPolicy
from trulyppo_learner import checkpoint
from trulyppo_learner.core import policy_spec
from trulyppo_learner.evaluate import eval_seed
from trulyppo_learner.metrics import EVAL_EPISODES_TOTAL, EVAL_RETURN, LearnerMetrics
from trulyppo_learner.run import InProcessRuntime, train

STEPS = 4 * 2 * 256  # 4 updates of the SMALL batch (2 envs x 256 steps)
ANSWER_KEYS = ("update", "env_steps", "return", "length")


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("evals")
    out = {}
    for name, extra in {
        "every1": ["--eval-every", "1"],
        "every1_again": ["--eval-every", "1"],
        "every2x3": ["--eval-every", "2", "--eval-episodes", "3"],
        "none": [],
    }.items():
        out[name] = base / name
        # the command's own main() in this process: the same runs as `trulyppo train` (its
        # determinism as a process is test_train_inprocess's), without 4 s of start-up each
        res = run_in_process(
            "train", "--runtime", "inprocess", "--no-progress", "--metrics-port", "0",
            "--run-dir", str(out[name]), "--env", "Hopper-v5", "--total-steps", str(STEPS),
            "--seed", "5", *SMALL, *extra, cwd=base,
        )  # fmt: skip
        assert res.returncode == 0, res.stderr
    return out


def test_one_deterministic_episode_after_every_update(runs: dict[str, Path]) -> None:
    evals = read_jsonl(runs["every1"] / "evals.jsonl")
    assert [(e["update"], e["env_steps"]) for e in evals] == [(k, 512 * k) for k in range(1, 5)]
    for e in evals:
        assert set(e) == set(ANSWER_KEYS)
        assert 1 <= e["length"] <= 1000
        assert np.isfinite(e["return"])
    ups = read_jsonl(runs["every1"] / "updates.jsonl")
    assert [u["eval_return"] for u in ups] == [e["return"] for e in evals]
    assert all(u["eval_seconds"] > 0 for u in ups)


def test_eval_every_and_episodes(runs: dict[str, Path]) -> None:
    evals = read_jsonl(runs["every2x3"] / "evals.jsonl")
    assert [e["update"] for e in evals] == [2, 2, 2, 4, 4, 4]
    # the three episodes of one evaluation start from different seeds
    assert len({e["return"] for e in evals[:3]}) == 3
    assert (runs["none"] / "evals.jsonl").read_text() == ""


def test_evaluation_never_changes_training(runs: dict[str, Path]) -> None:
    def train_view(run: Path) -> list[dict]:
        drop = {"eval_return"}
        return [
            {k: v for k, v in r.items() if k not in drop}
            for r in without_timing(read_jsonl(run / "updates.jsonl"))
        ]

    assert train_view(runs["every1"]) == train_view(runs["none"])
    assert (runs["every1"] / "episodes.jsonl").read_text() == (
        runs["none"] / "episodes.jsonl"
    ).read_text()


def test_same_seed_same_evaluations(runs: dict[str, Path]) -> None:
    a = (runs["every1"] / "evals.jsonl").read_text()
    assert a
    assert a == (runs["every1_again"] / "evals.jsonl").read_text()


def test_last_evaluation_is_the_greedy_policy_of_the_final_checkpoint(
    runs: dict[str, Path],
) -> None:
    """An independent greedy rollout: the checkpoint's weights and the normaliser of its
    version, the mean action clipped to the bounds, the evaluation's episode seed."""
    _, st = checkpoint.load_latest(runs["every1"])
    cfg = build_config(
        {k: v for k, v in st["config"].items() if k != "surrogate_params"}, discrete=False
    )
    policy = NumpyPolicy(policy_spec(cfg), st["weights"])
    norm = st["norm_history"][str(st["policy_version"])]
    env = make_env("Hopper-v5")
    obs, _ = env.reset(seed=eval_seed(5, st["updates"], 1))
    total, n, done = 0.0, 0, False
    while not done:
        x = normalize_obs(np.asarray(obs, np.float64)[None], norm)
        mean, _ = policy.forward(x)
        a = np.clip(mean[0, :3], env.action_space.low, env.action_space.high)
        obs, r, term, trunc, _ = env.step(a)
        total, n, done = total + float(r), n + 1, bool(term or trunc)
    env.close()
    last = read_jsonl(runs["every1"] / "evals.jsonl")[-1]
    assert last["update"] == st["updates"] == 4
    assert last["length"] == n
    assert last["return"] == pytest.approx(total, rel=1e-9)


def test_eval_metrics_are_scraped(tmp_path: Path) -> None:
    cfg = build_config(
        {
            "env_id": "Hopper-v5",
            "total_steps": 1024,
            "steps_per_env": 256,
            "minibatches": 8,
            "epochs": 1,
            "eval_every": 1,
            "eval_episodes": 2,
            "runtime": "inprocess",
        }
    )
    with LearnerMetrics("m", cfg.surrogate, cfg.env_id) as m:
        port = m.serve("127.0.0.1", free_port())
        train(cfg, tmp_path, "m", InProcessRuntime(cfg, "m", m), progress=False, metrics=m)
        text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10).read()
    got = {
        s.name: s.value for f in text_string_to_metric_families(text.decode()) for s in f.samples
    }
    evals = [json.loads(line) for line in (tmp_path / "evals.jsonl").read_text().splitlines()]
    assert len(evals) == 4
    assert got[EVAL_EPISODES_TOTAL] == 4
    assert got[EVAL_RETURN] == pytest.approx(np.mean([e["return"] for e in evals[-2:]]))
