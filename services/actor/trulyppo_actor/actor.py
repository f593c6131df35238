"""The actor: V environments, batched inference, chunks out over Zenoh, weights in.

``ActorLoop`` is plain Python (no Ray) so that the same loop runs inside a Ray actor
(``RolloutActor``) and as a standalone process (``trulyppo actor``). Each instance opens its own
Zenoh session in its own process: a session never crosses a fork.

Weights arrive on ``trulyppo/<run_id>/weights``; the subscriber callback only stores the newest
payload (latest wins), and the loop swaps weights in between chunks, never mid-chunk. A late
joiner (restart, standalone) asks the learner's queryable for the current weights.
In sync mode the actor collects exactly one chunk per policy version and then waits for the
next version (bounded waits, re-asking the queryable in case a publication was missed); in async
mode it never waits.
"""

from __future__ import annotations

import logging
import os
import secrets
import threading
import time
from typing import Any

from trulyppo import pin_threads, transport, wire
from trulyppo.actor_settings import ActorSettings
from trulyppo.rollout import Collector

log = logging.getLogger("trulyppo.actor")


class ActorLoop:
    """Collect -> encode -> publish, swapping weights between chunks."""

    def __init__(self, settings: ActorSettings, incarnation: str | None = None):
        pin_threads()  # one process per core's worth of work: no BLAS/torch thread pools
        self.s = settings
        self.actor_id = f"{settings.name}.{incarnation or secrets.token_hex(3)}"
        self.spec = settings.spec()
        self.max_bytes = int(settings.zenoh.get("max_message_bytes", 16 << 20))
        self.collector = Collector(
            settings.env_id,
            settings.env_ids,
            settings.seed,
            self.spec,
            settings.steps_per_env,
            settings.run_id,
            self.actor_id,
            normalize=settings.normalize_obs,
        )
        self.zsettings = transport.ZenohSettings.from_dict(settings.zenoh)
        self.session = transport.open_session(self.zsettings)
        run_id = settings.run_id
        self.weights_key = transport.weights_key(run_id)
        self.traj_pub = transport.declare_trajectory_publisher(
            self.session, transport.traj_key(run_id, self.actor_id), self.max_bytes
        )
        self.hb_pub = transport.declare_heartbeat_publisher(
            self.session, transport.heartbeat_key(run_id, self.actor_id)
        )
        # capacity 1 with drop-oldest: the inbox always holds the newest weights only
        self.weights_inbox = transport.BoundedInbox(capacity=1, max_bytes=2 * self.max_bytes)
        self.weights_sub = transport.subscribe(self.session, self.weights_key, self.weights_inbox)
        self.version = -1
        self.chunks_sent = 0
        self._stop = threading.Event()
        self._hb = threading.Thread(target=self._heartbeat, name="heartbeat", daemon=True)
        self._hb.start()

    # --- weights -------------------------------------------------------------------------
    def _install(self, data: bytes) -> bool:
        """Decode and install a weights payload if it is newer; False if refused/old."""
        try:
            msg = wire.decode_weights(data, run_id=self.s.run_id, max_bytes=self.max_bytes)
        except wire.WireError as e:
            log.warning("%s: refused weights message (%s)", self.actor_id, e)
            return False
        if msg.policy_version <= self.version:
            return False
        try:
            self.collector.set_weights(msg.policy_version, msg.state, msg.obs_norm)
        except (KeyError, ValueError) as e:  # well-formed, but not weights of this policy
            log.warning("%s: refused weights v%d (%s)", self.actor_id, msg.policy_version, e)
            return False
        self.version = msg.policy_version
        return True

    def _query(self, timeout: float) -> bool:
        data = transport.fetch_latest(self.session, self.weights_key, timeout)
        return data is not None and self._install(data)

    def wait_for_weights(self, newer_than: int, timeout: float | None = None) -> bool:
        """Block (bounded polls) until weights newer than ``newer_than`` are installed."""
        deadline = float("inf") if timeout is None else time.monotonic() + timeout
        while not self._stop.is_set() and time.monotonic() < deadline:
            msg = self.weights_inbox.get(self.s.weights_poll)
            if msg is not None and self._install(msg.payload) and self.version > newer_than:
                return True
            if self.version > newer_than:
                return True
            # nothing (new) on the subscription within a poll: ask the learner directly
            if self._query(self.s.weights_poll) and self.version > newer_than:
                return True
        return self.version > newer_than

    def _take_latest(self) -> None:
        msg = self.weights_inbox.get(0.0)
        if msg is not None:
            self._install(msg.payload)

    # --- main loop -----------------------------------------------------------------------
    def run(self, max_chunks: int = 0) -> dict[str, Any]:
        """Collect until stopped (or ``max_chunks``); returns counters."""
        log.info(
            "%s: starting on %s envs %s (%s mode)",
            self.actor_id,
            self.s.env_id,
            list(self.s.env_ids),
            self.s.mode,
        )
        self.wait_for_weights(-1)
        while not self._stop.is_set():
            if self.s.mode == "sync":
                if self.chunks_sent and not self.wait_for_weights(self.collector.policy_version):
                    break
            else:
                self._take_latest()
            chunk = self.collector.collect()
            self.traj_pub.put(wire.encode_chunk(chunk))
            self.chunks_sent += 1
            if max_chunks and self.chunks_sent >= max_chunks:
                break
        return {"actor_id": self.actor_id, "chunks": self.chunks_sent, "version": self.version}

    def _heartbeat(self) -> None:
        while not self._stop.wait(self.s.heartbeat_interval):
            msg = wire.ControlMessage(
                kind=wire.KIND_HEARTBEAT,
                run_id=self.s.run_id,
                actor_id=self.actor_id,
                pid=os.getpid(),
                policy_version=self.version,
                time=time.time(),
            )
            try:
                self.hb_pub.put(wire.encode_control(msg))
            except Exception as e:  # a closed session at shutdown
                log.debug("heartbeat failed: %s", e)

    def stop(self) -> None:
        self._stop.set()

    def close(self) -> None:
        self.stop()
        self._hb.join(timeout=2 * self.s.heartbeat_interval)
        self.weights_sub.undeclare()
        self.traj_pub.close()
        self.hb_pub.close()
        self.session.close()
        self.collector.close()


class RolloutActor:
    """The Ray actor: a thin shell around ActorLoop (the learner applies ``ray.remote``).

    Create with ``max_concurrency >= 2`` so that ``stop()`` can run while ``run()`` loops.
    """

    def __init__(self, settings: dict[str, Any]):
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        logging.basicConfig(
            level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
        )
        self.loop = ActorLoop(ActorSettings.from_dict(settings))

    def run(self, max_chunks: int = 0) -> dict[str, Any]:
        return self.loop.run(max_chunks)

    def stop(self) -> bool:
        self.loop.stop()
        return True

    def close(self) -> bool:
        self.loop.close()
        return True

    def info(self) -> dict[str, Any]:
        return {
            "actor_id": self.loop.actor_id,
            "pid": os.getpid(),
            "version": self.loop.version,
            "chunks": self.loop.chunks_sent,
            "collect_seconds": self.loop.collector.times.total,
            "env_step_seconds": self.loop.collector.times.env_step,
            "inference_seconds": self.loop.collector.times.inference,
        }

    def ping(self) -> int:
        return os.getpid()
