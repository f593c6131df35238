"""trulyppo.config: the paper's presets, precedence preset < YAML < overrides, validation."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest
import yaml

from trulyppo.config import (
    ConfigError,
    TrainConfig,
    build_config,
    field_defaults,
    field_docs,
    with_changes,
)
from trulyppo.surrogates import SURROGATES


def _yaml(tmp_path: Path, data: Any, name: str = "cfg.yaml") -> Path:
    p = tmp_path / name
    p.write_text(data if isinstance(data, str) else yaml.safe_dump(data))
    return p


# --- presets ------------------------------------------------------------------------------------
def test_mujoco_preset_hopper() -> None:
    c = build_config({"env_id": "Hopper-v5"}, discrete=False)
    assert (c.actors, c.envs_per_actor, c.steps_per_env) == (2, 1, 1024)
    assert c.num_envs == 2
    assert c.batch_size == 2048
    assert c.epochs == 10
    assert c.minibatches == 32
    assert c.batch_size // c.minibatches == 64
    assert c.lr == 3e-4
    assert c.adam_eps == 1e-5
    assert c.max_grad_norm == 0.5
    assert (c.gamma, c.gae_lambda) == (0.99, 0.95)
    assert (c.vf_coef, c.ent_coef, c.value_clip) == (0.5, 0.0, 0.2)
    assert c.hidden == (64, 64)
    assert c.init_log_std == 0.0
    assert c.total_steps == 1_000_000
    assert c.anneal_clip is False
    assert c.surrogate == "truly-ppo"
    assert c.surrogate_params == {"delta": 0.03, "alpha": 5.0}


def test_halfcheetah_init_log_std() -> None:
    c = build_config({"env_id": "HalfCheetah-v5"}, discrete=False)
    assert c.init_log_std == -1.34
    assert c.batch_size == 2048


def test_humanoid_preset_and_surrogate_overrides() -> None:
    c = build_config({"env_id": "Humanoid-v5", "surrogate": "truly-ppo"}, discrete=False)
    assert c.num_envs == 64
    assert c.batch_size == 65536
    assert c.batch_size // c.minibatches == 1024
    assert c.total_steps == 20_000_000
    assert c.surrogate_params == {"delta": 0.05, "alpha": 5.0}
    rb = build_config({"env_id": "Humanoid-v5", "surrogate": "ppo-rb"}, discrete=False)
    assert rb.surrogate_params == {"epsilon": 0.2, "alpha": 0.02}
    tr = build_config({"env_id": "Humanoid-v5", "surrogate": "tr-ppo"}, discrete=False)
    assert tr.surrogate_params == {"delta": 0.05}
    # a surrogate without Humanoid overrides keeps its defaults
    ppo = build_config({"env_id": "Humanoid-v5", "surrogate": "ppo"}, discrete=False)
    assert ppo.surrogate_params == {"epsilon": 0.2}
    # the other MuJoCo tasks use the plain defaults
    walker = build_config({"env_id": "Walker2d-v5", "surrogate": "tr-ppo"}, discrete=False)
    assert walker.surrogate_params == {"delta": 0.035}


def test_discrete_preset() -> None:
    c = build_config({"env_id": "CartPole-v1", "surrogate": "truly-ppo"}, discrete=True)
    assert c.num_envs == 8
    assert c.steps_per_env == 128
    assert c.batch_size == 1024
    assert c.epochs == 4
    assert c.minibatches == 4
    assert c.lr == 2.5e-4
    assert c.anneal_clip is True
    assert c.ent_coef == 0.01
    assert c.surrogate_params == {"delta": 0.0008, "alpha": 20.0}
    # every surrogate of the paper's Atari table has its own row (tests/unit/test_presets.py)
    ppo = build_config({"env_id": "CartPole-v1", "surrogate": "ppo"}, discrete=True)
    assert ppo.surrogate_params == {"epsilon": 0.1}
    assert ppo.anneal_clip is True
    assert ppo.anneal_lr is True


def test_preset_probes_the_action_space_when_not_told() -> None:
    c = build_config({"env_id": "CartPole-v1"})
    assert c.steps_per_env == 128
    assert c.surrogate_params["delta"] == 0.0008
    p = build_config({"env_id": "Pendulum-v1"})
    assert p.steps_per_env == 1024


def test_explicit_preset_beats_the_action_space() -> None:
    c = build_config({"env_id": "Hopper-v5", "preset": "discrete"}, discrete=False)
    assert c.steps_per_env == 128
    m = build_config({"env_id": "CartPole-v1", "preset": "mujoco"}, discrete=True)
    assert m.steps_per_env == 1024
    assert m.anneal_clip is False


# --- precedence ---------------------------------------------------------------------------------
def test_precedence_preset_yaml_overrides(tmp_path: Path) -> None:
    y = _yaml(
        tmp_path,
        {
            "env_id": "Humanoid-v5",
            "steps_per_env": 512,
            "epochs": 3,
            "surrogate_params": {"alpha": 2.0},
        },
    )
    c = build_config({}, yaml_path=y, discrete=False)
    assert c.env_id == "Humanoid-v5"
    assert c.steps_per_env == 512  # YAML beats the Humanoid preset's 1024
    assert c.envs_per_actor == 32  # the preset where YAML is silent
    assert c.epochs == 3
    assert c.surrogate_params == {"delta": 0.05, "alpha": 2.0}  # merged key by key
    c2 = build_config(
        {"steps_per_env": 256, "surrogate_params": {"delta": 0.07}}, yaml_path=y, discrete=False
    )
    assert c2.steps_per_env == 256  # flags beat YAML
    assert c2.epochs == 3
    assert c2.surrogate_params == {"delta": 0.07, "alpha": 2.0}
    # the same surrogate key in YAML and flags: the flag wins
    c3 = build_config({"surrogate_params": {"alpha": 3.0}}, yaml_path=y, discrete=False)
    assert c3.surrogate_params == {"delta": 0.05, "alpha": 3.0}


def test_yaml_env_id_selects_preset_and_flag_env_id_beats_yaml(tmp_path: Path) -> None:
    y = _yaml(tmp_path, {"env_id": "HalfCheetah-v5"})
    assert build_config({}, yaml_path=y, discrete=False).init_log_std == -1.34
    c = build_config({"env_id": "Hopper-v5"}, yaml_path=y, discrete=False)
    assert c.env_id == "Hopper-v5"
    assert c.init_log_std == 0.0


def test_empty_yaml_is_fine(tmp_path: Path) -> None:
    y = _yaml(tmp_path, "")
    assert build_config({}, yaml_path=y, discrete=False) == build_config({}, discrete=False)


# --- validation ---------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"surrogate": "ppo2"}, "surrogate must be one of"),
        ({"surrogate": "ppo", "surrogate_params": {"epsilon": 1.5}}, "epsilon must be in"),
        ({"surrogate": "ppo", "surrogate_params": {"epsilon": 0.0}}, "epsilon must be in"),
        ({"surrogate": "tr-ppo", "surrogate_params": {"delta": -0.1}}, "delta must be > 0"),
        ({"surrogate": "truly-ppo", "surrogate_params": {"alpha": -1.0}}, "alpha must be >= 0"),
        ({"surrogate": "ppo", "surrogate_params": {"epsilon": True}}, "finite real number"),
        ({"surrogate": "ppo", "surrogate_params": {"epsilon": "0.2"}}, "finite real number"),
        ({"surrogate": "ppo", "surrogate_params": {"delta": 0.1}}, "takes no parameter 'delta'"),
        ({"surrogate": "a2c", "surrogate_params": {"epsilon": 0.1}}, "valid parameters: none"),
        ({"surrogate_params": [1, 2]}, "surrogate_params must be a mapping"),
        ({"lr": -3e-4}, "lr must be > 0"),
        ({"lr": 0.0}, "lr must be > 0"),
        ({"total_steps": 0}, "total_steps must be > 0"),
        ({"epochs": -1}, "epochs must be > 0"),
        ({"keep_checkpoints": 0}, "keep_checkpoints must be > 0"),
        ({"ent_coef": -0.01}, "ent_coef must be >= 0"),
        ({"vf_coef": -1.0}, "vf_coef must be >= 0"),
        ({"checkpoint_every": -1}, "checkpoint_every must be >= 0"),
        ({"seed": -1}, "seed must be >= 0"),
        ({"gamma": 1.01}, r"gamma must be in \[0, 1\]"),
        ({"gae_lambda": -0.1}, r"gae_lambda must be in \[0, 1\]"),
        ({"minibatches": 30}, "not divisible into 30"),
        ({"steps_per_env": 4, "minibatches": 32}, "cannot make 32 minibatches"),
        ({"epochs": True}, "epochs must be a number"),
        ({"total_steps": False}, "total_steps must be a number"),
        ({"lr": True}, "lr must be a number"),
        ({"total_steps": 1.5}, "total_steps must be an integer"),
        ({"epochs": "10"}, "epochs must be an integer"),
        ({"lr": "fast"}, "lr must be a finite number"),
        ({"lr": math.inf}, "lr must be a finite number"),
        ({"gamma": math.nan}, "gamma must be a finite number"),
        ({"normalize_obs": "yes"}, "normalize_obs must be true or false"),
        ({"anneal_clip": 1}, "anneal_clip must be true or false"),
        ({"env_id": ""}, "env_id must be a non-empty string"),
        ({"env_id": 3}, "env_id must be a non-empty string"),
        ({"preset": "arcade"}, "preset must be one of"),
        ({"runtime": "k8s"}, "runtime must be one of"),
        ({"mode": "semi"}, "mode must be one of"),
        ({"engine": "jax"}, "engine must be one of"),
        ({"dtype": "float16"}, "dtype must be one of"),
        ({"hidden": []}, "hidden must be positive layer sizes"),
        ({"hidden": [64, 0]}, "hidden must be positive layer sizes"),
        ({"hidden": [64.0, 64]}, "hidden must be positive layer sizes"),
        ({"no_such_key": 1}, r"unknown config keys \['no_such_key'\]"),
    ],
)
def test_every_validation_error(changes: dict[str, Any], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        TrainConfig.from_mapping(changes)


def test_unknown_key_message_lists_valid_keys() -> None:
    with pytest.raises(ConfigError, match="valid keys") as ei:
        TrainConfig.from_mapping({"learning_rate": 1e-3})
    assert "'lr'" in str(ei.value)


def test_config_error_is_a_value_error() -> None:
    assert issubclass(ConfigError, ValueError)


def test_hidden_scalar_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="hidden"):
        TrainConfig.from_mapping({"hidden": 64})


def test_hidden_bool_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="hidden"):
        TrainConfig.from_mapping({"hidden": [True, 64]})


def test_build_config_non_mapping_surrogate_params_is_a_config_error(tmp_path: Path) -> None:
    y = _yaml(tmp_path, {"surrogate_params": [1, 2]})
    with pytest.raises(ConfigError, match="surrogate_params must be a mapping"):
        build_config({}, yaml_path=y, discrete=False)


def test_build_config_validation_errors_are_config_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="unknown config keys"):
        build_config({}, yaml_path=_yaml(tmp_path, {"lrr": 1.0}), discrete=False)
    with pytest.raises(ConfigError, match="lr must be > 0"):
        build_config({"lr": -1.0}, discrete=False)
    with pytest.raises(ConfigError, match="takes no parameter"):
        build_config(
            {"surrogate": "ppo"},
            yaml_path=_yaml(tmp_path, {"surrogate_params": {"alpha": 1.0}}),
            discrete=False,
        )
    with pytest.raises(ConfigError, match="must hold a mapping"):
        build_config({}, yaml_path=_yaml(tmp_path, "- 1\n- 2\n", "list.yaml"), discrete=False)
    with pytest.raises(ConfigError, match="not valid YAML"):
        build_config({}, yaml_path=_yaml(tmp_path, "a: [1, 2\n", "bad.yaml"), discrete=False)
    with pytest.raises(ConfigError, match="cannot read config file"):
        build_config({}, yaml_path=tmp_path / "missing.yaml", discrete=False)
    with pytest.raises(ConfigError, match="not divisible"):
        build_config({"steps_per_env": 100}, discrete=False)


def test_with_changes_validates() -> None:
    c = build_config({}, discrete=False)
    assert with_changes(c, lr=1e-3).lr == 1e-3
    with pytest.raises(ConfigError, match="lr must be > 0"):
        with_changes(c, lr=-1.0)


# --- serialisation ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "overrides",
    [
        {"env_id": "Hopper-v5"},
        {"env_id": "Humanoid-v5", "surrogate": "ppo-rb", "hidden": [32, 16, 8], "seed": 7},
        {"env_id": "CartPole-v1", "surrogate": "ppo-penalty", "dtype": "float64"},
    ],
)
def test_to_yaml_from_mapping_round_trip(tmp_path: Path, overrides: dict[str, Any]) -> None:
    c = build_config(overrides, discrete=overrides["env_id"] == "CartPole-v1")
    p = tmp_path / "config.yaml"
    c.to_yaml(p)
    back = TrainConfig.from_mapping(yaml.safe_load(p.read_text()))
    assert back == c
    assert isinstance(back.hidden, tuple)
    # and a preset-free config: the YAML holds the resolved surrogate params
    plain = TrainConfig(surrogate="ppo")
    plain.to_yaml(p)
    data = yaml.safe_load(p.read_text())
    assert data["surrogate_params"] == {"epsilon": 0.2}
    assert TrainConfig.from_mapping(data).to_dict() == plain.to_dict()


def test_to_yaml_through_build_config_reproduces_the_run(tmp_path: Path) -> None:
    c = build_config({"env_id": "Humanoid-v5", "lr": 1e-4}, discrete=False)
    p = tmp_path / "config.yaml"
    c.to_yaml(p)
    # the saved config, fed back as --config, gives the same config whatever the preset says
    assert build_config({}, yaml_path=p, discrete=False) == c


def test_every_field_documented_and_defaulted() -> None:
    docs = field_docs()
    defaults = field_defaults()
    assert set(docs) == set(defaults)
    assert all(isinstance(d, str) and len(d) > 5 for d in docs.values())
    # the defaults themselves form a valid config
    TrainConfig(**defaults)
    assert defaults["surrogate"] in SURROGATES
    # mutable defaults are not shared between instances
    assert field_defaults()["surrogate_params"] is not defaults["surrogate_params"]


@pytest.mark.parametrize("name", list(SURROGATES))
def test_every_surrogate_builds_with_its_defaults(name: str) -> None:
    c = build_config({"surrogate": name}, discrete=False)
    assert c.surrogate == name
    assert c.resolved_surrogate_params == c.surrogate_params
