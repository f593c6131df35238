"""The Python API (trulyppo_app.api): the README's example runs as written, and what it returns
is the run that the CLI would have written (same logs, same policy as `trulyppo eval` uses)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

import trulyppo_app
from trulyppo.errors import ConfigError, UserError
from trulyppo_learner.evaluate import PolicyEvaluator, load_policy

ROOT = Path(__file__).resolve().parents[2]


def _readme_example() -> str:
    text = (ROOT / "README.md").read_text()
    m = re.search(r"### Python API.*?```python\n(.*?)```", text, re.S)
    assert m, "README.md has no Python API example"
    return m.group(1)


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """The README's block, executed in a fresh directory (its runs/ is relative)."""
    cwd = tmp_path_factory.mktemp("api")
    ns: dict = {}
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(cwd)
        exec(compile(_readme_example(), "README.md:python-api", "exec"), ns)
    return cwd / "runs" / "api-demo", ns


def test_readme_example_trains_loads_and_acts(demo: tuple[Path, dict]) -> None:
    run_dir, ns = demo
    run = ns["run"]
    assert run.run_dir == run_dir.resolve()
    assert run_dir.is_dir()
    assert run.summary.env_steps == 4096
    assert run.summary.updates == 2
    assert [r["update"] for r in run.updates] == [1, 2]
    assert np.isfinite(run.updates[-1]["kl_max"])
    assert ns["action"].shape == (3,)
    assert np.all(np.abs(ns["action"]) <= 1.0)
    assert np.isfinite(ns["reward"])


def test_load_reads_the_run_back(demo: tuple[Path, dict]) -> None:
    run_dir, ns = demo
    again = trulyppo_app.load(run_dir)
    assert again.run_id == ns["run"].run_id
    assert again.config == ns["cfg"]
    assert again.updates == ns["run"].updates


def test_predict_is_the_evaluators_action(demo: tuple[Path, dict]) -> None:
    """predict() = normalise with the shipped normaliser, mean action, clip: what evaluation
    does (an API that normalised differently would act differently from `trulyppo eval`)."""
    run_dir, _ = demo
    policy = trulyppo_app.load(run_dir).policy()
    net, norm, cfg, version = load_policy(run_dir)
    assert policy.version == version
    ev = PolicyEvaluator(cfg["env_id"], net.spec, True)
    try:
        obs, _ = ev.env.reset(seed=3)
        obs_batch = np.stack([obs, obs * 1.5, obs * 0.0])
        expected = []
        for x in obs_batch:
            z = np.clip((x - norm["mean"]) / np.sqrt(norm["var"] + 1e-8), -10, 10)
            expected.append(np.clip(net.greedy(z), ev.low, ev.high))
    finally:
        ev.close()
    np.testing.assert_array_equal(policy.predict(obs_batch), np.stack(expected))
    np.testing.assert_array_equal(policy.predict(obs_batch[0]), policy.predict(obs_batch)[0])
    rng = np.random.default_rng(0)
    sampled = policy.predict(obs_batch, deterministic=False, rng=rng)
    assert sampled.shape == (3, 3)
    assert not np.allclose(sampled, policy.predict(obs_batch))


def test_bad_input_is_a_user_error(demo: tuple[Path, dict], tmp_path: Path) -> None:
    run_dir, _ = demo
    policy = trulyppo_app.load(run_dir).policy()
    with pytest.raises(ConfigError, match="observations must be"):
        policy.predict(np.zeros(5))
    with pytest.raises(UserError):
        trulyppo_app.config("Hopper-v5", "no-such-surrogate")
    with pytest.raises(UserError, match="already holds a run"):
        trulyppo_app.train(trulyppo_app.load(run_dir).config, run_dir=run_dir)
    with pytest.raises(UserError, match="run id"):
        trulyppo_app.train(ns_cfg(), run_dir=tmp_path / "r", run_id="bad/id")


def ns_cfg() -> trulyppo_app.TrainConfig:
    return trulyppo_app.config("Hopper-v5", "ppo", total_steps=2048, runtime="inprocess")
