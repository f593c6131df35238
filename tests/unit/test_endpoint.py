"""The learner endpoint: what a received message passes before it can reach a batch, counted by
reason; one test over a real Zenoh session on 127.0.0.1, the others through the inbox's
``put`` (exactly what the Zenoh callback calls). No Ray."""

from __future__ import annotations

import logging
import time
from collections import Counter
from typing import Any

import numpy as np
import pytest

from trulyppo import runkey, transport, wire
from trulyppo.chunk import Chunk
from trulyppo.config import TrainConfig, build_config
from trulyppo.errors import ConfigError
from trulyppo_learner import endpoint as E
from trulyppo_learner.runtime_options import RuntimeOptions
from trulyppo_learner.supervisor import HUNG, UP, Slot

RUN = "ep-test"
RUN_KEY = runkey.new_key()
SLOT_KEYS = [runkey.new_key(), runkey.new_key()]


@pytest.fixture(scope="module")
def cfg() -> TrainConfig:
    # 2 Ray slots x 1 env: env ids 0 and 1 belong to them; a cheap env (no MuJoCo)
    overrides = {"env_id": "Pendulum-v1", "actors": 2, "envs_per_actor": 1, "steps_per_env": 64}
    return build_config({**overrides, "minibatches": 2, "checkpoint_every": 0}, discrete=False)


class Metrics:
    def __init__(self) -> None:
        self.rejected: Counter[str] = Counter()
        self.n = Counter[str]()

    def chunk_rejected(self, reason: str) -> None:
        self.rejected[reason] += 1

    def chunk_accepted(self) -> None:
        self.n["accepted"] += 1

    def chunk_stale(self) -> None:
        self.n["stale"] += 1

    def chunk_dropped(self, k: int) -> None:
        self.n["dropped"] += k

    def set_transport_degraded(self, on: bool) -> None:
        self.n["degraded"] = int(on)


class Rig:
    def __init__(self, cfg: TrainConfig, **opts: Any) -> None:
        self.slots = [Slot(i, (i,), f"h{i}", None, state=UP) for i in range(2)]
        self.alive: list[tuple[int, str]] = []
        self.metrics = Metrics()
        self.ep = E.LearnerEndpoint(
            cfg,
            RUN,
            RuntimeOptions(**opts),
            run_key=RUN_KEY,
            slot_keys=SLOT_KEYS,
            slots=self.slots,
            on_alive=lambda s, aid, _when: self.alive.append((s.index, aid)),
            metrics=self.metrics,
        )

    def send(self, actor_id: str, payload: bytes, version: int = 0) -> Chunk | None:
        """Deliver one trajectory message; the decoded chunk (None: refused or rejected)."""
        self.ep.inbox.put(transport.traj_key(RUN, actor_id), payload)
        msg = self.ep.inbox.get(0.0)
        return None if msg is None else self.ep.decode(msg, version)


def chunk(actor_id: str, env_ids: tuple[int, ...] = (0,), **kw: Any) -> Chunk:
    t, v = 8, len(env_ids)
    reward = kw.pop("reward", 0.5)
    obs = kw.pop("obs", 0.1)
    return Chunk(
        run_id=RUN,
        actor_id=actor_id,
        seq=kw.pop("seq", 0),
        policy_version=kw.pop("version", 0),
        env_ids=np.array(env_ids, np.int64),
        obs=np.full((t, v, 3), obs),
        actions=np.zeros((t, v, 1)),
        logp=np.full((t, v), -1.0),
        dist_params=np.zeros((t, v, 2)),
        values=np.zeros((t, v)),
        rewards=np.full((t, v), reward),
        terminated=np.zeros((t, v), bool),
        truncated=np.zeros((t, v), bool),
        final_index=np.zeros(0, np.int64),
        final_obs=np.zeros((0, 3)),
        final_values=np.zeros(0),
        bootstrap_obs=np.zeros((v, 3)),
        bootstrap_values=np.zeros(v),
    )


def own(slot: int, token: str = "a", **kw: Any) -> tuple[str, bytes]:
    aid = f"actor-{slot}.{token}"
    return aid, wire.encode_chunk(chunk(aid, kw.pop("env_ids", (slot,)), **kw), SLOT_KEYS[slot])


def external(aid: str, env_ids: tuple[int, ...] = (7,), **kw: Any) -> tuple[str, bytes]:
    key = runkey.external_actor_key(RUN_KEY, aid)
    return aid, wire.encode_chunk(chunk(aid, env_ids, **kw), key)


