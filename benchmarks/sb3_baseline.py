"""Stable-Baselines3 PPO as an outside baseline, in the run-directory layout of
``trulyppo compare`` so its report puts SB3 in the same tables and figures.

Every (env, seed) trains SB3's PPO with the settings of trulyppo's paper preset (the ``ppo``
surrogate's preset for that env, read from ``trulyppo.config.build_config``): for the MuJoCo
tasks 2 envs (``make_vec_env`` + ``DummyVecEnv``) x 1024 steps = 2048 samples per update,
10 epochs of minibatches of 64, Adam 3e-4 (eps 1e-5), gamma 0.99, GAE 0.95, clip 0.2, value
clip 0.2, entropy 0, vf 0.5, grad-norm 0.5, separate 64x64 tanh policy and value MLPs,
orthogonal init, log-std 0 (HalfCheetah and Humanoid -1.34; Humanoid also gets the preset's
64 envs and minibatches of 1024), ``VecNormalize`` (observations and rewards, clip 10,
gamma 0.99), one torch/BLAS thread per run, CPU. Only Box-action (MuJoCo preset) envs.

Each run writes ``DIR/runs/<env>/sb3-ppo/seed-<k>/``:

- ``grid-run.yaml`` (and the same as ``config.yaml``, which ``trulyppo_learner.plot`` reads for
  the env and seed): label ``SB3 PPO``, variant/surrogate ``sb3-ppo``, env_id, seed, total_steps and
  every SB3 setting used (``sb3:``);
- ``episodes.jsonl``: every finished training episode, from SB3's ``Monitor`` (raw rewards):
  ``env_steps`` (``model.num_timesteps`` at the step it ended), ``return``, ``length``;
- ``evals.jsonl``: after EVERY rollout+update (the paper's protocol), one deterministic episode
  in a separate single env (``deterministic=True``, actions clipped to the bounds as SB3's
  ``predict`` does), observations normalised with a frozen copy of the training
  ``VecNormalize`` statistics, raw return, reset seed ``trulyppo_learner.evaluate.eval_seed(seed,
  update, 1)`` (as trulyppo's own evaluations): ``update, env_steps, return, length``;
- ``updates.jsonl``: per update ``update, env_steps, clip_fraction`` (SB3's
  ``train/clip_fraction``), ``kl_mean`` (``train/approx_kl``), ``entropy`` (minus
  ``train/entropy_loss``), ``explained_variance``, ``std``, the losses, ``wall_time``,
  ``collect_seconds``, ``update_seconds``, ``eval_seconds``, ``eval_return``; no ``ratio_max``
  / ``kl_max`` (SB3 does not compute them);
- ``train.log`` (the run's stdout/stderr) and ``DONE`` (``{"env_steps", "seconds"}``) at the end.

Rerunning the same command skips runs that have ``DONE``; an unfinished run directory is
deleted and the run starts over (SB3 runs are not resumed). ``--jobs`` runs at a time, each a
single-threaded subprocess of this script; SIGINT/SIGTERM terminate them. Then
``trulyppo compare --report-only --out DIR ...`` (or ``trulyppo_app.compare.write_report(DIR)``)
reports them beside trulyppo's runs.

How SB3's PPO differs from trulyppo's ``ppo`` with the same numbers:

- advantages are normalised per minibatch (trulyppo: over the whole batch);
- ``clip_range_vf`` clips the value prediction and takes the plain MSE of the clipped
  prediction, without PPO2's ``max(unclipped, clipped)``; and its value loss is the MSE without
  PPO2's 1/2, so ``vf_coef 0.5`` weighs it twice as much relative to the policy loss (it matters
  through the global grad-norm clip);
- it bootstraps a time-limit truncation with ``V(terminal observation)`` (as trulyppo's
  default ``bootstrap_truncation``; the authors' code does not);
- it clips the sampled actions to the bounds before ``env.step`` (as trulyppo's default
  ``clip_actions``; the authors' code does not);
- ``VecNormalize`` updates its observation statistics at every env step, during the rollout
  (trulyppo: once per update, the actors use the shipped statistics for the whole rollout);
- its diagnostics are means over the minibatches DURING the update (``clip_fraction`` over every
  minibatch of every epoch, pre-step; ``approx_kl`` = mean of ``(r - 1) - log r`` over the last
  epoch's minibatches; ``entropy`` over all minibatches; ``explained_variance`` of the
  pre-update values), while trulyppo's are of the final parameters over the whole batch: the
  diagnostics columns are indicative only.

Usage::

    python benchmarks/sb3_baseline.py --env Hopper-v5,Walker2d-v5 --seeds 3 \\
        [--seed-list 0,1,2] --total-steps 1000000 --out DIR [--jobs 2]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import yaml

LABEL = "SB3 PPO"
VARIANT = "sb3-ppo"
#: compare.py's layout names (repeated so that the worker process need not import trulyppo's
#: numpy-importing modules before its thread settings are in place; checked in main())
RUNS_DIR = "runs"
RUN_SPEC_FILE = "grid-run.yaml"
DONE_FILE = "DONE"
LOG_FILE = "train.log"
CONFIG_FILE = "config.yaml"
UPDATES_FILE = "updates.jsonl"
EPISODES_FILE = "episodes.jsonl"
EVALS_FILE = "evals.jsonl"
#: seconds between two status lines
STATUS_PERIOD = 60.0
#: seconds the stopped runs get to exit before they are killed
STOP_GRACE = 10.0
_SAFE = re.compile(r"[^A-Za-z0-9_.-]+")
_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


# --------------------------------------------------------------------------------------------
# settings
# --------------------------------------------------------------------------------------------
def sb3_settings(env_id: str, total_steps: int) -> dict[str, Any]:
    """SB3 settings equal to trulyppo's paper preset (the ``ppo`` surrogate) for ``env_id``."""
    from trulyppo.config import ConfigError, build_config
    from trulyppo.envs import probe_env

    try:
        info = probe_env(env_id)
    except Exception as e:  # trulyppo.errors.EnvError and gymnasium's own errors
        raise SystemExit(f"sb3_baseline: {env_id}: {e}") from None
    if info.action_kind != "box":
        raise SystemExit(
            f"sb3_baseline: {env_id}: only Box-action envs (the MuJoCo preset) are supported"
        )
    try:
        cfg = build_config(
            {"env_id": env_id, "surrogate": "ppo", "total_steps": total_steps},
            discrete=False,
        )
    except ConfigError as e:
        raise SystemExit(f"sb3_baseline: {env_id}: {e}") from None
    if cfg.anneal_lr or cfg.anneal_clip:
        raise SystemExit(f"sb3_baseline: {env_id}: annealed presets are not supported")
    return {
        "n_envs": cfg.num_envs,
        "vec_env_cls": "DummyVecEnv",
        "n_steps": cfg.steps_per_env,
        "batch_size": cfg.batch_size // cfg.minibatches,
        "n_epochs": cfg.epochs,
        "learning_rate": cfg.lr,
        "adam_eps": cfg.adam_eps,  # SB3's ActorCriticPolicy default for Adam is 1e-5 as well
        "gamma": cfg.gamma,
        "gae_lambda": cfg.gae_lambda,
        "clip_range": float(cfg.resolved_surrogate_params["epsilon"]),
        "clip_range_vf": cfg.value_clip,
        "normalize_advantage": True,
        "ent_coef": cfg.ent_coef,
        "vf_coef": cfg.vf_coef,
        "max_grad_norm": cfg.max_grad_norm,
        "net_arch": {"pi": list(cfg.hidden), "vf": list(cfg.hidden)},
        "activation_fn": "tanh",
        "ortho_init": True,
        "log_std_init": cfg.init_log_std,
        "vec_normalize": {
            "norm_obs": cfg.normalize_obs,
            "norm_reward": cfg.normalize_reward,
            "clip_obs": 10.0,
            "clip_reward": 10.0,
            "gamma": cfg.gamma,
        },
        "device": "cpu",
        "torch_threads": 1,
        "eval": "one deterministic episode after every update, frozen VecNormalize obs stats",
    }


