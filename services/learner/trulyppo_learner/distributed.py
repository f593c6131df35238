"""The distributed runtime: Ray actor processes publish chunks over Zenoh; weights go back.

Ray only places and restarts the actor processes; experience and weights travel over Zenoh
(msgpack, ``trulyppo.wire``). The learner's session listens on ``--zenoh-listen`` (peer mode,
loopback by default) or connects to routers (``--zenoh-connect``); actors connect to it.

Batches (``collect``):
- sync: exactly the chunks produced under the current policy version: one from every live Ray
  actor slot, plus any external (``trulyppo actor``) chunk of that version that arrived by then.
  Older chunks are counted stale and dropped; newer ones cannot exist and are rejected. A slot
  that is *down* (crashed and restarting, hung, or starting again after a crash) is waited for
  at most ``sync_wait`` seconds after the first chunk of the version arrived; then the batch is
  completed by the live actors and the slot is counted as left out (``actors_left_out``). If
  the slot comes back within the window it is waited for like any live one.
- async: the freshest chunks until the batch size is reached; chunks more than
  ``max_policy_lag`` versions old are dropped and counted; the inbox drops its oldest when full.
Everything received is decoded and validated before it can reach a batch; a rejected message is
counted by reason and logged (rate-limited), never fatal.

Actor health (each slot is one Ray actor):
- a crash (the process dies, ``run()`` raises or returns) is restarted: Ray restarts the process
  (``max_restarts = actor_max_restarts``) and the learner re-issues ``run()`` after a back-off of
  ``restart_backoff * 2**(n-1)`` seconds (capped at ``restart_backoff_max``) for the n-th
  restart, so a crash loop cannot spin; after ``actor_max_restarts`` restarts the slot is given
  up and the run goes on without it (every slot gone is fatal).
- a hang (the process alive but silent: no heartbeat, which actors also withhold when their
  main loop stalls) for ``heartbeat_timeout`` seconds is treated as a crash: the learner
  ``ray.kill``s the process (Ray restarts it) and ignores whatever that incarnation sends later.
  Hang detection pauses while the learner has no router (client mode) and for one timeout after
  it reconnects, and while every live actor went silent at once (a transport problem, not two
  hangs).
- each new incarnation has a new actor id, opens its own session, fetches the current weights
  from the queryable and starts its envs from their seeds (``seq`` 0: the learner forgets the
  envs' running returns; its half-finished episodes are never stitched to the old ones).

Transport health: ``trulyppo_transport_degraded`` is 1 while the learner has no router (client
mode) or while every live actor has been silent for ``DEGRADED_AFTER_S``; transitions are
logged with the outage's duration.
"""

from __future__ import annotations

import logging
import math
import os
import re
import shutil
import tempfile
import time
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from trulyppo import runkey, transport, wire
from trulyppo.actor_settings import ActorSettings
from trulyppo.chunk import Chunk, WeightsMessage
from trulyppo.config import TrainConfig
from trulyppo.errors import ConfigError
from trulyppo.wire import check_run_key
from trulyppo_learner.core import policy_spec
from trulyppo_learner.metrics import LearnerMetrics
from trulyppo_learner.runtime_options import RuntimeOptions

log = logging.getLogger("trulyppo.learner")

#: every live actor silent for this long means the transport, not the actors, is in trouble
DEGRADED_AFTER_S = 3.0
#: how often the learner looks at heartbeats, Ray and the link while it waits for chunks
POLL_PERIOD_S = 0.2
_SLOT_RE = re.compile(r"actor-(\d{1,6})\.[A-Za-z0-9]{1,16}")


class _RateLimitedLog:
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


#: slot states
STARTING = "starting"  # run() issued, no sign of life from this incarnation yet
UP = "up"  # heartbeats or chunks from the current incarnation
RESTARTING = "restarting"  # crashed; run() is re-issued when the back-off ends
HUNG = "hung"  # silent past the heartbeat timeout; killed, waiting for Ray to restart it
DEAD = "dead"  # restarts exhausted: the run goes on without it


