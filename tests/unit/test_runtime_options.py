"""One source for every setting: RuntimeOptions (and the standalone actor's options) get their
flags, TRULYPPO_* variables and YAML keys from trulyppo.settings; defaults < YAML < env <
flags; a bad value in any layer is one line and status 2; each shared default and the id rule
are defined once. All in-process (no subprocess, no Zenoh session)."""

from __future__ import annotations

import argparse
import ast
from pathlib import Path
from typing import Any

import pytest

from trulyppo import settings, transport, wire
from trulyppo.actor_settings import StandaloneOptions
from trulyppo.errors import ConfigError
from trulyppo_app.api import default_run_id
from trulyppo_app.cli import build_parser
from trulyppo_learner.runtime_options import RuntimeOptions, runtime_options_from_args

ROOT = Path(__file__).resolve().parents[2]
ACTOR = ["actor", "--connect", "tcp/127.0.0.1:1", "--run-id", "r", "--env", "Hopper-v5"]
#: a non-default value per setting, as (YAML value, flag/env text, field value); a new field
#: must be added here, so it cannot miss its flag, variable or YAML key
SAMPLES: dict[str, tuple[Any, str, Any]] = {
    "zenoh_listen": (["tcp/0.0.0.0:7000"], "tcp/0.0.0.0:7000", ("tcp/0.0.0.0:7000",)),
    "zenoh_connect": ("tcp/r:7000", "tcp/r:7000", ("tcp/r:7000",)),
    "zenoh_config": ("z.json5", "z.json5", "z.json5"),
    "ray_address": ("auto", "auto", "auto"),
    "metrics_host": ("0.0.0.0", "0.0.0.0", "0.0.0.0"),
    "metrics_port": (9000, "9000", 9000),
    "actor_timeout": (5.0, "5", 5.0),
    "max_message_bytes": (32 << 20, "32", 32 << 20),  # flag and env in MiB
    "inbox_capacity": (8, "8", 8),
    "actor_num_cpus": (0.5, "0.5", 0.5),
    # the YAML key also takes a mapping; every form ends as the same canonical JSON
    "actor_resources": ({"actor_node": 1}, '{"actor_node": 1}', '{"actor_node": 1}'),
    "actor_placement": ("spread", "spread", "spread"),
    "zenoh_username": ("u", "u", "u"),
    "zenoh_actor_username": ("a", "a", "a"),
    "zenoh_auth_dictionary": ("d.txt", "d.txt", "d.txt"),
    "zenoh_tls_root_ca": ("ca.pem", "ca.pem", "ca.pem"),
    "zenoh_tls_cert": ("n.pem", "n.pem", "n.pem"),
    "zenoh_tls_key": ("n.key", "n.key", "n.key"),
    "zenoh_mtls": (True, "true", True),
    "zenoh_actor_tls_dir": ("tls", "tls", "tls"),
    "external_actors": (2, "2", 2),
    "external_max_steps": (100, "100", 100),
    "external_max_reward": (5.0, "5", 5.0),
    "external_max_obs": (6.0, "6", 6.0),
    "actor_max_restarts": (1, "1", 1),
    "restart_backoff": (2.0, "2", 2.0),
    "restart_backoff_max": (20.0, "20", 20.0),
    "heartbeat_timeout": (3.0, "3", 3.0),
    "sync_wait": (4.0, "4", 4.0),
    "startup_timeout": (50.0, "50", 50.0),
}
#: given only as files or their own variables (transport.credentials, runkey), never as YAML
SECRETS = {
    "zenoh_password": "--zenoh-password-file",
    "zenoh_actor_password": "--zenoh-actor-password-file",
    "zenoh_actor_credentials": "--zenoh-actor-credentials",
    "run_key": "--run-key-file",
}
DERIVED = {"run_key_file"}  # set by trulyppo train (RUN_DIR/run.key)


@pytest.fixture(autouse=True)
def _no_trulyppo_env(monkeypatch: pytest.MonkeyPatch) -> None:
    import os

    for k in [k for k in os.environ if k.startswith("TRULYPPO_")]:
        monkeypatch.delenv(k)


@pytest.fixture(scope="module")
def parser() -> argparse.ArgumentParser:
    return build_parser()


