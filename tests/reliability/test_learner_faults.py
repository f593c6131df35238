"""Learner faults for real: SIGKILL of a ``trulyppo train`` process, ``--resume``, and corrupt
checkpoints, all through the CLI.

Why a resumed run cannot equal an uninterrupted one: the actors' environments (MuJoCo state,
the envs' and the action noise's generators, the step counters of the time limits) live in the
actor processes and are not checkpointed, so a resumed run restarts them from their seeds. What
does hold, and is tested here bit for bit: the learner restored from a checkpoint is exactly the
checkpointed learner, and a run killed with SIGKILL then resumed equals a reference run that
stopped cleanly at the same checkpoint and resumed (every record and the final weights).
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.conftest import free_port
from tests.reliability import _helpers as H
from trulyppo.config import TrainConfig
from trulyppo_learner import checkpoint
from trulyppo_learner.core import Learner
from trulyppo_learner.run import InProcessRuntime, train

pytestmark = pytest.mark.integration

DETERMINISTIC = (
    "env_steps",
    "policy_version",
    "ratio_max",
    "ratio_min",
    "kl_max",
    "kl_mean",
    "entropy",
    "explained_variance",
    "policy_loss",
    "value_loss",
    "episode_return_mean",
    "episodes",
)
SMALL = [
    "--env",
    "Hopper-v5",
    "--seed",
    "7",
    "--steps-per-env",
    "256",
    "--minibatches",
    "4",
    "--epochs",
    "2",
    "--hidden",
    "32,32",
]


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "trulyppo_app.cli", "--log-level", "INFO", *args]


def _env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


def _run(args: list[str], cwd: Path, timeout: float = 240) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        _cli(*args), cwd=cwd, env=_env(), capture_output=True, text=True, timeout=timeout
    )


def _lines(path: Path) -> list[dict[str, Any]]:
    return [json.loads(x) for x in path.read_text().splitlines()] if path.exists() else []


def _assert_continuous(run_dir: Path, updates: int, batch: int) -> None:
    """updates.jsonl: 1..N once each, env steps in batch-sized steps; episodes.jsonl: no
    duplicate, in order, none beyond the last update."""
    recs = _lines(run_dir / "updates.jsonl")
    assert [r["update"] for r in recs] == list(range(1, updates + 1))
    assert [r["env_steps"] for r in recs] == [batch * (i + 1) for i in range(updates)]
    assert [r["policy_version"] for r in recs] == list(range(1, updates + 1))
    eps = _lines(run_dir / "episodes.jsonl")
    steps = [e["env_steps"] for e in eps]
    assert steps == sorted(steps)
    assert steps[-1] <= updates * batch
    assert recs[-1]["episodes"] == len(eps), "episodes.jsonl lost or duplicated episodes"


def _same_state(a: Any, b: Any, path: str = "") -> None:
    if isinstance(a, dict):
        assert isinstance(b, dict), path
        assert set(a) == set(b), (path, sorted(a), sorted(b))
        for k in a:
            _same_state(a[k], b[k], f"{path}/{k}")
    elif isinstance(a, list | tuple):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _same_state(x, y, f"{path}[{i}]")
    elif isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        x, y = np.asarray(a), np.asarray(b)
        assert x.dtype == y.dtype, path
        assert x.shape == y.shape, path
        assert x.tobytes() == y.tobytes(), path  # bit for bit (NaN-safe)
    else:
        assert a == b, (path, a, b)


def _reference(cfg: TrainConfig, run_dir: Path, stop_at: int) -> Learner:
    """In-process: train until the checkpoint at update ``stop_at`` exists, stop, resume."""

    class _Stop(Exception):
        pass

    def hook(learner: Any, rec: dict[str, Any]) -> None:
        if rec["update"] == stop_at + 1:
            raise _Stop

    with pytest.raises(_Stop):
        train(cfg, run_dir, "ref", InProcessRuntime(cfg, "ref"), progress=False, on_update=hook)
    return train(cfg, run_dir, "ref", InProcessRuntime(cfg, "ref"), resume=True, progress=False)


def test_sigkill_learner_then_resume(tmp_path: Path) -> None:
    """``trulyppo train`` (Ray actors, sync) SIGKILLed mid-run, then ``--resume``: counters and
    logs continue without a gap or duplicate, the actors train on the restored version, and the
    result equals a clean stop + resume at the same checkpoint, bit for bit."""
    run_dir = tmp_path / "run"
    updates, batch = 10, 512
    args = [
        "train",
        *SMALL,
        "--total-steps",
        str(updates * batch),
        "--checkpoint-every",
        "2",
        "--run-dir",
        str(run_dir),
        "--run-id",
        "resume-test",
        "--metrics-port",
        "0",
        "--no-progress",
    ]
    log1 = (tmp_path / "first.log").open("w")
    proc = subprocess.Popen(
        _cli(*args, "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}"),
        cwd=tmp_path,
        env=_env(),
        stdout=log1,
        stderr=subprocess.STDOUT,
    )
    try:
        ok = H.wait_for(lambda: len(_lines(run_dir / "updates.jsonl")) >= 5, timeout=180)
        assert ok, (tmp_path / "first.log").read_text()[-3000:]
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        log1.close()
    killed_at = len(_lines(run_dir / "updates.jsonl"))
    assert killed_at < updates, "the run finished before it was killed"
    t0 = time.monotonic()
    res = _run(
        [
            "train",
            "--resume",
            str(run_dir),
            "--metrics-port",
            "0",
            "--no-progress",
            "--zenoh-listen",
            f"tcp/127.0.0.1:{free_port()}",
        ],
        cwd=tmp_path,
    )
    resume_wall = time.monotonic() - t0
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]
    m = re.search(r"resumed from ckpt-(\d{8})\.pt at update (\d+)", res.stderr)
    assert m, res.stderr[-3000:]
    k = int(m.group(2))
    assert k % 2 == 0
    assert 2 <= k <= killed_at
    assert f"{updates} updates, {updates * batch} env steps" in res.stdout
    _assert_continuous(run_dir, updates, batch)
    recs = _lines(run_dir / "updates.jsonl")
    # the actors of the resumed run got the restored weights: sync chunks carry version k
    assert recs[k]["policy_lag_max"] == 0.0
    assert recs[k]["policy_version"] == k + 1
    assert all(r["policy_lag_max"] == 0.0 and r["chunks"] == 2 for r in recs)

    # the strongest property that holds: equal to a clean stop at update k + resume
    cfg = TrainConfig.from_mapping(
        {**checkpoint.load_latest(run_dir)[1]["config"], "runtime": "inprocess"}
    )
    ref = _reference(cfg, tmp_path / "ref", k)
    ref_recs = _lines(tmp_path / "ref" / "updates.jsonl")
    assert len(ref_recs) == len(recs) == updates
    for a, b in zip(recs, ref_recs, strict=True):
        for key in DETERMINISTIC:
            assert a[key] == pytest.approx(b[key], rel=1e-9, abs=1e-12), (a["update"], key)
    final = checkpoint.load_latest(run_dir)[1]
    for name, w in ref.model.numpy_state().items():
        np.testing.assert_array_equal(final["weights"][name], w, err_msg=name)
    assert _lines(run_dir / "episodes.jsonl") == _lines(tmp_path / "ref" / "episodes.jsonl")
    # for the record: an uninterrupted run differs (its envs were never restarted)
    full = train(cfg, tmp_path / "full", "full", InProcessRuntime(cfg, "full"), progress=False)
    diff = max(
        float(np.max(np.abs(full.model.numpy_state()[n] - w)))
        for n, w in ref.model.numpy_state().items()
    )
    print(
        f"\n[figures] learner SIGKILLed after {killed_at} logged updates, resumed from the "
        f"checkpoint at update {k} in {resume_wall:.1f} s (incl. Ray start): {updates} updates, "
        f"no gap/duplicate, final weights == clean stop+resume bit for bit; vs an uninterrupted "
        f"run: max |dw| = {diff:.2e}"
    )


def test_restored_learner_equals_checkpoint(tmp_path: Path) -> None:
    """Every piece of learner state survives a checkpoint bit for bit, including ppo-penalty's
    beta, the reward scaler's per-env returns, the normaliser history and the RNG."""
    cfg = H.small_cfg(
        surrogate="ppo-penalty", runtime="inprocess", total_steps=3 * 512, checkpoint_every=1
    )
    learner = train(cfg, tmp_path / "run", "st", InProcessRuntime(cfg, "st"), progress=False)
    path, st = checkpoint.load_latest(tmp_path / "run")
    assert path.name == "ckpt-00000003.pt"
    for key in (
        "weights",
        "optimizer",
        "obs_rms",
        "norm_history",
        "reward_scaler",
        "surrogate",
        "policy_version",
        "env_steps",
        "updates",
        "episodes",
        "rng",
        "config",
        "run_id",
    ):
        assert key in st, key
    assert st["surrogate"]["beta"] == learner.surrogate.params["beta"] != 1.0
    assert st["reward_scaler"]["env_ids"].tolist() == [0, 1]
    _same_state(st, checkpoint.loads(checkpoint.dumps(learner.state())))
    restored = Learner(TrainConfig.from_mapping(st["config"]), "st")
    restored.load_state(st)
    _same_state(checkpoint.loads(checkpoint.dumps(restored.state())), st)
    assert restored.rng.random() == learner.rng.random()


