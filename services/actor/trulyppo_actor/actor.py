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

Faults:
- Liveness: a heartbeat every ``heartbeat_interval`` (a ``hello`` first). The heartbeat thread
  withholds them while the main loop has made no progress (no env step, no wait poll) for
  ``STALL_S``, so a loop wedged in a simulator looks hung to the learner, which restarts it.
- Lost chunks (sync): a chunk published while the link was down is gone (Zenoh does not store
  and forward), and the learner would wait for it. So when no newer version comes although the
  link dropped after the chunk was sent (and is back for ``RESEND_GRACE_S``), or after
  ``resend_after`` (4x the longest wait seen so far, at least ``RESEND_MIN_S``), the actor
  collects one more chunk under the same version; the learner keeps the first it gets per
  version and counts any other as stale.
- The link itself: losing and regaining the router/learner is logged with its duration.
"""

from __future__ import annotations

import logging
import os
import secrets
import threading
import time
from collections import deque
from typing import Any

from trulyppo import pin_threads, runkey, transport, wire
from trulyppo.actor_settings import ActorSettings
from trulyppo.rollout import Collector

log = logging.getLogger("trulyppo.actor")

#: the main loop silent this long: stop heartbeating (the learner then declares us hung)
STALL_S = 15.0
#: sync: re-collect once the link is back this long and still no newer version came
RESEND_GRACE_S = 2.0
#: sync: re-collect after waiting at least this long for a newer version (with the link up)
RESEND_MIN_S = 60.0


class ActorLoop:
    """Collect -> encode -> publish, swapping weights between chunks."""

    def __init__(
        self,
        settings: ActorSettings,
        incarnation: str | None = None,
        idle_timeout: float | None = None,
    ):
        pin_threads()  # one process per core's worth of work: no BLAS/torch thread pools
        self.s = settings
        self.actor_id = f"{settings.name}.{incarnation or secrets.token_hex(3)}"
        #: stop when no new weights came for this long (None: never; standalone actors set it)
        self.idle_timeout = idle_timeout
        self.spec = settings.spec()
        self.max_bytes = int(
            settings.zenoh.get("max_message_bytes", transport.DEFAULT_MAX_MESSAGE_BYTES)
        )
        if not settings.run_key:
            raise ValueError("the actor settings carry no run key (trulyppo.runkey)")
        #: weights must verify under this key (wire.weights_mac) to be even looked at
        self.run_key = runkey.from_hex(settings.run_key)
        #: chunks and heartbeats are signed with this (a Ray slot's key, or the external one)
        self.actor_key = (
            runkey.from_hex(settings.actor_key)
            if settings.actor_key
            else runkey.external_actor_key(self.run_key, self.actor_id)
        )
        #: weights messages refused, by reason (a forged or replayed broadcast, bad shapes)
        self.weights_refused: dict[str, int] = {}
        self._refusal_log = 0.0
        self.collector = Collector(
            settings.env_id,
            settings.env_ids,
            settings.seed,
            self.spec,
            settings.steps_per_env,
            settings.run_id,
            self.actor_id,
            normalize=settings.normalize_obs,
            clip_actions=settings.clip_actions,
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
        # capacity 1 with drop-oldest: the inbox always holds the newest weights only; only
        # authentic ones get in (a flood of forged ones cannot evict the learner's)
        self.weights_inbox = transport.BoundedInbox(
            capacity=1, max_bytes=2 * self.max_bytes, admit=self._authentic
        )
        self.weights_sub = transport.subscribe(self.session, self.weights_key, self.weights_inbox)
        self.version = -1
        #: monotonic time the last new version was installed (async mode's idle timeout)
        self._new_version_at = time.monotonic()
        self.chunks_sent = 0
        #: sync: extra chunks collected because the learner seemed to have lost one
        self.resends = 0
        #: seconds between sending a chunk and receiving the next version (recent ones)
        self._waits: deque[float] = deque(maxlen=16)
        self._progress = time.perf_counter()
        #: the main loop runs (before ``run()`` an idle process is not a stalled one)
        self._running = False
        self._linked = True
        self._link_lost_at = 0.0
        self._linked_since = time.monotonic()
        #: ``chunks_sent`` when the link was last seen down
        self._lost_after_chunk = -1
        self._stop = threading.Event()
        self._hb = threading.Thread(target=self._heartbeat, name="heartbeat", daemon=True)
        self._hb.start()

    # --- weights -------------------------------------------------------------------------
    def _authentic(self, _key: str, payload: bytes) -> bool:
        """The inbox's admission test (Zenoh's callback thread): the mac verifies."""
        ok = wire.weights_mac_ok(payload, self.run_key)
        if not ok:
            self._refused(wire.R_MAC, "forged or altered (the mac does not verify)")
        return ok

    def _refused(self, reason: str, why: str) -> None:
        self.weights_refused[reason] = self.weights_refused.get(reason, 0) + 1
        now = time.monotonic()
        if now - self._refusal_log >= 10.0:  # a flood must not flood the log too
            self._refusal_log = now
            log.warning(
                "%s: refused a weights message: %s (refused so far: %s)",
                self.actor_id,
                why,
                self.weights_refused,
            )

    def _install(self, data: bytes) -> bool:
        """Verify, decode and install a weights payload if it is newer; False if refused or
        not newer. Never raises: whatever a message holds, the actor keeps its weights."""
        try:
            msg = wire.decode_weights(
                data, run_id=self.s.run_id, max_bytes=self.max_bytes, key=self.run_key
            )
        except wire.WireError as e:
            self._refused(e.reason, str(e))
            return False
        if msg.policy_version <= self.version:
            if msg.policy_version < self.version:  # an authentic but old message: a replay
                self._refused("replay", f"v{msg.policy_version} after v{self.version}")
            return False
        try:
            self.spec.check_state(msg.state)
            self.collector.set_weights(msg.policy_version, msg.state, msg.obs_norm)
        except Exception as e:  # authentic, but not weights of this policy
            self._refused("install", f"v{msg.policy_version}: {type(e).__name__}: {e}")
            return False
        self.version = msg.policy_version
        self._new_version_at = time.monotonic()
        return True

    def _query(self, timeout: float) -> bool:
        # every answer is tried: a queryable of somebody else's must not shadow the learner's
        data = transport.fetch_latest(self.session, self.weights_key, timeout, accept=self._install)
        return data is not None

    def wait_for_weights(self, newer_than: int, timeout: float | None = None) -> bool:
        """Block (bounded polls) until weights newer than ``newer_than`` are installed."""
        deadline = float("inf") if timeout is None else time.monotonic() + timeout
        while not self._stop.is_set() and time.monotonic() < deadline:
            self._tick()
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

    # --- link and progress ---------------------------------------------------------------
    def _tick(self) -> None:
        """The main loop is alive; notice link losses and recoveries."""
        self._progress = time.perf_counter()
        try:
            info = self.session.info
            linked = bool(info.routers_zid() or info.peers_zid())
        except Exception:  # a closed session
            linked = False
        now = time.monotonic()
        if not linked:
            self._lost_after_chunk = self.chunks_sent
        if linked != self._linked:
            self._linked = linked
            if linked:
                self._linked_since = now
                log.warning(
                    "%s: reconnected to %s after %.1f s",
                    self.actor_id,
                    ", ".join(self.zsettings.connect) or "the network",
                    now - self._link_lost_at,
                )
            else:
                self._link_lost_at = now
                log.warning(
                    "%s: lost the connection to %s; Zenoh keeps retrying (chunks published "
                    "meanwhile are lost)",
                    self.actor_id,
                    ", ".join(self.zsettings.connect) or "the network",
                )

    def _await_next_version(self) -> str:
        """Sync: wait for a version newer than the last chunk's. Returns ``"new"``, ``"stop"``
        or ``"resend"`` (the learner probably never got our chunk: collect another)."""
        waited_from = time.monotonic()
        sent_version = self.collector.policy_version
        resend_after = max(RESEND_MIN_S, 4.0 * max(self._waits, default=0.0))
        while not self._stop.is_set():
            if self.wait_for_weights(sent_version, timeout=self.s.weights_poll):
                self._waits.append(time.monotonic() - waited_from)
                return "new"
            now = time.monotonic()
            waited = now - waited_from
            if self.idle_timeout is not None and waited > self.idle_timeout:
                log.warning(
                    "%s: no new weights for %.0f s; is the learner gone? stopping",
                    self.actor_id,
                    waited,
                )
                return "stop"
            lost_since_put = self._lost_after_chunk == self.chunks_sent
            if self._linked and lost_since_put and now - self._linked_since >= RESEND_GRACE_S:
                why = "the link dropped after it was sent"
                break
            if self._linked and waited > resend_after:
                why = f"no newer version after {waited:.0f} s"
                break
        else:
            return "stop"
        self.resends += 1
        self._lost_after_chunk = -1
        log.warning(
            "%s: chunk %d (v%d) was probably lost (%s); collecting another one under v%d",
            self.actor_id,
            self.chunks_sent - 1,
            sent_version,
            why,
            sent_version,
        )
        return "resend"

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
        self._progress = time.perf_counter()
        self._running = True
        try:
            self._loop(max_chunks)
        finally:
            self._running = False
        return self._result()

    def _loop(self, max_chunks: int) -> None:
        self._send_control(wire.KIND_HELLO)
        if not self.wait_for_weights(-1, timeout=self.idle_timeout):
            return
        while not self._stop.is_set():
            if self.s.mode == "sync":
                if self.chunks_sent and self._await_next_version() == "stop":
                    break
            else:
                self._take_latest()
                idle = time.monotonic() - self._new_version_at
                if self.idle_timeout is not None and idle > self.idle_timeout:
                    log.warning(
                        "%s: no new weights for %.0f s while collecting (async); is the "
                        "learner gone? stopping",
                        self.actor_id,
                        idle,
                    )
                    break
            self._tick()
            chunk = self.collector.collect()
            self._progress = time.perf_counter()
            self.traj_pub.put(wire.encode_chunk(chunk, self.actor_key))
            self.chunks_sent += 1
            self._tick()
            if max_chunks and self.chunks_sent >= max_chunks:
                break

    def _result(self) -> dict[str, Any]:
        return {
            "actor_id": self.actor_id,
            "chunks": self.chunks_sent,
            "version": self.version,
            "resends": self.resends,
            "env_errors": dict(self.collector.errors_total),
            "weights_refused": dict(self.weights_refused),
        }

    def _send_control(self, kind: str) -> None:
        msg = wire.ControlMessage(
            kind=kind,
            run_id=self.s.run_id,
            actor_id=self.actor_id,
            pid=os.getpid(),
            policy_version=self.version,
            time=time.time(),
        )
        try:
            self.hb_pub.put(wire.encode_control(msg, self.actor_key))
        except Exception as e:  # a closed session at shutdown
            log.debug("%s failed: %s", kind, e)

    def _heartbeat(self) -> None:
        stalled = False
        while not self._stop.wait(self.s.heartbeat_interval):
            idle = time.perf_counter() - max(self._progress, self.collector.progress)
            if self._running and idle > STALL_S:
                if not stalled:
                    log.warning(
                        "%s: main loop stalled for %.0f s; withholding heartbeats",
                        self.actor_id,
                        idle,
                    )
                stalled = True
                continue
            stalled = False
            self._send_control(wire.KIND_HEARTBEAT)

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
            "weights_refused": dict(self.loop.weights_refused),
            "weights_kept_out": self.loop.weights_inbox.refused,
        }

    def ping(self) -> int:
        return os.getpid()
