"""Atari learns (issue 13, slow tier): Breakout with the paper's Atari preset through the whole
service (`trulyppo train`: Ray actors, Zenoh, the CNN learner), on a budget a 2-core machine
runs in ~25 minutes, must clearly beat a random policy measured here on the same env and
wrappers: the mean raw score of the last 30 games >= 2x random's and >= random + 1.5, and
>= 1.5x the first 30 games'.

The surrogate is ppo, the algorithm Stable-Baselines3's PPO runs, so the run reads beside
``benchmarks/sb3_atari.py`` on the same budget (its reference run: 4.90 over the last 30 games
at 200k steps, random 1.53). truly-ppo on the same budget: 3.37 (the issue's closing note).

The budget is 200k env steps (the preset's 10M is ~18 h here); lr, epsilon/delta and the value
clip anneal over the budget as they would over 10M. The run directory is kept under pytest's
basetemp (``--basetemp DIR`` to find it: its episodes.jsonl is the learning curve).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from tests.cli_runner import run_process

from trulyppo.atari import GAME_EPISODE
from trulyppo.envs import make_env

pytestmark = [pytest.mark.slow, pytest.mark.timeout(4 * 3600)]

ENV = "ALE/Breakout-v5"
BUDGET = 200_000
SURROGATE = "ppo"
#: the last this many games are the trained policy's score
LAST_GAMES = 30


def random_scores(games: int, seed: int = 123) -> list[float]:
    """Raw full-game scores of uniformly random actions, through the training wrappers."""
    env = make_env(ENV)
    rng = np.random.default_rng(seed)
    out: list[float] = []
    env.reset(seed=seed)
    for _ in range(games * 20_000):  # bounded: a random Breakout game is ~200 steps
        _, _, term, trunc, info = env.step(int(rng.integers(env.action_space.n)))
        if GAME_EPISODE in info:
            out.append(float(info[GAME_EPISODE]["r"]))
            if len(out) == games:
                break
        if term or trunc:
            env.reset()
    env.close()
    assert len(out) == games
    return out


def test_breakout_beats_random_clearly(tmp_path: Path) -> None:
    run_dir = tmp_path / f"breakout-{SURROGATE}"
    args = [
        "train", "--env", ENV, "--surrogate", SURROGATE, "--total-steps", str(BUDGET),
        "--seed", "0", "--run-dir", str(run_dir), "--metrics-port", "0",
        "--checkpoint-every", "50",
    ]  # fmt: skip
    proc = run_process(*args, cwd=tmp_path, timeout=4 * 3600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    games = [json.loads(x) for x in (run_dir / "episodes.jsonl").read_text().splitlines()]
    scores = [g["return"] for g in games]
    assert len(scores) >= 2 * LAST_GAMES, len(scores)
    first, last = np.mean(scores[:LAST_GAMES]), np.mean(scores[-LAST_GAMES:])
    rand = np.mean(random_scores(LAST_GAMES))
    curve = [
        (g["env_steps"], round(float(np.mean(scores[max(0, i - 29) : i + 1])), 2))
        for i, g in enumerate(games)
        if i % 50 == 0
    ]
    msg = f"random {rand:.2f}, first {first:.2f}, last {last:.2f}; curve {curve}"
    print(msg)
    assert last >= 2.0 * rand, msg
    assert last >= rand + 1.5, msg
    assert last >= 1.5 * first, msg