def _flags_of(parser: argparse.ArgumentParser, command: str) -> set[str]:
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return {s for a in sub.choices[command]._actions for s in a.option_strings}


def _train(parser: argparse.ArgumentParser, *argv: str) -> RuntimeOptions:
    return runtime_options_from_args(parser.parse_args(["train", *argv]))


def test_every_field_is_a_setting_a_secret_or_derived_and_has_a_doc() -> None:
    specs = {s.name: s for s in settings.specs(RuntimeOptions)}
    assert set(specs) == set(SAMPLES) | set(SECRETS) | DERIVED
    assert all(s.doc for s in specs.values())
    assert {n for n, s in specs.items() if s.is_setting} == set(SAMPLES)
    assert {n: s.secret_file_flag for n, s in specs.items() if s.secret_file_flag} == SECRETS
    assert {n for n, s in specs.items() if s.derived} == DERIVED
    assert "run_key=" not in repr(RuntimeOptions(run_key=b"k" * 32))  # secrets are not shown


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_every_setting_has_a_flag_an_env_var_and_a_yaml_key(
    parser: argparse.ArgumentParser, name: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    yaml_value, text, value = SAMPLES[name]
    s = settings.spec_of(RuntimeOptions, name)
    assert getattr(RuntimeOptions(), name) != value
    assert s.flag in _flags_of(parser, "train")
    if name.endswith("username"):  # a user needs its password (from its variable)
        actor = name == "zenoh_actor_username"
        monkeypatch.setenv(transport.ACTOR_PASSWORD_ENV if actor else transport.PASSWORD_ENV, "pw")
    argv = [s.flag] if s.kind == "bool" else [s.flag, text]
    assert getattr(_train(parser, *argv), name) == value
    assert s.env == "TRULYPPO_" + s.flag.lstrip("-").replace("-", "_").upper()
    assert getattr(RuntimeOptions.from_layers({}, environ={s.env: text}), name) == value
    assert getattr(RuntimeOptions.from_layers({}, {name: yaml_value}, environ={}), name) == value


def test_secrets_have_file_flags_and_are_refused_in_yaml(parser: argparse.ArgumentParser) -> None:
    assert set(SECRETS.values()) <= _flags_of(parser, "train")
    assert "--zenoh-password" not in _flags_of(parser, "train")
    for name, flag in SECRETS.items():
        with pytest.raises(ConfigError, match=f"{name} is a secret; give it with {flag}"):
            RuntimeOptions.from_layers({}, {name: "x"}, environ={})


def test_defaults_yaml_env_flags_in_that_order(
    parser: argparse.ArgumentParser, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    yml = tmp_path / "c.yaml"
    yml.write_text(
        "lr: 0.001\nruntime_options:\n  heartbeat_timeout: 5\n  sync_wait: 6\n"
        "  metrics_port: 9001\n  zenoh_connect: [tcp/yaml:7000]\n"
    )
    o = _train(parser)
    assert (o.heartbeat_timeout, o.sync_wait, o.metrics_port) == (10.0, 10.0, 9464)
    assert o.zenoh_listen == (transport.DEFAULT_ENDPOINT,)
    o = _train(parser, "--config", str(yml))
    assert (o.heartbeat_timeout, o.sync_wait, o.metrics_port) == (5.0, 6.0, 9001)
    assert (o.zenoh_connect, o.zenoh_listen) == (("tcp/yaml:7000",), ())  # a router's client
    monkeypatch.setenv("TRULYPPO_HEARTBEAT_TIMEOUT", "7")
    monkeypatch.setenv("TRULYPPO_METRICS_PORT", "9002")
    monkeypatch.setenv("TRULYPPO_SYNC_WAIT", "")  # empty: unset
    o = _train(parser, "--config", str(yml))
    assert (o.heartbeat_timeout, o.sync_wait, o.metrics_port) == (7.0, 6.0, 9002)
    args = parser.parse_args(["train", "--config", str(yml), "--metrics-port", "9003"])
    assert args.metrics_port == 9003  # the resolved value is where cmd_train reads it
    o = runtime_options_from_args(args)
    assert (o.heartbeat_timeout, o.metrics_port) == (7.0, 9003)
    # the training config reads the same file and ignores the runtime section
    from trulyppo_app.cli import config_from_args

    assert config_from_args(args).lr == 1e-3


@pytest.mark.parametrize(
    ("argv", "env", "yaml_text", "needle"),
    [
        (["--metrics-port", "x"], {}, None, "argument --metrics-port: expected a valid int"),
        (["--sync-wait", "-1"], {}, None, "sync_wait must be >= 0"),
        ([], {"TRULYPPO_HEARTBEAT_TIMEOUT": "soon"}, None, "TRULYPPO_HEARTBEAT_TIMEOUT='soon'"),
        ([], {"TRULYPPO_ZENOH_MTLS": "maybe"}, None, "TRULYPPO_ZENOH_MTLS='maybe'"),
        ([], {"TRULYPPO_MAX_MESSAGE_MB": "0"}, None, "max_message_bytes must be >= 1024"),
        ([], {}, "runtime_options: {heartbeat_timeout: -1}", "heartbeat_timeout must be > 0"),
        ([], {}, "runtime_options: {metrics_port: nine}", "metrics_port must be an integer"),
        ([], {}, "runtime_options: {bogus: 1}", "unknown runtime_options keys ['bogus']"),
        ([], {}, "runtime_options: {zenoh_password: x}", "zenoh_password is a secret"),
        ([], {}, "runtime_options: [1]", "runtime_options must be a mapping"),
        ([], {}, "runtime_options: {a: [1", "is not valid YAML"),
        (["--run-id", "a/b"], {}, None, "run id 'a/b' must be 1-64 characters"),
        (["--actor-resources", "actor_node=1"], {}, None, "actor_resources must be a JSON obj"),
        (["--actor-resources", '{"CPU": 1}'], {}, None, "CPU is one of Ray's own resources"),
        ([], {"TRULYPPO_ACTOR_RESOURCES": '{"a": -1}'}, None, "actor_resources: a must be >="),
        ([], {}, "runtime_options: {actor_resources: {a: x}}", "actor_resources: a must be a num"),
        (["--actor-placement", "pack"], {}, None, "actor_placement must be one of default, spr"),
    ],
)
def test_a_bad_runtime_value_in_any_layer_is_one_line_and_status_2(
    parser: argparse.ArgumentParser,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    argv: list[str],
    env: dict[str, str],
    yaml_text: str | None,
    needle: str,
) -> None:
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    if yaml_text is not None:
        (tmp_path / "c.yaml").write_text(yaml_text + "\n")
        argv = [*argv, "--config", str(tmp_path / "c.yaml")]
    with pytest.raises(SystemExit) as exc:
        parser.parse_args(["train", *argv])
    assert exc.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    assert lines[0].startswith("trulyppo: error:")
    assert needle in lines[0], lines[0]


# --- the standalone actor ------------------------------------------------------------------------
def test_actor_flags_env_and_the_truth_of_its_help(
    parser: argparse.ArgumentParser, monkeypatch: pytest.MonkeyPatch
) -> None:
    for s in settings.specs(StandaloneOptions):
        assert s.doc
        assert (s.flag if s.is_setting else s.secret_file_flag) in _flags_of(parser, "actor")
    o = StandaloneOptions.from_args(parser.parse_args(ACTOR), environ={})
    from trulyppo.config import TrainConfig

    assert o.steps_per_env == TrainConfig().steps_per_env == 1024  # what its help says
    monkeypatch.setenv("TRULYPPO_STEPS_PER_ENV", "128")
    assert parser.parse_args(ACTOR).steps_per_env == 128
    assert parser.parse_args([*ACTOR, "--steps-per-env", "64"]).steps_per_env == 64
    monkeypatch.setenv("TRULYPPO_ENV", "CartPole-v1")
    assert parser.parse_args(["actor", "--connect", "tcp/h:1", "--run-id", "r"]).env_id == (
        "CartPole-v1"
    )


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["actor", "--connect", "tcp/h:1", "--run-id", "r"], "--env is required"),
        (["actor", "--connect", "tcp/h:1", "--env", "Hopper-v5"], "--run-id is required"),
        (["actor", "--run-id", "r", "--env", "Hopper-v5"], "give --connect tcp/HOST:PORT"),
        ([*ACTOR, "--envs", "0"], "envs must be > 0"),
        ([*ACTOR, "--join-timeout", "x"], "argument --join-timeout"),
    ],
)
def test_a_bad_actor_value_is_one_line_and_status_2(
    capsys: pytest.CaptureFixture[str], argv: list[str], needle: str
) -> None:
    from trulyppo_app.cli import main

    try:
        code = main(argv)  # required settings: refused when the actor starts, not at parse time
    except SystemExit as e:
        code = e.code
    assert code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    assert lines[0].startswith("trulyppo: error:")
    assert needle in lines[0], lines[0]


