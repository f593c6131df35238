"""Batch forming for the two modes (distributed.py's docstring, "Batches"):

- sync: exactly the chunks produced under the current policy version: one from every live Ray
  slot, plus external chunks of that version that arrived by then. Older chunks are stale. A
  slot that is down (restarting, hung, starting again after a crash), or whose every chunk of
  the round was rejected, is waited for at most ``sync_wait`` after the first chunk of the
  version arrived; then the batch goes without it and counts it left out.
- async: the freshest chunks until the batch size is reached; chunks more than
  ``max_policy_lag`` versions old are dropped and counted stale.

The batchers see the bus through :class:`ChunkSource` and the slots through a live list of
:class:`Slot` ("the learner runtime in parts": unit-testable with synthetic decoded chunks).
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

from trulyppo.chunk import Chunk
from trulyppo_learner.runtime_options import RuntimeOptions
from trulyppo_learner.supervisor import Slot

if TYPE_CHECKING:  # the metrics module loads torch; the parts only call it
    from trulyppo_learner.metrics import LearnerMetrics

log = logging.getLogger("trulyppo.learner")

#: how long one sync / async wait for a message lasts before the batch is looked at again
SYNC_WAIT_STEP_S = 0.25
ASYNC_WAIT_STEP_S = 0.5
#: async: messages decoded in a row before the batch is re-checked (a flood must not keep the
#: learner in the receive loop forever)
ASYNC_DECODE_BUDGET = 256


class ChunkSource(Protocol):
    """Where the batchers get chunks from (the runtime: its endpoint plus its polling)."""

    def poll(self) -> None:
        """Heartbeats, actor health and the link (rate-limited by the source)."""

    def wait(self, timeout: float) -> Any:
        """The next message (None after ``timeout``); polls."""

    def get_nowait(self) -> Any:
        """The next message already queued, or None; does not poll."""

    def pending(self) -> int:
        """Messages queued now."""

    def decode(self, msg: Any, version: int) -> Chunk | None:
        """The message's chunk if it passes every check (None: rejected, counted)."""

    def stale(self, n: int = 1) -> None:
        """Count ``n`` chunks dropped as stale."""

    def slot_of(self, chunk: Chunk) -> Slot | None:
        """The Ray slot that sent ``chunk``, None for an external actor."""

    def external_cap(self, chunks: list[Chunk]) -> list[Chunk]:
        """The external chunks within the per-batch admission cap."""


def _every_actor_died() -> RuntimeError:
    return RuntimeError("every actor has died; giving up")


@dataclass
class _Round:
    """One sync batch being formed."""

    version: int
    started: float
    by_slot: dict[int, Chunk] = field(default_factory=dict)
    extra: list[Chunk] = field(default_factory=list)
    #: monotonic arrival of the first chunk of this version (or the first rejection)
    first: float | None = None
    announced: bool = False


