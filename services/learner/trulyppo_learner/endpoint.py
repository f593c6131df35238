"""The learner's end of the bus: its Zenoh session, the actors' Zenoh settings, the inboxes,
and everything a trajectory message passes before it can reach a batch.

Nothing gets into an inbox unless its mac verifies under the key of the actor its Zenoh key
names (a Ray slot's own key, else the external actor key derived from the run key); the
learner's own actors have a priority lane a flood on other keys cannot evict. A chunk is then
decoded and validated (``wire.decode_chunk``), must not claim another slot's env ids, must not
replay a sequence number, must not come from an incarnation declared lost, and an external
actor's must fit the admission limits. A rejected message is counted by reason and logged
(rate-limited), never fatal (distributed.py's docstring; docs/reliability.md section 4).
"""

from __future__ import annotations

import dataclasses
import logging
import re
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from trulyppo import runkey, transport, wire
from trulyppo.chunk import Chunk, WeightsMessage
from trulyppo.config import TrainConfig
from trulyppo.errors import ConfigError
from trulyppo_learner.core import policy_spec
from trulyppo_learner.metrics import LearnerMetrics
from trulyppo_learner.runtime_options import RuntimeOptions
from trulyppo_learner.supervisor import SLOT_RE, UP, Slot, slot_index

log = logging.getLogger("trulyppo.learner")

#: every live actor silent for this long means the transport, not the actors, is in trouble
DEGRADED_AFTER_S = 3.0


class RateLimitedLog:
    """At most one line per reason every ``period`` seconds, with the count since the last."""

    def __init__(self, period: float = 10.0):
        self.period = period
        self.last: dict[str, float] = {}
        self.suppressed: dict[str, int] = {}

    def warn(self, reason: str, msg: str, *args: Any) -> None:
        now = time.monotonic()
        if now - self.last.get(reason, -1e18) >= self.period:
            n = self.suppressed.pop(reason, 0)
            extra = f" (+{n} more since last report)" if n else ""
            log.warning(msg + extra, *args)
            self.last[reason] = now
        else:
            self.suppressed[reason] = self.suppressed.get(reason, 0) + 1


# --- Zenoh settings --------------------------------------------------------------------------
def learner_zenoh(opts: RuntimeOptions) -> transport.ZenohSettings:
    """The learner's session: a listening peer, or a client of ``--zenoh-connect`` routers."""
    o = opts
    return transport.ZenohSettings(
        mode="client" if o.zenoh_connect else "peer",
        listen=() if o.zenoh_connect else o.zenoh_listen,
        connect=o.zenoh_connect,
        config_file=o.zenoh_config,
        username=o.zenoh_username,
        password=o.zenoh_password,
        auth_dictionary_file=None if o.zenoh_connect else o.zenoh_auth_dictionary,
        tls_root_ca=o.zenoh_tls_root_ca,
        tls_cert=o.zenoh_tls_cert,
        tls_key=o.zenoh_tls_key,
        tls_enable_mtls=o.zenoh_mtls,
        max_message_bytes=o.max_message_bytes,
    )


def actor_zenoh(opts: RuntimeOptions, index: int = 0, actors: int = 1) -> dict[str, Any]:
    """Zenoh settings of actor slot ``index`` (of ``actors``): its own user/password when
    per-slot credentials are given (so the router's ACL can hold each slot to its own keys), and
    with mTLS its own certificate from --zenoh-actor-tls-dir (else the learner's)."""
    o = opts
    connect = o.zenoh_connect or tuple(reachable(ep) for ep in o.zenoh_listen)
    own = o.zenoh_actor_username is not None
    user = o.zenoh_actor_username if own else o.zenoh_username
    password = o.zenoh_actor_password if own else o.zenoh_password
    if o.zenoh_actor_credentials:
        if index >= len(o.zenoh_actor_credentials):
            raise ConfigError(
                f"--zenoh-actor-credentials has {len(o.zenoh_actor_credentials)} lines for "
                f"{actors} actors (one user:password per actor slot)"
            )
        user, password = o.zenoh_actor_credentials[index]
    cert, key = (o.zenoh_tls_cert, o.zenoh_tls_key) if o.zenoh_mtls else (None, None)
    if o.zenoh_mtls and o.zenoh_actor_tls_dir is not None:
        cert = str(Path(o.zenoh_actor_tls_dir) / f"actor-{index}.pem")
        key = str(Path(o.zenoh_actor_tls_dir) / f"actor-{index}.key")
        for f in (cert, key):
            if not Path(f).is_file():
                raise ConfigError(f"--zenoh-actor-tls-dir: {f} is missing (make-certs.sh)")
    return transport.ZenohSettings(
        mode="client",
        listen=(),
        connect=connect,
        config_file=o.zenoh_config,
        username=user,
        password=password,
        tls_root_ca=o.zenoh_tls_root_ca,
        # an actor presents a certificate only for mTLS
        tls_cert=cert,
        tls_key=key,
        tls_enable_mtls=o.zenoh_mtls,
        max_message_bytes=o.max_message_bytes,
    ).to_dict()