def run_path(out: Path, env_id: str, seed: int) -> Path:
    return out / RUNS_DIR / _SAFE.sub("-", env_id) / VARIANT / f"seed-{seed}"


def run_spec(env_id: str, seed: int, total_steps: int, settings: dict[str, Any]) -> dict[str, Any]:
    from importlib.metadata import version

    return {
        "label": LABEL,
        "variant": VARIANT,
        "env_id": env_id,
        "surrogate": VARIANT,
        "seed": int(seed),
        "total_steps": int(total_steps),
        "sb3_version": version("stable-baselines3"),
        "sb3": settings,
    }


# --------------------------------------------------------------------------------------------
# one run (in its own subprocess: ``--_worker RUN_DIR``)
# --------------------------------------------------------------------------------------------
def _num(v: Any) -> float | None:
    """A finite float, or None (JSON has no NaN)."""
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def worker(run_dir: Path) -> int:
    """Train one run described by ``run_dir/grid-run.yaml``; writes its logs and DONE."""
    for var in _THREAD_VARS:
        os.environ[var] = "1"
    import gymnasium as gym
    import numpy as np
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize
    from torch import nn

    from trulyppo_learner.evaluate import eval_seed

    torch.set_num_threads(1)
    spec = yaml.safe_load((run_dir / RUN_SPEC_FILE).read_text())
    s: dict[str, Any] = spec["sb3"]
    env_id = str(spec["env_id"])
    seed = int(spec["seed"])
    total_steps = int(spec["total_steps"])
    vn: dict[str, Any] = s["vec_normalize"]
    t_start = time.perf_counter()

    venv = make_vec_env(env_id, n_envs=int(s["n_envs"]), seed=seed, vec_env_cls=DummyVecEnv)
    venv = VecNormalize(
        venv,
        norm_obs=bool(vn["norm_obs"]),
        norm_reward=bool(vn["norm_reward"]),
        clip_obs=float(vn["clip_obs"]),
        clip_reward=float(vn["clip_reward"]),
        gamma=float(vn["gamma"]),
    )
    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=int(s["n_steps"]),
        batch_size=int(s["batch_size"]),
        n_epochs=int(s["n_epochs"]),
        learning_rate=float(s["learning_rate"]),
        gamma=float(s["gamma"]),
        gae_lambda=float(s["gae_lambda"]),
        clip_range=float(s["clip_range"]),
        clip_range_vf=float(s["clip_range_vf"]),
        normalize_advantage=bool(s["normalize_advantage"]),
        ent_coef=float(s["ent_coef"]),
        vf_coef=float(s["vf_coef"]),
        max_grad_norm=float(s["max_grad_norm"]),
        policy_kwargs={
            "net_arch": {"pi": list(s["net_arch"]["pi"]), "vf": list(s["net_arch"]["vf"])},
            "activation_fn": nn.Tanh,
            "ortho_init": bool(s["ortho_init"]),
            "log_std_init": float(s["log_std_init"]),
            "optimizer_kwargs": {"eps": float(s["adam_eps"])},
        },
        device="cpu",
        seed=seed,
        verbose=0,
    )
    eval_env = gym.make(env_id)

    class Recorder(BaseCallback):
        """Writes episodes.jsonl per step, and per update (read at the next rollout's start or
        at the end of training, i.e. right after ``train()``) updates.jsonl + one evaluation."""

        def __init__(self, files: dict[str, IO[str]]) -> None:
            super().__init__()
            self.files = files
            self.updates = 0
            self.pending = False  # a rollout ended; its train() has run by the next hook
            self.t_rollout = time.perf_counter()
            self.t_rollout_end = self.t_rollout
            self.recent: list[float] = []

        def _write(self, name: str, rec: dict[str, Any]) -> None:
            self.files[name].write(json.dumps(rec) + "\n")

        def _on_rollout_start(self) -> None:
            if self.pending:
                self._record()
            self.t_rollout = time.perf_counter()

        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                ep = info.get("episode")
                if ep is not None:
                    ret = float(ep["r"])
                    self.recent = [*self.recent[-99:], ret]
                    self._write(
                        EPISODES_FILE,
                        {
                            "env_steps": int(self.num_timesteps),
                            "return": ret,
                            "length": int(ep["l"]),
                        },
                    )
            return True

        def _on_rollout_end(self) -> None:
            self.pending = True
            self.t_rollout_end = time.perf_counter()

        def _on_training_end(self) -> None:
            if self.pending:
                self._record()

        def _evaluate(self) -> tuple[float, int]:
            norm = self.model.get_vec_normalize_env()
            obs_norm = norm is not None and norm.norm_obs
            if obs_norm:
                assert norm is not None
                mean = np.array(norm.obs_rms.mean, dtype=np.float64)  # frozen copies
                denom = np.sqrt(np.array(norm.obs_rms.var, dtype=np.float64) + norm.epsilon)
                clip = float(norm.clip_obs)
            obs, _ = eval_env.reset(seed=eval_seed(seed, self.updates, 1))
            total, length, done = 0.0, 0, False
            while not done:
                x = np.asarray(obs, dtype=np.float64)
                if obs_norm:
                    x = np.clip((x - mean) / denom, -clip, clip)
                action, _ = self.model.predict(x.astype(np.float32), deterministic=True)
                obs, r, term, trunc, _ = eval_env.step(action)
                total += float(r)
                length += 1
                done = bool(term or trunc)
            return total, length

        def _record(self) -> None:
            self.pending = False
            t_trained = time.perf_counter()
            self.updates += 1
            vals = dict(self.logger.name_to_value)
            ev_ret, ev_len = self._evaluate()
            now = time.perf_counter()
            steps = int(self.num_timesteps)
            self._write(
                EVALS_FILE,
                {"update": self.updates, "env_steps": steps, "return": ev_ret, "length": ev_len},
            )
            ent_loss = _num(vals.get("train/entropy_loss"))
            rec: dict[str, Any] = {
                "update": self.updates,
                "env_steps": steps,
                "clip_fraction": _num(vals.get("train/clip_fraction")),
                "kl_mean": _num(vals.get("train/approx_kl")),
                "entropy": None if ent_loss is None else -ent_loss,
                "explained_variance": _num(vals.get("train/explained_variance")),
                "std": _num(vals.get("train/std")),
                "policy_loss": _num(vals.get("train/policy_gradient_loss")),
                "value_loss": _num(vals.get("train/value_loss")),
                "loss": _num(vals.get("train/loss")),
                "episode_return_mean": (
                    sum(self.recent) / len(self.recent) if self.recent else None
                ),
                "eval_return": ev_ret,
                "wall_time": now - t_start,
                "collect_seconds": self.t_rollout_end - self.t_rollout,
                "update_seconds": t_trained - self.t_rollout_end,
                "eval_seconds": now - t_trained,
            }
            self._write(UPDATES_FILE, {k: v for k, v in rec.items() if v is not None})
            for f in self.files.values():
                f.flush()
            if self.updates % 50 == 0 or steps >= total_steps:
                print(
                    f"update {self.updates}: {steps} steps, eval {ev_ret:.1f}, "
                    f"{steps / (now - t_start):,.0f} steps/s",
                    flush=True,
                )

    names = (EPISODES_FILE, EVALS_FILE, UPDATES_FILE)
    with contextlib.ExitStack() as stack:
        files = {n: stack.enter_context(open(run_dir / n, "w")) for n in names}
        print(f"training {env_id} seed {seed} for {total_steps} steps", flush=True)
        recorder = Recorder(files)
        model.learn(total_timesteps=total_steps, callback=recorder)
    eval_env.close()
    venv.close()
    seconds = time.perf_counter() - t_start
    steps = int(model.num_timesteps)
    n_updates = recorder.updates
    n_evals = len((run_dir / EVALS_FILE).read_text().splitlines())
    if n_evals != n_updates:
        print(f"error: {n_evals} evaluations for {n_updates} updates", flush=True)
        return 1
    if steps < total_steps:
        print(f"error: stopped at {steps} < {total_steps} steps", flush=True)
        return 1
    (run_dir / DONE_FILE).write_text(json.dumps({"env_steps": steps, "seconds": seconds}) + "\n")
    print(f"done: {steps} steps, {n_updates} updates in {seconds:.1f} s", flush=True)
    return 0