def test_real_session_admits_authentic_messages_only(cfg: TrainConfig, free_tcp_port: int) -> None:
    port = free_tcp_port
    r = Rig(cfg, zenoh_listen=(f"tcp/127.0.0.1:{port}",))
    r.ep.open()
    # an actor as the learner configures it: its settings dial the learner's listener
    actor = transport.open_session(transport.ZenohSettings.from_dict(E.actor_zenoh(r.ep.opts)))
    try:
        aid, genuine = own(0)
        pub = transport.declare_trajectory_publisher(actor, transport.traj_key(RUN, aid), 1 << 20)
        hb = transport.declare_heartbeat_publisher(actor, transport.heartbeat_key(RUN, "actor-1.b"))
        deadline = time.monotonic() + 10
        while not pub.has_subscribers and time.monotonic() < deadline:
            time.sleep(0.01)
        pub.put(wire.encode_chunk(chunk(aid), runkey.new_key()))  # "of actor-0", wrong key
        pub.put(genuine)
        beat = wire.ControlMessage(wire.KIND_HEARTBEAT, RUN, "actor-1.b", 1, 0, time.time())
        hb.put(wire.encode_control(beat, SLOT_KEYS[0]))  # signed with another slot's key
        hb.put(wire.encode_control(beat, SLOT_KEYS[1]))
        msg = r.ep.inbox.get(10.0)
        assert msg is not None
        assert r.ep.decode(msg, 0) is not None
        deadline = time.monotonic() + 10
        while len(r.ep.hb_inbox) < 1 and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        actor.close()
        r.ep.close()
    r.ep.drain_heartbeats()
    r.ep.account_drops()
    assert r.ep.stats["accepted"] == 1
    assert r.ep.stats["heartbeats"] == 1
    assert r.ep.stats["forged"] == 1
    assert r.ep.stats["forged_heartbeats"] == 1
    assert r.ep.stats["rejected"] == 1  # the forged chunk; forged heartbeats are not chunks
    assert r.metrics.rejected == {wire.R_MAC: 2}
    assert r.alive == [(0, "actor-0.a"), (1, "actor-1.b")]
    assert r.ep.inbox.received == 2


def test_stale_duplicate_and_foreign_chunks_are_counted_by_reason(cfg: TrainConfig) -> None:
    r = Rig(cfg, external_actors=1)
    assert r.send(*own(0)) is not None
    assert r.send(*own(0)) is None  # the same seq again
    assert r.send(*own(1, env_ids=(0,))) is None  # slot 1 claims slot 0's env
    assert r.send(*external("robot-1", env_ids=(1,))) is None  # an outsider claims a Ray env
    assert r.send(*own(0, seq=1, version=3), version=2) is None  # from the future
    assert r.send(*own(0, seq=2, obs=np.nan)) is None
    r.slots[1].lost.add("actor-1.old")
    assert r.send(*own(1, "old")) is None  # a zombie of a lost incarnation: stale
    assert r.metrics.rejected == {
        wire.R_REPLAY: 1,
        wire.R_ENV_IDS: 2,
        wire.R_POLICY_VERSION: 1,
        wire.R_NON_FINITE: 1,
    }
    assert r.ep.stats["rejected"] == 5
    assert r.ep.stats["accepted"] == 1
    assert r.ep.stats["stale"] == 1
    assert r.metrics.n["stale"] == 1
    # a slot's rejected chunks mark it (sync waits for it at most --sync-wait), a replay not
    assert r.slots[1].rejected_reason == wire.R_ENV_IDS
    assert r.slots[0].rejected_reason == wire.R_NON_FINITE
    assert r.alive == [(0, "actor-0.a")]


def test_a_replay_does_not_mark_the_slot(cfg: TrainConfig) -> None:
    r = Rig(cfg)
    r.send(*own(0))
    r.send(*own(0))
    assert r.metrics.rejected == {wire.R_REPLAY: 1}
    assert r.slots[0].rejected_at == 0.0


def test_external_actors_are_admitted_within_limits(cfg: TrainConfig) -> None:
    r = Rig(cfg, external_actors=1, external_max_reward=10.0)
    assert r.send(*external("robot-1")) is not None
    assert r.send(*external("robot-2", env_ids=(8,))) is None  # no room for a second one
    assert r.send(*external("robot-1", seq=1, reward=11.0)) is None
    assert r.send(*external("robot-1", seq=2, obs=2e4)) is None
    assert r.metrics.rejected == {wire.R_EXTERNAL: 1, wire.R_MAGNITUDE: 2}
    assert r.alive == []  # external actors are not supervised
    # nobody is admitted when --external-actors is 0
    r0 = Rig(cfg)
    assert r0.send(*external("robot-1")) is None
    assert r0.metrics.rejected == {wire.R_EXTERNAL: 1}


def test_external_cap_per_batch(cfg: TrainConfig) -> None:
    r = Rig(cfg, external_actors=2, external_max_steps=12)
    chunks = [chunk(f"robot-{i}", (7 + i,)) for i in range(3)]  # 8 steps each
    assert r.ep.external_cap(chunks) == chunks[:1]  # 16 steps > 12
    assert r.metrics.rejected == {wire.R_EXTERNAL: 2}
    r = Rig(cfg, external_actors=2)  # steps capped at one batch (128)
    assert r.ep.external_cap(chunks) == chunks[:2]  # at most 2 chunks


