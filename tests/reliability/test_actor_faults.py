"""Actor faults for real: SIGKILL and SIGSTOP of Ray actor processes, and simulators that break.

Every test trains Hopper-v5 (or a flaky Hopper) with 2 Ray actors over Zenoh on 127.0.0.1 and
asserts the run finishes its step budget. Figures are printed (``pytest -s``) for
docs/reliability.md.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import signal
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from tests.reliability import _helpers as H
from tests.reliability.flaky_env import ENV_ID as FLAKY_ENV
from trulyppo_learner import metrics as M
from trulyppo_learner.distributed import UP
from trulyppo_learner.metrics import LearnerMetrics
from trulyppo_learner.run import train

pytestmark = pytest.mark.integration


def _incarnations(rec: H.Recorder, slot: str) -> list[str]:
    seen: list[str] = []
    for batch in rec.batches:
        for c in batch:
            if c.actor_id.startswith(slot + ".") and c.actor_id not in seen:
                seen.append(c.actor_id)
    return seen


def _assert_not_stitched(rec: H.Recorder, actor_id: str, cfg: Any, env_index: int) -> None:
    """Chunks of a restarted incarnation start from the envs' seeds and count episodes from
    the restart: an episode ending at step t of chunk seq s is at most s*T + t + 1 long."""
    T = cfg.steps_per_env
    mine = [c for b in rec.batches for c in b if c.actor_id == actor_id]
    assert mine, f"{actor_id} never reached a batch"
    for c in mine:
        for length, t in zip(c.episode_lengths, c.episode_end_t, strict=True):
            assert length <= c.seq * T + t + 1, (actor_id, c.seq, length, t)
        if c.seq == 0:
            env = gym.make(cfg.env_id)
            first = env.reset(seed=cfg.seed + env_index)[0]
            env.close()
            np.testing.assert_array_equal(c.first_obs[0], first)


# async recovers through the same supervisor (tests/unit/test_supervisor.py): the slow tier
@pytest.mark.parametrize("mode", ["sync", pytest.param("async", marks=pytest.mark.slow)])
def test_sigkill_actor_mid_run(ray_runtime: None, tmp_path: Path, mode: str) -> None:
    run_id = f"kill-actor-{mode}"
    # sync: a fixed budget (every batch waits for the restarted actor or counts it out); async
    # never waits for anyone, so the run goes on until the restarted actor's chunks trained
    # (3 updates more), bounded by a wall-clock deadline: how long a restart takes depends on
    # the machine's load, a fixed step budget would race it
    cfg = H.small_cfg(mode=mode, total_steps=(12 if mode == "sync" else 4000) * 512)
    m = LearnerMetrics(run_id, cfg.surrogate, cfg.env_id)
    rt = H.Recorder(H.distributed(cfg, run_id, m, heartbeat_timeout=5.0, sync_wait=5.0))
    times: dict[int, float] = {}
    killed: dict[str, Any] = {}
    seen: dict[str, Any] = {}

    class _Back(Exception):
        pass

    def on_update(learner: Any, rec: dict[str, Any]) -> None:
        seen["learner"] = learner
        times[rec["update"]] = time.monotonic()
        if rec["update"] == 3:
            pid = H.actor_pid(rt.runtime, 1)
            os.kill(pid, signal.SIGKILL)
            killed.update(pid=pid, at=time.monotonic())
        if mode == "async" and killed:
            inc = _incarnations(rt, "actor-1")
            back_at = next(
                (b[0].update for b in rt.batches if any(c.actor_id in inc[1:] for c in b)), None
            )
            if back_at is not None and rec["update"] >= back_at + 3:
                raise _Back
            assert time.monotonic() - killed["at"] < 240, "actor-1 never trained again"

    t0 = time.monotonic()
    try:
        learner = train(cfg, tmp_path / "run", run_id, rt, progress=False, on_update=on_update)
    except _Back:
        learner = seen["learner"]
    wall = time.monotonic() - t0
    recs = H.records(tmp_path / "run")
    if mode == "sync":
        assert learner.env_steps >= cfg.total_steps
    assert [r["update"] for r in recs] == list(range(1, len(recs) + 1))
    H.assert_finite_records(recs)
    # the restart is counted: in the runtime, the records and the metric
    assert rt.runtime.restarts >= 1
    assert recs[-1]["actor_restarts"] >= 1
    assert H.metric(m, M.ACTOR_RESTARTS_TOTAL) >= 1
    # a new incarnation of actor-1 trained after the kill, and it did not stitch episodes
    inc = _incarnations(rt, "actor-1")
    assert len(inc) >= 2, inc
    for actor_id in inc[1:]:
        _assert_not_stitched(rt, actor_id, cfg, env_index=1)
    back = next(b[0].update for b in rt.batches if any(c.actor_id in inc[1:] for c in b))
    if mode == "sync":
        assert all(r["policy_lag_max"] == 0 for r in recs)
        left_out = sum(r["actors_left_out"] for r in recs)
        assert H.metric(m, M.ACTORS_LEFT_OUT_TOTAL) == left_out
        for r, b in zip(recs, rt.batches, strict=True):
            assert r["chunks"] + r["actors_left_out"] == 2  # every slot: in, or counted out
            assert len({c.env_ids for c in b}) == len(b)  # never two incarnations of a slot
    print(
        f"\n[figures] {mode}: SIGKILL actor-1 after update 3; restarts {rt.runtime.restarts}, "
        f"its new incarnation first trained in update {back} "
        f"({times[back] - killed['at']:.1f} s after the kill); "
        f"updates left without it {sum(r['actors_left_out'] for r in recs)}; "
        f"{len(recs)} updates in {wall:.0f} s"
    )
    m.close()


def test_sigstop_actor_is_detected_as_hung(
    ray_runtime: None, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """A SIGSTOP'd actor is alive to Ray but silent: the heartbeat timeout catches it, it is
    restarted, and sync batches go on without it meanwhile."""
    run_id = "stop-actor"
    cfg = H.small_cfg(total_steps=12 * 512)
    m = LearnerMetrics(run_id, cfg.surrogate, cfg.env_id)
    rt = H.distributed(cfg, run_id, m, heartbeat_timeout=3.0, sync_wait=3.0)
    stopped: dict[str, Any] = {}
    hung_at: list[float] = []

    def watch() -> tuple[float, str]:
        state = rt.slots[1].state if len(rt.slots) > 1 else "-"
        if state != UP and "at" in stopped and not hung_at and state == "hung":
            hung_at.append(time.monotonic())
        return H.metric(m, M.ACTORS_ALIVE), state

    sampler = H.Sampler(watch, period=0.1)

    def on_update(learner: Any, rec: dict[str, Any]) -> None:
        if rec["update"] == 2:
            pid = H.actor_pid(rt, 1)
            os.kill(pid, signal.SIGSTOP)
            stopped.update(pid=pid, at=time.monotonic())

    caplog.set_level(logging.WARNING, logger="trulyppo.learner")
    try:
        learner = train(cfg, tmp_path / "run", run_id, rt, progress=False, on_update=on_update)
    finally:
        samples = sampler.stop()
        if "pid" in stopped:
            with contextlib.suppress(ProcessLookupError):  # Ray killed it, as it should
                os.kill(stopped["pid"], signal.SIGCONT)
    recs = H.records(tmp_path / "run")
    assert learner.env_steps >= cfg.total_steps
    H.assert_finite_records(recs)
    assert "is hung" in caplog.text
    assert rt.restarts >= 1
    alive = [a for _, (a, _) in samples if not math.isnan(a)]
    assert min(alive) <= 1.0, "trulyppo_actors_alive never showed the hung actor"
    assert hung_at, "the slot never went to the hung state"
    detect = hung_at[0] - stopped["at"]
    # not before the timeout (with the sampler's 0.1 s and the last heartbeat's 1 s of slack);
    # after it, a generous 10 s: the learner polls every 0.25 s, but on a loaded 2-core machine
    # its thread and the sampler's may each wait seconds for a core
    assert 3.0 - 1.5 <= detect < 3.0 + 10.0, detect
    assert sum(r["actors_left_out"] for r in recs) >= 1
    print(
        f"\n[figures] SIGSTOP actor-1 after update 2: declared hung {detect:.1f} s later "
        f"(--heartbeat-timeout 3), restarts {rt.restarts}, updates without it "
        f"{sum(r['actors_left_out'] for r in recs)}"
    )
    m.close()


def test_unstable_env_never_reaches_a_batch(ray_runtime: None, tmp_path: Path) -> None:
    """Actors on a Hopper that raises, returns NaN/Inf/1e30 and goes MuJoCo-unstable now and
    then: the run finishes, nothing restarts, errors are counted by reason, no record or
    parameter turns non-finite, and the discarded samples never reach a batch."""
    run_id = "flaky-env"
    cfg = H.small_cfg(env_id=FLAKY_ENV, total_steps=10 * 512)
    m = LearnerMetrics(run_id, cfg.surrogate, cfg.env_id)
    rt = H.Recorder(H.distributed(cfg, run_id, m))
    learner = train(cfg, tmp_path / "run", run_id, rt, progress=False, metrics=m)
    recs = H.records(tmp_path / "run")
    assert learner.env_steps >= cfg.total_steps
    H.assert_finite_records(recs)
    assert np.isfinite(learner.model.flat.detach().numpy()).all()
    assert rt.runtime.restarts == 0
    by_reason = {r: H.metric(m, M.ENV_ERRORS_TOTAL, reason=r) for r in M.ENV_ERROR_REASONS}
    total = sum(by_reason.values())
    assert total == sum(r["env_errors"] for r in recs) > 0
    assert sum(v > 0 for v in by_reason.values()) >= 3, by_reason
    invalid = sum(r["invalid_samples"] for r in recs)
    assert invalid > 0
    for r, b in zip(recs, rt.batches, strict=True):
        assert r["samples"] == sum(c.num_valid for c in b)
        assert r["invalid_samples"] == sum(c.env_steps - c.num_valid for c in b)
    print(
        f"\n[figures] flaky Hopper: {int(total)} env errors "
        f"({', '.join(f'{k} {int(v)}' for k, v in by_reason.items() if v)}), "
        f"{invalid} of {sum(r['samples'] + r['invalid_samples'] for r in recs)} samples "
        f"discarded, 0 restarts, every record finite"
    )
    m.close()