@dataclass
class _Slot:
    """One Ray actor slot: its handle, its running ``run()`` call, its envs, its health."""

    index: int
    env_ids: tuple[int, ...]
    handle: Any
    #: the pending ``run()`` call (None while a restart back-off runs)
    run_ref: Any
    state: str = STARTING
    restarts: int = 0
    #: monotonic time the slot went down (None: it never did since it was last up)
    down_since: float | None = None
    #: monotonic time the back-off ends (then a ``ping`` probes the process, then ``run()``)
    restart_at: float = 0.0
    #: the pending ``ping()`` that tells when a restarted process accepts calls
    probe_ref: Any = None
    #: monotonic time ``run()`` was (re)issued
    started_at: float = field(default_factory=time.monotonic)
    #: a ``ping()`` issued with the first ``run()``: it answers once the actor process runs
    ready_ref: Any = None
    #: monotonic time the current incarnation's process was known to run (None: not yet;
    #: Ray may still be placing it or it may still be importing, e.g. on a loaded node)
    process_up_at: float | None = None
    #: monotonic time of the last "not running yet" warning
    placement_warned: float = 0.0
    #: actor id of the current incarnation (``actor-<i>.<token>``), once seen
    incarnation: str | None = None
    #: incarnations declared dead: anything they still send is ignored
    lost: set[str] = field(default_factory=set)
    #: monotonic time of the last heartbeat/chunk of the current incarnation (0: none yet)
    last_alive: float = 0.0
    #: Unix time of the last accepted chunk (for the liveness metrics)
    last_chunk: float = field(default_factory=time.time)
    #: monotonic time of its last chunk that passed the mac but failed validation (0: none), and
    #: why: an actor that only sends unusable chunks must not stall sync training
    rejected_at: float = 0.0
    rejected_reason: str = ""

    @property
    def dead(self) -> bool:
        return self.state == DEAD