def test_an_actor_namespace_parses_without_its_required_settings(
    parser: argparse.ArgumentParser,
) -> None:
    """Only read, not run (tests/reliability/test_security.py reads the actor's flags)."""
    a = parser.parse_args(["actor", "--run-id", "r", "--connect", "tcp/h:1", "--zenoh-mtls"])
    assert (a.run_id, a.zenoh_connect, a.zenoh_mtls, a.env_id) == ("r", ["tcp/h:1"], True, None)


# --- the id rule: the CLI refuses exactly what the transport refuses ------------------------------
IDS = ["a", "A.b-c_d:e", "0run", "a" * 57, "a" * 58, "a" * 64, "a" * 65, "", "-a", ".", "..",
       "_a", "a/b", "a b", "a*", "a$", "a#", "a?", "é", "run\n"]  # fmt: skip


def _transport_accepts(run_id: str) -> bool:
    try:
        transport.weights_key(run_id)
    except ConfigError:
        return False
    return True


def _parses(parser: argparse.ArgumentParser, argv: list[str]) -> bool:
    try:
        parser.parse_args(argv)
    except SystemExit:
        return False
    return True


@pytest.mark.parametrize("run_id", IDS)
def test_the_cli_refuses_exactly_the_ids_the_transport_refuses(
    parser: argparse.ArgumentParser, run_id: str, capsys: pytest.CaptureFixture[str]
) -> None:
    ok = _transport_accepts(run_id)
    assert ok == wire.is_valid_id(run_id)
    assert _parses(parser, ["train", "--run-id", run_id]) == ok
    assert _parses(parser, [*ACTOR, "--run-id", run_id]) == ok
    # an actor's id on the wire is its name plus ".<6 hex>" (ActorLoop): the name is checked so
    try:
        transport.traj_key("r", f"{run_id}.abc123")
        wire_ok = True
    except ConfigError:
        wire_ok = False
    assert _parses(parser, [*ACTOR, "--actor-id", run_id]) == wire_ok