def reachable(endpoint: str) -> str:
    """An endpoint actors can dial: a wildcard listen address becomes this node's IP."""
    proto, _, addr = endpoint.partition("/")
    host, _, port = addr.rpartition(":")
    if host in ("0.0.0.0", "[::]", "::"):
        import ray

        host = ray.util.get_node_ip_address()
    return f"{proto}/{host}:{port}"


def chunk_spec(cfg: TrainConfig, run_id: str, max_bytes: int) -> wire.ChunkSpec:
    """What a chunk of this run must look like. The msgpack limits (bin length, element
    counts) derive from ``max_bytes``; max_policy_version is passed per decode."""
    spec = policy_spec(cfg)
    return wire.ChunkSpec(
        run_id=run_id,
        obs_dim=spec.obs_dim,
        action_kind=spec.action_kind,
        act_dim=spec.act_dim if spec.is_box else 0,
        n_actions=0 if spec.is_box else spec.act_dim,
        dist_param_dim=spec.dist_param_dim,
        max_steps=max(cfg.steps_per_env, 4096),
        max_envs=1024,
        max_bytes=max_bytes,
        obs_shape=spec.obs_shape,
        game_episodes=spec.is_cnn,
    )


#: the default limit grows to this multiple of the run's own typical chunk when they do not fit
#: (room for truncations' final observations and episode records)
FIT_MARGIN = 1.25


