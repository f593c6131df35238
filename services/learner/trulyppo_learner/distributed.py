"""The distributed runtime: Ray actor processes publish chunks over Zenoh; weights go back.

Ray only places and restarts the actor processes; experience and weights travel over Zenoh
(msgpack, ``trulyppo.wire``). The learner's session listens on ``--zenoh-listen`` (peer mode,
loopback by default) or connects to routers (``--zenoh-connect``); actors connect to it.

Batches (``collect``):
- sync: exactly the chunks produced under the current policy version: one from every Ray
  actor slot, plus any external (``trulyppo actor``) chunk of that version that arrived by then.
  Older chunks are counted stale and dropped; newer ones cannot exist and are rejected.
- async: the freshest chunks until the batch size is reached; chunks more than
  ``max_policy_lag`` versions old are dropped and counted; the inbox drops its oldest when full.
Everything received is decoded and validated before it can reach a batch; a rejected message is
counted by reason and logged (rate-limited), never fatal.
"""

from __future__ import annotations

import logging
import os
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from trulyppo import transport, wire
from trulyppo.actor_settings import ActorSettings
from trulyppo.chunk import Chunk, WeightsMessage
from trulyppo.config import TrainConfig
from trulyppo.metrics import LearnerMetrics
from trulyppo_learner.core import policy_spec

log = logging.getLogger("trulyppo.learner")

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


@dataclass(frozen=True)
class RuntimeOptions:
    """Transport and cluster settings of the learner (flags of ``trulyppo train``)."""

    #: endpoints the learner listens on (peer mode) when it does not use a router
    zenoh_listen: tuple[str, ...] = (DEFAULT_LISTEN,)
    #: router endpoints; when set, the learner and the actors are clients of these routers
    zenoh_connect: tuple[str, ...] = ()
    #: a full Zenoh JSON5 config, used by the learner and handed to the actors
    zenoh_config: str | None = None
    #: Ray cluster to join (None: start a local runtime; "auto": the one we run in)
    ray_address: str | None = None
    #: seconds without chunks before the learner reports its actors silent
    actor_timeout: float = 60.0
    #: largest accepted message in bytes
    max_message_bytes: int = 16 << 20
    #: times Ray restarts a dead actor process
    actor_max_restarts: int = 3
    #: inbox capacity in messages (async: drop-oldest beyond this)
    inbox_capacity: int = 64
    #: CPUs each actor asks Ray for (None: 1, or less when there are more actors than CPUs)
    actor_num_cpus: float | None = None
    #: Zenoh user/password for both sides (optional)
    zenoh_username: str | None = None
    zenoh_password: str | None = field(default=None, repr=False)


def runtime_options_from_args(args: Any) -> RuntimeOptions:
    listen = tuple(args.zenoh_listen or (DEFAULT_LISTEN,))
    connect = tuple(args.zenoh_connect or ())
    return RuntimeOptions(
        zenoh_listen=() if connect and not args.zenoh_listen else listen,
        zenoh_connect=connect,
        zenoh_config=args.zenoh_config,
        ray_address=args.ray_address,
        actor_timeout=float(args.actor_timeout),
        max_message_bytes=int(args.max_message_mb * (1 << 20)),
        actor_max_restarts=int(getattr(args, "actor_max_restarts", 3)),
        zenoh_username=os.environ.get("TRULYPPO_ZENOH_USER"),
        zenoh_password=os.environ.get("TRULYPPO_ZENOH_PASSWORD"),
    )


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


