"""The distributed runtime for real: Ray actor processes, Zenoh on 127.0.0.1, MuJoCo Hopper-v5."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from tests.conftest import free_port

from trulyppo import runkey, transport, wire
from trulyppo.config import build_config
from trulyppo_actor.actor import RolloutActor
from trulyppo_learner.distributed import DistributedRuntime
from trulyppo_learner.run import InProcessRuntime, train
from trulyppo_learner.runtime_options import RuntimeOptions

pytestmark = pytest.mark.integration

DETERMINISTIC = (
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
    "env_steps",
)


def _cfg(**kw: Any) -> Any:
    base = {"env_id": "Hopper-v5", "surrogate": "truly-ppo", "seed": 3, "checkpoint_every": 0}
    return build_config({**base, **kw}, discrete=False)


def _records(run_dir: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in (run_dir / "updates.jsonl").read_text().splitlines()]


def _distributed(cfg: Any, run_id: str, port: int, **opts: Any) -> DistributedRuntime:
    return DistributedRuntime(
        cfg,
        run_id,
        RolloutActor,
        RuntimeOptions(zenoh_listen=(f"tcp/127.0.0.1:{port}",), actor_timeout=30.0, **opts),
    )


class _Observer:
    """A third-party Zenoh subscriber on the learner's endpoint, like a monitoring tool."""

    def __init__(self, port: int, run_id: str):
        self.run_id = run_id
        self.session = transport.open_session(
            transport.ZenohSettings(mode="peer", connect=(f"tcp/127.0.0.1:{port}",))
        )
        self.inbox = transport.BoundedInbox(capacity=4096, max_bytes=1 << 30)
        self.sub = transport.subscribe(self.session, f"trulyppo/{run_id}/**", self.inbox)

    def close(self) -> list[transport.Message]:
        msgs = self.inbox.drain()
        self.sub.undeclare()
        self.session.close()
        return msgs


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_hopper_two_actors_end_to_end(ray_runtime: None, tmp_path: Path, mode: str) -> None:
    """2 Ray actors train Hopper-v5 for a few updates; an outside subscriber decodes the traffic."""
    port = free_port()
    run_id = f"e2e-{mode}"
    cfg = _cfg(mode=mode, total_steps=5 * 2048)
    observer: dict[str, _Observer] = {}

    def on_update(learner: Any, rec: dict[str, Any]) -> None:
        if "obs" not in observer:
            observer["obs"] = _Observer(port, run_id)
            assert transport.wait_connected(observer["obs"].session, 10.0)

    learner = train(
        cfg,
        tmp_path / mode,
        run_id,
        _distributed(cfg, run_id, port),
        progress=False,
        on_update=on_update,
    )
    msgs = observer["obs"].close()
    assert learner.updates == 5
    assert learner.env_steps == 5 * 2048
    recs = _records(tmp_path / mode)
    assert [r["update"] for r in recs] == [1, 2, 3, 4, 5]
    for r in recs:
        assert r["chunks"] == 2
        assert r["external_chunks"] == 0
        assert np.isfinite(r["kl_max"])
        assert r["ratio_max"] >= 1.0 >= r["ratio_min"]
        if mode == "sync":
            assert r["policy_lag_max"] == 0.0
            assert r["first_minibatch_ratio_dev"] < 1e-5
            assert r["first_minibatch_kl_max"] < 1e-6
        else:
            assert 0.0 <= r["policy_lag_mean"] <= r["policy_lag_max"] <= cfg.max_policy_lag
    if mode == "async":
        assert any(r["policy_lag_max"] > 0 for r in recs), "async never trained on lagged data"
    spec = wire.ChunkSpec(
        run_id=run_id,
        obs_dim=11,
        action_kind="box",
        act_dim=3,
        dist_param_dim=6,
        max_steps=1024,
        max_envs=4,
        max_bytes=16 << 20,
    )
    traj = [m for m in msgs if "/traj/" in m.key]
    weights = [m for m in msgs if m.key.endswith("/weights")]
    assert traj, f"observer saw {[m.key for m in msgs]}"
    assert weights, f"observer saw {[m.key for m in msgs]}"
    for m in traj:
        chunk = wire.decode_chunk(m.payload, spec)
        assert chunk.num_steps == 1024
        assert chunk.actor_id.startswith("actor-")
    versions = [
        # a third-party observer without the run key (it never acts on the weights)
        wire.decode_weights(m.payload, run_id=run_id, max_bytes=16 << 20, key=None).policy_version
        for m in weights
    ]
    assert versions == sorted(versions)
    assert versions[-1] == 5


