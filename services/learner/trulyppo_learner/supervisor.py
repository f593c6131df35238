"""The actor supervisor: one state machine per Ray actor slot.

The rules are those of ``distributed.py``'s docstring and docs/reliability.md section 1:

- a crash (the process dies, ``run()`` raises or returns) is restarted after a back-off of
  ``restart_backoff * 2**(n-1)`` seconds (capped at ``restart_backoff_max``) for the n-th
  restart, once a ``ping`` shows the restarted process accepts calls; after
  ``actor_max_restarts`` restarts the slot is dead (every slot dead is fatal: the batchers
  raise);
- a hang (no heartbeat or chunk for ``heartbeat_timeout``) is treated as a crash: the process
  is killed (Ray restarts it) and its incarnation is never listened to again;
- a starting incarnation's first-report deadline, ``startup_timeout``, counts from when its
  process answers a ping, never from its creation call (a loaded node may take minutes);
- hang checks pause while the learner's own link is down and for one heartbeat timeout after it
  is back, and while every live actor went silent at once (a transport fault, not hangs), but
  that pause lasts at most ``actor_timeout``.

Every Ray call goes through :class:`ActorBackend` ("the learner runtime in parts": the state
machine runs in unit tests with a scripted backend and an injected clock).
"""

from __future__ import annotations

import logging
import math
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, NamedTuple, Protocol

from trulyppo_learner.runtime_options import RuntimeOptions

if TYPE_CHECKING:  # the metrics module loads torch; the parts only call it
    from trulyppo_learner.metrics import LearnerMetrics

log = logging.getLogger("trulyppo.learner")

#: actor ids of the Ray slots: ``actor-<slot>.<incarnation token>``
SLOT_RE = re.compile(r"actor-(\d{1,6})\.[A-Za-z0-9]{1,16}")

#: slot states
STARTING = "starting"  # run() issued, no sign of life from this incarnation yet
UP = "up"  # heartbeats or chunks from the current incarnation
RESTARTING = "restarting"  # crashed; run() is re-issued when the back-off ends
HUNG = "hung"  # silent past the heartbeat timeout; killed, waiting for Ray to restart it
DEAD = "dead"  # restarts exhausted: the run goes on without it

#: a starting process not running yet is reported this often (it is never restarted for it)
PLACEMENT_WARN_S = 60.0
#: a restarted process that does not accept calls yet is pinged again after this long
PROBE_RETRY_S = 0.5


def slot_index(actor_id: str) -> int | None:
    """The slot an actor id names (``actor-3.x7`` -> 3), None for any other id."""
    m = SLOT_RE.fullmatch(actor_id)
    return None if m is None else int(m.group(1))


@dataclass
class Slot:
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


#: how a ``run()`` call ended (``RunOutcome.kind``)
RETURNED = "returned"  # run() returned: the process is alive
FAILED = "failed"  # run() raised: the process is alive
DIED = "died"  # the process died; Ray restarts it
GONE = "gone"  # the process died and Ray will not restart it
ERROR = "error"  # anything else (the process may be gone)
#: what a probe ``ping()`` answered
PING_OK = "ok"
PING_RETRY = "retry"  # the process is still being restarted
PING_GONE = "gone"


class RunOutcome(NamedTuple):
    kind: str
    #: the result or the error's first line, for the log
    detail: str


class ActorBackend(Protocol):
    """The Ray calls the supervisor makes; references are opaque to it."""

    def run(self, handle: Any) -> Any:
        """Issue ``run()`` on the actor; a reference to its end."""

    def ping(self, handle: Any) -> Any:
        """Issue ``ping()``; a reference that is done once the process accepts calls."""

    def done(self, refs: Sequence[Any]) -> list[bool]:
        """Which of ``refs`` are done, without waiting."""

    def run_outcome(self, ref: Any) -> RunOutcome:
        """How the done ``run()`` call ``ref`` ended."""

    def ping_outcome(self, ref: Any) -> tuple[str, str]:
        """``(PING_*, detail)`` of the done ``ping()`` call ``ref``."""

    def kill(self, handle: Any) -> None:
        """Kill the process so that Ray restarts it (may raise when it is already gone)."""