@dataclass
class _Slot:
    """One Ray actor slot: its handle, its running ``run()`` call, its envs."""

    index: int
    env_ids: tuple[int, ...]
    handle: Any
    run_ref: Any
    restarts: int = 0
    dead: bool = False
    incarnation: str | None = None
    last_chunk: float = field(default_factory=time.time)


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
        self.metrics = metrics
        self.spec = policy_spec(cfg)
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
        self.rlog = _RateLimitedLog()
        self.slots: list[_Slot] = []
        self.pool: deque[Chunk] = deque()
        self.owned_env_ids = set(range(cfg.num_envs))
        self.started_ray = False
        self.session: Any = None
        self.last_chunk_time = time.time()
        self.stats = {"accepted": 0, "rejected": 0, "stale": 0, "dropped": 0}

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
            max_message_bytes=o.max_message_bytes,
        )

    def _actor_zenoh(self) -> dict[str, Any]:
        o = self.opts
        connect = o.zenoh_connect or tuple(_reachable(ep) for ep in o.zenoh_listen)
        return transport.ZenohSettings(
            mode="client",
            listen=(),
            connect=connect,
            config_file=o.zenoh_config,
            username=o.zenoh_username,
            password=o.zenoh_password,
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
            # a local runtime sized so every actor fits; loopback only, no dashboard
            kw.update(num_cpus=max(os.cpu_count() or 1, self.cfg.actors), include_dashboard=False)
            ray.init(**kw)
        else:
            ray.init(address=self.opts.ray_address, **kw)
        self.started_ray = True

    def start(self, weights: WeightsMessage) -> None:
        import ray

        self.session = transport.open_session(self._learner_zenoh())
        self.inbox = transport.BoundedInbox(
            capacity=self.opts.inbox_capacity,
            max_bytes=max(256 << 20, 2 * self.opts.max_message_bytes),
        )
        self.traj_sub = transport.subscribe(
            self.session, transport.traj_selector(self.run_id), self.inbox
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
        zcfg = self._actor_zenoh()
        for a in range(self.cfg.actors):
            env_ids = tuple(range(a * V, (a + 1) * V))
            settings = self._actor_settings(a, env_ids, zcfg)
            handle = remote_cls.options(
                num_cpus=cpus,
                max_restarts=self.opts.actor_max_restarts,
                max_concurrency=2,
            ).remote(settings)
            self.slots.append(_Slot(a, env_ids, handle, handle.run.remote()))
        log.info(
            "started %d actors x %d envs (%.2f CPU each); zenoh %s",
            self.cfg.actors,
            V,
            cpus,
            ", ".join(self._learner_zenoh().listen or self.opts.zenoh_connect),
        )
        if self.metrics is not None:
            self.metrics.set_actors_alive(len(self.slots))

    def _actor_settings(
        self, index: int, env_ids: tuple[int, ...], zcfg: dict[str, Any]
    ) -> dict[str, Any]:
        return ActorSettings.for_run(
            self.cfg, self.run_id, f"actor-{index}", env_ids, zcfg
        ).to_dict()

    # --- weights -----------------------------------------------------------------------------
    def publish(self, weights: WeightsMessage) -> None:
        self.weights.publish(wire.encode_weights(weights))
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
            return None
        self.stats["accepted"] += 1
        now = time.time()
        self.last_chunk_time = now
        slot = self._slot_of(chunk)
        if slot is not None:
            slot.last_chunk = now
        if self.metrics is not None:
            self.metrics.chunk_accepted()
        return chunk

    def _slot_of(self, chunk: Chunk) -> _Slot | None:
        name = chunk.actor_id.split(".", 1)[0]
        if name.startswith("actor-"):
            idx = name[len("actor-") :]
            if idx.isdigit() and int(idx) < len(self.slots):
                return self.slots[int(idx)]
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

    def _account_drops(self) -> None:
        dropped = self.inbox.dropped - self.stats["dropped"]
        if dropped > 0:
            self.stats["dropped"] += dropped
            if self.metrics is not None:
                self.metrics.chunk_dropped(dropped)
            self.rlog.warn("dropped", "inbox full: dropped %d oldest messages", dropped)

    def collect(self, version: int) -> list[Chunk]:
        if self.cfg.mode == "sync":
            return self._collect_sync(version)
        return self._collect_async(version)

    def _wait(self, timeout: float) -> transport.Message | None:
        msg = self.inbox.get(timeout)
        self._account_drops()
        self._check_actors()
        if msg is None and time.time() - self.last_chunk_time > self.opts.actor_timeout:
            log.warning(
                "no trajectory chunk for %.0f s (actors alive: %d); still waiting",
                time.time() - self.last_chunk_time,
                self._alive(),
            )
            if self.metrics is not None:
                self.metrics.actor_timeout()
            self.last_chunk_time = time.time()
        return msg

    def _collect_sync(self, version: int) -> list[Chunk]:
        by_slot: dict[int, Chunk] = {}
        extra: list[Chunk] = []
        needed = {s.index for s in self.slots if not s.dead}
        while not needed <= set(by_slot):
            msg = self._wait(0.5)
            needed = {s.index for s in self.slots if not s.dead}
            if not needed:
                raise RuntimeError("every actor has died; giving up")
            if msg is None:
                continue
            chunk = self._decode(msg, version)
            if chunk is None:
                continue
            if chunk.policy_version < version:
                self._stale()
                continue
            slot = self._slot_of(chunk)
            if slot is None:
                extra.append(chunk)
            elif slot.index in by_slot:
                # a second chunk of this version from one slot: a restarted incarnation
                # re-collected it; keep the first, count the other as stale
                self._stale()
            else:
                by_slot[slot.index] = chunk
        # external chunks of this version that arrived meanwhile
        while (msg := self.inbox.get(0.0)) is not None:
            chunk = self._decode(msg, version)
            if chunk is None:
                continue
            if chunk.policy_version == version and self._slot_of(chunk) is None:
                extra.append(chunk)
            else:
                self._stale()
        return [by_slot[i] for i in sorted(by_slot)] + extra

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
            while msg is not None:
                chunk = self._decode(msg, version)
                if chunk is not None:
                    self.pool.append(chunk)
                msg = self.inbox.get(0.0)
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
        return batch

    # --- actor health ------------------------------------------------------------------------
    def _alive(self) -> int:
        return sum(not s.dead for s in self.slots)

    def _check_actors(self) -> None:
        import ray

        refs = [s.run_ref for s in self.slots if not s.dead]
        if not refs:
            return
        ready, _ = ray.wait(refs, num_returns=len(refs), timeout=0)
        for ref in ready:
            slot = next(s for s in self.slots if s.run_ref is ref)
            try:
                result = ray.get(ref)
                log.warning(
                    "actor-%d stopped by itself (%s); restarting its loop", slot.index, result
                )
            except ray.exceptions.RayActorError as e:
                log.warning("actor-%d died (%s)", slot.index, type(e).__name__)
            if slot.restarts >= self.opts.actor_max_restarts:
                slot.dead = True
                log.error(
                    "actor-%d exceeded %d restarts; continuing without it",
                    slot.index,
                    self.opts.actor_max_restarts,
                )
                continue
            slot.restarts += 1
            if self.metrics is not None:
                self.metrics.actor_restarted()
            slot.run_ref = slot.handle.run.remote()
        if self.metrics is not None:
            self.metrics.set_actors_alive(self._alive())

    # --- teardown ----------------------------------------------------------------------------
    def close(self) -> None:
        import ray

        try:
            if self.slots and ray.is_initialized():
                stops = [s.handle.stop.remote() for s in self.slots if not s.dead]
                ray.wait(stops, num_returns=len(stops), timeout=5)
                runs = [s.run_ref for s in self.slots if not s.dead]
                ray.wait(runs, num_returns=len(runs), timeout=10)
                closes = [s.handle.close.remote() for s in self.slots if not s.dead]
                ray.wait(closes, num_returns=len(closes), timeout=5)
                for s in self.slots:
                    ray.kill(s.handle, no_restart=True)
        finally:
            sub = getattr(self, "traj_sub", None)
            if sub is not None:
                sub.undeclare()
            weights = getattr(self, "weights", None)
            if weights is not None:
                weights.close()
            if self.session is not None:
                self.session.close()
            if self.started_ray and self.opts.ray_address is None:
                ray.shutdown()


def _reachable(endpoint: str) -> str:
    """An endpoint actors can dial: a wildcard listen address becomes this node's IP."""
    proto, _, addr = endpoint.partition("/")
    host, _, port = addr.rpartition(":")
    if host in ("0.0.0.0", "[::]", "::"):
        import ray

        host = ray.util.get_node_ip_address()
    return f"{proto}/{host}:{port}"