def test_heartbeats_of_strangers_and_bad_ones(cfg: TrainConfig) -> None:
    r = Rig(cfg)
    other = wire.ControlMessage(wire.KIND_HEARTBEAT, "other-run", "actor-0.a", 1, 0, time.time())
    r.ep.hb_inbox.put(
        transport.heartbeat_key(RUN, "actor-0.a"), wire.encode_control(other, SLOT_KEYS[0])
    )
    robot = wire.ControlMessage(wire.KIND_HEARTBEAT, RUN, "robot-1", 1, 0, time.time())
    key = runkey.external_actor_key(RUN_KEY, "robot-1")
    r.ep.hb_inbox.put(transport.heartbeat_key(RUN, "robot-1"), wire.encode_control(robot, key))
    r.ep.drain_heartbeats()
    assert r.ep.stats["heartbeats_rejected"] == 1
    assert r.ep.stats["heartbeats"] == 0
    assert r.alive == []


def test_a_full_inbox_counts_its_drops(cfg: TrainConfig) -> None:
    r = Rig(cfg, inbox_capacity=2)
    for seq in range(5):  # an outsider's lane, so the oldest are evicted
        aid, payload = external("robot-1", seq=seq)
        r.ep.inbox.put(transport.traj_key(RUN, aid), payload)
    r.ep.account_drops()
    assert r.ep.stats["dropped"] == 3
    assert r.metrics.n["dropped"] == 3
    r.ep.account_drops()  # counted once
    assert r.metrics.n["dropped"] == 3


def test_rate_limited_log(caplog: pytest.LogCaptureFixture) -> None:
    rl = E.RateLimitedLog(period=10.0)
    with caplog.at_level(logging.WARNING, logger="trulyppo.learner"):
        for _ in range(3):
            rl.warn("shape", "bad %s", "x")
        rl.warn("mac", "forged")
        rl.last["shape"] -= 10.0
        rl.warn("shape", "bad %s", "y")
    assert [rec.getMessage() for rec in caplog.records] == [
        "bad x",
        "forged",
        "bad y (+2 more since last report)",
    ]


def test_transport_health_degrades_and_recovers() -> None:
    m = Metrics()
    h = E.TransportHealth(m, now=0.0)
    slots = [Slot(i, (i,), None, None, state=UP, last_alive=10.0) for i in range(2)]
    h.check(10.0 + E.DEGRADED_AFTER_S, True, slots)
    assert not h.degraded
    h.check(10.1 + E.DEGRADED_AFTER_S, True, slots)  # every live actor silent
    assert h.degraded
    assert m.n["degraded"] == 1
    slots[0].last_alive = 14.0
    h.check(14.0, True, slots)
    assert not h.degraded
    assert m.n["degraded"] == 0
    h.check(20.0, False, slots)  # the link is down
    assert h.degraded
    assert not h.link_ok
    h.check(21.0, True, slots)
    assert h.link_up_at == 21.0
    assert h.link_ok
    slots[1].state = HUNG  # one live actor left: its silence is its own
    h.check(30.0, True, slots)
    assert not h.degraded


def test_actor_settings_per_slot(tmp_path: Any) -> None:
    creds = (("a0", "p0"), ("a1", "p1"))
    opts = RuntimeOptions(zenoh_listen=("tcp/127.0.0.1:7447",), zenoh_actor_credentials=creds)
    s1 = transport.ZenohSettings.from_dict(E.actor_zenoh(opts, 1, 2))
    assert s1.connect == ("tcp/127.0.0.1:7447",)
    assert s1.username == "a1"
    with pytest.raises(ConfigError, match="2 lines for 3 actors"):
        E.actor_zenoh(opts, 2, 3)
    learner = E.learner_zenoh(RuntimeOptions(zenoh_connect=("tcp/10.0.0.1:7447",)))
    assert learner.mode == "client"
    assert learner.listen == ()


def test_the_default_message_limit_grows_to_fit_the_runs_own_chunks() -> None:
    """The paper's Humanoid preset (2 actors x 32 envs x 1024 steps of 376-dim observations) has
    ~101 MiB chunks: with the default 16 MiB limit the run used to refuse to start. The default
    now grows to fit (x FIT_MARGIN); an explicit limit is kept and refused as before; a Hopper
    run keeps the default."""
    mib = 1 << 20
    humanoid = build_config({"env_id": "Humanoid-v5"})
    assert (humanoid.envs_per_actor, humanoid.steps_per_env) == (32, 1024)
    need = E.chunk_spec(humanoid, "h", 16 * mib).typical_size(1024, 32)
    assert 95 * mib < need < 110 * mib
    fitted = E.fit_message_limit(humanoid, RuntimeOptions())
    assert need * E.FIT_MARGIN <= fitted.max_message_bytes < need * E.FIT_MARGIN + mib
    assert fitted.max_message_bytes % mib == 0
    E.check_chunk_fits(humanoid, E.chunk_spec(humanoid, "h", fitted.max_message_bytes))
    explicit = RuntimeOptions(max_message_bytes=32 * mib)
    assert E.fit_message_limit(humanoid, explicit) is explicit
    with pytest.raises(ConfigError, match="--max-message-mb"):
        E.check_chunk_fits(humanoid, E.chunk_spec(humanoid, "h", explicit.max_message_bytes))
    hopper = build_config({"env_id": "Hopper-v5"})
    default = RuntimeOptions()
    assert E.fit_message_limit(hopper, default) is default
