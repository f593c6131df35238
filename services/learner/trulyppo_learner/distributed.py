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

Placement: each actor asks Ray for ``actor_num_cpus`` CPUs and the custom resources of
``--actor-resources`` (so it runs only on nodes started with them), under Ray's default or SPREAD
strategy (``--actor-placement``). Whenever a slot's incarnation first reports, the learner asks
its process where it runs and logs the Ray node (id, address, head or not); the latest per slot
is :attr:`DistributedRuntime.placements`. A private local runtime offers the requested
resources itself (one node: nothing to pin, the run works as without them).

Transport health: ``trulyppo_transport_degraded`` is 1 while the learner has no router (client
mode) or while every live actor has been silent for ``DEGRADED_AFTER_S``; transitions are
logged with the outage's duration.

Parts ("the learner runtime in parts"): ``supervisor`` (the slots' state machine behind a
small backend interface; :class:`RayBackend` here is its Ray implementation), ``endpoint``
(the Zenoh session, inboxes and every check of a received message, link health) and
``batchers`` (the sync and async batch forming). :class:`DistributedRuntime` assembles them:
Ray, the actors, the polling, start/publish/collect/close.
"""

from __future__ import annotations

import logging
import math
import os
import shutil
import socket
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from trulyppo import runkey, transport, wire
from trulyppo.actor_settings import ActorSettings
from trulyppo.chunk import Chunk, WeightsMessage
from trulyppo.config import TrainConfig
from trulyppo.wire import check_run_key
from trulyppo_learner.batchers import AsyncBatcher, SyncBatcher
from trulyppo_learner.core import policy_spec
from trulyppo_learner.endpoint import (
    DEGRADED_AFTER_S,
    LearnerEndpoint,
    TransportHealth,
    actor_zenoh,
    fit_message_limit,
    learner_zenoh,
)
from trulyppo_learner.metrics import LearnerMetrics
from trulyppo_learner.runtime_options import RuntimeOptions
from trulyppo_learner.supervisor import (
    DEAD,
    DIED,
    ERROR,
    FAILED,
    GONE,
    HUNG,
    PING_GONE,
    PING_OK,
    PING_RETRY,
    RESTARTING,
    RETURNED,
    STARTING,
    UP,
    RunOutcome,
    Slot,
    Supervisor,
)

__all__ = [
    "DEAD",
    "DEGRADED_AFTER_S",
    "HUNG",
    "POLL_PERIOD_S",
    "RESTARTING",
    "STARTING",
    "UP",
    "DistributedRuntime",
    "Placement",
    "RayBackend",
]

log = logging.getLogger("trulyppo.learner")

#: how often the learner looks at heartbeats, Ray and the link while it waits for chunks
POLL_PERIOD_S = 0.2
#: seconds a --ray-address gets to accept a TCP connection before the run gives up
RAY_CONNECT_TIMEOUT_S = 10.0
#: the resource Ray gives the head node only
HEAD_RESOURCE = "node:__internal_head__"
#: the smallest default CPU share of an actor (when actors outnumber the CPUs)
MIN_ACTOR_CPUS = 0.01


@dataclass(frozen=True)
class Placement:
    """Where one incarnation of an actor slot runs, as its own process saw it."""

    incarnation: str
    pid: int
    node_id: str
    #: the node's IP (``ray.util.get_node_ip_address()`` in the actor)
    node_ip: str
    #: the node's raylet, ``ip:port`` (tells apart two nodes on one machine); "" if unknown
    raylet: str = ""
    head: bool = False

    def describe(self) -> str:
        where = self.raylet or self.node_ip
        return f"Ray node {self.node_id} at {where} ({'head' if self.head else 'worker'} node)"


class RayBackend:
    """The supervisor's :class:`~trulyppo_learner.supervisor.ActorBackend` on Ray actors."""

    def run(self, handle: Any) -> Any:
        return handle.run.remote()

    def ping(self, handle: Any) -> Any:
        return handle.ping.remote()

    def done(self, refs: Sequence[Any]) -> list[bool]:
        import ray

        ready, _ = ray.wait(list(refs), num_returns=len(refs), timeout=0)
        ready_ids = {id(r) for r in ready}
        return [id(r) in ready_ids for r in refs]

    def run_outcome(self, ref: Any) -> RunOutcome:
        import ray

        # the order matters: ActorDiedError is a RayActorError
        try:
            return RunOutcome(RETURNED, str(ray.get(ref, timeout=0)))
        except ray.exceptions.ActorDiedError as e:
            return RunOutcome(GONE, _first_line(e))
        except ray.exceptions.RayActorError as e:
            return RunOutcome(DIED, _first_line(e))
        except ray.exceptions.RayTaskError as e:
            return RunOutcome(FAILED, _first_line(e))
        except Exception as e:  # GetTimeoutError cannot happen for a ready ref
            return RunOutcome(ERROR, _first_line(e))

    def ping_outcome(self, ref: Any) -> tuple[str, str]:
        import ray

        try:
            ray.get(ref, timeout=0)
        except ray.exceptions.ActorDiedError as e:
            return PING_GONE, str(e)
        except ray.exceptions.RayError:
            return PING_RETRY, ""
        return PING_OK, ""

    def kill(self, handle: Any) -> None:
        import ray

        ray.kill(handle, no_restart=False)

    def where(self, handle: Any) -> Any:
        """Ask the actor's process where it runs: a reference to ``(node_id, node_ip, pid)``."""

        # nested, so pickled by value: an actor's node needs no learner package installed
        def where_am_i(_actor: Any) -> tuple[str, str, int]:
            import os

            import ray

            ctx = ray.get_runtime_context()
            return ctx.get_node_id(), ray.util.get_node_ip_address(), os.getpid()

        return handle.__ray_call__.remote(where_am_i)


