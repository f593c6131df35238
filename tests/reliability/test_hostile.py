"""Bad input for real: a hostile Zenoh peer floods a TRAINING learner's ``traj/**`` with more than
10,000 mutations of real chunks; the learner keeps training, counts every one by reason, and no
update record ever turns non-finite.

The attacker here is an insider: it holds the run key, so it can sign its mutations as the
external actor it claims to be (they pass the mac and reach every validator); what it sends
as a Ray actor slot is refused by the mac, since it lacks that slot's key."""

from __future__ import annotations

import re
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from tests.reliability import _helpers as H
from trulyppo import runkey, wire
from trulyppo import transport as tp
from trulyppo.policy import ActorCritic, PolicySpec
from trulyppo.rollout import Collector
from trulyppo_learner import metrics as M
from trulyppo_learner.metrics import LearnerMetrics
from trulyppo_learner.run import train

pytestmark = pytest.mark.integration

HOSTILE = "ext-hostile"
REAL_KEY = re.compile(r"trulyppo/soak/traj/actor-\d+\.[0-9a-f]{6}")


def _base_chunk(run_id: str, hidden: tuple[int, ...]) -> bytes:
    """A valid Hopper chunk of a would-be external actor (its own env ids)."""
    spec = PolicySpec(11, "box", 3, hidden)
    c = Collector("Hopper-v5", [1_000_000], 0, spec, 32, run_id, HOSTILE, normalize=False)
    c.set_weights(0, ActorCritic(spec, seed=0).numpy_state(), {})
    data = wire.encode_chunk(c.collect())
    c.close()
    return data


