"""Stable-Baselines3 PPO (``CnnPolicy``) on an ALE game with the paper's Atari configuration:
the outside baseline of ``bench_atari.py`` (throughput) and a learning curve to plot beside a
trulyppo Atari run's ``RUN_DIR/episodes.jsonl``.

The env (:func:`make_env`): ``make_atari_env(env_id, n_envs=8, seed=seed)`` (a ``DummyVecEnv``:
the 8 envs are stepped one after the other in this process) + ``VecFrameStack(n_stack=4)``.
SB3's ``AtariWrapper`` is OpenAI baselines' preprocessing: up to 30 random no-ops at reset, the
action repeated for 4 frames with the pixel-wise max of the last two, episodic life (a life
loss ends the learner's episode), FIRE on reset, 84x84 grayscale, reward clipped to its sign.
``PPO`` adds ``VecTransposeImage`` (channel-first ``(4, 84, 84)`` uint8) and ``CnnPolicy``
scales by 1/255: Nature CNN shared by the policy and value heads, orthogonal init, Adam eps 1e-5.

Frame skipping of ``ALE/<Game>-v5`` ids: SB3 does nothing about it. ``make_atari_env`` hands
``env_kwargs`` to ``gym.make`` unchanged and ``AtariWrapper``'s ``MaxAndSkipEnv`` always repeats
the action ``frame_skip=4`` times (its docstring asks for ``*NoFrameskip-v4`` ids); a v5 id,
registered with ``frameskip=4``, would then move 16 frames per agent step without the max-pool
over the last two. So v5 ids are made with ``env_kwargs={"frameskip": 1}`` (the skipping is the
wrapper's) and keep v5's other defaults, as ``trulyppo.atari`` makes them: sticky actions
(``repeat_action_probability=0.25``), the minimal action set, the 108000-frame limit.
``<Game>NoFrameskip-v4`` ids (the paper's baselines setting, no sticky actions) are made as
registered. ``ale_py`` is registered with gymnasium here (gymnasium 1.x needs it).

PPO (:data:`SETTINGS`): 8 envs x ``n_steps=128`` = 1024 samples per update, ``n_epochs=4`` x
4 minibatches (``batch_size=256``), learning rate linear 2.5e-4 -> 0 and ``clip_range`` linear
0.1 -> 0 over the run (SB3's ``LinearSchedule`` of ``progress_remaining``), ``ent_coef=0.01``,
``vf_coef=0.5``, ``gamma=0.99``, ``gae_lambda=0.95``, ``max_grad_norm=0.5``, CPU, one torch and
BLAS thread. How it differs from trulyppo's ``ppo`` Atari preset with the same numbers:

- no value clipping by default (SB3's default, and RL Zoo's Atari setting); the preset clips the
  value at 0.1, annealed. ``--value-clip 0.1`` gives SB3's ``clip_range_vf`` the same linear
  schedule, but SB3 takes the plain MSE of the clipped prediction, not PPO2's
  ``max(unclipped, clipped)``; and its value loss has no 1/2 (``vf_coef`` weighs it twice);
- advantages are normalised per minibatch (trulyppo: over the batch);
- no reward scaling on top of the sign clip (the Atari preset has none either);
- SB3 computes the annealing fraction after each rollout, so the first update already runs at
  ``(1 - 1024/steps)`` of the initial rates (baselines: the full rate).

Outputs:

1. throughput: env steps/s in steady state, the first ``--warmup`` iterations (rollout +
   update: imports are before, torch's first passes inside) excluded, from the wall clock at
   every iteration end (as ``bench_train.py``'s SB3 worker); also the seconds of ``train()``
   (the update of 1024 samples) and of ``collect_rollouts()`` per iteration;
2. a learning curve (``--episodes-out FILE``): one JSON line per finished GAME, the fields of
   trulyppo's episodes.jsonl (``trulyppo_learner.records.EpisodeRecord``): ``env_steps``
   (``model.num_timesteps`` at the step the game ended: every env's steps so far, the step's
   own included, as trulyppo counts), ``return`` (the game's raw score: SB3's ``Monitor`` sits
   under the ``AtariWrapper``, so it sees unclipped rewards and the real game over, not the
   life losses) and ``length`` (the agent steps of the game, counted here per env: ``Monitor``'s
   own ``l`` counts raw frames, no-op starts included). trulyppo's ``length`` (like baselines'
   Monitor) also counts the hidden steps of the resets after a life loss (a NOOP, FIRE and
   action 2: 2 at the game's start, 3 after each life lost but the last, so 14 more per 5-life
   Breakout game); the returns are the same quantity.

Usage::

    python benchmarks/sb3_atari.py --env ALE/Breakout-v5 --steps 20480 --seed 0 \\
        [--episodes-out FILE] [--json [FILE]] [--warmup 2] [--value-clip 0.1]

``--json`` alone prints the result as JSON on stdout (instead of the summary); ``--json FILE``
writes it there. As a module (``benchmarks/`` on ``sys.path``): :func:`train`, :func:`make_env`,
:func:`make_model`.
"""

