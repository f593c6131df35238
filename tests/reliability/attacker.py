"""A hostile party on the bus, as a real separate process: ``python -m tests.reliability.attacker
MODE --connect ENDPOINT --run-id RUN --seconds S [--key-file F]``. Every loop is bounded by
``--seconds``; at the end it prints one JSON line of what it sent.

Modes (weights):
  forge    publishes forged weights (policy_version 2^63-1; signed with a key of its own, or
           unsigned) and answers weights queries with them (a shadow queryable)
  replay   captures the learner's genuine weights and keeps re-publishing the oldest one
  insider  holds the real run key (--key-file), captures the learner's weights and publishes
           authentic copies under ever newer versions with one weight array made 1-D

Modes (poisoning, an insider with the run key: --key-file):
  poison   publishes correctly signed external chunks built from a real Hopper collector, their
           rewards and observations multiplied to 1e6, from many actor ids with fresh env ids,
           plus a flood of valid-looking (modest) chunks, to skew the normalisers, exhaust the
           step budget and grow the reward scaler's per-env state

Modes (Atari frames, an insider with the run key: --key-file):
  frames   publishes correctly signed external chunks of an Atari run that break the frame
           schema in valid-looking ways: frames as float32 (in range 0-255), cropped frames,
           frames flattened to [T, V, obs_dim], and whole-game episode records at steps where
           nothing ended (a fake learning curve)

Modes (actors):
  impersonate  learns the Ray actors' incarnation ids off the bus and then (a) publishes their
           genuine captured chunks re-labelled as a new incarnation of the same slot
           ("actor-<i>.<random>", the slot's env ids: a would-be slot hijack), (b) forges
           heartbeats of the real incarnations (to hide a hang), and, with --key-file, (c)
           floods correctly signed heartbeats of made-up external actors (to evict real ones)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import signal
import sys
import time

import numpy as np
import zenoh

from trulyppo import runkey, transport, wire
from trulyppo.chunk import WeightsMessage

_STOP: list[int] = []


def _running(end: float) -> bool:
    """Bounded by --seconds; SIGTERM ends it early (it still reports what it sent)."""
    return not _STOP and time.monotonic() < end


def _session(endpoint: str) -> zenoh.Session:
    return transport.open_session(transport.ZenohSettings(mode="client", connect=(endpoint,)))


def _fake(run_id: str, version: int) -> WeightsMessage:
    rng = np.random.default_rng(version % 1000)
    return WeightsMessage(
        run_id=run_id,
        policy_version=version,
        state={"pi.0.weight": rng.normal(size=(32, 11)).astype(np.float32) * 100.0},
        obs_norm={},
        surrogate="truly-ppo",
        surrogate_params={},
        mode="sync",
    )


def _impersonate(
    session: zenoh.Session, a: argparse.Namespace, end: float, period: float, sent: dict
) -> None:
    import msgpack

    chunks = transport.BoundedInbox(capacity=8)
    beats = transport.BoundedInbox(capacity=64)
    subs = [
        transport.subscribe(session, transport.traj_selector(a.run_id), chunks),
        transport.subscribe(session, transport.heartbeat_selector(a.run_id), beats),
    ]
    pubs: dict[str, zenoh.Publisher] = {}

    def put(key: str, payload: bytes) -> None:
        if key not in pubs:
            pubs[key] = session.declare_publisher(key)
        pubs[key].put(payload)

    ext_key = runkey.read_key_file(a.key_file) if a.key_file else None
    real_ids: set[str] = set()
    captured: dict[int, dict] = {}
    n = 0
    while _running(end):
        for m in chunks.drain(8) + beats.drain(64):
            aid = m.key.rsplit("/", 1)[-1]
            if re.fullmatch(r"actor-\d+\.e\d{5}", aid):
                continue  # its own (a session hears itself)
            if aid.startswith("actor-"):
                real_ids.add(aid)
            if "/traj/" in m.key and aid.startswith("actor-"):
                captured[int(aid.split("-")[1].split(".")[0])] = msgpack.unpackb(m.payload)
        for slot, raw in captured.items():  # (a) a "new incarnation" of the slot, its env ids
            evil = f"actor-{slot}.e{n % 100000:05d}"
            msg = dict(raw, actor_id=evil, seq=0)
            msg["mac"] = msg.pop("mac")
            put(transport.traj_key(a.run_id, evil), msgpack.packb(msg, use_bin_type=True))
            sent["hijack_chunks"] = sent.get("hijack_chunks", 0) + 1
        for aid in real_ids:  # (b) "I am alive" on behalf of the real incarnations
            hb = wire.ControlMessage(wire.KIND_HEARTBEAT, a.run_id, aid, 1, 0, time.time())
            put(transport.heartbeat_key(a.run_id, aid), wire.encode_control(hb, runkey.new_key()))
            sent["forged_heartbeats"] = sent.get("forged_heartbeats", 0) + 1
        if ext_key is not None:  # (c) genuine-looking heartbeats of many external actors
            for k in range(20):
                aid = f"ext-flood{(n * 20 + k) % 5000}"
                hb = wire.ControlMessage(wire.KIND_HEARTBEAT, a.run_id, aid, 1, 0, time.time())
                payload = wire.encode_control(hb, runkey.external_actor_key(ext_key, aid))
                put(transport.heartbeat_key(a.run_id, aid), payload)
                sent["flood_heartbeats"] = sent.get("flood_heartbeats", 0) + 1
        n += 1
        time.sleep(period)
    for sub in subs:
        sub.undeclare()
    for pub in pubs.values():
        pub.undeclare()
    sent["real_ids_seen"] = len(real_ids)


def _poison(
    session: zenoh.Session, a: argparse.Namespace, end: float, period: float, sent: dict
) -> None:
    from trulyppo.policy import ActorCritic, PolicySpec
    from trulyppo.rollout import Collector

    real = runkey.read_key_file(a.key_file)
    spec = PolicySpec(11, "box", 3, (32, 32))
    col = Collector("Hopper-v5", [7_000_000], 0, spec, a.steps, a.run_id, "ext-poison0")
    col.set_weights(0, ActorCritic(spec, seed=0).numpy_state(), {})
    base = col.collect()
    col.close()
    pubs: dict[str, zenoh.Publisher] = {}
    weights = transport.BoundedInbox(capacity=1)
    wsub = transport.subscribe(session, transport.weights_key(a.run_id), weights)
    version = 0
    n = 0
    while _running(end):
        w = weights.get(0.0)
        if w is not None:  # chunks of the current version are the ones a sync batch takes
            version = wire.decode_weights(w.payload, run_id=a.run_id, max_bytes=1 << 24,
                                          key=real).policy_version  # fmt: skip
        n += 1
        aid = f"ext-poison{n % 64}"
        huge = n % 2 == 0
        chunk = dataclasses.replace(
            base,
            actor_id=aid,
            seq=n,
            policy_version=version,
            env_ids=np.array([7_000_000 + n], np.int64),  # a new env id every time
            rewards=base.rewards * (1e6 if huge else 1.0),
            obs=base.obs * (1e5 if huge else 1.0),
            episode_returns=base.episode_returns * (1e6 if huge else 1.0),
        )
        key = transport.traj_key(a.run_id, aid)
        if key not in pubs:
            pubs[key] = session.declare_publisher(key)
        pubs[key].put(wire.encode_chunk(chunk, runkey.external_actor_key(real, aid)))
        sent["huge" if huge else "modest"] = sent.get("huge" if huge else "modest", 0) + 1
        time.sleep(period)
    wsub.undeclare()
    for pub in pubs.values():
        pub.undeclare()


def _frames(
    session: zenoh.Session, a: argparse.Namespace, end: float, period: float, sent: dict
) -> None:
    from trulyppo.chunk import Chunk

    real = runkey.read_key_file(a.key_file)
    rng = np.random.default_rng(0)
    t, v = 8, 1
    base = Chunk(
        run_id=a.run_id, actor_id="ext-frames", seq=0, policy_version=0,
        env_ids=np.array([9_000_000], np.int64),
        obs=rng.integers(0, 256, (t, v, 4, 84, 84), dtype=np.uint8),
        actions=rng.integers(0, 4, (t, v)), logp=np.full((t, v), -np.log(4.0)),
        dist_params=np.zeros((t, v, 4)), values=np.zeros((t, v)), rewards=np.zeros((t, v)),
        terminated=np.zeros((t, v), bool), truncated=np.zeros((t, v), bool),
        final_index=np.zeros(0, np.int64), final_obs=np.zeros((0, 4, 84, 84), np.uint8),
        final_values=np.zeros(0), bootstrap_obs=np.zeros((v, 4, 84, 84), np.uint8),
        bootstrap_values=np.zeros(v),
    )  # fmt: skip
    variants = {
        "float_frames": {"obs": base.obs.astype(np.float32)},
        "cropped_frames": {"obs": np.ascontiguousarray(base.obs[..., :80])},
        "flat_frames": {"obs": base.obs.reshape(t, v, -1)},
        "fake_game": {
            "episode_returns": np.array([864.0]),
            "episode_lengths": np.array([400], np.int64),
            "episode_end_t": np.array([3], np.int64),
        },
    }
    aid = "ext-frames"
    pub = session.declare_publisher(transport.traj_key(a.run_id, aid))
    n = 0
    while _running(end):
        for name, change in variants.items():
            n += 1
            chunk = dataclasses.replace(base, seq=n, **change)
            pub.put(wire.encode_chunk(chunk, runkey.external_actor_key(real, aid)))
            sent[name] = sent.get(name, 0) + 1
        time.sleep(period)
    pub.undeclare()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument(
        "mode", choices=["forge", "replay", "insider", "impersonate", "poison", "frames"]
    )
    p.add_argument("--steps", type=int, default=256, help="poison: steps per chunk")
    p.add_argument("--connect", required=True)
    p.add_argument("--run-id", required=True)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--rate", type=float, default=200.0, help="messages per second")
    p.add_argument("--key-file", default=None)
    a = p.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda signum, _f: _STOP.append(signum))
    session = _session(a.connect)
    key = transport.weights_key(a.run_id)
    sent: dict[str, int] = {}
    end = time.monotonic() + a.seconds
    period = 1.0 / a.rate
    pub = session.declare_publisher(key)
    queryable = None
    try:
        if a.mode == "forge":
            own_key = runkey.new_key()
            frozen = wire.encode_weights(_fake(a.run_id, wire.MAX_INT64), own_key)
            unsigned = frozen[:-32] + bytes(32)

            def answer(query: zenoh.Query) -> None:
                query.reply(key, frozen)

            queryable = session.declare_queryable(key, answer)
            while _running(end):
                for name, payload in (("forged_v2^63-1", frozen), ("unsigned", unsigned)):
                    pub.put(payload)
                    sent[name] = sent.get(name, 0) + 1
                time.sleep(period)
        elif a.mode == "replay":
            inbox = transport.BoundedInbox(capacity=64)
            sub = transport.subscribe(session, key, inbox)
            captured: list[tuple[int, bytes]] = []
            while _running(end):
                msg = inbox.get(0.0)
                if msg is not None:
                    v = wire.decode_weights(msg.payload, run_id=a.run_id, max_bytes=1 << 24,
                                            key=None).policy_version  # fmt: skip
                    captured.append((v, msg.payload))
                if len(captured) >= 2:
                    pub.put(min(captured)[1])  # the oldest genuine message, again and again
                    sent["replayed"] = sent.get("replayed", 0) + 1
                time.sleep(period)
            sub.undeclare()
            sent["captured_versions"] = len(captured)
        elif a.mode == "impersonate":
            _impersonate(session, a, end, period, sent)
        elif a.mode == "poison":
            _poison(session, a, end, period, sent)
        elif a.mode == "frames":
            _frames(session, a, end, period, sent)
        else:
            real = runkey.read_key_file(a.key_file)
            inbox = transport.BoundedInbox(capacity=4)
            sub = transport.subscribe(session, key, inbox)
            genuine: WeightsMessage | None = None
            v = 1000
            while _running(end):
                msg = inbox.get(0.0)
                if msg is not None:
                    genuine = wire.decode_weights(msg.payload, run_id=a.run_id, max_bytes=1 << 24,
                                                  key=real, copy=True)  # fmt: skip
                if genuine is not None:
                    v += 1
                    state = dict(genuine.state)
                    state["pi.0.weight"] = state["pi.0.weight"].reshape(-1)  # 1-D: IndexError
                    bad = dataclasses.replace(genuine, policy_version=v, state=state)
                    pub.put(wire.encode_weights(bad, real))
                    sent["authentic_1d"] = sent.get("authentic_1d", 0) + 1
                time.sleep(period)
            sub.undeclare()
    finally:
        if queryable is not None:
            queryable.undeclare()
        pub.undeclare()
        session.close()
    print(json.dumps(sent), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