def _arr(a: Any) -> dict[str, Any]:
    a = np.ascontiguousarray(a)
    return {"dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}


def _mutations(base: bytes, rng: np.random.Generator) -> Iterator[tuple[str, bytes]]:
    """Endless (kind, payload) pairs; every payload is invalid (none may ever be accepted)."""
    msg = msgpack.unpackb(base, raw=False)
    T, V = msg["rewards"]["shape"]

    def repack(**changes: Any) -> bytes:
        m = dict(msg)
        m.update(changes)
        m["mac"] = m.pop("mac")  # the mac stays the last field (an insider re-signs it)
        return bytes(msgpack.packb(m, use_bin_type=True))

    obs = np.frombuffer(msg["obs"]["data"], "<f8").reshape(msg["obs"]["shape"])
    rewards = np.frombuffer(msg["rewards"]["data"], "<f8").reshape(T, V)
    bad_mask = np.ones((T, V), bool)
    bad_mask[T // 2 :, 0] = False  # starts mid-episode (no done before it)
    while True:
        k = int(rng.integers(0, 1 << 30))
        yield "truncated", base[: k % (len(base) - 1)]
        yield "random", rng.bytes(1 + k % 2000)
        yield "schema", repack(schema=1)
        yield "run_id", repack(run_id="someone-else")
        yield "dtype", repack(obs={**msg["obs"], "dtype": "<f2"})
        yield "shape", repack(obs=_arr(obs[:, :, :5]))
        yield "nan", repack(rewards=_arr(np.where(rewards == rewards[0, 0], np.nan, rewards)))
        yield "huge", repack(obs=_arr(obs * 0 + 1e30))
        yield "inf", repack(values=_arr(np.full((T, V), np.inf)))
        yield "claimed_length", b"\x8f\xa3obs\xc6\x7f\xff\xff\xff\x00"  # bin32 of 2 GiB
        yield "claimed_map", b"\xdf\xff\xff\xff\xff"
        yield "nesting", b"\x91" * (50 + k % 500) + b"\x00"
        yield "ext", repack(seq=msgpack.ExtType(1, b"x"))
        yield "timestamp", b"\xd6\xff\x00\x00\x00\x01"
        yield "future_version", repack(policy_version=10**9)
        yield "negative_seq", repack(seq=-1)
        yield "unknown_field", repack(extra=1)
        yield (
            "missing_field",
            bytes(msgpack.packb({x: y for x, y in msg.items() if x != "valid"}, use_bin_type=True)),
        )
        yield "actor_id", repack(actor_id="ext-other")
        yield "mask", repack(valid=_arr(bad_mask))
        yield "env_errors", repack(env_errors={"bogus": 1})
        yield "owned_env_ids", repack(env_ids=_arr(np.array([0], np.int64)))
        yield "bool_bytes", repack(terminated={**msg["terminated"], "data": b"\x02" * (T * V)})


@pytest.mark.parametrize("mode", ["sync", pytest.param("async", marks=pytest.mark.slow)])
def test_hostile_flood_while_training(ray_runtime: None, tmp_path: Path, mode: str) -> None:
    run_id = "soak"
    cfg = H.small_cfg(mode=mode, total_steps=400 * 512)
    m = LearnerMetrics(run_id, cfg.surrogate, cfg.env_id)
    rt = H.distributed(cfg, run_id, m, inbox_capacity=4096, max_message_bytes=4 << 20)
    endpoint = rt.opts.zenoh_listen[0]
    base = _base_chunk(run_id, cfg.hidden)
    target = 11_500
    sent: dict[str, int] = {}
    report: dict[str, Any] = {}
    errors: list[BaseException] = []

    def attack() -> None:
        try:
            session = tp.open_session(tp.ZenohSettings(mode="peer", connect=(endpoint,)))
        except BaseException as e:
            errors.append(e)
            return
        spy = tp.BoundedInbox(capacity=64)
        sub = tp.subscribe(session, tp.traj_selector(run_id), spy)
        pubs: dict[str, tp.TopicPublisher] = {}

        def put(key: str, payload: bytes) -> None:
            if key not in pubs:
                pubs[key] = tp.declare_trajectory_publisher(session, key)
            pubs[key].put(payload)

        ext_key = runkey.external_actor_key(rt.run_key, HOSTILE)

        def signed(payload: bytes) -> bytes:
            # a mac under its own (external) key: a map whose last field is the mac gets it
            # replaced, anything else gets a mac field appended (trailing bytes: malformed)
            tail = b"\xa3mac\xc4\x20"
            if payload[-32 - len(tail) : -32] != tail:
                payload = payload + tail + bytes(32)
            head = payload[:-32]
            return head + wire.weights_mac(ext_key, head)

        try:
            assert tp.wait_connected(session, 10)
            time.sleep(0.5)
            rng = np.random.default_rng(0)
            gen = _mutations(base, rng)
            own = tp.traj_key(run_id, HOSTILE)
            spoofed = tp.traj_key(run_id, "actor-0.evil00")
            replayed: set[bytes] = set()
            t0 = time.monotonic()
            n = 0
            while n < target:
                kind, payload = next(gen)
                # most on its own key, signed; a few on a spoofed key of a Ray actor (whose key
                # it does not have) and a few unsigned
                if n % 500 == 0:
                    put(spoofed, payload)
                    kind = "spoofed"
                elif n % 97 == 0:
                    put(own, payload)
                    kind = "unsigned"
                else:
                    put(own, signed(payload))
                sent[kind] = sent.get(kind, 0) + 1
                n += 1
                # replays: real chunks captured off the bus, re-sent on their own key
                for real in spy.drain(8):
                    if not REAL_KEY.fullmatch(real.key) or real.payload in replayed:
                        continue  # our own messages (a session hears itself), or done already
                    replayed.add(real.payload)
                    for _ in range(2):
                        put(real.key, real.payload)
                        sent["replay"] = sent.get("replay", 0) + 1
                        n += 1
                if n % 200 == 0:
                    time.sleep(0.01)  # a flood, not a benchmark of the loopback
            report["seconds"] = time.monotonic() - t0
            # keep the session open until the learner has seen everything (closing it may drop
            # what Zenoh still queues), bounded
            total = sum(sent.values())
            H.wait_for(lambda: seen() >= total, timeout=30, period=0.1)
            report["drained"] = time.monotonic() - t0
        except BaseException as e:
            errors.append(e)
        finally:
            report["done"] = time.monotonic()
            sub.undeclare()
            for p in pubs.values():
                p.close()
            session.close()

    def seen() -> float:
        rejected = sum(H.metric(m, M.CHUNKS_REJECTED_TOTAL, reason=r) for r in M.REJECTION_REASONS)
        return rejected + H.metric(m, M.CHUNKS_DROPPED_TOTAL) + len(rt.inbox)

    attacker = threading.Thread(target=attack, daemon=True)
    updates_at: dict[int, float] = {}

    class _Done(Exception):
        pass

    def on_update(learner: Any, rec: dict[str, Any]) -> None:
        updates_at[rec["update"]] = time.monotonic()
        if rec["update"] == 2:
            attacker.start()
        if "done" in report and len([t for t in updates_at.values() if t > report["done"]]) >= 3:
            raise _Done
        if rec["update"] >= 350:
            raise AssertionError(f"the attack did not finish: {sent}")

    with pytest.raises(_Done):
        train(cfg, tmp_path / "run", run_id, rt, progress=False, on_update=on_update, metrics=m)
    attacker.join(timeout=60)
    assert not errors, errors
    total_sent = sum(sent.values())
    assert total_sent >= 10_000
    recs = H.records(tmp_path / "run")
    H.assert_finite_records(recs)
    # it kept training during the flood, on its own actors' chunks only
    start, end = updates_at[2], report["done"]
    during = [u for u, t in updates_at.items() if start < t <= end]
    assert len(during) >= 3, (len(during), report)
    assert all(r["external_chunks"] == 0 for r in recs)
    if mode == "sync":
        assert all(r["chunks"] == 2 for r in recs)
        assert all(r["policy_lag_max"] == 0 for r in recs)
    # everything was counted, by reason; nothing hostile was dropped unseen or accepted
    by_reason = {r: H.metric(m, M.CHUNKS_REJECTED_TOTAL, reason=r) for r in M.REJECTION_REASONS}
    rejected = sum(by_reason.values())
    dropped = H.metric(m, M.CHUNKS_DROPPED_TOTAL)
    unread = len(rt.inbox)  # still queued when the run stopped (may include real chunks)
    assert rejected <= total_sent
    assert rejected + dropped + unread >= total_sent, (rejected, dropped, unread, sent)
    assert rejected >= 10_000
    for reason in (
        "malformed",
        "schema",
        "run_id",
        "dtype",
        "shape",
        "non_finite",
        "magnitude",
        "length",
        "nesting",
        "ext_type",
        "policy_version",
        "seq",
        "unknown_field",
        "missing_field",
        "actor_id",
        "mask",
        "type",
        "env_ids",
        "replay",
        "mac",
    ):
        assert by_reason[reason] > 0, (reason, by_reason)
    rate = rejected / report["seconds"]
    print(
        f"\n[figures] hostile soak ({mode}): {total_sent} messages in {report['seconds']:.1f} s "
        f"({rate:.0f}/s), {int(rejected)} rejected, {int(dropped)} dropped "
        f"({rt.inbox.dropped_priority} of them on the actors' lane), 0 accepted; "
        f"{len(during)} updates during the flood; reasons: "
        + ", ".join(f"{k} {int(v)}" for k, v in sorted(by_reason.items()) if v)
    )
    m.close()