class SyncBatcher:
    """The sync batch of one version (see the module docstring)."""

    def __init__(
        self,
        source: ChunkSource,
        slots: Sequence[Slot],
        opts: RuntimeOptions,
        *,
        metrics: LearnerMetrics | None = None,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.source = source
        self.slots = slots
        self.sync_wait = opts.sync_wait
        self.actor_timeout = opts.actor_timeout
        self.metrics = metrics
        self.clock = clock
        #: slots the last batch went without
        self.left_out = 0

    def collect(self, version: int) -> list[Chunk]:
        r = _Round(version, started=self.clock())
        while not self._complete(r):
            msg = self.source.wait(SYNC_WAIT_STEP_S)
            if msg is None:
                continue
            chunk = self.source.decode(msg, version)
            if chunk is not None:
                self._take(r, chunk)
        self._drain_external(r)
        self._count_left_out(r)
        return [r.by_slot[i] for i in sorted(r.by_slot)] + self.source.external_cap(r.extra)

    def _complete(self, r: _Round) -> bool:
        """Whether the round may end now; raises when it never can."""
        self.source.poll()
        # live: up, or still starting for the first time (waited for without a deadline);
        # down: went down since they were last up (waited for at most sync_wait); a slot whose
        # chunks of this round were all rejected counts as down too
        unusable = {s.index for s in self.slots if not s.dead and s.rejected_at >= r.started}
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
            raise _every_actor_died()
        missing_live = live - set(r.by_slot)
        missing_down = down - set(r.by_slot)
        if r.first is None and not missing_live and missing_down == unusable - set(r.by_slot):
            # nothing usable arrived yet and only unusable slots are missing: their first
            # rejection starts the bounded wait
            r.first = min(self.slots[i].rejected_at for i in missing_down) if missing_down else None
        if missing_live or r.first is None:
            return False
        left = r.first + self.sync_wait - self.clock()
        if (not missing_down or left <= 0) and r.by_slot:
            return True
        waited = self.clock() - r.started
        if not r.by_slot and left <= 0 and waited > self.actor_timeout:
            reasons = sorted({self.slots[i].rejected_reason for i in unusable})
            raise RuntimeError(
                f"version {r.version}: no usable chunk from any actor in {waited:.0f} s "
                f"(their chunks are rejected: {', '.join(reasons) or 'none arrived'})"
            )
        if not r.announced and missing_down:
            r.announced = True
            log.info(
                "version %d: waiting up to %.1f s for %s (down), then training on the other "
                "actors' chunks",
                r.version,
                left,
                ", ".join(f"actor-{i}" for i in sorted(missing_down)),
            )
        return False

    def _take(self, r: _Round, chunk: Chunk) -> None:
        if chunk.policy_version < r.version:
            self.source.stale()
            return
        if r.first is None:
            r.first = self.clock()
        slot = self.source.slot_of(chunk)
        if slot is None:
            r.extra.append(chunk)
        elif slot.index in r.by_slot:
            # a second chunk of this version from one slot: a restarted incarnation
            # re-collected it, or the actor re-sent after a suspected loss; keep the first
            self.source.stale()
        else:
            r.by_slot[slot.index] = chunk

    def _drain_external(self, r: _Round) -> None:
        """External chunks of this version that arrived meanwhile (bounded: under a flood the
        inbox never empties)."""
        for _ in range(self.source.pending()):
            msg = self.source.get_nowait()
            if msg is None:
                break
            chunk = self.source.decode(msg, r.version)
            if chunk is None:
                continue
            if chunk.policy_version == r.version and self.source.slot_of(chunk) is None:
                r.extra.append(chunk)
            else:
                self.source.stale()

    def _count_left_out(self, r: _Round) -> None:
        out = [s for s in self.slots if not s.dead and s.index not in r.by_slot]
        self.left_out = len(out)
        if not out:
            return
        log.warning(
            "version %d: training without %s (down for longer than --sync-wait %.1f s)",
            r.version,
            ", ".join(
                f"actor-{s.index} ({s.state}"
                + (
                    f"; its chunks were rejected: {s.rejected_reason}"
                    if s.rejected_at >= r.started
                    else ""
                )
                + ")"
                for s in out
            ),
            self.sync_wait,
        )
        if self.metrics is not None:
            self.metrics.actors_left_out(self.left_out)


class AsyncBatcher:
    """The async batch: the freshest chunks within the policy lag (see the module docstring)."""

    def __init__(
        self, source: ChunkSource, slots: Sequence[Slot], batch_size: int, max_policy_lag: int
    ):
        self.source = source
        self.slots = slots
        self.batch_size = batch_size
        self.max_policy_lag = max_policy_lag
        #: chunks received and not trained on yet, in arrival order
        self.pool: deque[Chunk] = deque()

    def collect(self, version: int) -> list[Chunk]:
        target = self.batch_size
        while True:
            self._drop_lagging(version)
            if sum(c.env_steps for c in self.pool) >= target:
                break
            msg = self.source.wait(ASYNC_WAIT_STEP_S)
            if all(s.dead for s in self.slots):
                raise _every_actor_died()
            budget = ASYNC_DECODE_BUDGET
            while msg is not None:
                chunk = self.source.decode(msg, version)
                if chunk is not None:
                    self.pool.append(chunk)
                budget -= 1
                msg = self.source.get_nowait() if budget > 0 else None
        batch = self._take_freshest(target)
        own = [c for c in batch if self.source.slot_of(c) is not None]
        return own + self.source.external_cap([c for c in batch if self.source.slot_of(c) is None])

    def _drop_lagging(self, version: int) -> None:
        oldest_ok = version - self.max_policy_lag
        fresh = [c for c in self.pool if c.policy_version >= oldest_ok]
        if len(fresh) != len(self.pool):
            self.source.stale(len(self.pool) - len(fresh))
            self.pool = deque(fresh)

    def _take_freshest(self, target: int) -> list[Chunk]:
        """Newest version first, then most recent arrival, until ``target`` steps; the batch
        keeps arrival order, the rest stays in the pool."""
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