def test_corrupt_latest_checkpoint_falls_back_via_cli(tmp_path: Path) -> None:
    """A truncated newest and a bit-flipped second-newest checkpoint: ``--resume`` warns, uses
    the third, moves the bad ones aside, cuts the logs back to it and finishes the run."""
    run_dir = tmp_path / "run"
    updates, batch = 4, 512
    base = ["--metrics-port", "0", "--no-progress"]
    first = _run(
        [
            "train",
            *SMALL,
            "--runtime",
            "inprocess",
            "--total-steps",
            str(updates * batch),
            "--checkpoint-every",
            "1",
            "--keep-checkpoints",
            "3",
            "--run-dir",
            str(run_dir),
            *base,
        ],
        cwd=tmp_path,
    )
    assert first.returncode == 0, first.stderr[-3000:]
    ckpts = checkpoint.list_checkpoints(run_dir)
    assert [p.name for p in ckpts] == [f"ckpt-0000000{i}.pt" for i in (2, 3, 4)]
    newest, second = ckpts[-1], ckpts[-2]
    newest.write_bytes(newest.read_bytes()[: newest.stat().st_size // 2])  # torn write
    blob = bytearray(second.read_bytes())
    blob[len(blob) // 2] ^= 0xFF  # bit rot: the checksum catches it
    second.write_bytes(bytes(blob))
    res = _run(["train", "--resume", str(run_dir), *base], cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "ckpt-00000004.pt is unusable" in res.stderr
    assert "ckpt-00000003.pt is unusable" in res.stderr
    assert "checksum" in res.stderr
    assert "resumed from ckpt-00000002.pt at update 2" in res.stderr
    assert "Traceback" not in res.stderr
    _assert_continuous(run_dir, updates, batch)
    names = sorted(p.name for p in (run_dir / "checkpoints").iterdir())
    assert "ckpt-00000003.pt.corrupt" in names
    assert "ckpt-00000004.pt.corrupt" in names
    assert checkpoint.load_latest(run_dir)[0].name == "ckpt-00000004.pt"
    # every checkpoint corrupt: a one-line error, no traceback
    for p in checkpoint.list_checkpoints(run_dir):
        p.write_bytes(b"garbage")
    res = _run(["train", "--resume", str(run_dir), *base], cwd=tmp_path)
    assert res.returncode != 0
    assert "Traceback" not in res.stderr
    assert res.stderr.strip().splitlines()[-1].startswith("trulyppo: error:")