class DistributedRuntime:
    """Runtime of ``trulyppo train --runtime ray`` (the default)."""

    def __init__(
        self,
        cfg: TrainConfig,
        run_id: str,
        actor_cls: type,
        opts: RuntimeOptions,
        metrics: LearnerMetrics | None = None,
    ):
        self.cfg = cfg
        self.run_id = run_id
        self.actor_cls = actor_cls
        self.opts = opts
        self.run_key = runkey.new_key() if opts.run_key is None else check_run_key(opts.run_key)
        #: each Ray actor slot's own signing key (issued through Ray, never sent on the bus):
        #: nobody else can send chunks or heartbeats as that slot
        self.slot_keys = [runkey.new_key() for _ in range(cfg.actors)]
        self.metrics = metrics
        self.spec = policy_spec(cfg)
        # the msgpack limits (bin length, element counts) derive from max_bytes, the configured
        # maximum message size; max_policy_version is passed per collect (the current version)
        self.chunk_spec = wire.ChunkSpec(
            run_id=run_id,
            obs_dim=self.spec.obs_dim,
            action_kind=self.spec.action_kind,
            act_dim=self.spec.act_dim if self.spec.is_box else 0,
            n_actions=0 if self.spec.is_box else self.spec.act_dim,
            dist_param_dim=self.spec.dist_param_dim,
            max_steps=max(cfg.steps_per_env, 4096),
            max_envs=1024,
            max_bytes=opts.max_message_bytes,
        )
        self.seq = wire.SequenceTracker()
        #: external actors admitted: actor id -> monotonic time of their last accepted chunk
        self.external: OrderedDict[str, float] = OrderedDict()
        self.rlog = _RateLimitedLog()
        self.slots: list[_Slot] = []
        self.pool: deque[Chunk] = deque()
        self.owned_env_ids = set(range(cfg.num_envs))
        self.started_ray = False
        #: the private local Ray runtime's temp dir (removed at close)
        self._ray_tmp: str | None = None
        self.session: Any = None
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
        #: sync: slots the last batch went without; restarts issued so far
        self.left_out = 0
        self.restarts = 0
        self.client_mode = bool(opts.zenoh_connect)
        self.degraded = False
        self.degraded_since = 0.0
        self.link_up_at = time.monotonic()
        self._link_ok = True
        self._last_poll = -math.inf

    # --- setup -------------------------------------------------------------------------------
    def _learner_zenoh(self) -> transport.ZenohSettings:
        o = self.opts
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

    def _actor_zenoh(self, index: int = 0) -> dict[str, Any]:
        """Zenoh settings of actor slot ``index``: its own user/password when per-slot
        credentials are given (so the router's ACL can hold each slot to its own keys), and
        with mTLS its own certificate from --zenoh-actor-tls-dir (else the learner's)."""
        o = self.opts
        connect = o.zenoh_connect or tuple(_reachable(ep) for ep in o.zenoh_listen)
        own = o.zenoh_actor_username is not None
        user = o.zenoh_actor_username if own else o.zenoh_username
        password = o.zenoh_actor_password if own else o.zenoh_password
        if o.zenoh_actor_credentials:
            if index >= len(o.zenoh_actor_credentials):
                raise ConfigError(
                    f"--zenoh-actor-credentials has {len(o.zenoh_actor_credentials)} lines for "
                    f"{self.cfg.actors} actors (one user:password per actor slot)"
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

    def _init_ray(self) -> None:
        import ray

        if ray.is_initialized():
            return
        env_vars = {v: "1" for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
        kw: dict[str, Any] = {
            "logging_level": logging.WARNING,
            "runtime_env": {"env_vars": env_vars},
        }
        if self.opts.ray_address is None:
            # a local runtime sized so every actor fits; no dashboard. Its GCS listens on the
            # node's address, so token authentication is on unless RAY_AUTH_MODE says
            # otherwise (Ray then keeps a token in ~/.ray/auth_token, mode 600)
            if os.environ.setdefault("RAY_AUTH_MODE", "token") != "token":
                log.warning(
                    "RAY_AUTH_MODE=%s: the local Ray runtime accepts anyone who can reach it",
                    os.environ["RAY_AUTH_MODE"],
                )
            # a PRIVATE runtime: address="local" never joins a cluster that runs beside it (a
            # `ray start --head`, a stale ray_current_cluster file, RAY_ADDRESS), and its own
            # temp dir keeps its sockets, ports file and logs apart from any other Ray's
            self._ray_tmp = tempfile.mkdtemp(prefix="trulyppo-ray-")
            kw.update(
                address="local",
                _temp_dir=self._ray_tmp,
                num_cpus=max(os.cpu_count() or 1, self.cfg.actors),
                include_dashboard=False,
            )
            ray.init(**kw)
        else:
            _check_ray_reachable(self.opts.ray_address)
            ray.init(address=self.opts.ray_address, **kw)
        self.started_ray = True

    def start(self, weights: WeightsMessage) -> None:
        import ray

        if self.opts.run_key_file is not None:
            runkey.write_key_file(self.opts.run_key_file, self.run_key)
        self.session = transport.open_session(self._learner_zenoh())
        # the learner's own actors get a priority lane: a flood on other keys cannot push their
        # chunks out of the inbox; and nothing gets in unless its mac verifies under its
        # sender's key (a forged chunk or heartbeat "of actor-0" is refused before it is queued)
        own = re.compile(r".*/" + _SLOT_RE.pattern)

        def is_own(key: str) -> bool:
            m = own.fullmatch(key)
            return m is not None and int(m.group(1)) < self.cfg.actors

        self.inbox = transport.BoundedInbox(
            capacity=self.opts.inbox_capacity,
            max_bytes=max(256 << 20, 2 * self.opts.max_message_bytes),
            priority=is_own,
            priority_capacity=self.opts.inbox_capacity,
            admit=self._authentic,
        )
        self.traj_sub = transport.subscribe(
            self.session, transport.traj_selector(self.run_id), self.inbox
        )
        # heartbeats: tiny, bounded (drop-oldest), drained on the learner's thread; the own
        # actors' in a lane of their own, so a flood of others' cannot evict them
        self.hb_inbox = transport.BoundedInbox(
            capacity=1024,
            max_bytes=4 << 20,
            priority=is_own,
            priority_capacity=256,
            admit=self._authentic,
        )
        self.hb_sub = transport.subscribe(
            self.session, transport.heartbeat_selector(self.run_id), self.hb_inbox
        )
        self.weights = transport.WeightsBroadcaster(
            self.session, self.run_id, self.opts.max_message_bytes
        )
        self.publish(weights)
        self._init_ray()
        cpus = self.opts.actor_num_cpus
        if cpus is None:
            total = float(ray.available_resources().get("CPU", 1.0))
            cpus = min(1.0, max(total / self.cfg.actors, 0.01))
        remote_cls: Any = ray.remote(self.actor_cls)
        V = self.cfg.envs_per_actor
        for a in range(self.cfg.actors):
            env_ids = tuple(range(a * V, (a + 1) * V))
            settings = self._actor_settings(a, env_ids, self._actor_zenoh(a))
            handle = remote_cls.options(
                num_cpus=cpus,
                max_restarts=self.opts.actor_max_restarts,
                max_concurrency=2,
            ).remote(settings)
            slot = _Slot(a, env_ids, handle, handle.run.remote())
            slot.ready_ref = handle.ping.remote()
            self.slots.append(slot)
        log.info(
            "started %d actors x %d envs (%.2f CPU each); zenoh %s",
            self.cfg.actors,
            V,
            cpus,
            ", ".join(self._learner_zenoh().listen or self.opts.zenoh_connect),
        )
        self._publish_health(time.monotonic())

    def _actor_settings(
        self, index: int, env_ids: tuple[int, ...], zcfg: dict[str, Any]
    ) -> dict[str, Any]:
        return ActorSettings.for_run(
            self.cfg,
            self.run_id,
            f"actor-{index}",
            env_ids,
            zcfg,
            self.run_key,
            self.slot_keys[index],
        ).to_dict()

    # --- weights -----------------------------------------------------------------------------
    def publish(self, weights: WeightsMessage) -> None:
        self.weights.publish(wire.encode_weights(weights, self.run_key))
        if self.metrics is not None:
            self.metrics.weights_published()

    # --- chunks ------------------------------------------------------------------------------
    def _decode(self, msg: transport.Message, version: int) -> Chunk | None:
        actor_id = msg.key.rsplit("/", 1)[-1]
        try:
            chunk = wire.decode_chunk(
                msg.payload, self.chunk_spec, actor_id=actor_id, max_policy_version=version
            )
            self._check_owner(chunk)
            self.seq.check(chunk.actor_id, chunk.seq)
        except wire.WireError as e:
            self.stats["rejected"] += 1
            if self.metrics is not None:
                self.metrics.chunk_rejected(e.reason)
            self.rlog.warn(e.reason, "rejected a trajectory message on %s: %s", msg.key, e)
            bad = self._slot_by_id(actor_id)
            if bad is not None and e.reason != wire.R_REPLAY:
                # the mac verified at admission: it really is that slot's (a replayed copy of
                # an old genuine chunk is somebody else's doing, not the slot's fault)
                bad.rejected_at, bad.rejected_reason = time.monotonic(), e.reason
            return None
        slot = self._slot_of(chunk)
        if slot is None:
            try:
                self._admit_external(chunk)
            except wire.WireError as e:
                self.stats["rejected"] += 1
                if self.metrics is not None:
                    self.metrics.chunk_rejected(e.reason)
                self.rlog.warn(e.reason, "rejected an external chunk on %s: %s", msg.key, e)
                return None
        if slot is not None and chunk.actor_id in slot.lost:
            # a zombie: the incarnation was declared hung/dead (and killed); never mix its data
            # with its successor's (they step the same env ids)
            self._stale()
            return None
        self.stats["accepted"] += 1
        now = time.time()
        self.last_chunk_time = now
        if slot is not None:
            slot.last_chunk = now
            self._alive(slot, chunk.actor_id, msg.received_at)
        if self.metrics is not None:
            self.metrics.chunk_accepted()
        return chunk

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

    def _external_cap(self, chunks: list[Chunk]) -> list[Chunk]:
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
            self.stats["rejected"] += 1
            if self.metrics is not None:
                self.metrics.chunk_rejected(wire.R_EXTERNAL)
            self.rlog.warn(
                wire.R_EXTERNAL,
                "an external chunk of %s beyond the per-batch cap (%d chunks, %d steps)",
                c.actor_id,
                self.opts.external_actors,
                cap_steps,
            )
        return kept

    def _slot_of(self, chunk: Chunk) -> _Slot | None:
        return self._slot_by_id(chunk.actor_id)

    def _slot_by_id(self, actor_id: str) -> _Slot | None:
        m = _SLOT_RE.fullmatch(actor_id)
        if m is not None and int(m.group(1)) < len(self.slots):
            return self.slots[int(m.group(1))]
        return None

    def _check_owner(self, chunk: Chunk) -> None:
        """Env ids 0..N-1 belong to the Ray actor slots; nobody else may claim them."""
        ids = {int(i) for i in chunk.env_ids}
        slot = self._slot_of(chunk)
        if slot is not None and ids == set(slot.env_ids):
            return
        if ids & self.owned_env_ids:
            raise wire.WireError("env_ids", f"{chunk.actor_id} claims env ids of a Ray actor")

    def _stale(self, n: int = 1) -> None:
        self.stats["stale"] += n
        if self.metrics is not None:
            for _ in range(n):
                self.metrics.chunk_stale()

    def sender_key(self, actor_id: str) -> bytes:
        """The key ``actor_id`` signs with: its slot's (``actor-<i>.<token>``, i < actors), or
        else the external actor key derived from the run key."""
        m = _SLOT_RE.fullmatch(actor_id)
        if m is not None and int(m.group(1)) < len(self.slot_keys):
            return self.slot_keys[int(m.group(1))]
        return runkey.external_actor_key(self.run_key, actor_id)

    def _authentic(self, key: str, payload: bytes) -> bool:
        """The inboxes' admission test (Zenoh's thread): the mac verifies under the key of the
        actor the message key names. Counted as ``mac`` rejections by ``_account_drops``."""
        actor_id = key.rsplit("/", 1)[-1]
        return wire.is_valid_id(actor_id) and wire.mac_ok(payload, self.sender_key(actor_id))

    def _account_drops(self) -> None:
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

    def collect(self, version: int) -> list[Chunk]:
        if self.cfg.mode == "sync":
            return self._collect_sync(version)
        self.left_out = 0
        return self._collect_async(version)

    def _wait(self, timeout: float) -> transport.Message | None:
        msg = self.inbox.get(timeout)
        self._poll()
        if msg is None and time.time() - self.last_chunk_time > self.opts.actor_timeout:
            log.warning(
                "no trajectory chunk for %.0f s (actors up: %d of %d; transport %s); still waiting",
                time.time() - self.last_chunk_time,
                self._alive_count(),
                len(self.slots),
                "degraded" if self.degraded else "ok",
            )
            if self.metrics is not None:
                self.metrics.actor_timeout()
            self.last_chunk_time = time.time()
        return msg

    def _collect_sync(self, version: int) -> list[Chunk]:
        by_slot: dict[int, Chunk] = {}
        extra: list[Chunk] = []
        first: float | None = None  # monotonic arrival of the first chunk of this version
        announced = False
        round_started = time.monotonic()
        while True:
            self._poll()
            # live: up, or still starting for the first time (waited for without a deadline);
            # down: went down since they were last up (waited for at most sync_wait)
            # a slot whose chunks of this round were all rejected counts as down: it is waited
            # for at most sync_wait, like one that is restarting
            unusable = {
                s.index for s in self.slots if not s.dead and s.rejected_at >= round_started
            }
            live = {
                s.index
                for s in self.slots
                if not s.dead and s.down_since is None and s.index not in unusable
            }
            down = {
                s.index
                for s in self.slots
                if not s.dead and (s.down_since is not None or s.index in unusable)
            }
            if not live and not down:
                raise RuntimeError("every actor has died; giving up")
            missing_live = live - set(by_slot)
            missing_down = down - set(by_slot)
            if first is None and not missing_live and missing_down == unusable - set(by_slot):
                # nothing usable arrived yet and only unusable slots are missing: their first
                # rejection starts the bounded wait
                first = (
                    min(self.slots[i].rejected_at for i in missing_down) if missing_down else None
                )
            if not missing_live and first is not None:
                left = first + self.opts.sync_wait - time.monotonic()
                if (not missing_down or left <= 0) and by_slot:
                    break
                waited = time.monotonic() - round_started
                if not by_slot and left <= 0 and waited > self.opts.actor_timeout:
                    reasons = sorted({self.slots[i].rejected_reason for i in unusable})
                    raise RuntimeError(
                        f"version {version}: no usable chunk from any actor in {waited:.0f} s "
                        f"(their chunks are rejected: {', '.join(reasons) or 'none arrived'})"
                    )
                if not announced and missing_down:
                    announced = True
                    log.info(
                        "version %d: waiting up to %.1f s for %s (down), then training on "
                        "the other actors' chunks",
                        version,
                        left,
                        ", ".join(f"actor-{i}" for i in sorted(missing_down)),
                    )
            msg = self._wait(0.25)
            if msg is None:
                continue
            chunk = self._decode(msg, version)
            if chunk is None:
                continue
            if chunk.policy_version < version:
                self._stale()
                continue
            if first is None:
                first = time.monotonic()
            slot = self._slot_of(chunk)
            if slot is None:
                extra.append(chunk)
            elif slot.index in by_slot:
                # a second chunk of this version from one slot: a restarted incarnation
                # re-collected it, or the actor re-sent after a suspected loss; keep the first
                self._stale()
            else:
                by_slot[slot.index] = chunk
        # external chunks of this version that arrived meanwhile (bounded: under a flood the
        # inbox never empties)
        for _ in range(len(self.inbox)):
            msg = self.inbox.get(0.0)
            if msg is None:
                break
            chunk = self._decode(msg, version)
            if chunk is None:
                continue
            if chunk.policy_version == version and self._slot_of(chunk) is None:
                extra.append(chunk)
            else:
                self._stale()
        self.left_out = sum(1 for s in self.slots if not s.dead and s.index not in by_slot)
        if self.left_out:
            log.warning(
                "version %d: training without %s (down for longer than --sync-wait %.1f s)",
                version,
                ", ".join(
                    f"actor-{s.index} ({s.state}"
                    + (
                        f"; its chunks were rejected: {s.rejected_reason}"
                        if s.rejected_at >= round_started
                        else ""
                    )
                    + ")"
                    for s in self.slots
                    if not s.dead and s.index not in by_slot
                ),
                self.opts.sync_wait,
            )
            if self.metrics is not None:
                self.metrics.actors_left_out(self.left_out)
        return [by_slot[i] for i in sorted(by_slot)] + self._external_cap(extra)

    def _collect_async(self, version: int) -> list[Chunk]:
        target = self.cfg.batch_size
        while True:
            oldest_ok = version - self.cfg.max_policy_lag
            fresh = [c for c in self.pool if c.policy_version >= oldest_ok]
            if len(fresh) != len(self.pool):
                self._stale(len(self.pool) - len(fresh))
                self.pool = deque(fresh)
            if sum(c.env_steps for c in self.pool) >= target:
                break
            msg = self._wait(0.5)
            if all(s.dead for s in self.slots):
                raise RuntimeError("every actor has died; giving up")
            budget = 256  # then re-check the batch: a flood must not keep us here forever
            while msg is not None:
                chunk = self._decode(msg, version)
                if chunk is not None:
                    self.pool.append(chunk)
                budget -= 1
                msg = self.inbox.get(0.0) if budget > 0 else None
        # freshest first (newest version, then most recent arrival)
        order = sorted(
            range(len(self.pool)), key=lambda i: (self.pool[i].policy_version, i), reverse=True
        )
        chosen, steps = [], 0
        for i in order:
            if steps >= target:
                break
            chosen.append(i)
            steps += self.pool[i].env_steps
        batch = [self.pool[i] for i in sorted(chosen)]
        keep = set(range(len(self.pool))) - set(chosen)
        self.pool = deque(self.pool[i] for i in sorted(keep))
        own = [c for c in batch if self._slot_of(c) is not None]
        return own + self._external_cap([c for c in batch if self._slot_of(c) is None])

    # --- actor health ------------------------------------------------------------------------
    def _alive_count(self) -> int:
        return sum(s.state == UP for s in self.slots)

    def _alive(self, slot: _Slot, actor_id: str, when: float) -> None:
        """A heartbeat or a chunk of ``actor_id`` arrived (monotonic ``when``)."""
        if actor_id in slot.lost:
            return
        if slot.incarnation != actor_id:
            if slot.incarnation is not None and slot.incarnation not in slot.lost:
                # a new incarnation we did not see die (e.g. a restart between two polls)
                self.seq.forget(slot.incarnation)
            slot.incarnation = actor_id
            log.info("actor-%d: incarnation %s reports", slot.index, actor_id)
        slot.last_alive = max(slot.last_alive, when)
        if slot.state == STARTING:
            if slot.down_since is not None:
                log.info(
                    "actor-%d is back after %.1f s (restart %d)",
                    slot.index,
                    time.monotonic() - slot.down_since,
                    slot.restarts,
                )
            slot.state = UP
            slot.down_since = None

    def _drain_heartbeats(self) -> None:
        for msg in self.hb_inbox.drain(4096):
            actor_id = msg.key.rsplit("/", 1)[-1]
            slot = self._slot_by_id(actor_id)
            if slot is None:
                continue  # an external actor's (or a stranger's): nothing to supervise
            try:
                wire.decode_control(msg.payload, run_id=self.run_id, actor_id=actor_id)
            except wire.WireError as e:
                self.stats["heartbeats_rejected"] += 1
                self.rlog.warn("heartbeat", "rejected a heartbeat on %s: %s", msg.key, e)
                continue
            self.stats["heartbeats"] += 1
            self._alive(slot, actor_id, msg.received_at)

    def _poll(self, force: bool = False) -> None:
        """Heartbeats, Ray, the link; at most every POLL_PERIOD_S (chunks may flow fast)."""
        now = time.monotonic()
        if not force and now - self._last_poll < POLL_PERIOD_S:
            return
        self._last_poll = now
        self._account_drops()
        self._drain_heartbeats()
        self._check_link(now)
        self._check_actors(now)
        self._publish_health(now)

    def _check_link(self, now: float) -> None:
        link_ok = True
        if self.client_mode and self.session is not None:
            try:
                link_ok = bool(self.session.info.routers_zid())
            except Exception:  # a closed session
                link_ok = False
        if link_ok and not self._link_ok:
            self.link_up_at = now
        self._link_ok = link_ok
        up = [s for s in self.slots if s.state == UP and s.last_alive > 0]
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

    def _hang_checks_paused(self, now: float) -> bool:
        if not self._link_ok or now - self.link_up_at < self.opts.heartbeat_timeout:
            return True  # our own link is (or just was) down: silence proves nothing
        up = [s for s in self.slots if s.state == UP]
        all_silent = len(up) >= 2 and all(
            now - s.last_alive > self.opts.heartbeat_timeout for s in up
        )
        if not all_silent:
            return False
        # every live actor silent at once looks like a transport fault, not hangs; but only for
        # --actor-timeout: then they are treated as hung (restarted), so the wait is bounded
        last = max(s.last_alive for s in up)
        return now - last <= self.opts.actor_timeout

    def _check_actors(self, now: float) -> None:
        import ray

        # finished run() calls: crashes (or a loop that stopped by itself)
        pending = [s for s in self.slots if s.run_ref is not None and not s.dead]
        if pending:
            ready, _ = ray.wait([s.run_ref for s in pending], num_returns=len(pending), timeout=0)
            ready_ids = {id(r) for r in ready}
            for slot in pending:
                if id(slot.run_ref) in ready_ids:
                    self._on_run_finished(slot, now)
        # restarts whose back-off ended: probe until the new process accepts calls (a call made
        # while Ray is still restarting it fails at once), then run it
        for slot in self.slots:
            if slot.state == RESTARTING and slot.run_ref is None and now >= slot.restart_at:
                self._probe(slot, now)
        # hangs
        if self._hang_checks_paused(now):
            return
        for slot in self.slots:
            if slot.state == STARTING:
                self._check_starting(slot, now)
                continue
            if slot.state != UP or now - slot.last_alive <= self.opts.heartbeat_timeout:
                continue
            log.warning(
                "actor-%d (%s) is hung: no heartbeat or chunk for %.1f s (--heartbeat-timeout "
                "%.1f s); killing it so Ray restarts it",
                slot.index,
                slot.incarnation,
                now - slot.last_alive,
                self.opts.heartbeat_timeout,
            )
            self._lose(slot, now, HUNG)
            try:
                ray.kill(slot.handle, no_restart=False)
            except Exception as e:  # already gone
                log.debug("ray.kill actor-%d: %s", slot.index, e)

    def _check_starting(self, slot: _Slot, now: float) -> None:
        """A starting incarnation is never restarted while its process is not running yet
        (Ray placing it, a slow node importing): the first-report deadline,
        --startup-timeout, counts from when its process answers a ping."""
        import ray

        if slot.process_up_at is None and slot.ready_ref is not None:
            ready, _ = ray.wait([slot.ready_ref], timeout=0)
            if ready:
                slot.ready_ref = None
                slot.process_up_at = now  # (a failed ping: run() fails too, handled there)
        if slot.process_up_at is None:
            if now - slot.started_at > 60.0 and now - slot.placement_warned > 60.0:
                slot.placement_warned = now
                log.warning(
                    "actor-%d's process is not running yet after %.0f s (Ray is still placing "
                    "or starting it); waiting",
                    slot.index,
                    now - slot.started_at,
                )
            return
        if now - slot.process_up_at <= self.opts.startup_timeout:
            return
        log.warning(
            "actor-%d runs but has not reported within --startup-timeout %.0f s; restarting it",
            slot.index,
            self.opts.startup_timeout,
        )
        self._lose(slot, now, HUNG)
        try:
            ray.kill(slot.handle, no_restart=False)
        except Exception as e:
            log.debug("ray.kill actor-%d: %s", slot.index, e)

    def _probe(self, slot: _Slot, now: float) -> None:
        import ray

        if slot.probe_ref is None:
            slot.probe_ref = slot.handle.ping.remote()
            return
        ready, _ = ray.wait([slot.probe_ref], timeout=0)
        if not ready:
            return
        ref, slot.probe_ref = slot.probe_ref, None
        try:
            ray.get(ref, timeout=0)
        except ray.exceptions.ActorDiedError as e:
            slot.state = DEAD
            log.error("actor-%d is gone for good (%s); continuing without it", slot.index, e)
            return
        except ray.exceptions.RayError:
            slot.restart_at = now + 0.5  # still restarting: ask again shortly
            return
        log.info("actor-%d: running it again (restart %d)", slot.index, slot.restarts)
        slot.run_ref = slot.handle.run.remote()
        slot.state = STARTING
        slot.started_at = now
        slot.process_up_at = now  # the ping just answered: this process runs

    def _lose(self, slot: _Slot, now: float, state: str) -> None:
        if slot.incarnation is not None:
            slot.lost.add(slot.incarnation)
            self.seq.forget(slot.incarnation)
            slot.incarnation = None
        slot.state = state
        slot.last_alive = 0.0
        if slot.down_since is None:
            slot.down_since = now

    def _on_run_finished(self, slot: _Slot, now: float) -> None:
        import ray

        ref, slot.run_ref = slot.run_ref, None
        was_hung = slot.state == HUNG
        process_alive = False
        try:
            result = ray.get(ref, timeout=0)
            log.warning("actor-%d stopped by itself (%s)", slot.index, result)
            process_alive = True
        except ray.exceptions.ActorDiedError as e:
            self._lose(slot, now, DEAD)
            log.error(
                "actor-%d died and Ray will not restart it (%s); continuing without it",
                slot.index,
                _first_line(e),
            )
            return
        except ray.exceptions.RayActorError as e:
            if not was_hung:
                log.warning("actor-%d died (%s)", slot.index, _first_line(e))
        except ray.exceptions.RayTaskError as e:
            log.warning("actor-%d failed: %s", slot.index, _first_line(e))
            process_alive = True
        except Exception as e:  # GetTimeoutError cannot happen for a ready ref
            log.warning("actor-%d: run() ended with %s", slot.index, _first_line(e))
        self._lose(slot, now, RESTARTING)
        if process_alive:
            # a fresh process, not a reused half-broken one: every restart is a new incarnation
            try:
                ray.kill(slot.handle, no_restart=False)
            except Exception as e:
                log.debug("ray.kill actor-%d: %s", slot.index, e)
        if slot.restarts >= self.opts.actor_max_restarts:
            slot.state = DEAD
            log.error(
                "actor-%d exceeded %d restarts; continuing without it",
                slot.index,
                self.opts.actor_max_restarts,
            )
            return
        slot.restarts += 1
        self.restarts += 1
        delay = min(
            self.opts.restart_backoff * 2 ** (slot.restarts - 1), self.opts.restart_backoff_max
        )
        slot.restart_at = now + delay
        log.warning(
            "actor-%d: restart %d of %d in %.1f s (Ray restarts the process; its envs start "
            "over from their seeds)",
            slot.index,
            slot.restarts,
            self.opts.actor_max_restarts,
            delay,
        )
        if self.metrics is not None:
            self.metrics.actor_restarted()

    def _publish_health(self, now: float) -> None:
        if self.metrics is None:
            return
        alive = [s for s in self.slots if s.state in (UP, STARTING) and s.down_since is None]
        self.metrics.set_actors_alive(len(alive))
        up = [s for s in self.slots if s.state == UP]
        oldest = min((s.last_chunk for s in up), default=math.nan)
        self.metrics.set_last_chunk_times(oldest, time.time())

    # --- teardown ----------------------------------------------------------------------------
    def close(self) -> None:
        import ray

        try:
            if self.slots and ray.is_initialized():
                live = [s for s in self.slots if not s.dead]
                stops = [s.handle.stop.remote() for s in live]
                ray.wait(stops, num_returns=len(stops), timeout=5)
                runs = [s.run_ref for s in live if s.run_ref is not None]
                ray.wait(runs, num_returns=len(runs), timeout=10)
                closes = [s.handle.close.remote() for s in live]
                ray.wait(closes, num_returns=len(closes), timeout=5)
                for s in self.slots:
                    ray.kill(s.handle, no_restart=True)
        finally:
            for name in ("traj_sub", "hb_sub"):
                sub = getattr(self, name, None)
                if sub is not None:
                    sub.undeclare()
            weights = getattr(self, "weights", None)
            if weights is not None:
                weights.close()
            if self.session is not None:
                self.session.close()
            if self.started_ray and self.opts.ray_address is None:
                ray.shutdown()
            if self._ray_tmp is not None:
                shutil.rmtree(self._ray_tmp, ignore_errors=True)


#: seconds a --ray-address gets to accept a TCP connection before the run gives up
RAY_CONNECT_TIMEOUT_S = 10.0


def _check_ray_reachable(address: str) -> None:
    """Fail in one line, and fast, when --ray-address names no reachable cluster (ray.init
    itself retries for minutes): "auto" is resolved the way Ray does (RAY_ADDRESS, then the
    cluster file), then the GCS port must accept a connection. ray:// client addresses are left
    to Ray."""
    import socket

    if address.startswith("ray://"):
        return
    try:
        from ray._private.services import canonicalize_bootstrap_address

        resolved = canonicalize_bootstrap_address(address)
    except Exception as e:  # Ray's own "no running cluster" error, or a changed private API
        raise RuntimeError(f"--ray-address {address}: {_first_line(e)}") from None
    if not resolved:
        raise RuntimeError(f"--ray-address {address}: no running Ray cluster found")
    host, _, port = resolved.rpartition(":")
    try:
        with socket.create_connection((host, int(port)), timeout=RAY_CONNECT_TIMEOUT_S):
            pass
    except (OSError, ValueError) as e:
        raise RuntimeError(
            f"--ray-address {address}: cannot reach the Ray cluster at {resolved} ({e})"
        ) from None


def _first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0][:300]}" if text else type(e).__name__


def _reachable(endpoint: str) -> str:
    """An endpoint actors can dial: a wildcard listen address becomes this node's IP."""
    proto, _, addr = endpoint.partition("/")
    host, _, port = addr.rpartition(":")
    if host in ("0.0.0.0", "[::]", "::"):
        import ray

        host = ray.util.get_node_ip_address()
    return f"{proto}/{host}:{port}"