class Supervisor:
    """The slots of the learner's Ray actors and their health (the module docstring's rules).

    ``forget(incarnation)`` is called whenever an incarnation is replaced or lost, so the
    learner's replay tracker drops its sequence numbers (a new incarnation starts at ``seq`` 0).
    """

    def __init__(
        self,
        backend: ActorBackend,
        opts: RuntimeOptions,
        *,
        metrics: LearnerMetrics | None = None,
        forget: Callable[[str], None] = lambda _incarnation: None,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.backend = backend
        self.opts = opts
        self.metrics = metrics
        self.forget = forget
        self.clock = clock
        self.slots: list[Slot] = []
        #: restarts issued so far, all slots
        self.restarts = 0

    def add(self, index: int, env_ids: tuple[int, ...], handle: Any) -> Slot:
        """Supervise a freshly created actor: ``run()`` it and ping it (start-up timeout)."""
        slot = Slot(index, env_ids, handle, self.backend.run(handle), started_at=self.clock())
        slot.ready_ref = self.backend.ping(handle)
        self.slots.append(slot)
        return slot

    def slot_by_id(self, actor_id: str) -> Slot | None:
        i = slot_index(actor_id)
        return self.slots[i] if i is not None and i < len(self.slots) else None

    def alive_count(self) -> int:
        return sum(s.state == UP for s in self.slots)

    def alive(self, slot: Slot, actor_id: str, when: float) -> None:
        """A heartbeat or a chunk of ``actor_id`` arrived (monotonic ``when``)."""
        if actor_id in slot.lost:
            return
        if slot.incarnation != actor_id:
            if slot.incarnation is not None and slot.incarnation not in slot.lost:
                # a new incarnation we did not see die (e.g. a restart between two polls)
                self.forget(slot.incarnation)
            slot.incarnation = actor_id
            log.info("actor-%d: incarnation %s reports", slot.index, actor_id)
        slot.last_alive = max(slot.last_alive, when)
        if slot.state == STARTING:
            if slot.down_since is not None:
                log.info(
                    "actor-%d is back after %.1f s (restart %d)",
                    slot.index,
                    self.clock() - slot.down_since,
                    slot.restarts,
                )
            slot.state = UP
            slot.down_since = None

    # --- the periodic check ------------------------------------------------------------------
    def check(self, now: float, link_ok: bool = True, link_up_at: float = -math.inf) -> None:
        """Finished ``run()`` calls, restarts whose back-off ended, hangs and start-up
        deadlines; ``link_ok`` / ``link_up_at``: the learner's own link (the pauses)."""
        pending = [s for s in self.slots if s.run_ref is not None and not s.dead]
        if pending:
            finished = self.backend.done([s.run_ref for s in pending])
            for slot, done in zip(pending, finished, strict=True):
                if done:
                    self._on_run_finished(slot, now)
        # restarts whose back-off ended: probe until the new process accepts calls (a call made
        # while Ray is still restarting it fails at once), then run it
        for slot in self.slots:
            if slot.state == RESTARTING and slot.run_ref is None and now >= slot.restart_at:
                self._probe(slot, now)
        if self.hang_checks_paused(now, link_ok, link_up_at):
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
            self.lose(slot, now, HUNG)
            self._kill(slot)

    def hang_checks_paused(self, now: float, link_ok: bool, link_up_at: float) -> bool:
        timeout = self.opts.heartbeat_timeout
        if not link_ok or now - link_up_at < timeout:
            return True  # our own link is (or just was) down: silence proves nothing
        up = [s for s in self.slots if s.state == UP]
        all_silent = len(up) >= 2 and all(now - s.last_alive > timeout for s in up)
        if not all_silent:
            return False
        # every live actor silent at once looks like a transport fault, not hangs; but only for
        # --actor-timeout: then they are treated as hung (restarted), so the wait is bounded
        last = max(s.last_alive for s in up)
        return now - last <= self.opts.actor_timeout

    def _check_starting(self, slot: Slot, now: float) -> None:
        """A starting incarnation is never restarted while its process is not running yet
        (Ray placing it, a slow node importing): the first-report deadline,
        --startup-timeout, counts from when its process answers a ping."""
        ready = slot.ready_ref
        if slot.process_up_at is None and ready is not None and self.backend.done([ready])[0]:
            slot.ready_ref = None
            slot.process_up_at = now  # (a failed ping: run() fails too, handled there)
        if slot.process_up_at is None:
            waited = now - slot.started_at
            if waited > PLACEMENT_WARN_S and now - slot.placement_warned > PLACEMENT_WARN_S:
                slot.placement_warned = now
                log.warning(
                    "actor-%d's process is not running yet after %.0f s (Ray is still placing "
                    "or starting it); waiting",
                    slot.index,
                    waited,
                )
            return
        if now - slot.process_up_at <= self.opts.startup_timeout:
            return
        log.warning(
            "actor-%d runs but has not reported within --startup-timeout %.0f s; restarting it",
            slot.index,
            self.opts.startup_timeout,
        )
        self.lose(slot, now, HUNG)
        self._kill(slot)

    def _probe(self, slot: Slot, now: float) -> None:
        if slot.probe_ref is None:
            slot.probe_ref = self.backend.ping(slot.handle)
            return
        if not self.backend.done([slot.probe_ref])[0]:
            return
        ref, slot.probe_ref = slot.probe_ref, None
        answer, detail = self.backend.ping_outcome(ref)
        if answer == PING_GONE:
            slot.state = DEAD
            log.error("actor-%d is gone for good (%s); continuing without it", slot.index, detail)
            return
        if answer != PING_OK:
            slot.restart_at = now + PROBE_RETRY_S  # still restarting: ask again shortly
            return
        log.info("actor-%d: running it again (restart %d)", slot.index, slot.restarts)
        slot.run_ref = self.backend.run(slot.handle)
        slot.state = STARTING
        slot.started_at = now
        slot.process_up_at = now  # the ping just answered: this process runs

    def lose(self, slot: Slot, now: float, state: str) -> None:
        """The current incarnation is gone (``state``): whatever it still sends is ignored."""
        if slot.incarnation is not None:
            slot.lost.add(slot.incarnation)
            self.forget(slot.incarnation)
            slot.incarnation = None
        slot.state = state
        slot.last_alive = 0.0
        if slot.down_since is None:
            slot.down_since = now

    def _kill(self, slot: Slot) -> None:
        try:
            self.backend.kill(slot.handle)
        except Exception as e:  # already gone
            log.debug("ray.kill actor-%d: %s", slot.index, e)

    def _on_run_finished(self, slot: Slot, now: float) -> None:
        ref, slot.run_ref = slot.run_ref, None
        was_hung = slot.state == HUNG
        out = self.backend.run_outcome(ref)
        if out.kind == GONE:
            self.lose(slot, now, DEAD)
            log.error(
                "actor-%d died and Ray will not restart it (%s); continuing without it",
                slot.index,
                out.detail,
            )
            return
        if out.kind == RETURNED:
            log.warning("actor-%d stopped by itself (%s)", slot.index, out.detail)
        elif out.kind == DIED:
            if not was_hung:
                log.warning("actor-%d died (%s)", slot.index, out.detail)
        elif out.kind == FAILED:
            log.warning("actor-%d failed: %s", slot.index, out.detail)
        else:
            log.warning("actor-%d: run() ended with %s", slot.index, out.detail)
        self.lose(slot, now, RESTARTING)
        if out.kind in (RETURNED, FAILED):
            # a fresh process, not a reused half-broken one: every restart is a new incarnation
            self._kill(slot)
        self._schedule_restart(slot, now)

    def _schedule_restart(self, slot: Slot, now: float) -> None:
        o = self.opts
        if slot.restarts >= o.actor_max_restarts:
            slot.state = DEAD
            log.error(
                "actor-%d exceeded %d restarts; continuing without it",
                slot.index,
                o.actor_max_restarts,
            )
            return
        slot.restarts += 1
        self.restarts += 1
        delay = min(o.restart_backoff * 2 ** (slot.restarts - 1), o.restart_backoff_max)
        slot.restart_at = now + delay
        log.warning(
            "actor-%d: restart %d of %d in %.1f s (Ray restarts the process; its envs start "
            "over from their seeds)",
            slot.index,
            slot.restarts,
            o.actor_max_restarts,
            delay,
        )
        if self.metrics is not None:
            self.metrics.actor_restarted()

    def publish_health(self) -> None:
        """``trulyppo_actors_alive`` and the last-chunk liveness series (docs/reliability.md 5)."""
        if self.metrics is None:
            return
        alive = [s for s in self.slots if s.state in (UP, STARTING) and s.down_since is None]
        self.metrics.set_actors_alive(len(alive))
        up = [s for s in self.slots if s.state == UP]
        oldest = min((s.last_chunk for s in up), default=math.nan)
        self.metrics.set_last_chunk_times(oldest, time.time())
