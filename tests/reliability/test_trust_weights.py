"""Authentic weights, for real: while Ray actors train over Zenoh on 127.0.0.1, an attacker
PROCESS on the same bus forges weights (a version that would freeze every actor, unsigned
copies, a shadow queryable answering with them), replays genuine old weights, or, holding the
run key, publishes authentic weights of the wrong shapes. The actors refuse every one (counted
by reason), never crash, and every update trains on both actors' chunks of the current
version."""

from __future__ import annotations

import contextlib
import json
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import ray

from tests.reliability import _helpers as H
from trulyppo import runkey
from trulyppo_learner.run import train

pytestmark = pytest.mark.integration

UPDATES = 10


def _attack(mode: str, endpoint: str, run_id: str, seconds: float, key_file: Path | None
            ) -> subprocess.Popen[str]:  # fmt: skip
    cmd = [sys.executable, "-m", "tests.reliability.attacker", mode, "--connect", endpoint,
           "--run-id", run_id, "--seconds", str(seconds)]  # fmt: skip
    if key_file is not None:
        cmd += ["--key-file", str(key_file)]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.parametrize("mode", ["forge", "replay", "insider"])
def test_actors_refuse_forged_replayed_and_malformed_weights(
    ray_runtime: None, tmp_path: Path, mode: str
) -> None:
    run_id = f"trust-{mode}"
    cfg = H.small_cfg(total_steps=UPDATES * 512, seed=11)
    rt = H.distributed(cfg, run_id, run_key_file=tmp_path / "run" / runkey.KEY_FILE)
    rec = H.Recorder(rt)
    attacker: list[subprocess.Popen[str]] = []
    infos: list[dict] = []

    def launch() -> None:
        # as soon as the learner listens (and, for the insider, has written its key)
        deadline = time.monotonic() + 60
        while not rt.slots and time.monotonic() < deadline:
            time.sleep(0.05)
        key_file = tmp_path / "run" / runkey.KEY_FILE if mode == "insider" else None
        attacker.append(_attack(mode, rt.opts.zenoh_listen[0], run_id, 12.0, key_file))

    def on_update(learner, rec_: dict) -> None:  # type: ignore[no-untyped-def]
        if learner.updates == UPDATES - 1:
            infos.extend(ray.get([s.handle.info.remote() for s in rt.slots], timeout=30))

    t = threading.Thread(target=launch, daemon=True)
    t.start()
    train(cfg, tmp_path / "run", run_id, rec, progress=False, on_update=on_update)
    t.join(timeout=5)
    assert attacker, "the attacker never started"
    out, err = attacker[0].communicate(timeout=60)
    assert attacker[0].returncode == 0, err
    sent = json.loads(out.strip().splitlines()[-1])
    print(f"\n{mode}: attacker sent {sent}; actors: {infos}")
    recs = H.records(tmp_path / "run")
    assert [r["update"] for r in recs] == list(range(1, UPDATES + 1))
    H.assert_finite_records(recs)
    # every update trained on both actors, each chunk collected under the current version
    for k, batch in enumerate(rec.batches):
        assert sorted(c.actor_id.split(".")[0] for c in batch) == ["actor-0", "actor-1"]
        assert {c.policy_version for c in batch} == {k}
    # asked right after version UPDATES-1 was published: each actor holds it or the one before
    # (it swaps between chunks), never the attacker's 2^63-1
    assert len(infos) == 2
    for info in infos:
        assert UPDATES - 2 <= info["version"] <= UPDATES - 1
    refused = {
        k: sum(i["weights_refused"].get(k, 0) for i in infos) for k in ("mac", "replay", "install")
    }
    kept_out = sum(i["weights_kept_out"] for i in infos)
    if mode == "forge":
        assert sum(sent.values()) > 100
        assert refused["mac"] > 100  # the flood never got into a weights inbox
        assert kept_out == refused["mac"] or kept_out > 100
    elif mode == "replay":
        assert sent.get("replayed", 0) > 50
        assert refused["replay"] > 0
    else:
        assert sent["authentic_1d"] > 50
        assert refused["install"] > 0


