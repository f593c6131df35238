"""One test per preset row of docs/algorithm.md "Defaults per task", against the config the
presets actually build; the paper's appendix values are typed in here a second time, so a
number wrong in both the code and the document still fails."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest
import yaml

from trulyppo.config import (
    ATARI_PRESET,
    DISCRETE_PRESET,
    DISCRETE_SURROGATE_OVERRIDES,
    TASK_OVERRIDES,
    TASK_SURROGATE_OVERRIDES,
    build_config,
)
from trulyppo.errors import ConfigError
from trulyppo.surrogates import DEFAULTS, SURROGATES

DOC = Path(__file__).resolve().parents[2] / "docs" / "algorithm.md"
#: subsection of "Defaults per task" -> (env id that selects it, discrete action space; None:
#: probe the env, as the CLI does: the Atari preset is chosen by the observation space)
SECTIONS: dict[str, tuple[str, bool | None]] = {
    "MuJoCo": ("Hopper-v5", False),
    "Humanoid": ("Humanoid-v5", False),
    "HalfCheetah": ("HalfCheetah-v5", False),
    "Discrete (Atari setting)": ("CartPole-v1", True),
    "Atari": ("ALE/Breakout-v5", None),
}
#: the paper's appendix tables (MuJoCo and Atari), typed in from the paper
PAPER: dict[tuple[str, str, str], float] = {
    ("MuJoCo", "ppo", "epsilon"): 0.2,
    ("MuJoCo", "ppo-rb", "epsilon"): 0.2,
    ("MuJoCo", "ppo-rb", "alpha"): 0.3,
    ("MuJoCo", "tr-ppo", "delta"): 0.035,
    ("MuJoCo", "truly-ppo", "delta"): 0.03,
    ("MuJoCo", "truly-ppo", "alpha"): 5.0,
    ("MuJoCo", "", "lr"): 3e-4,
    ("MuJoCo", "", "steps_per_env"): 1024,
    ("MuJoCo", "", "init_log_std"): 0.0,
    ("MuJoCo", "", "gae_lambda"): 0.95,
    ("Humanoid", "ppo-rb", "alpha"): 0.02,
    ("Humanoid", "tr-ppo", "delta"): 0.05,
    ("Humanoid", "truly-ppo", "delta"): 0.05,
    ("Humanoid", "", "init_log_std"): -1.34,
    ("Humanoid", "", "steps_per_env"): 1024,
    ("HalfCheetah", "", "init_log_std"): -1.34,
    ("Discrete (Atari setting)", "ppo", "epsilon"): 0.1,
    ("Discrete (Atari setting)", "ppo-rb", "epsilon"): 0.1,
    ("Discrete (Atari setting)", "ppo-rb", "alpha"): 0.01,
    ("Discrete (Atari setting)", "tr-ppo", "delta"): 0.001,
    ("Discrete (Atari setting)", "truly-ppo", "delta"): 0.0008,
    ("Discrete (Atari setting)", "truly-ppo", "alpha"): 20.0,
    ("Discrete (Atari setting)", "", "lr"): 2.5e-4,
    ("Discrete (Atari setting)", "", "steps_per_env"): 128,
    ("Discrete (Atari setting)", "", "ent_coef"): 0.01,
    ("Atari", "ppo", "epsilon"): 0.1,
    ("Atari", "ppo-rb", "epsilon"): 0.1,
    ("Atari", "ppo-rb", "alpha"): 0.01,
    ("Atari", "tr-ppo", "delta"): 0.001,
    ("Atari", "truly-ppo", "delta"): 0.0008,
    ("Atari", "truly-ppo", "alpha"): 20.0,
    ("Atari", "", "lr"): 2.5e-4,
    ("Atari", "", "steps_per_env"): 128,
    ("Atari", "", "epochs"): 4,
    ("Atari", "", "minibatches"): 4,
    ("Atari", "", "ent_coef"): 0.01,
    ("Atari", "", "total_steps"): 10_000_000,
}
#: 64 parallel envs (Humanoid) and 8 (Atari), 2 (other MuJoCo tasks): actors x envs_per_actor
PAPER_ENVS = {
    "MuJoCo": 2,
    "Humanoid": 64,
    "HalfCheetah": 2,
    "Discrete (Atari setting)": 8,
    "Atari": 8,
}


def _rows() -> list[tuple[str, str, str, Any]]:
    """(section, surrogate or "", field or parameter, value) of every preset row."""
    text = DOC.read_text()
    body = text.split("## Defaults per task", 1)[1].split("\n## ", 1)[0]
    out: list[tuple[str, str, str, Any]] = []
    for part in body.split("\n### ")[1:]:
        title, _, rest = part.partition("\n")
        if title not in SECTIONS:
            continue
        header: list[str] = []
        for line in rest.splitlines():
            if not line.startswith("|"):
                header = []
                continue
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if not header:
                header = cells
                continue
            if set(line) <= set("|-: "):
                continue
            tick = [re.fullmatch(r"`([^`]+)`", c) for c in cells]
            if header[:2] == ["field", "value"] and tick[0]:
                out.append((title, "", tick[0].group(1), yaml.safe_load(cells[1])))
            elif header[:3] == ["surrogate", "parameter", "value"] and tick[0] and tick[1]:
                out.append((title, tick[0].group(1), tick[1].group(1), yaml.safe_load(cells[2])))
    return out


ROWS = _rows()


def test_the_document_has_every_section() -> None:
    assert {r[0] for r in ROWS} == set(SECTIONS)
    assert len(ROWS) > 60


def _config(section: str, surrogate: str) -> Any:
    env, discrete = SECTIONS[section]
    over = {"env_id": env}
    if surrogate:
        over["surrogate"] = surrogate
    return build_config(over, discrete=discrete)


@pytest.mark.parametrize(
    ("section", "surrogate", "key", "value"),
    ROWS,
    ids=[f"{s}:{g or 'config'}:{k}" for s, g, k, _ in ROWS],
)
def test_preset_row(section: str, surrogate: str, key: str, value: Any) -> None:
    cfg = _config(section, surrogate)
    got = cfg.surrogate_params[key] if surrogate else getattr(cfg, key)
    if isinstance(got, tuple):
        got = list(got)
    assert got == pytest.approx(value) if isinstance(value, float) else got == value
    paper = PAPER.get((section, surrogate, key))
    if paper is not None:
        assert value == pytest.approx(paper), f"docs/algorithm.md disagrees with the paper: {key}"


@pytest.mark.parametrize("section", list(SECTIONS))
def test_parallel_envs_are_the_papers(section: str) -> None:
    assert _config(section, "").num_envs == PAPER_ENVS[section]


def test_every_preset_value_is_documented() -> None:
    documented = {(s, g, k) for s, g, k, _ in ROWS}
    for fam, section in (("Humanoid", "Humanoid"), ("HalfCheetah", "HalfCheetah")):
        for k in TASK_OVERRIDES[fam]:
            assert (section, "", k) in documented, (section, k)
        for sur, params in TASK_SURROGATE_OVERRIDES.get(fam, {}).items():
            for k in params:
                assert (section, sur, k) in documented, (section, sur, k)
    disc = "Discrete (Atari setting)"
    for k in DISCRETE_PRESET:
        assert (disc, "", k) in documented, k
    for sur, params in DISCRETE_SURROGATE_OVERRIDES.items():
        for k in params:
            assert (disc, sur, k) in documented, (sur, k)
    for sur, params in DEFAULTS.items():
        for k in params:
            assert ("MuJoCo", sur, k) in documented, (sur, k)
    for k in set(ATARI_PRESET) - set(DISCRETE_PRESET):
        assert ("Atari", "", k) in documented, k


@pytest.mark.parametrize("surrogate", sorted(SURROGATES))
def test_atari_is_the_discrete_preset_on_frames(surrogate: str) -> None:
    """One definition: every Atari value that is not about frames is the discrete preset's,
    for every surrogate; the frame-specific ones are what the CNN path needs."""
    atari = build_config({"env_id": "ALE/Breakout-v5", "surrogate": surrogate})
    disc = build_config({"env_id": "CartPole-v1", "surrogate": surrogate}, discrete=True)
    assert atari.preset == "auto"
    assert atari.surrogate_params == disc.surrogate_params
    for k, v in DISCRETE_PRESET.items():
        assert getattr(atari, k) == v == getattr(disc, k), k
    assert (atari.engine, atari.normalize_obs, atari.normalize_reward) == ("autograd", False, False)
    assert atari.anneal_clip
    assert atari.anneal_lr
    # the NoFrameskip-v4 ids pick it too; an explicit preset wins over the probe
    assert build_config({"env_id": "BreakoutNoFrameskip-v4"}).engine == "autograd"
    assert build_config({"env_id": "ALE/Pong-v5", "preset": "discrete", "engine": "autograd",
                         "normalize_obs": False}).normalize_reward  # fmt: skip


def test_what_frames_cannot_do_is_refused() -> None:
    with pytest.raises(ConfigError, match="engine autograd"):
        build_config({"env_id": "ALE/Breakout-v5", "engine": "fast"})
    with pytest.raises(ConfigError, match="normalize_obs must be false"):
        build_config({"env_id": "ALE/Breakout-v5", "normalize_obs": True})
    with pytest.raises(ConfigError, match="device cuda needs engine autograd"):
        build_config({"env_id": "Hopper-v5", "device": "cuda"}, discrete=False)


def test_annealing_of_the_discrete_preset_hand_computed() -> None:
    """lr, epsilon, delta and the value clip at f = 1 - steps_done / total, before each update."""
    import numpy as np

    from trulyppo_learner.core import Learner

    cfg = build_config(
        {"env_id": "CartPole-v1", "surrogate": "ppo", "total_steps": 4096, "runtime": "inprocess"},
        discrete=True,
    )
    learner = Learner(cfg, "anneal")
    seen = []
    # ... and at the last update (f = 1/4096) and past the end, where the 1e-8 floor holds
    for steps in (0, 1024, 3072, 4095, 4096):
        learner.env_steps = steps
        learner._anneal()
        u = learner.updater
        seen.append((u.settings.lr, u.lr, learner.surrogate.epsilon, u.settings.value_clip))
    f = np.array([1.0, 0.75, 0.25, 1 / 4096, 1e-8])
    np.testing.assert_allclose([s[0] for s in seen], 2.5e-4 * f)
    np.testing.assert_allclose([s[1] for s in seen], 2.5e-4 * f)
    np.testing.assert_allclose([s[2] for s in seen], 0.1 * f)
    np.testing.assert_allclose([s[3] for s in seen], 0.1 * f)
    # the MuJoCo preset anneals nothing
    m = Learner(
        build_config({"env_id": "Pendulum-v1", "surrogate": "ppo", "runtime": "inprocess"}), "m"
    )
    m.env_steps = 500_000
    m._anneal()
    assert (m.updater.settings.lr, m.surrogate.epsilon) == (3e-4, 0.2)
    # truly-ppo's delta anneals too (alpha does not)
    t = Learner(build_config({"env_id": "CartPole-v1", "runtime": "inprocess"}, discrete=True), "t")
    t.env_steps = 2048  # of 1M
    t._anneal()
    f1 = 1 - 2048 / 1_000_000
    assert t.surrogate.delta == pytest.approx(0.0008 * f1)
    assert t.surrogate.alpha == 20.0
