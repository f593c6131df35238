"""Short real training runs with ``--runtime inprocess``: run-dir outputs, determinism, eval.

The Hopper smoke run uses the paper's MuJoCo config (2 envs x 1024 steps, 10 epochs x 32
minibatches) for two updates; the other runs use small batches via flags.
"""

from __future__ import annotations

import json
import math
import re
import subprocess
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import yaml
from tests.cli_runner import run_process

from trulyppo.config import DISCRETE_PRESET, DISCRETE_SURROGATE_OVERRIDES, TrainConfig
from trulyppo.normalize import normalize_obs
from trulyppo.surrogates import SURROGATES
from trulyppo_app.cli import main as cli_main
from trulyppo_learner import checkpoint
from trulyppo_learner.evaluate import load_policy

REQUIRED_FIELDS = (
    "update",
    "env_steps",
    "wall_time",
    "sps",
    "ratio_max",
    "ratio_min",
    "ratio_mean",
    "clip_fraction",
    "kl_max",
    "kl_mean",
    "trust_region_fraction",
    "not_improved_fraction",
    "entropy",
    "explained_variance",
    "policy_loss",
    "value_loss",
    "episode_return_mean",
    "policy_lag_max",
    "policy_lag_mean",
)
TIMING_FIELDS = {"wall_time", "sps", "update_seconds", "collect_seconds", "eval_seconds"}
#: small batch for the runs that do not need the paper's config
SMALL = ["--steps-per-env", "256", "--minibatches", "8", "--epochs", "2"]
#: no /metrics server (the default port would collide between parallel runs)
NO_METRICS = ["--metrics-port", "0"]
RETURN_RE = re.compile(r"return (-?\d+\.\d+) \+- (\d+\.\d+) over (\d+) episodes")