def test_impersonation_neither_hijacks_a_slot_nor_hides_a_hang(
    ray_runtime: None, tmp_path: Path
) -> None:
    """An attacker process re-labels captured genuine chunks as new incarnations of the slots,
    forges heartbeats of the real incarnations and, holding the run key, floods signed
    heartbeats of made-up external actors; meanwhile actor-1 is SIGSTOPped. The slots keep their
    incarnations, no forged chunk reaches a batch, and the hang is still detected in time."""
    import os
    import signal

    from trulyppo_learner.distributed import UP

    run_id = "trust-impersonate"
    cfg = H.small_cfg(total_steps=14 * 512, seed=12)
    rt = H.distributed(cfg, run_id, heartbeat_timeout=3.0, sync_wait=3.0,
                       run_key_file=tmp_path / "run" / runkey.KEY_FILE)  # fmt: skip
    rec = H.Recorder(rt)
    attacker: list[subprocess.Popen[str]] = []
    stopped: dict[str, float] = {}
    hung_at: list[float] = []

    def watch() -> str:
        state = rt.slots[1].state if len(rt.slots) > 1 else "-"
        if state == "hung" and "at" in stopped and not hung_at:
            hung_at.append(time.monotonic())
        return state

    sampler = H.Sampler(watch, period=0.1)

    def on_update(learner, r: dict) -> None:  # type: ignore[no-untyped-def]
        if r["update"] == 2:
            attacker.append(_attack("impersonate", rt.opts.zenoh_listen[0], run_id, 25.0,
                                    tmp_path / "run" / runkey.KEY_FILE))  # fmt: skip
        if r["update"] == 5:
            pid = H.actor_pid(rt, 1)
            os.kill(pid, signal.SIGSTOP)
            stopped.update(pid=pid, at=time.monotonic())

    try:
        train(cfg, tmp_path / "run", run_id, rec, progress=False, on_update=on_update)
    finally:
        sampler.stop()
        if "pid" in stopped:
            with contextlib.suppress(ProcessLookupError):
                os.kill(int(stopped["pid"]), signal.SIGCONT)
        for p in attacker:
            p.terminate()  # it stops and reports what it sent
    out, _ = attacker[0].communicate(timeout=30)
    sent = json.loads(out.strip().splitlines()[-1]) if out.strip() else {}
    print(f"\nimpersonate: attacker sent {sent}; learner stats {rt.stats}")
    recs = H.records(tmp_path / "run")
    assert [r["update"] for r in recs] == list(range(1, len(recs) + 1))
    assert recs[-1]["env_steps"] >= cfg.total_steps
    # no forged chunk ever reached a batch; every chunk came from a learner-started actor
    ids = {c.actor_id for b in rec.batches for c in b}
    assert not any(re.fullmatch(r"actor-\d+\.e\d{5}", i) for i in ids), ids
    assert all(r["external_chunks"] == 0 for r in recs)
    # the forged heartbeats did not hide the hang: detected within the timeout (+ polling)
    assert hung_at, "the stopped actor was never declared hung"
    assert hung_at[0] - stopped["at"] < 3.0 + 2.0
    assert rt.restarts >= 1
    assert rt.stats["forged"] > 0  # the hijack chunks: refused by the mac, before the inbox
    assert rt.stats["forged_heartbeats"] > 0
    # slot 0 was never taken over: it is up, with one of the learner's incarnations
    assert rt.slots[0].state == UP or rt.slots[0].incarnation is None
    assert sent.get("hijack_chunks", 0) > 10
    assert sent.get("forged_heartbeats", 0) > 10
    assert sent.get("flood_heartbeats", 0) > 100


@pytest.mark.parametrize("admitted", [0, 2])
def test_poisoning_external_chunks_stay_within_their_bounds(
    ray_runtime: None, tmp_path: Path, admitted: int
) -> None:
    """An insider attacker process (it holds the run key) publishes correctly signed external
    chunks of the current version from 64 actor ids: half with rewards and observations scaled
    to 1e6/1e5, each with a fresh env id. With external actors refused (the default) or 2
    admitted: the step count, the normalisers and the reward scaler's state stay what the
    learner's own actors make them; external steps are counted apart."""
    run_id = f"trust-poison-{admitted}"
    cfg = H.small_cfg(total_steps=10 * 512, seed=13)
    from trulyppo_learner.metrics import LearnerMetrics

    m = LearnerMetrics(run_id, cfg.surrogate, cfg.env_id)
    rt = H.distributed(cfg, run_id, m, external_actors=admitted,
                       run_key_file=tmp_path / "run" / runkey.KEY_FILE)  # fmt: skip
    attacker: list[subprocess.Popen[str]] = []

    def on_update(learner, r: dict) -> None:  # type: ignore[no-untyped-def]
        if r["update"] == 1:
            before = rt.inbox.received
            attacker.append(_attack("poison", rt.opts.zenoh_listen[0], run_id, 60.0,
                                    tmp_path / "run" / runkey.KEY_FILE))  # fmt: skip
            # the rest of the run happens under the attack (bounded wait for its first chunks)
            assert H.wait_for(lambda: rt.inbox.received > before + 20, timeout=60), "no attack"

    learner = train(cfg, tmp_path / "run", run_id, rt, progress=False, on_update=on_update,
                    metrics=m)  # fmt: skip
    for p in attacker:
        p.terminate()
    out, _ = attacker[0].communicate(timeout=30)
    sent = json.loads(out.strip().splitlines()[-1])
    rejected = {
        r: H.metric(m, "trulyppo_trajectory_chunks_rejected_total", reason=r)
        for r in ("external", "magnitude", "mac")
    }
    print(f"\npoison (admitted {admitted}): sent {sent}; rejected {rejected}; "
          f"external steps {learner.external_steps}")  # fmt: skip
    recs = H.records(tmp_path / "run")
    assert sent["huge"] > 20
    assert sent["modest"] > 20
    # the step budget is the own actors': exactly 10 updates of 512 steps
    assert [r["env_steps"] for r in recs] == [512 * k for k in range(1, 11)]
    # no 1e6 reward or 1e5 observation ever reached a statistic
    # (the run may end before the learner has looked at every message sent)
    assert rejected["magnitude"] >= 10
    assert float(learner.obs_rms.mean.__abs__().max()) < 100.0
    assert float(learner.reward_scaler.rms.var) < 1e4
    # the reward scaler holds the own envs' streams and at most the admitted actors' few
    assert set(range(cfg.num_envs)) <= set(learner.reward_scaler.returns)
    assert len(learner.reward_scaler.returns) <= cfg.num_envs + admitted * len(recs)
    own_episodes = sum(1 for _ in (tmp_path / "run" / "episodes.jsonl").open())
    assert own_episodes == recs[-1]["episodes"]
    if admitted == 0:
        assert rejected["external"] >= 10
        assert learner.external_steps == 0
        assert all(r["external_chunks"] == 0 for r in recs)
    else:
        # at most 2 external chunks and one batch's worth of external steps per update
        assert all(r["external_chunks"] <= admitted for r in recs)
        assert learner.external_steps <= len(recs) * cfg.batch_size
        assert learner.external_steps > 0
        assert rejected["external"] > 0
    m.close()