# --------------------------------------------------------------------------------------------
# the grid
# --------------------------------------------------------------------------------------------
@dataclass
class _Job:
    env_id: str
    seed: int
    path: Path
    proc: subprocess.Popen[bytes]
    log: IO[bytes]
    started: float


def _hms(seconds: float) -> str:
    s = int(seconds)
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def _last_env_steps(path: Path) -> int:
    try:
        lines = (path / UPDATES_FILE).read_text().splitlines()
    except OSError:
        return 0
    for line in reversed(lines):
        try:
            return int(json.loads(line)["env_steps"])
        except (ValueError, KeyError, TypeError):
            continue
    return 0


def _child_env() -> dict[str, str]:
    env = dict(os.environ)
    env.update(dict.fromkeys(_THREAD_VARS, "1"))
    env["PYTHONUNBUFFERED"] = "1"
    return env


def run_all(
    out: Path, envs: list[str], seeds: list[int], total_steps: int, jobs: int
) -> tuple[int, int, bool]:
    """Run every unfinished (env, seed), ``jobs`` at a time. Returns (done, failed, stopped)."""
    settings = {env_id: sb3_settings(env_id, total_steps) for env_id in envs}
    plans = [(env_id, seed, run_path(out, env_id, seed)) for seed in seeds for env_id in envs]
    queue = [p for p in plans if not (p[2] / DONE_FILE).is_file()]
    finished = len(plans) - len(queue)
    print(
        f"[sb3] {len(plans)} runs: {finished} finished before, {len(queue)} to run, "
        f"{jobs} at a time",
        flush=True,
    )
    running: list[_Job] = []
    failed = 0
    stop: list[int] = []

    def on_signal(signum: int, _frame: Any) -> None:
        stop.append(signum)

    old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    last_status = time.monotonic()
    try:
        while (queue or running) and not stop:
            while queue and len(running) < jobs and not stop:
                env_id, seed, path = queue.pop(0)
                if path.exists():  # an unfinished earlier attempt: start over
                    shutil.rmtree(path)
                path.mkdir(parents=True)
                spec = run_spec(env_id, seed, total_steps, settings[env_id])
                text = yaml.safe_dump(spec, sort_keys=False)
                (path / RUN_SPEC_FILE).write_text(text)
                (path / CONFIG_FILE).write_text(text)
                cmd = [sys.executable, str(Path(__file__).resolve()), "--_worker", str(path)]
                log = open(path / LOG_FILE, "ab")  # noqa: SIM115
                log.write(f"$ {' '.join(cmd)}\n".encode())
                log.flush()
                proc = subprocess.Popen(
                    cmd,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    stdin=subprocess.DEVNULL,
                    env=_child_env(),
                )
                running.append(_Job(env_id, seed, path, proc, log, time.monotonic()))
                print(f"[sb3] start {env_id} seed {seed}", flush=True)
            time.sleep(0.5)
            for job in list(running):
                rc = job.proc.poll()
                if rc is None:
                    continue
                running.remove(job)
                job.log.close()
                took = time.monotonic() - job.started
                if rc == 0 and (job.path / DONE_FILE).is_file():
                    finished += 1
                    steps = _last_env_steps(job.path)
                    print(
                        f"[sb3] done  {job.env_id} seed {job.seed} in {_hms(took)} "
                        f"({steps / max(took, 1e-9):,.0f} steps/s); "
                        f"{finished}/{len(plans)} runs done",
                        flush=True,
                    )
                else:
                    failed += 1
                    print(
                        f"[sb3] FAILED {job.env_id} seed {job.seed} (exit {rc}); "
                        f"see {job.path / LOG_FILE}",
                        flush=True,
                    )
            now = time.monotonic()
            if now - last_status >= STATUS_PERIOD and running:
                last_status = now
                live = ", ".join(
                    f"{j.env_id} s{j.seed} {_last_env_steps(j.path):,}/{total_steps:,}"
                    for j in running
                )
                print(
                    f"[sb3] {finished}/{len(plans)} runs done, {len(queue)} queued, "
                    f"{failed} failed; running: {live}",
                    flush=True,
                )
    finally:
        from trulyppo_app.compare import stop_processes

        stop_processes([(job.proc, job.log) for job in running], STOP_GRACE)
        for sig, handler in old.items():
            signal.signal(sig, handler)
    if stop:
        print(
            f"[sb3] stopped by signal {stop[0]}: {len(running)} runs interrupted (they start "
            "over on the next invocation)",
            flush=True,
        )
    return finished, failed, bool(stop)