def fit_message_limit(cfg: TrainConfig, opts: RuntimeOptions) -> RuntimeOptions:
    """The options with the message limit raised to fit the run's own chunks when the limit is
    the default one and they would not fit (the paper's Humanoid preset: 32 envs x 1024 steps
    of 376-dim observations are ~101 MiB per actor; 8 Atari envs x 128 steps ~29 MB). An
    explicitly chosen limit is kept (and :func:`check_chunk_fits` refuses a layout over it)."""
    if opts.max_message_bytes != transport.DEFAULT_MAX_MESSAGE_BYTES:
        return opts
    need = chunk_spec(cfg, "size", opts.max_message_bytes).typical_size(
        cfg.steps_per_env, cfg.envs_per_actor
    )
    if need <= opts.max_message_bytes:
        return opts
    mib = 1 << 20
    limit = -(-int(need * FIT_MARGIN) // mib) * mib
    log.info(
        "one actor's chunk (%d envs x %d steps) is ~%.1f MiB: the message limit grows from the "
        "default %d MiB to %d MiB for this run (--max-message-mb sets it explicitly)",
        cfg.envs_per_actor,
        cfg.steps_per_env,
        need / mib,
        opts.max_message_bytes // mib,
        limit // mib,
    )
    return dataclasses.replace(opts, max_message_bytes=limit)


def check_chunk_fits(cfg: TrainConfig, spec: wire.ChunkSpec) -> None:
    """Refuse at start a layout whose chunks the transport would refuse to carry (the actors
    would otherwise fail on every chunk): Atari frames are ~28 KB per sample."""
    need = spec.typical_size(cfg.steps_per_env, cfg.envs_per_actor)
    if need > spec.max_bytes:
        raise ConfigError(
            f"one actor's chunk ({cfg.envs_per_actor} envs x {cfg.steps_per_env} steps) is "
            f"~{need / 2**20:.1f} MiB, over the transport's message limit of "
            f"{spec.max_bytes / 2**20:.1f} MiB: raise --max-message-mb or use fewer "
            "envs per actor (more actors) or fewer steps per env"
        )


# --- link health -----------------------------------------------------------------------------
class TransportHealth:
    """``trulyppo_transport_degraded``: 1 while the learner has no router (client mode) or
    while every live actor has been silent for ``DEGRADED_AFTER_S``; transitions are logged
    with the outage's duration. ``link_ok`` / ``link_up_at`` feed the supervisor's pause."""

    def __init__(self, metrics: LearnerMetrics | None = None, now: float | None = None):
        self.metrics = metrics
        self.degraded = False
        self.degraded_since = 0.0
        self.link_ok = True
        self.link_up_at = time.monotonic() if now is None else now

    def check(self, now: float, link_ok: bool, slots: Sequence[Slot]) -> None:
        if link_ok and not self.link_ok:
            self.link_up_at = now
        self.link_ok = link_ok
        up = [s for s in slots if s.state == UP and s.last_alive > 0]
        silent = len(up) >= 2 and all(now - s.last_alive > DEGRADED_AFTER_S for s in up)
        degraded = not link_ok or silent
        if degraded and not self.degraded:
            self.degraded, self.degraded_since = True, now
            log.warning(
                "transport degraded: %s; Zenoh keeps reconnecting, chunks published meanwhile "
                "are lost and actors re-send",
                "no connection to the Zenoh router"
                if not link_ok
                else f"no heartbeat from any of the {len(up)} live actors for "
                f"{DEGRADED_AFTER_S:.0f} s",
            )
        elif not degraded and self.degraded:
            self.degraded = False
            log.warning("transport recovered after %.1f s", now - self.degraded_since)
        if self.metrics is not None:
            self.metrics.set_transport_degraded(self.degraded)


# --- the endpoint ----------------------------------------------------------------------------
#: a message key of a Ray slot: ``.../actor-<slot>.<token>``
_OWN_KEY_RE = re.compile(r".*/" + SLOT_RE.pattern)


def _actor_id(key: str) -> str:
    return key.rsplit("/", 1)[-1]


class LearnerEndpoint:
    """The learner's session, inboxes, weights broadcaster, and the checks of every received
    message. ``slots`` is a live view of the Ray slots (the supervisor's list); ``on_alive``
    is told of every accepted chunk or heartbeat of a slot (the supervisor's ``alive``)."""

    def __init__(
        self,
        cfg: TrainConfig,
        run_id: str,
        opts: RuntimeOptions,
        *,
        run_key: bytes,
        slot_keys: Sequence[bytes],
        slots: Sequence[Slot],
        on_alive: Callable[[Slot, str, float], None] = lambda _slot, _actor_id, _when: None,
        seq: wire.SequenceTracker | None = None,
        metrics: LearnerMetrics | None = None,
    ):
        self.cfg = cfg
        self.run_id = run_id
        self.opts = opts
        self.run_key = run_key
        self.slot_keys = list(slot_keys)
        self.slots = slots
        self.on_alive = on_alive
        self.seq = wire.SequenceTracker() if seq is None else seq
        self.metrics = metrics
        self.chunk_spec = chunk_spec(cfg, run_id, opts.max_message_bytes)
        check_chunk_fits(cfg, self.chunk_spec)
        self.owned_env_ids = set(range(cfg.num_envs))
        #: external actors admitted: actor id -> monotonic time of their last accepted chunk
        self.external: OrderedDict[str, float] = OrderedDict()
        self.rlog = RateLimitedLog()
        self.client_mode = bool(opts.zenoh_connect)
        #: Unix time of the last accepted chunk (the "no chunk for --actor-timeout" warning)
        self.last_chunk_time = time.time()
        self.stats = {
            "accepted": 0,
            "rejected": 0,
            "stale": 0,
            "dropped": 0,
            "heartbeats": 0,
            "heartbeats_rejected": 0,
            "forged": 0,
            "forged_heartbeats": 0,
        }
        self.session: Any = None
        self.traj_sub: Any = None
        self.hb_sub: Any = None
        self.weights: transport.WeightsBroadcaster | None = None
        # the learner's own actors get a priority lane: a flood on other keys cannot push their
        # chunks out of the inbox; and nothing gets in unless its mac verifies under its
        # sender's key (a forged chunk or heartbeat "of actor-0" is refused before it is queued)
        self.inbox = transport.BoundedInbox(
            capacity=opts.inbox_capacity,
            max_bytes=max(256 << 20, 2 * opts.max_message_bytes),
            priority=self._is_own,
            priority_capacity=opts.inbox_capacity,
            admit=self.authentic,
        )
        # heartbeats: tiny, bounded (drop-oldest), drained on the learner's thread; the own
        # actors' in a lane of their own, so a flood of others' cannot evict them
        self.hb_inbox = transport.BoundedInbox(
            capacity=1024,
            max_bytes=4 << 20,
            priority=self._is_own,
            priority_capacity=256,
            admit=self.authentic,
        )

    def _is_own(self, key: str) -> bool:
        """Whether a message key names one of the learner's own Ray slots (the priority lane)."""
        m = _OWN_KEY_RE.fullmatch(key)
        return m is not None and int(m.group(1)) < self.cfg.actors

    def open(self) -> None:
        """Open the session, subscribe the inboxes, declare the weights queryable."""
        self.session = transport.open_session(learner_zenoh(self.opts))
        self.traj_sub = transport.subscribe(
            self.session, transport.traj_selector(self.run_id), self.inbox
        )
        self.hb_sub = transport.subscribe(
            self.session, transport.heartbeat_selector(self.run_id), self.hb_inbox
        )
        self.weights = transport.WeightsBroadcaster(
            self.session, self.run_id, self.opts.max_message_bytes
        )

    def publish(self, weights: WeightsMessage) -> None:
        assert self.weights is not None, "open() first"
        self.weights.publish(wire.encode_weights(weights, self.run_key))
        if self.metrics is not None:
            self.metrics.weights_published()

    def routers_ok(self) -> bool:
        """Whether the learner's own link is up (only a client can lose it: its routers)."""
        if not self.client_mode or self.session is None:
            return True
        try:
            return bool(self.session.info.routers_zid())
        except Exception:  # a closed session
            return False

    def close(self) -> None:
        for sub in (self.traj_sub, self.hb_sub):
            if sub is not None:
                sub.undeclare()
        if self.weights is not None:
            self.weights.close()
        if self.session is not None:
            self.session.close()

    # --- who sent it -------------------------------------------------------------------------
    def slot_by_id(self, actor_id: str) -> Slot | None:
        i = slot_index(actor_id)
        return self.slots[i] if i is not None and i < len(self.slots) else None

    def slot_of(self, chunk: Chunk) -> Slot | None:
        return self.slot_by_id(chunk.actor_id)

    def sender_key(self, actor_id: str) -> bytes:
        """The key ``actor_id`` signs with: its slot's (``actor-<i>.<token>``, i < actors), or
        else the external actor key derived from the run key."""
        i = slot_index(actor_id)
        if i is not None and i < len(self.slot_keys):
            return self.slot_keys[i]
        return runkey.external_actor_key(self.run_key, actor_id)

    def authentic(self, key: str, payload: bytes) -> bool:
        """The inboxes' admission test (Zenoh's thread): the mac verifies under the key of the
        actor the message key names. Counted as ``mac`` rejections by ``account_drops``."""
        actor_id = _actor_id(key)
        return wire.is_valid_id(actor_id) and wire.mac_ok(payload, self.sender_key(actor_id))

    # --- trajectory messages -----------------------------------------------------------------
    def decode(self, msg: transport.Message, version: int) -> Chunk | None:
        """The chunk in ``msg`` if it passes every check (None: rejected or stale, counted)."""
        actor_id = _actor_id(msg.key)
        try:
            chunk = wire.decode_chunk(
                msg.payload, self.chunk_spec, actor_id=actor_id, max_policy_version=version
            )
            self._check_owner(chunk)
            self.seq.check(chunk.actor_id, chunk.seq)
        except wire.WireError as e:
            self._reject(e.reason, "rejected a trajectory message on %s: %s", msg.key, e)
            bad = self.slot_by_id(actor_id)
            if bad is not None and e.reason != wire.R_REPLAY:
                # the mac verified at admission: it really is that slot's (a replayed copy of
                # an old genuine chunk is somebody else's doing, not the slot's fault)
                bad.rejected_at, bad.rejected_reason = time.monotonic(), e.reason
            return None
        slot = self.slot_of(chunk)
        if slot is None:
            try:
                self._admit_external(chunk)
            except wire.WireError as e:
                self._reject(e.reason, "rejected an external chunk on %s: %s", msg.key, e)
                return None
        elif chunk.actor_id in slot.lost:
            # a zombie: the incarnation was declared hung/dead (and killed); never mix its data
            # with its successor's (they step the same env ids)
            self.stale()
            return None
        self.stats["accepted"] += 1
        now = time.time()
        self.last_chunk_time = now
        if slot is not None:
            slot.last_chunk = now
            self.on_alive(slot, chunk.actor_id, msg.received_at)
        if self.metrics is not None:
            self.metrics.chunk_accepted()
        return chunk

    def _reject(self, reason: str, msg: str, *args: Any) -> None:
        self.stats["rejected"] += 1
        if self.metrics is not None:
            self.metrics.chunk_rejected(reason)
        self.rlog.warn(reason, msg, *args)

    def _check_owner(self, chunk: Chunk) -> None:
        """Env ids 0..N-1 belong to the Ray actor slots; nobody else may claim them."""
        ids = {int(i) for i in chunk.env_ids}
        slot = self.slot_of(chunk)
        if slot is not None and ids == set(slot.env_ids):
            return
        if ids & self.owned_env_ids:
            raise wire.WireError("env_ids", f"{chunk.actor_id} claims env ids of a Ray actor")

    def _admit_external(self, chunk: Chunk) -> None:
        """Admission control for an actor the learner did not start (``R_EXTERNAL``), and the
        magnitude limits on its data (``R_MAGNITUDE``), before anything uses it."""
        o = self.opts
        now = time.monotonic()
        for aid, seen in list(self.external.items()):
            if now - seen > o.actor_timeout:  # silent: its admission lapses
                del self.external[aid]
        if chunk.actor_id not in self.external and len(self.external) >= o.external_actors:
            raise wire.WireError(
                wire.R_EXTERNAL,
                f"{chunk.actor_id}: no room for another external actor "
                f"(--external-actors {o.external_actors})",
            )
        r_max = o.external_max_reward
        x_max = o.external_max_obs
        if chunk.rewards.size and float(np.abs(chunk.rewards).max()) > r_max:
            raise wire.WireError(wire.R_MAGNITUDE, f"{chunk.actor_id}: a reward beyond {r_max:g}")
        lengths = np.maximum(chunk.episode_lengths, 1)
        if chunk.episode_returns.size and bool(
            (np.abs(chunk.episode_returns) > r_max * lengths).any()
        ):
            raise wire.WireError(wire.R_MAGNITUDE, f"{chunk.actor_id}: an episode return too big")
        for name in ("obs", "final_obs", "bootstrap_obs"):
            a = getattr(chunk, name)
            if a.size and float(np.abs(a).max()) > x_max:
                raise wire.WireError(wire.R_MAGNITUDE, f"{chunk.actor_id}: {name} beyond {x_max:g}")
        self.external[chunk.actor_id] = now
        self.external.move_to_end(chunk.actor_id)

    def external_cap(self, chunks: list[Chunk]) -> list[Chunk]:
        """At most ``external_actors`` external chunks and ``external_max_steps`` external
        steps in one batch; the rest are refused (``R_EXTERNAL``)."""
        cap_steps = self.opts.external_max_steps
        if cap_steps is None:
            cap_steps = self.cfg.batch_size
        kept: list[Chunk] = []
        steps = 0
        for c in chunks:
            if len(kept) < self.opts.external_actors and steps + c.env_steps <= cap_steps:
                kept.append(c)
                steps += c.env_steps
                continue
            self._reject(
                wire.R_EXTERNAL,
                "an external chunk of %s beyond the per-batch cap (%d chunks, %d steps)",
                c.actor_id,
                self.opts.external_actors,
                cap_steps,
            )
        return kept

    def stale(self, n: int = 1) -> None:
        self.stats["stale"] += n
        if self.metrics is not None:
            for _ in range(n):
                self.metrics.chunk_stale()

    # --- heartbeats and the inboxes' own counters --------------------------------------------
    def drain_heartbeats(self) -> None:
        for msg in self.hb_inbox.drain(4096):
            actor_id = _actor_id(msg.key)
            slot = self.slot_by_id(actor_id)
            if slot is None:
                continue  # an external actor's (or a stranger's): nothing to supervise
            try:
                wire.decode_control(msg.payload, run_id=self.run_id, actor_id=actor_id)
            except wire.WireError as e:
                self.stats["heartbeats_rejected"] += 1
                self.rlog.warn("heartbeat", "rejected a heartbeat on %s: %s", msg.key, e)
                continue
            self.stats["heartbeats"] += 1
            self.on_alive(slot, actor_id, msg.received_at)

    def account_drops(self) -> None:
        """Turn the inboxes' refused (mac) and dropped (full) counts into stats and metrics."""
        for inbox, stat in ((self.inbox, "forged"), (self.hb_inbox, "forged_heartbeats")):
            refused = inbox.refused - self.stats[stat]
            if refused > 0:
                self.stats[stat] += refused
                if inbox is self.inbox:
                    self.stats["rejected"] += refused
                if self.metrics is not None:
                    for _ in range(refused):
                        self.metrics.chunk_rejected(wire.R_MAC)
                self.rlog.warn(
                    "mac",
                    "refused %d %s whose mac did not verify under their sender's key",
                    refused,
                    "trajectory messages" if inbox is self.inbox else "heartbeats",
                )
        dropped = self.inbox.dropped - self.stats["dropped"]
        if dropped > 0:
            self.stats["dropped"] += dropped
            if self.metrics is not None:
                self.metrics.chunk_dropped(dropped)
            self.rlog.warn("dropped", "inbox full: dropped %d oldest messages", dropped)