def fitting_nodes(
    nodes: Sequence[Mapping[str, Any]], resources: Mapping[str, float]
) -> list[Mapping[str, Any]]:
    """The alive nodes of ``ray.nodes()`` that offer every one of ``resources`` in full."""
    return [
        n
        for n in nodes
        if n.get("Alive", n.get("alive", False))
        and all(float(n.get("Resources", {}).get(r, 0.0)) >= a for r, a in resources.items())
    ]


def actors_that_fit(
    nodes: Sequence[Mapping[str, Any]], resources: Mapping[str, float], cpus: float
) -> int:
    """How many actors asking ``cpus`` CPUs and ``resources`` each the nodes hold at once."""
    total = 0
    for n in fitting_nodes(nodes, resources):
        have = n.get("Resources", {})
        asks = {**resources, "CPU": cpus}
        total += min(
            math.floor(float(have.get(r, 0.0)) / a + 1e-9) for r, a in asks.items() if a > 0
        )
    return total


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
        opts = fit_message_limit(cfg, opts)
        self.opts = opts
        self.run_key = runkey.new_key() if opts.run_key is None else check_run_key(opts.run_key)
        #: each Ray actor slot's own signing key (issued through Ray, never sent on the bus):
        #: nobody else can send chunks or heartbeats as that slot
        self.slot_keys = [runkey.new_key() for _ in range(cfg.actors)]
        self.metrics = metrics
        self.spec = policy_spec(cfg)
        self.seq = wire.SequenceTracker()
        self.supervisor = Supervisor(RayBackend(), opts, metrics=metrics, forget=self.seq.forget)
        self.endpoint = LearnerEndpoint(
            cfg,
            run_id,
            opts,
            run_key=self.run_key,
            slot_keys=self.slot_keys,
            slots=self.supervisor.slots,
            on_alive=self.supervisor.alive,
            seq=self.seq,
            metrics=metrics,
        )
        self.health = TransportHealth(metrics)
        self.sync = SyncBatcher(self, self.supervisor.slots, opts, metrics=metrics)
        self.async_ = AsyncBatcher(self, self.supervisor.slots, cfg.batch_size, cfg.max_policy_lag)
        #: sync: slots the last batch went without (0 in async mode)
        self.left_out = 0
        self.started_ray = False
        #: the private local Ray runtime's temp dir (removed at close)
        self._ray_tmp: str | None = None
        #: slot index -> where its latest incarnation runs (logged when it changes)
        self.placements: dict[int, Placement] = {}
        #: slot index -> (incarnation, pending ``where`` reference)
        self._where: dict[int, tuple[str, Any]] = {}
        #: slot index -> the last incarnation asked and answered (or gone before it answered)
        self._asked: dict[int, str] = {}
        self._last_poll = -math.inf

    # --- the parts' state, under the names callers and tests use -----------------------------
    @property
    def slots(self) -> list[Slot]:
        return self.supervisor.slots

    @property
    def restarts(self) -> int:
        """Restarts issued so far in this learner process (``actor_restarts`` in updates)."""
        return self.supervisor.restarts

    @property
    def stats(self) -> dict[str, int]:
        return self.endpoint.stats

    @property
    def inbox(self) -> transport.BoundedInbox:
        return self.endpoint.inbox

    @property
    def degraded(self) -> bool:
        return self.health.degraded

    def _learner_zenoh(self) -> transport.ZenohSettings:
        return learner_zenoh(self.opts)

    def _actor_zenoh(self, index: int = 0) -> dict[str, Any]:
        return actor_zenoh(self.opts, index, self.cfg.actors)

    # --- setup -------------------------------------------------------------------------------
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
            wanted = self.opts.actor_resource_amounts
            if wanted:
                # one node: nothing to pin; it offers what every actor asks, so the run works
                kw["resources"] = {r: a * self.cfg.actors for r, a in wanted.items()}
                log.info(
                    "local Ray runtime (no --ray-address): it offers the actors' resources %s "
                    "itself",
                    self.opts.actor_resources,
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
        self.endpoint.open()
        self.publish(weights)
        self._init_ray()
        cpus = self._actor_cpus()
        options = self._actor_options(cpus)
        remote_cls: Any = ray.remote(self.actor_cls)
        V = self.cfg.envs_per_actor
        for a in range(self.cfg.actors):
            env_ids = tuple(range(a * V, (a + 1) * V))
            settings = self._actor_settings(a, env_ids, self._actor_zenoh(a))
            handle = remote_cls.options(**options).remote(settings)
            self.supervisor.add(a, env_ids, handle)
        log.info(
            "started %d actors x %d envs (%.2f CPU each%s; placement %s); zenoh %s",
            self.cfg.actors,
            V,
            cpus,
            f", resources {self.opts.actor_resources}" if self.opts.actor_resources else "",
            self.opts.actor_placement,
            ", ".join(self._learner_zenoh().listen or self.opts.zenoh_connect),
        )
        self.supervisor.publish_health()

    def _actor_cpus(self) -> float:
        """--actor-num-cpus, else 1 CPU, or an equal share of the CPUs the actors may use
        (those of the nodes offering --actor-resources) when the actors outnumber them."""
        import ray

        if self.opts.actor_num_cpus is not None:
            return self.opts.actor_num_cpus
        wanted = self.opts.actor_resource_amounts
        if wanted:
            nodes = fitting_nodes(ray.nodes(), wanted)
            total = sum(float(n.get("Resources", {}).get("CPU", 0.0)) for n in nodes)
        else:
            total = float(ray.available_resources().get("CPU", 1.0))
        return min(1.0, max(total / self.cfg.actors, MIN_ACTOR_CPUS))

    def _actor_options(self, cpus: float) -> dict[str, Any]:
        """Ray's ``.options()`` of every actor; warns when they cannot all be placed now."""
        import ray

        options: dict[str, Any] = {
            "num_cpus": cpus,
            "max_restarts": self.opts.actor_max_restarts,
            "max_concurrency": 2,
        }
        wanted = self.opts.actor_resource_amounts
        if wanted:
            options["resources"] = wanted
        if self.opts.actor_placement == "spread":
            options["scheduling_strategy"] = "SPREAD"
        if not wanted:
            return options
        nodes = ray.nodes()
        fit = actors_that_fit(nodes, wanted, cpus)
        count = len(fitting_nodes(nodes, wanted))
        if fit < self.cfg.actors:
            log.warning(
                "only %d of %d actors fit on the %d Ray node(s) offering %s (each asks %.2f CPU "
                "and these resources); the others wait until a node with room joins the cluster",
                fit,
                self.cfg.actors,
                count,
                self.opts.actor_resources,
                cpus,
            )
        else:
            log.info(
                "actors ask for %s: %d Ray node(s) of %d offer it",
                self.opts.actor_resources,
                count,
                sum(1 for n in nodes if n.get("Alive", n.get("alive", False))),
            )
        return options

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

    # --- weights and batches -----------------------------------------------------------------
    def publish(self, weights: WeightsMessage) -> None:
        self.endpoint.publish(weights)

    def collect(self, version: int) -> list[Chunk]:
        if self.cfg.mode == "sync":
            batch = self.sync.collect(version)
            self.left_out = self.sync.left_out
            return batch
        self.left_out = 0
        return self.async_.collect(version)

    # --- the batchers' ChunkSource -----------------------------------------------------------
    def poll(self) -> None:
        """Heartbeats, Ray, the link; at most every POLL_PERIOD_S (chunks may flow fast)."""
        now = time.monotonic()
        if now - self._last_poll < POLL_PERIOD_S:
            return
        self._last_poll = now
        self.endpoint.account_drops()
        self.endpoint.drain_heartbeats()
        self.health.check(now, self.endpoint.routers_ok(), self.supervisor.slots)
        self.supervisor.check(now, self.health.link_ok, self.health.link_up_at)
        self.supervisor.publish_health()
        self._check_placements()

    def _check_placements(self) -> None:
        """Ask each newly reporting incarnation where it runs; log and keep the answer."""
        backend = self.supervisor.backend
        if not isinstance(backend, RayBackend):
            return
        for slot in self.supervisor.slots:
            inc = slot.incarnation
            if slot.dead or inc is None:
                continue
            if self._asked.get(slot.index) == inc:
                continue
            pending = self._where.get(slot.index)
            if pending is None or pending[0] != inc:
                try:
                    self._where[slot.index] = (inc, backend.where(slot.handle))
                except Exception as e:  # the handle is being restarted: ask its next one
                    log.debug("actor-%d: where: %s", slot.index, e)
                continue
            if not backend.done([pending[1]])[0]:
                continue
            del self._where[slot.index]
            self._asked[slot.index] = inc
            self._record_placement(slot.index, inc, pending[1])

    def _record_placement(self, index: int, incarnation: str, ref: Any) -> None:
        import ray

        try:
            node_id, node_ip, pid = ray.get(ref, timeout=0)
        except Exception as e:  # the process went away meanwhile; its successor is asked
            log.debug("actor-%d: where: %s", index, _first_line(e))
            return
        node = next((n for n in _nodes() if n.get("NodeID") == node_id), {})
        raylet = ""
        if node:
            raylet = f"{node.get('NodeManagerAddress', node_ip)}:{node.get('NodeManagerPort', '')}"
        placed = Placement(
            incarnation=incarnation,
            pid=int(pid),
            node_id=str(node_id),
            node_ip=str(node_ip),
            raylet=raylet,
            head=HEAD_RESOURCE in node.get("Resources", {}),
        )
        previous = self.placements.get(index)
        self.placements[index] = placed
        moved = previous is not None and previous.node_id != placed.node_id
        log.info(
            "actor-%d (%s, pid %d) runs on %s%s",
            index,
            incarnation,
            placed.pid,
            placed.describe(),
            f"; it ran on Ray node {previous.node_id} before" if moved and previous else "",
        )

    def wait(self, timeout: float) -> transport.Message | None:
        msg = self.endpoint.inbox.get(timeout)
        self.poll()
        ep = self.endpoint
        if msg is None and time.time() - ep.last_chunk_time > self.opts.actor_timeout:
            log.warning(
                "no trajectory chunk for %.0f s (actors up: %d of %d; transport %s); still waiting",
                time.time() - ep.last_chunk_time,
                self.supervisor.alive_count(),
                len(self.supervisor.slots),
                "degraded" if self.health.degraded else "ok",
            )
            if self.metrics is not None:
                self.metrics.actor_timeout()
            ep.last_chunk_time = time.time()
        return msg

    def get_nowait(self) -> transport.Message | None:
        return self.endpoint.inbox.get(0.0)

    def pending(self) -> int:
        return len(self.endpoint.inbox)

    def decode(self, msg: transport.Message, version: int) -> Chunk | None:
        return self.endpoint.decode(msg, version)

    def stale(self, n: int = 1) -> None:
        self.endpoint.stale(n)

    def slot_of(self, chunk: Chunk) -> Slot | None:
        return self.endpoint.slot_of(chunk)

    def external_cap(self, chunks: list[Chunk]) -> list[Chunk]:
        return self.endpoint.external_cap(chunks)

    # --- teardown ----------------------------------------------------------------------------
    def close(self) -> None:
        import ray

        try:
            slots = self.supervisor.slots
            if slots and ray.is_initialized():
                live = [s for s in slots if not s.dead]
                stops = [s.handle.stop.remote() for s in live]
                ray.wait(stops, num_returns=len(stops), timeout=5)
                runs = [s.run_ref for s in live if s.run_ref is not None]
                ray.wait(runs, num_returns=len(runs), timeout=10)
                closes = [s.handle.close.remote() for s in live]
                ray.wait(closes, num_returns=len(closes), timeout=5)
                for s in slots:
                    ray.kill(s.handle, no_restart=True)
        finally:
            self.endpoint.close()
            if self.started_ray and self.opts.ray_address is None:
                ray.shutdown()
            if self._ray_tmp is not None:
                shutil.rmtree(self._ray_tmp, ignore_errors=True)


def _nodes() -> list[dict[str, Any]]:
    """``ray.nodes()``, or [] when the GCS does not answer (placement logs go without it)."""
    import ray

    try:
        return list(ray.nodes())
    except Exception as e:
        log.debug("ray.nodes(): %s", _first_line(e))
        return []


def _check_ray_reachable(address: str) -> None:
    """Fail in one line, and fast, when --ray-address names no reachable cluster (ray.init
    itself retries for minutes): "auto" is resolved the way Ray does (RAY_ADDRESS, then the
    cluster file), then the GCS port must accept a connection. ray:// client addresses are left
    to Ray."""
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
