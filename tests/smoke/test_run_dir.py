"""Run directories are never reused destructively (a fresh run into a used directory is
refused; --overwrite replaces only run outputs; a resume loads only its own run's checkpoints);
run ids follow the transport's rule."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest
from tests.cli_runner import run_in_process

from trulyppo_learner import checkpoint

SMALL = ["--steps-per-env", "128", "--minibatches", "4", "--epochs", "1"]
BASE = ["train", "--env", "Pendulum-v1", "--runtime", "inprocess", "--no-progress",
        "--metrics-port", "0", *SMALL]  # fmt: skip


def cli(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    """The command's main() in this process (the run-directory rules live in it, not in the
    interpreter around it; tests/smoke/test_cli.py runs the real entry point)."""
    return run_in_process(*args, cwd=cwd)


def _uuid(run: Path) -> str:
    return str(json.loads((run / "run.json").read_text())["run_uuid"])


@pytest.fixture
def used(tmp_path: Path) -> Path:
    run = tmp_path / "run"
    r = cli(*BASE, "--total-steps", "1024", "--checkpoint-every", "1", "--run-dir", str(run),
            cwd=tmp_path)  # fmt: skip
    assert r.returncode == 0, r.stderr
    return run


def test_fresh_run_into_a_used_directory_is_refused(used: Path) -> None:
    before = {p.name: p.read_bytes() for p in used.iterdir() if p.is_file()}
    ckpts = checkpoint.list_checkpoints(used)
    r = cli(*BASE, "--total-steps", "512", "--run-dir", str(used), cwd=used.parent)
    assert r.returncode == 2
    assert r.stderr.startswith(f"trulyppo: error: run directory {used} already holds a run")
    assert "--resume" in r.stderr
    assert "--overwrite" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    # nothing was touched: no truncated log, no deleted checkpoint
    assert {p.name: p.read_bytes() for p in used.iterdir() if p.is_file()} == before
    assert checkpoint.list_checkpoints(used) == ckpts


def test_overwrite_replaces_only_run_outputs(used: Path) -> None:
    old_uuid = _uuid(used)
    (used / "notes.txt").write_text("mine")
    r = cli(*BASE, "--total-steps", "256", "--run-dir", str(used), "--overwrite", cwd=used.parent)
    assert r.returncode == 0, r.stderr
    assert (used / "notes.txt").read_text() == "mine"
    assert _uuid(used) != old_uuid
    # only the new run's checkpoint is left: the old run's higher-numbered ones are gone
    assert [p.name for p in checkpoint.list_checkpoints(used)] == ["ckpt-00000001.pt"]
    ups = [json.loads(x) for x in (used / "updates.jsonl").read_text().splitlines()]
    assert [u["update"] for u in ups] == [1]


def test_resume_never_loads_another_runs_checkpoint(used: Path, tmp_path: Path) -> None:
    other = tmp_path / "other"
    r = cli(*BASE, "--total-steps", "2560", "--checkpoint-every", "10", "--run-dir", str(other),
            cwd=tmp_path)  # fmt: skip
    assert r.returncode == 0, r.stderr
    # plant the other run's (higher-numbered) final checkpoint in our run's directory
    foreign = checkpoint.list_checkpoints(other)[-1]
    shutil.copy(foreign, used / "checkpoints" / "ckpt-00000099.pt")
    _, st = checkpoint.load_latest(used, _uuid(used))
    assert st["run_uuid"] == _uuid(used)
    assert st["updates"] == 4
    r = cli("train", "--resume", str(used), "--no-progress", "--metrics-port", "0", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "belongs to another run" in r.stderr
    assert "resumed from ckpt-00000004.pt" in r.stderr


def test_resume_and_overwrite_together_is_an_error(used: Path) -> None:
    r = cli("train", "--resume", str(used), "--overwrite", cwd=used.parent)
    assert r.returncode == 2
    assert r.stderr.startswith("trulyppo: error: --resume continues a run, --overwrite")


@pytest.mark.parametrize("run_id", ["..", ".hidden", "_x", "a" * 65, "a/b", "a b"])
def test_run_ids_the_transport_refuses_are_refused_up_front(tmp_path: Path, run_id: str) -> None:
    r = cli(*BASE, "--total-steps", "256", f"--run-id={run_id}", cwd=tmp_path)
    assert r.returncode == 2
    assert r.stderr.startswith(f"trulyppo: error: run id {run_id!r} must be 1-64 characters")
    assert not (tmp_path / "runs").exists()