def run_cli(*args: str, cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    proc = run_process(*args, cwd=cwd, timeout=timeout)
    assert proc.returncode == 0, f"trulyppo {' '.join(args)} failed:\n{proc.stderr}"
    assert "Traceback" not in proc.stderr
    return proc


def train_cli(run_dir: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return run_cli(
        "train",
        "--runtime",
        "inprocess",
        "--no-progress",
        *NO_METRICS,
        "--run-dir",
        str(run_dir),
        *args,
        cwd=run_dir.parent,
    )


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def without_timing(recs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: v for k, v in r.items() if k not in TIMING_FIELDS} for r in recs]


def is_finite(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


# ------------------------------------------------------------------------------------------------
# Hopper-v5, the paper's config, 2 updates
# ------------------------------------------------------------------------------------------------
HOPPER_STEPS = 4096


@pytest.fixture(scope="module")
def hopper_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run_dir = tmp_path_factory.mktemp("hopper") / "run"
    train_cli(
        run_dir,
        "--env",
        "Hopper-v5",
        "--total-steps",
        str(HOPPER_STEPS),
        "--seed",
        "3",
        "--delta",
        "0.025",
        "--keep-checkpoints",
        "2",
        "--checkpoint-every",
        "1",
    )
    return run_dir


def test_hopper_config_yaml_matches_flags(hopper_run: Path):
    data = yaml.safe_load((hopper_run / "config.yaml").read_text())
    cfg = TrainConfig.from_mapping(data)  # loadable, valid
    assert cfg.env_id == "Hopper-v5"
    assert cfg.total_steps == HOPPER_STEPS
    assert cfg.seed == 3
    assert cfg.runtime == "inprocess"
    assert cfg.keep_checkpoints == 2
    assert cfg.checkpoint_every == 1
    assert cfg.surrogate == "truly-ppo"
    assert cfg.surrogate_params == {"delta": 0.025, "alpha": 5.0}  # flag + preset
    # the paper's MuJoCo preset for everything not given
    assert (cfg.actors, cfg.envs_per_actor, cfg.steps_per_env) == (2, 1, 1024)
    assert (cfg.epochs, cfg.minibatches, cfg.lr, cfg.adam_eps) == (10, 32, 3e-4, 1e-5)
    assert (cfg.gamma, cfg.gae_lambda, cfg.max_grad_norm, cfg.ent_coef) == (0.99, 0.95, 0.5, 0.0)
    assert cfg.hidden == (64, 64)
    assert cfg.init_log_std == 0.0


def test_hopper_updates_jsonl(hopper_run: Path):
    recs = read_jsonl(hopper_run / "updates.jsonl")
    assert [r["update"] for r in recs] == [1, 2]
    assert [r["env_steps"] for r in recs] == [2048, 4096]
    for r in recs:
        missing = [k for k in REQUIRED_FIELDS if k not in r]
        assert not missing, f"update {r.get('update')}: missing fields {missing}"
        bad = [k for k in REQUIRED_FIELDS if not is_finite(r[k])]
        assert not bad, f"update {r['update']}: non-finite {[(k, r[k]) for k in bad]}"
        assert "beta" not in r  # only ppo-penalty writes beta
        # pi_old == pi_new on the first minibatch (observations normalised as when sampled)
        assert r["first_minibatch_ratio_dev"] < 1e-5, r["first_minibatch_ratio_dev"]
        assert r["first_minibatch_kl_max"] < 1e-6, r["first_minibatch_kl_max"]
        assert r["ratio_min"] <= r["ratio_mean"] <= r["ratio_max"]
        assert 0.0 <= r["kl_mean"] <= r["kl_max"]
        for k in ("clip_fraction", "trust_region_fraction", "not_improved_fraction"):
            assert 0.0 <= r[k] <= 1.0, (k, r[k])
        assert r["policy_lag_max"] == r["policy_lag_mean"] == 0.0  # sync
        assert r["wall_time"] > 0
        assert r["sps"] > 0
    assert recs[0]["wall_time"] < recs[1]["wall_time"]


def test_hopper_episodes_jsonl(hopper_run: Path):
    eps = read_jsonl(hopper_run / "episodes.jsonl")
    assert len(eps) > 10  # an untrained Hopper falls within a few dozen steps
    steps = [e["env_steps"] for e in eps]
    assert steps == sorted(steps)
    for e in eps:
        assert set(e) == {"env_steps", "return", "length"}
        assert isinstance(e["env_steps"], int)
        assert 0 < e["env_steps"] <= HOPPER_STEPS
        assert isinstance(e["length"], int)
        assert 1 <= e["length"] <= 1000
        assert is_finite(e["return"])
    recs = read_jsonl(hopper_run / "updates.jsonl")
    last10 = [e["return"] for e in eps[-10:]]
    assert recs[-1]["episode_return_mean"] == pytest.approx(np.mean(last10))
    assert recs[-1]["episodes"] == len(eps)


def test_hopper_checkpoint(hopper_run: Path):
    paths = checkpoint.list_checkpoints(hopper_run)
    assert [p.name for p in paths] == ["ckpt-00000001.pt", "ckpt-00000002.pt"]
    path, st = checkpoint.load_latest(hopper_run)
    assert path.name == "ckpt-00000002.pt"
    assert st["updates"] == 2
    assert st["env_steps"] == HOPPER_STEPS
    assert st["policy_version"] == 2
    assert st["config"]["seed"] == 3


# --- eval ---------------------------------------------------------------------------------------
def _manual_mean_action(st: dict[str, Any], obs: np.ndarray) -> np.ndarray:
    """The policy mean from the checkpoint's raw weights and saved normaliser, by hand."""
    rms = st["obs_rms"]
    x = np.clip((obs - rms["mean"]) / np.sqrt(rms["var"] + 1e-8), -10.0, 10.0)
    w = st["weights"]
    h = x.astype(w["pi.0.weight"].dtype)
    for i in (0, 2):
        h = np.tanh(h @ np.ascontiguousarray(w[f"pi.{i}.weight"].T) + w[f"pi.{i}.bias"])
    return h @ np.ascontiguousarray(w["pi.4.weight"].T) + w["pi.4.bias"]


def _manual_eval(st: dict[str, Any], episodes: int, seed: int) -> list[float]:
    """evaluate()'s protocol (mean action, clipped, env seeds seed+k), written out by hand."""
    env = gym.make(st["config"]["env_id"])
    low, high = env.action_space.low, env.action_space.high
    out = []
    try:
        for k in range(episodes):
            obs, _ = env.reset(seed=seed + k)
            total, done = 0.0, False
            while not done:
                a = _manual_mean_action(st, np.asarray(obs, np.float64).reshape(1, -1))[0]
                obs, r, term, trunc, _ = env.step(np.clip(a, low, high))
                total += float(r)
                done = bool(term or trunc)
            out.append(total)
    finally:
        env.close()
    return out


def test_eval_prints_mean_std_and_is_deterministic(hopper_run: Path):
    args = ("eval", "--run-dir", str(hopper_run), "--episodes", "2")
    first = run_cli(*args, cwd=hopper_run.parent).stdout
    second = run_cli(*args, cwd=hopper_run.parent).stdout
    m = RETURN_RE.search(first)
    assert m, first
    assert int(m.group(3)) == 2
    assert "Hopper-v5" in first
    assert first == second, "deterministic evaluation printed different results"
    # the printed returns are the manual evaluation from the checkpoint (saved normaliser)
    _, st = checkpoint.load_latest(hopper_run)
    rets = _manual_eval(st, 2, seed=10_000)  # the CLI's default eval seed
    assert float(m.group(1)) == pytest.approx(np.mean(rets), abs=0.006)
    assert float(m.group(2)) == pytest.approx(np.std(rets), abs=0.006)


def test_load_policy_uses_saved_normaliser(hopper_run: Path):
    policy, norm, cfg, version = load_policy(hopper_run)
    _, st = checkpoint.load_latest(hopper_run)
    assert version == st["policy_version"] == 2
    assert cfg["env_id"] == "Hopper-v5"
    assert norm is not None
    # the normaliser of the final version is the one the learner holds at save time
    np.testing.assert_array_equal(norm["mean"], st["obs_rms"]["mean"])
    np.testing.assert_array_equal(norm["var"], st["obs_rms"]["var"])
    # ... and it is far from the identity, so using it or not changes the actions
    assert np.abs(norm["mean"]).max() > 0.05
    assert np.abs(norm["var"] - 1.0).max() > 0.05
    rng = np.random.default_rng(7)
    obs = norm["mean"] + np.sqrt(norm["var"]) * rng.standard_normal((16, norm["mean"].shape[0]))
    obs[0] *= 50.0  # exercise the +-10 clip
    expected = _manual_mean_action(st, obs)
    rngs = [np.random.default_rng(0) for _ in range(len(obs))]
    actions = policy.sample(normalize_obs(obs, norm), rngs, deterministic=True)[0]
    np.testing.assert_allclose(actions, expected, rtol=1e-5, atol=1e-6)
    unnormalised = policy.sample(obs, rngs, deterministic=True)[0]
    assert np.abs(unnormalised - expected).max() > 1e-3


# ------------------------------------------------------------------------------------------------
# determinism across processes
# ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def seeded_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("seeds")
    runs = {"a": ("0", base / "seed0-a"), "b": ("0", base / "seed0-b"), "c": ("1", base / "seed1")}
    for seed, run_dir in runs.values():
        train_cli(run_dir, "--env", "Hopper-v5", "--total-steps", "1024", "--seed", seed, *SMALL)
    return {k: d for k, (_, d) in runs.items()}


def test_same_seed_gives_identical_logs(seeded_runs: dict[str, Path]):
    a = read_jsonl(seeded_runs["a"] / "updates.jsonl")
    b = read_jsonl(seeded_runs["b"] / "updates.jsonl")
    assert len(a) == len(b) == 2
    assert without_timing(a) == without_timing(b)
    assert (seeded_runs["a"] / "episodes.jsonl").read_text() == (
        seeded_runs["b"] / "episodes.jsonl"
    ).read_text()
    wa = checkpoint.load_latest(seeded_runs["a"])[1]["weights"]
    wb = checkpoint.load_latest(seeded_runs["b"])[1]["weights"]
    for k in wa:
        np.testing.assert_array_equal(wa[k], wb[k])


def test_different_seed_gives_different_logs(seeded_runs: dict[str, Path]):
    a = without_timing(read_jsonl(seeded_runs["a"] / "updates.jsonl"))
    c = without_timing(read_jsonl(seeded_runs["c"] / "updates.jsonl"))
    assert len(c) == 2
    for ra, rc in zip(a, c, strict=True):
        assert ra["ratio_max"] != rc["ratio_max"]
        assert ra["policy_loss"] != rc["policy_loss"]
    assert (seeded_runs["a"] / "episodes.jsonl").read_text() != (
        seeded_runs["c"] / "episodes.jsonl"
    ).read_text()


# ------------------------------------------------------------------------------------------------
# every surrogate, Box and Discrete, one update each (in-process CLI entry point)
# ------------------------------------------------------------------------------------------------
def train_main(run_dir: Path, capsys: pytest.CaptureFixture[str], *args: str) -> str:
    argv = ["train", "--runtime", "inprocess", "--no-progress", *NO_METRICS]
    argv += ["--run-dir", str(run_dir), *args]
    assert cli_main(argv) == 0
    return capsys.readouterr().out


ENV_ARGS = {
    # Box: batch 2 x 256 = 512, 8 minibatches, 2 epochs -> one update
    "Pendulum-v1": ["--total-steps", "512", *SMALL],
    # Discrete preset: 2 actors x 4 envs; 32 steps -> batch 256, 4 minibatches; 2 epochs
    "CartPole-v1": ["--total-steps", "256", "--steps-per-env", "32", "--epochs", "2"],
}


@pytest.mark.parametrize("env_id", list(ENV_ARGS))
@pytest.mark.parametrize("surrogate", list(SURROGATES))
def test_every_surrogate_runs_one_update(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], env_id: str, surrogate: str
):
    run_dir = tmp_path / "run"
    out = train_main(run_dir, capsys, "--env", env_id, "--surrogate", surrogate, *ENV_ARGS[env_id])
    assert "1 updates" in out
    (rec,) = read_jsonl(run_dir / "updates.jsonl")
    bad = [k for k in REQUIRED_FIELDS if not is_finite(rec.get(k))]
    assert not bad, f"{surrogate} on {env_id}: missing/non-finite {bad}"
    assert rec["first_minibatch_ratio_dev"] < 1e-5
    assert rec["first_minibatch_kl_max"] < 1e-6
    assert checkpoint.list_checkpoints(run_dir)
    cfg = TrainConfig.from_mapping(yaml.safe_load((run_dir / "config.yaml").read_text()))
    assert cfg.surrogate == surrogate
    if surrogate == "ppo-penalty":
        # beta after the update: halved / doubled / kept by the batch-mean KL (docs/algorithm.md)
        kl, target = rec["kl_mean"], cfg.surrogate_params["kl_target"]
        expected = 0.5 if kl < target / 1.5 else 2.0 if kl > target * 1.5 else 1.0
        assert rec["beta"] == expected, (kl, rec["beta"])
    else:
        assert "beta" not in rec


def test_discrete_env_picks_discrete_preset(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    run_dir = tmp_path / "run"
    batch = DISCRETE_PRESET["actors"] * DISCRETE_PRESET["envs_per_actor"] * 128
    train_main(run_dir, capsys, "--env", "CartPole-v1", "--total-steps", str(batch))
    cfg = TrainConfig.from_mapping(yaml.safe_load((run_dir / "config.yaml").read_text()))
    for k, v in DISCRETE_PRESET.items():
        assert getattr(cfg, k) == v, k
    assert cfg.batch_size == batch
    assert cfg.surrogate == "truly-ppo"
    assert cfg.surrogate_params == DISCRETE_SURROGATE_OVERRIDES["truly-ppo"]
    (rec,) = read_jsonl(run_dir / "updates.jsonl")
    assert rec["env_steps"] == batch


def test_box_env_picks_mujoco_preset(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    run_dir = tmp_path / "run"
    train_main(run_dir, capsys, "--env", "Pendulum-v1", "--total-steps", "512", *SMALL)
    cfg = TrainConfig.from_mapping(yaml.safe_load((run_dir / "config.yaml").read_text()))
    assert (cfg.actors, cfg.envs_per_actor, cfg.lr, cfg.ent_coef) == (2, 1, 3e-4, 0.0)
    assert not cfg.anneal_clip
    assert cfg.surrogate_params == {"delta": 0.03, "alpha": 5.0}


def test_inprocess_run_reports_collectors_as_live_actors(tmp_path: Path) -> None:
    """An in-process run feeds the same liveness series as a distributed one (no false alerts)."""
    from trulyppo.config import build_config
    from trulyppo_learner.metrics import LearnerMetrics
    from trulyppo_learner.run import InProcessRuntime, train

    cfg = build_config(
        {
            "env_id": "Pendulum-v1",
            "runtime": "inprocess",
            "steps_per_env": 64,
            "minibatches": 4,
            "epochs": 1,
            "total_steps": 2 * 2 * 64,
            "checkpoint_every": 0,
        },
        discrete=False,
    )
    metrics = LearnerMetrics("inproc-metrics", cfg.surrogate, cfg.env_id)
    train(
        cfg,
        tmp_path / "run",
        "inproc-metrics",
        InProcessRuntime(cfg, "inproc-metrics", metrics),
        progress=False,
        metrics=metrics,
    )
    labels = {"run_id": "inproc-metrics", "surrogate": cfg.surrogate, "env_id": cfg.env_id}
    sample = metrics.registry.get_sample_value
    assert sample("trulyppo_actors_alive", labels) == cfg.actors
    assert sample("trulyppo_trajectory_chunks_total", labels) == 2 * cfg.actors
    assert sample("trulyppo_weights_published_total", labels) == 3  # initial + after 2 updates
    assert sample("trulyppo_updates_total", labels) == 2