def _parse_list(text: str) -> list[str]:
    return [x.strip() for x in text.split(",") if x.strip()]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description="SB3 PPO baseline runs in the layout of `trulyppo compare`",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--env", default="Hopper-v5", help="comma-separated Gymnasium env ids")
    p.add_argument("--seeds", type=int, default=3, help="seeds 0..N-1")
    p.add_argument(
        "--seed-list", default=None, help="explicit comma-separated seeds (overrides --seeds)"
    )
    p.add_argument("--total-steps", type=int, default=1_000_000, help="env steps per run")
    p.add_argument("--out", type=Path, default=None, help="the compare output directory")
    p.add_argument("--jobs", type=int, default=1, help="runs at a time (one core each)")
    p.add_argument("--_worker", dest="worker", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        return worker(Path(args.worker))

    from trulyppo_app import compare

    assert (compare.RUNS_DIR, compare.RUN_SPEC_FILE, compare.DONE_FILE, compare.LOG_FILE) == (
        RUNS_DIR,
        RUN_SPEC_FILE,
        DONE_FILE,
        LOG_FILE,
    ), "trulyppo_app.compare's layout changed"
    if args.out is None:
        p.error("--out DIR is required")
    envs = _parse_list(args.env)
    if not envs:
        p.error("--env: no environment given")
    if args.seed_list is not None:
        try:
            seeds = [int(x) for x in _parse_list(args.seed_list)]
        except ValueError:
            p.error(f"--seed-list must be integers, got {args.seed_list!r}")
    else:
        seeds = list(range(args.seeds))
    if not seeds or any(s < 0 for s in seeds):
        p.error("need at least one seed, all >= 0")
    if len(set(seeds)) != len(seeds):
        p.error("a seed is given twice")
    if args.total_steps <= 0:
        p.error("--total-steps must be > 0")
    if args.jobs < 1:
        p.error("--jobs must be >= 1")
    _, failed, stopped = run_all(args.out, envs, seeds, args.total_steps, args.jobs)
    if not stopped and not failed:
        print(
            f"[sb3] report: trulyppo compare --report-only --out {args.out} ... "
            f"(or trulyppo_app.compare.write_report(Path({str(args.out)!r})))",
            flush=True,
        )
    return 130 if stopped else (1 if failed else 0)


if __name__ == "__main__":
    sys.exit(main())