def test_distributed_sync_equals_inprocess(ray_runtime: None, tmp_path: Path) -> None:
    """Same seeds, sync mode: the distributed run's diagnostics equal the in-process run's."""
    cfg = _cfg(total_steps=3 * 2048, runtime="inprocess")
    train(cfg, tmp_path / "inproc", "eq-inproc", InProcessRuntime(cfg, "eq-inproc"), progress=False)
    dcfg = _cfg(total_steps=3 * 2048)
    train(
        dcfg,
        tmp_path / "dist",
        "eq-dist",
        _distributed(dcfg, "eq-dist", free_port()),
        progress=False,
    )
    a, b = _records(tmp_path / "inproc"), _records(tmp_path / "dist")
    assert len(a) == len(b) == 3
    for ra, rb in zip(a, b, strict=True):
        for k in DETERMINISTIC:
            assert ra[k] == pytest.approx(rb[k], abs=1e-5, rel=1e-5), (ra["update"], k)


def test_standalone_actor_joins_and_is_used(ray_runtime: None, tmp_path: Path) -> None:
    """``trulyppo actor`` as a plain process joins a running async learner; its chunks train."""
    port = free_port()
    run_id = "join-test"
    cfg = _cfg(
        mode="async", actors=1, steps_per_env=256, minibatches=4, epochs=2, total_steps=400 * 256
    )

    class _Done(Exception):
        pass

    seen: list[dict[str, Any]] = []
    t0 = time.monotonic()

    def on_update(learner: Any, rec: dict[str, Any]) -> None:
        seen.append(rec)
        if rec["external_chunks"] > 0 or time.monotonic() - t0 > 120:
            raise _Done

    errors: list[BaseException] = []

    def run() -> None:
        try:
            train(
                cfg,
                tmp_path / "run",
                run_id,
                _distributed(
                    cfg,
                    run_id,
                    port,
                    run_key_file=tmp_path / "run" / "run.key",
                    external_actors=1,  # admitted: external actors are refused by default
                ),
                progress=False,
                on_update=on_update,
            )
        except _Done:
            pass
        except BaseException as e:
            errors.append(e)

    th = threading.Thread(target=run, daemon=True)
    th.start()
    deadline = time.monotonic() + 60
    while not seen and time.monotonic() < deadline:
        time.sleep(0.2)
    assert seen, "learner never updated"
    actor = subprocess.run(
        [
            sys.executable,
            "-m",
            "trulyppo_app.cli",
            "actor",
            "--connect",
            f"tcp/127.0.0.1:{port}",
            "--run-id",
            run_id,
            "--env",
            "Hopper-v5",
            "--steps-per-env",
            "256",
            "--max-chunks",
            "4",
            "--actor-id",
            "robot-1",
            # the learner keeps the run key in RUN_DIR/run.key; without it no weights verify
            "--run-key-file",
            str(tmp_path / "run" / "run.key"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    th.join(timeout=60)
    assert not errors, errors
    assert actor.returncode == 0, actor.stderr[-2000:]
    assert "sent 4 chunks" in actor.stdout
    assert any(r["external_chunks"] > 0 for r in seen), "the external actor's chunks were unused"


def test_standalone_actor_without_learner_fails_cleanly(tmp_path: Path) -> None:
    port = free_port()
    key_file = tmp_path / "run.key"
    runkey.write_key_file(key_file, runkey.new_key())
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "trulyppo_app.cli",
            "actor",
            "--connect",
            f"tcp/127.0.0.1:{port}",
            "--run-id",
            "nobody",
            "--env",
            "Hopper-v5",
            "--join-timeout",
            "2",
            "--run-key-file",
            str(key_file),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode != 0
    lines = [line for line in res.stderr.splitlines() if line.startswith("trulyppo: error:")]
    assert lines, res.stderr
    assert "Traceback" not in res.stderr, res.stderr


# the CI tier submits the learner as a Ray job in test_startup_load (under CPU load, with
# stricter checks) and in the compose-stack test; this plain one is the slow tier's
@pytest.mark.slow
def test_ray_job_submit(ray_head: dict[str, Any], tmp_path: Path) -> None:
    """``ray job submit`` of the learner against a ``ray start --head`` cluster succeeds."""
    ray_bin = str(Path(sys.executable).parent / "ray")
    run_dir = tmp_path / "job"
    entry = [
        str(Path(sys.executable).parent / "trulyppo"),
        "train",
        "--env",
        "Hopper-v5",
        "--surrogate",
        "truly-ppo",
        "--total-steps",
        "4096",
        "--run-dir",
        str(run_dir),
        "--ray-address",
        "auto",
        "--zenoh-listen",
        f"tcp/127.0.0.1:{free_port()}",
        "--metrics-port",
        "0",
        "--no-progress",
        "--run-id",
        "job-test",
    ]
    cmd = [ray_bin, "job", "submit", "--address", ray_head["address"], "--", *entry]
    deadline = time.monotonic() + 90
    while True:
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=ray_head["env"])
        # the job agent of a fresh head registers a few seconds after the dashboard answers
        if "No available agent" not in res.stderr or time.monotonic() > deadline:
            break
        time.sleep(2)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert "succeeded" in (res.stdout + res.stderr)
    recs = _records(run_dir)
    assert [r["update"] for r in recs] == [1, 2]
