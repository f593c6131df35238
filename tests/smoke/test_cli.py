"""The ``trulyppo`` command's contract on bad input: one line, no traceback.

Every bad invocation must exit non-zero with exactly one line on stderr that starts with
``trulyppo: error:`` (cli.py's contract), and print no traceback. Each case runs ``main()`` in
this process (the same code as the console script: parser, config layering, the error
handler); and one case of each kind also runs as the real entry point in a fresh interpreter
(``python -m trulyppo_app.cli``), which is what sees import-time output and the exit status:
``test_the_real_entry_point_fails_in_one_line_too`` runs one case of each kind that way (a fresh
interpreter costs ~4 s of imports, so not every case pays it: CI time).
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest
from tests.cli_runner import run_in_process, run_process

ERROR_PREFIX = "trulyppo: error:"
NO_METRICS = ("--metrics-port", "0")


#: every case below runs in-process; test_the_real_entry_point_fails_in_one_line_too repeats
#: one case of each kind as a real process
run_cli = run_in_process


def assert_one_line_error(proc: subprocess.CompletedProcess[str], needle: str = "") -> str:
    lines = proc.stderr.splitlines()
    detail = f"rc={proc.returncode}\nstdout:\n{proc.stdout}\nstderr:\n{proc.stderr}"
    assert proc.returncode != 0, detail
    assert "Traceback" not in proc.stderr, detail
    assert len(lines) == 1, detail
    assert lines[0].startswith(ERROR_PREFIX), detail
    assert needle.lower() in lines[0].lower(), detail
    return lines[0]


@pytest.fixture
def train_args(tmp_path: Path) -> list[str]:
    """A valid in-process train command; a case adds the one bad piece. (No /metrics server:
    port 0, so parallel runs never collide on the default port.)"""
    return [
        "train",
        "--runtime",
        "inprocess",
        "--total-steps",
        "64",
        "--no-progress",
        "--metrics-port",
        "0",
        "--run-dir",
        str(tmp_path / "run"),
    ]


# --- flags -------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        pytest.param(["--no-such-flag"], "--no-such-flag", id="unknown-flag"),
        pytest.param(["--epochs", "abc"], "--epochs", id="bad-type-int"),
        pytest.param(["--lr", "fast"], "--lr", id="bad-type-float"),
        pytest.param(["--surrogate", "nope"], "surrogate", id="unknown-surrogate"),
        pytest.param(["--env", "NoSuchEnv-v0"], "NoSuchEnv-v0", id="unknown-env"),
        pytest.param(["--surrogate", "ppo", "--epsilon", "1.5"], "epsilon", id="epsilon-1.5"),
        pytest.param(["--surrogate", "ppo", "--epsilon", "nan"], "epsilon", id="epsilon-nan"),
        pytest.param(["--delta", "0"], "delta", id="delta-0"),
        pytest.param(["--alpha", "-1"], "alpha", id="alpha-negative"),
        pytest.param(["--surrogate", "ppo-penalty", "--kl-target", "0"], "kl_target", id="kl0"),
        pytest.param(["--surrogate", "ppo", "--delta", "0.1"], "delta", id="param-not-taken"),
        pytest.param(["--surrogate", "a2c", "--epsilon", "0.2"], "epsilon", id="a2c-no-params"),
        pytest.param(["--minibatches", "7"], "divisible", id="non-divisible-minibatches"),
        pytest.param(["--minibatches", "4096"], "minibatches", id="more-minibatches-than-samples"),
        pytest.param(["--gamma", "1.5"], "gamma", id="gamma-out-of-range"),
        pytest.param(["--engine", "gpu"], "engine", id="unknown-engine"),
        pytest.param(["--mode", "async"], "async", id="async-with-inprocess"),
        pytest.param(["--run-id", "bad id"], "run id", id="bad-run-id"),
    ],
)
def test_bad_train_flags(train_args: list[str], tmp_path: Path, extra: list[str], needle: str):
    proc = run_cli(*train_args, *extra, cwd=tmp_path)
    assert_one_line_error(proc, needle)
    assert not (tmp_path / "run" / "updates.jsonl").exists(), "a bad command must not train"


def test_no_command(tmp_path: Path):
    assert_one_line_error(run_cli(cwd=tmp_path), "command")


# --- YAML --config -----------------------------------------------------------------------------
def _yaml_case(text: str | None, needle: str, id: str = ""):
    return pytest.param(text, needle, id=id)


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        _yaml_case(None, "cannot read", id="missing-file"),
        _yaml_case("epochs: [1\n", "not valid YAML", id="yaml-syntax-error"),
        _yaml_case("- 1\n- 2\n", "mapping", id="yaml-not-a-mapping"),
        _yaml_case("no_such_key: 1\n", "no_such_key", id="unknown-key"),
        _yaml_case("epochs: abc\n", "epochs", id="bad-type"),
        _yaml_case("preset: foo\n", "preset", id="unknown-preset"),
        _yaml_case("surrogate_params: {epsilon: 0.2}\n", "epsilon", id="param-not-taken"),
        _yaml_case("surrogate: ppo\nsurrogate_params: {epsilon: 2}\n", "epsilon", id="eps-2"),
        _yaml_case("hidden: 64\n", "hidden", id="hidden-scalar"),
        _yaml_case("env_id: 5\n", "env_id", id="env-id-not-a-string"),
        _yaml_case("surrogate: [ppo]\n", "surrogate", id="surrogate-not-a-string"),
        _yaml_case("surrogate_params: 3\n", "surrogate_params", id="surrogate-params-scalar"),
    ],
)
def test_bad_yaml_config(train_args: list[str], tmp_path: Path, text: str | None, needle: str):
    path = tmp_path / "config.yaml"
    if text is not None:
        path.write_text(text)
    proc = run_cli(*train_args, "--config", str(path), cwd=tmp_path)
    assert_one_line_error(proc, needle)


def test_config_is_a_directory(train_args: list[str], tmp_path: Path):
    assert_one_line_error(run_cli(*train_args, "--config", str(tmp_path), cwd=tmp_path))


# --- eval / resume without checkpoints ---------------------------------------------------------
def test_eval_without_checkpoints(tmp_path: Path):
    (tmp_path / "empty").mkdir()
    proc = run_cli("eval", "--run-dir", str(tmp_path / "empty"), "--episodes", "1", cwd=tmp_path)
    assert_one_line_error(proc, "checkpoint")


def test_eval_of_missing_dir(tmp_path: Path):
    proc = run_cli("eval", "--run-dir", str(tmp_path / "nope"), cwd=tmp_path)
    assert_one_line_error(proc, "checkpoint")


def test_eval_bad_episodes(tmp_path: Path):
    proc = run_cli("eval", "--run-dir", str(tmp_path), "--episodes", "0", cwd=tmp_path)
    assert_one_line_error(proc, "--episodes")


def test_resume_without_checkpoints(tmp_path: Path):
    (tmp_path / "empty").mkdir()
    proc = run_cli(
        "train", "--resume", str(tmp_path / "empty"), "--no-progress", *NO_METRICS, cwd=tmp_path
    )
    assert_one_line_error(proc, "checkpoint")
    assert not (tmp_path / "empty" / "updates.jsonl").exists()


def test_resume_with_corrupt_checkpoint(tmp_path: Path):
    ck = tmp_path / "run" / "checkpoints"
    ck.mkdir(parents=True)
    (ck / "ckpt-00000001.pt").write_bytes(b"not a checkpoint")
    proc = run_process(
        "train", "--resume", str(tmp_path / "run"), "--no-progress", *NO_METRICS, cwd=tmp_path
    )
    # the loader logs a WARNING per unusable file first (its text may span lines: it quotes
    # torch's message); the error itself is still exactly one line, the last one
    lines = proc.stderr.splitlines()
    assert proc.returncode != 0, proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    assert [ln for ln in lines if ln.startswith(ERROR_PREFIX)] == lines[-1:], proc.stderr
    assert "corrupt" in lines[-1], proc.stderr


# --- help ----------------------------------------------------------------------------------------
def test_top_level_help(tmp_path: Path):
    proc = run_cli("--help", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    for cmd in ("train", "eval", "plot", "actor"):
        assert cmd in proc.stdout
    assert proc.stderr == ""


def test_train_help_lists_surrogate_and_config_flags(tmp_path: Path):
    proc = run_cli("train", "--help", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    for flag in ("--epsilon", "--alpha", "--delta", "--beta", "--kl-target", "--config"):
        assert flag in proc.stdout, f"{flag} missing from train --help"
    for flag in ("--env", "--surrogate", "--runtime", "--steps-per-env", "--minibatches"):
        assert flag in proc.stdout
    assert proc.stderr == ""


def test_eval_help(tmp_path: Path):
    proc = run_cli("eval", "--help", cwd=tmp_path)
    assert proc.returncode == 0
    assert "--run-dir" in proc.stdout
    assert "--episodes" in proc.stdout


@pytest.mark.parametrize(
    ("key_text", "needle"),
    [
        (None, "--run-key-file is required"),
        ("abcd", "a run key is at least 32 bytes"),
        ("zz" * 32, "a run key is at least 32 bytes"),
    ],
)
def test_standalone_actor_needs_a_usable_run_key(tmp_path: Path, key_text: str | None, needle: str):
    args = ["actor", "--connect", "tcp/127.0.0.1:1", "--run-id", "r", "--env", "Hopper-v5"]
    if key_text is not None:
        (tmp_path / "k").write_text(key_text)
        args += ["--run-key-file", str(tmp_path / "k")]
    assert_one_line_error(run_cli(*args, cwd=tmp_path), needle)


def test_learner_run_key_file_must_be_usable(train_args: list[str], tmp_path: Path):
    (tmp_path / "k").write_text("00" * 8)
    proc = run_cli(*train_args, "--runtime", "ray", "--run-key-file", str(tmp_path / "k"),
                   cwd=tmp_path)  # fmt: skip
    assert_one_line_error(proc, "a run key is at least 32 bytes")


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        pytest.param(["train", "--no-such-flag"], "--no-such-flag", id="argparse"),
        pytest.param(["train", "--env", "NoSuchEnv-v0", *NO_METRICS], "NoSuchEnv-v0", id="env"),
        pytest.param(["train", "--run-id", "bad id", *NO_METRICS], "run id", id="run-id"),
        pytest.param(["eval", "--run-dir", "nope"], "checkpoint", id="eval"),
        pytest.param(
            ["actor", "--connect", "tcp/127.0.0.1:1", "--run-id", "r", "--env", "Hopper-v5"],
            "--run-key-file is required",
            id="actor",
        ),
    ],
)
def test_the_real_entry_point_fails_in_one_line_too(
    tmp_path: Path, args: list[str], needle: str
) -> None:
    """The console script in a fresh interpreter: nothing printed at import (a library's log
    line, a warning) may add a line, and the exit status is the process's."""
    proc = run_process(*args, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert_one_line_error(proc, needle)


def test_the_real_entry_point_yaml_error_and_help(tmp_path: Path) -> None:
    (tmp_path / "c.yaml").write_text("epochs: [1\n")
    proc = run_process("train", "--config", str(tmp_path / "c.yaml"), *NO_METRICS, cwd=tmp_path)
    assert_one_line_error(proc, "not valid YAML")
    proc = run_process("--help", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    assert "train" in proc.stdout