@pytest.mark.parametrize("env_id", ["Hopper-v5", "ALE/Pong-v5", "ns:Env-v0", "é/..x" * 20, "-"])
def test_generated_run_ids_follow_the_rule(env_id: str) -> None:
    assert wire.is_valid_id(default_run_id(env_id, "truly-ppo"))


# --- each shared default is defined once ---------------------------------------------------------
def _literals(path: Path) -> list[tuple[int, str]]:
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.BinOp) and isinstance(node.op, ast.LShift):
            if ast.unparse(node) == "16 << 20":
                out.append((node.lineno, "16 << 20"))
        elif isinstance(node, ast.Constant):
            v = node.value
            if type(v) is int and v in (7447, 16 << 20):
                out.append((node.lineno, repr(v)))
            elif isinstance(v, str) and v.endswith(":7447") and " " not in v:
                out.append((node.lineno, v))
    return out


def test_the_port_endpoint_and_message_limit_are_defined_once() -> None:
    found = {}
    for top in ("src", "services", "benchmarks", "scripts"):
        for path in sorted((ROOT / top).rglob("*.py")):
            for line, lit in _literals(path):
                found[f"{path.relative_to(ROOT)}:{line}"] = lit
    assert found == {
        "src/trulyppo/transport_defaults.py:9": "7447",
        "src/trulyppo/transport_defaults.py:13": "16 << 20",
    }


def test_the_cli_and_the_settings_have_no_id_pattern_of_their_own() -> None:
    for rel in (
        "src/trulyppo_app/cli.py",
        "src/trulyppo/settings.py",
        "src/trulyppo/actor_settings.py",
        "services/learner/trulyppo_learner/runtime_options.py",
        "services/actor/trulyppo_actor/standalone.py",
    ):
        assert "A-Za-z0-9" not in (ROOT / rel).read_text(), rel
