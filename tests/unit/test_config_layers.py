"""The configuration layers of `trulyppo train`: preset < YAML (--config) < TRULYPPO_* env <
flags, field by field, and one-line errors for bad values in each layer."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest
from tests.cli_runner import run_in_process

from trulyppo_app.cli import build_parser, config_from_args


def _cfg(argv: list[str]) -> object:
    return config_from_args(build_parser().parse_args(["train", *argv]))


def test_each_layer_overrides_the_one_below(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    yml = tmp_path / "c.yaml"
    yml.write_text("env_id: Hopper-v5\nlr: 0.001\nepochs: 7\nminibatches: 16\nseed: 3\n"
                   "surrogate_params: {delta: 0.05}\n")  # fmt: skip
    for k in ("TRULYPPO_LR", "TRULYPPO_EPOCHS", "TRULYPPO_DELTA", "TRULYPPO_SEED"):
        monkeypatch.delenv(k, raising=False)
    # the preset alone
    base = _cfg(["--env", "Hopper-v5"])
    assert (base.lr, base.epochs, base.minibatches, base.seed) == (3e-4, 10, 32, 0)
    assert base.surrogate_params["delta"] == 0.03
    # YAML over the preset
    y = _cfg(["--config", str(yml)])
    assert (y.lr, y.epochs, y.minibatches, y.seed) == (1e-3, 7, 16, 3)
    assert y.surrogate_params == {"delta": 0.05, "alpha": 5.0}  # merged key by key
    # the environment over YAML
    monkeypatch.setenv("TRULYPPO_LR", "0.002")
    monkeypatch.setenv("TRULYPPO_EPOCHS", "5")
    monkeypatch.setenv("TRULYPPO_DELTA", "0.04")
    e = _cfg(["--config", str(yml)])
    assert (e.lr, e.epochs, e.minibatches) == (2e-3, 5, 16)
    assert e.surrogate_params["delta"] == 0.04
    # flags over the environment
    f = _cfg(["--config", str(yml), "--lr", "0.003", "--delta", "0.045"])
    assert (f.lr, f.epochs) == (3e-3, 5)
    assert f.surrogate_params["delta"] == 0.045
    # an empty variable is unset, not a value
    monkeypatch.setenv("TRULYPPO_EPOCHS", "")
    assert _cfg(["--config", str(yml)]).epochs == 7


def _run(args: list[str], env: dict[str, str], cwd: Path) -> subprocess.CompletedProcess[str]:
    """``trulyppo train ARGS`` in-process with exactly ``env`` as its TRULYPPO_* variables (the
    real entry point's one-line errors: tests/smoke/test_cli.py)."""
    import os

    clean = {k: v for k, v in os.environ.items() if not k.startswith("TRULYPPO_")}
    return run_in_process("train", *args, cwd=cwd, env={**clean, **env})


@pytest.mark.parametrize(
    ("args", "env", "yaml_text", "needle"),
    [
        ([], {"TRULYPPO_EPOCHS": "ten"}, None, "TRULYPPO_EPOCHS='ten' is not a valid int"),
        ([], {"TRULYPPO_NORMALIZE_OBS": "maybe"}, None, "TRULYPPO_NORMALIZE_OBS='maybe'"),
        ([], {"TRULYPPO_DELTA": "x"}, None, "TRULYPPO_DELTA='x' is not a number"),
        ([], {"TRULYPPO_LR": "-1"}, None, "lr must be > 0"),
        ([], {}, "lr: -1\n", "lr must be > 0"),
        ([], {}, "bogus: 1\n", "unknown config keys ['bogus']"),
        (["--epochs", "0"], {}, None, "epochs must be > 0"),
    ],
)
def test_a_bad_value_in_any_layer_is_one_line(
    tmp_path: Path, args: list[str], env: dict[str, str], yaml_text: str | None, needle: str
) -> None:
    if yaml_text is not None:
        (tmp_path / "c.yaml").write_text(yaml_text)
        args = [*args, "--config", str(tmp_path / "c.yaml")]
    res = _run([*args, "--runtime", "inprocess", "--metrics-port", "0"], env, tmp_path)
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("trulyppo: error:")
    assert needle in lines[0], lines[0]