from __future__ import annotations

import time

T_START = time.time()  # before the heavy imports: start-up includes them

import _common as C  # first: pins BLAS threads  # isort: skip  # noqa: E402

import argparse  # noqa: E402
import contextlib  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import IO, Any  # noqa: E402

N_ENVS = 8
N_STEPS = 128
N_STACK = 4
#: the PPO settings (schedules as (start, end) of a linear anneal over the run)
SETTINGS: dict[str, Any] = {
    "policy": "CnnPolicy",
    "n_envs": N_ENVS,
    "vec_env_cls": "DummyVecEnv",
    "frame_stack": N_STACK,
    "n_steps": N_STEPS,
    "batch_size": 256,
    "n_epochs": 4,
    "learning_rate": (2.5e-4, 0.0),
    "clip_range": (0.1, 0.0),
    "clip_range_vf": None,
    "ent_coef": 0.01,
    "vf_coef": 0.5,
    "gamma": 0.99,
    "gae_lambda": 0.95,
    "max_grad_norm": 0.5,
    "normalize_advantage": True,
    "device": "cpu",
    "torch_threads": 1,
}
BATCH = N_ENVS * N_STEPS


def env_kwargs(env_id: str) -> dict[str, Any]:
    """``gym.make`` keywords: v5 ids without their own frame skip (the wrapper skips 4)."""
    return {"frameskip": 1} if env_id.startswith("ALE/") else {}


def make_env(env_id: str, n_envs: int = N_ENVS, seed: int = 0) -> Any:
    """The preprocessed, 4-frame-stacked VecEnv (see the module docstring)."""
    import ale_py
    import gymnasium as gym
    from stable_baselines3.common.env_util import make_atari_env
    from stable_baselines3.common.vec_env import VecFrameStack

    gym.register_envs(ale_py)
    venv = make_atari_env(env_id, n_envs=n_envs, seed=seed, env_kwargs=env_kwargs(env_id))
    return VecFrameStack(venv, n_stack=N_STACK)


def make_model(venv: Any, seed: int = 0, value_clip: float | None = None) -> Any:
    """SB3 PPO with :data:`SETTINGS` on ``venv`` (``value_clip``: ``clip_range_vf``, annealed
    linearly to 0 like ``clip_range``; None: no value clipping)."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.utils import LinearSchedule

    torch.set_num_threads(int(SETTINGS["torch_threads"]))
    s = SETTINGS
    return PPO(
        str(s["policy"]),
        venv,
        n_steps=int(s["n_steps"]),
        batch_size=int(s["batch_size"]),
        n_epochs=int(s["n_epochs"]),
        learning_rate=LinearSchedule(*s["learning_rate"], end_fraction=1.0),
        clip_range=LinearSchedule(*s["clip_range"], end_fraction=1.0),
        clip_range_vf=(
            None if value_clip is None else LinearSchedule(value_clip, 0.0, end_fraction=1.0)
        ),
        ent_coef=float(s["ent_coef"]),
        vf_coef=float(s["vf_coef"]),
        gamma=float(s["gamma"]),
        gae_lambda=float(s["gae_lambda"]),
        max_grad_norm=float(s["max_grad_norm"]),
        normalize_advantage=bool(s["normalize_advantage"]),
        device=str(s["device"]),
        seed=seed,
        verbose=0,
    )


def _recorder(episodes: IO[str] | None, n_envs: int) -> Any:
    from stable_baselines3.common.callbacks import BaseCallback

    class Recorder(BaseCallback):
        """Wall clock (``time.time()``) at every rollout start / end and at the end of
        training; every finished game (Monitor's ``info["episode"]``) as a JSON line."""

        def __init__(self) -> None:
            super().__init__()
            self.rollout_start: list[float] = []
            self.rollout_end: list[float] = []
            self.end = math.nan
            self.steps = [0] * n_envs  # agent steps of each env's current game
            self.games: list[tuple[int, float, int]] = []

        def _on_rollout_start(self) -> None:
            self.rollout_start.append(time.time())

        def _on_step(self) -> bool:
            for i, info in enumerate(self.locals["infos"]):
                self.steps[i] += 1
                ep = info.get("episode")
                if ep is not None:
                    rec = (int(self.num_timesteps), float(ep["r"]), self.steps[i])
                    self.steps[i] = 0
                    self.games.append(rec)
                    if episodes is not None:
                        line = {"env_steps": rec[0], "return": rec[1], "length": rec[2]}
                        episodes.write(json.dumps(line) + "\n")
            return True

        def _on_rollout_end(self) -> None:
            self.rollout_end.append(time.time())
            if episodes is not None:
                episodes.flush()

        def _on_training_end(self) -> None:
            self.end = time.time()

    return Recorder()


def train(
    env_id: str,
    steps: int,
    seed: int = 0,
    episodes_out: str | Path | None = None,
    warmup: int = 2,
    value_clip: float | None = None,
) -> dict[str, Any]:
    """Train for ``steps`` env steps; the throughput figures (see the module docstring), the
    iteration marks and the games. ``episodes_out``: the learning curve's JSONL file."""
    from importlib.metadata import version

    venv = make_env(env_id, N_ENVS, seed)
    model = make_model(venv, seed, value_clip)
    t_setup = time.time()
    with open(episodes_out, "w") if episodes_out else contextlib.nullcontext() as f:
        rec = _recorder(f, N_ENVS)
        t_learn = time.time()
        model.learn(total_timesteps=steps, callback=rec)
    venv.close()
    # iteration i ends when rollout i+1 starts (or at the end of training)
    ends = [*rec.rollout_start[1:], rec.end]
    update_s = [e - r for e, r in zip(ends, rec.rollout_end, strict=True)]
    collect_s = [e - s for s, e in zip(rec.rollout_start, rec.rollout_end, strict=True)]
    cum = [(i + 1) * BATCH for i in range(len(ends))]
    w = max(1, min(warmup, len(ends) - 1))
    sps, dt, n = C.steady_state(ends, cum, w)
    last = [r for _, r, _ in rec.games[-10:]]
    return {
        "system": "sb3",
        "env_id": env_id,
        "seed": seed,
        "steps": steps,
        "settings": {**SETTINGS, "clip_range_vf": value_clip, "env_kwargs": env_kwargs(env_id)},
        "sb3_version": version("stable-baselines3"),
        "t_start": T_START,
        "t_setup": t_setup,
        "t_learn": t_learn,
        "iteration_end": ends,
        "steps_per_iteration": BATCH,
        "collect_s": collect_s,
        "update_s": update_s,
        "num_timesteps": int(model.num_timesteps),
        "warmup": w,
        "steady_sps": sps,
        "steady_seconds": dt,
        "steady_updates": n,
        "startup_s": ends[w - 1] - T_START if ends else math.nan,
        "wall_s": rec.end - T_START,
        "update_s_median": C.median(update_s[w:]),
        "collect_s_median": C.median(collect_s[w:]),
        "games": len(rec.games),
        "return_last10_mean": sum(last) / len(last) if last else math.nan,
        "episodes_out": str(episodes_out) if episodes_out else None,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="ALE/Breakout-v5", help="ALE/<Game>-v5 or <Game>NoFrameskip-v4")
    p.add_argument("--steps", type=int, default=20480, help="env steps (all 8 envs together)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episodes-out", metavar="FILE", default=None, help="games as JSON lines")
    p.add_argument(
        "--json",
        metavar="FILE",
        nargs="?",
        const="-",
        default=None,
        help="the result as JSON: to FILE, or alone on stdout instead of the summary",
    )
    p.add_argument("--warmup", type=int, default=2, help="iterations excluded as start-up")
    p.add_argument(
        "--value-clip",
        type=float,
        default=None,
        help="clip_range_vf, annealed to 0 (default: none)",
    )
    args = p.parse_args(argv)
    if args.steps < 2 * BATCH:
        p.error(f"--steps must be >= {2 * BATCH} (two iterations: one warm-up, one measured)")
    if args.warmup < 1:
        p.error("--warmup must be >= 1")
    res = train(args.env, args.steps, args.seed, args.episodes_out, args.warmup, args.value_clip)
    if args.json == "-":  # write_json's NaN -> null and meta, on stdout
        print(json.dumps(C._jsonable({**res, "meta": C.meta()}), indent=2))
        return 0
    C.write_json(args.json, res)
    print(
        f"SB3 PPO CnnPolicy {args.env} seed {args.seed}: {res['num_timesteps']} env steps in "
        f"{res['wall_s']:.1f} s (start-up to the end of iteration {res['warmup']}: "
        f"{res['startup_s']:.1f} s)\n"
        f"  steady {C.fmt(res['steady_sps'])} env steps/s over {res['steady_updates']} "
        f"iterations; per iteration of {BATCH} samples: update (train) "
        f"{C.fmt(res['update_s_median'], '.3f')} s, collect "
        f"{C.fmt(res['collect_s_median'], '.3f')} s"
        f"\n  {res['games']} full games, mean raw score of the last 10: "
        f"{C.fmt(res['return_last10_mean'], '.1f')} ({C.load_str()})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
