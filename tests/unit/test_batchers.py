"""Sync and async batch forming on synthetic decoded chunks, a scripted source and a fake clock
(no Zenoh, no Ray: waiting advances the clock instead of sleeping)."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any

import pytest

from trulyppo_learner import supervisor as S
from trulyppo_learner.batchers import AsyncBatcher, SyncBatcher
from trulyppo_learner.runtime_options import RuntimeOptions


@dataclass(frozen=True)
class FakeChunk:
    actor_id: str
    policy_version: int
    env_steps: int = 256


@dataclass(frozen=True)
class Rejected:
    """A message of ``slot`` that fails validation (its mac verified: it is that slot's)."""

    slot: int
    reason: str = "nonfinite"


#: the fake clock's start (a slot's ``rejected_at`` 0.0 means "never", like monotonic time)
T0 = 100.0


class Clock:
    def __init__(self) -> None:
        self.t = T0

    def __call__(self) -> float:
        return self.t

    @property
    def elapsed(self) -> float:
        return self.t - T0


class Source:
    """The batchers' ChunkSource: messages arrive at scripted times."""

    def __init__(self, clock: Clock, slots: list[S.Slot], external_cap: int = 99) -> None:
        self.clock = clock
        self.slots = slots
        self.queue: deque[tuple[float, Any]] = deque()
        self.stale_count = 0
        self.cap = external_cap
        self.capped: list[Any] = []

    def push(self, after: float, *items: Any) -> None:
        """``items`` arrive ``after`` seconds after the start."""
        self.queue.extend((T0 + after, i) for i in items)
        self.queue = deque(sorted(self.queue, key=lambda e: e[0]))

    def poll(self) -> None:
        pass

    def _arrived(self) -> bool:
        return bool(self.queue) and self.queue[0][0] <= self.clock.t

    def wait(self, timeout: float) -> Any:
        if not self._arrived():
            nxt = self.queue[0][0] if self.queue else float("inf")
            if nxt > self.clock.t + timeout:
                self.clock.t += timeout
                return None
            self.clock.t = nxt
        return self.queue.popleft()[1]

    def get_nowait(self) -> Any:
        return self.queue.popleft()[1] if self._arrived() else None

    def pending(self) -> int:
        return sum(at <= self.clock.t for at, _ in self.queue)

    def decode(self, msg: Any, version: int) -> Any:
        if isinstance(msg, Rejected):
            slot = self.slots[msg.slot]
            slot.rejected_at, slot.rejected_reason = self.clock.t, msg.reason
            return None
        return msg

    def stale(self, n: int = 1) -> None:
        self.stale_count += n

    def slot_of(self, chunk: Any) -> S.Slot | None:
        i = S.slot_index(chunk.actor_id)
        return self.slots[i] if i is not None and i < len(self.slots) else None

    def external_cap(self, chunks: list[Any]) -> list[Any]:
        self.capped = list(chunks)
        return chunks[: self.cap]


class Metrics:
    def __init__(self) -> None:
        self.left_out: list[int] = []

    def actors_left_out(self, n: int) -> None:
        self.left_out.append(n)


def slots(*states: str) -> list[S.Slot]:
    out = []
    for i, state in enumerate(states):
        s = S.Slot(i, (i,), f"h{i}", None, state=state)
        if state in (S.RESTARTING, S.HUNG):
            s.down_since = -1.0
        out.append(s)
    return out


def sync(
    states: tuple[str, ...], sync_wait: float = 2.0, actor_timeout: float = 30.0
) -> tuple[SyncBatcher, Source, Clock, Metrics]:
    clock, m = Clock(), Metrics()
    sl = slots(*states)
    src = Source(clock, sl)
    opts = RuntimeOptions(sync_wait=sync_wait, actor_timeout=actor_timeout)
    return SyncBatcher(src, sl, opts, metrics=m, clock=clock), src, clock, m


def c(slot: int | str, version: int, steps: int = 256) -> FakeChunk:
    aid = slot if isinstance(slot, str) else f"actor-{slot}.a"
    return FakeChunk(aid, version, steps)


# --- sync ------------------------------------------------------------------------------------
def test_sync_takes_one_chunk_per_slot_of_this_version_and_counts_the_rest_stale() -> None:
    b, src, _clock, m = sync((S.UP, S.UP))
    first = c(0, 5)
    src.push(0.1, c(0, 4), first, c(0, 5), c(1, 5))  # old, kept, a duplicate, the other slot
    batch = b.collect(5)
    assert batch == [first, c(1, 5)]
    assert batch[0] is first
    assert src.stale_count == 2
    assert b.left_out == 0
    assert m.left_out == []


def test_sync_waits_for_a_down_slot_at_most_sync_wait_then_counts_it_left_out() -> None:
    b, src, clock, m = sync((S.UP, S.RESTARTING), sync_wait=2.0)
    src.push(1.0, c(0, 3))
    assert b.collect(3) == [c(0, 3)]
    assert 3.0 <= clock.elapsed <= 3.0 + 0.25  # the first chunk's arrival + sync_wait (+ a step)
    assert b.left_out == 1
    assert m.left_out == [1]


def test_sync_a_down_slot_back_within_the_window_is_in_the_batch() -> None:
    b, src, clock, m = sync((S.UP, S.RESTARTING), sync_wait=2.0)
    src.push(1.0, c(0, 3))
    src.push(2.5, c(1, 3))
    assert b.collect(3) == [c(0, 3), c(1, 3)]
    assert clock.elapsed == 2.5
    assert b.left_out == 0
    assert m.left_out == []


def test_sync_a_live_slot_is_waited_for_without_a_deadline() -> None:
    b, src, clock, _ = sync((S.UP, S.STARTING), sync_wait=2.0)  # starting for the first time
    src.push(1.0, c(0, 0))
    src.push(100.0, c(1, 0))
    assert b.collect(0) == [c(0, 0), c(1, 0)]
    assert clock.elapsed == 100.0
    assert b.left_out == 0


def test_sync_a_slot_whose_chunks_are_all_rejected_is_waited_for_like_a_down_one() -> None:
    b, src, clock, m = sync((S.UP, S.UP), sync_wait=2.0)
    src.push(0.5, Rejected(1))
    src.push(1.0, c(0, 2))
    assert b.collect(2) == [c(0, 2)]
    assert 3.0 <= clock.elapsed <= 3.25
    assert b.left_out == 1
    assert m.left_out == [1]


def test_sync_when_every_slot_was_rejected_the_first_rejection_starts_the_wait() -> None:
    b, src, clock, _ = sync((S.UP, S.UP), sync_wait=2.0)
    src.push(0.5, Rejected(0))
    src.push(0.6, Rejected(1))
    src.push(1.0, c(0, 2))  # a usable one after all
    assert b.collect(2) == [c(0, 2)]
    assert 2.5 <= clock.elapsed <= 2.75
    assert b.left_out == 1


def test_sync_a_round_with_only_rejected_chunks_ends_in_an_error_after_actor_timeout() -> None:
    b, src, clock, _ = sync((S.UP, S.UP), sync_wait=1.0, actor_timeout=5.0)
    src.push(0.5, Rejected(0, "nonfinite"), Rejected(1, "shape"))
    with pytest.raises(RuntimeError, match=r"no usable chunk.*nonfinite, shape"):
        b.collect(0)
    assert 5.0 < clock.elapsed <= 5.5


def test_sync_external_chunks_of_the_version_join_after_the_own_ones() -> None:
    b, src, _clock, _ = sync((S.UP, S.UP))
    src.cap = 1
    ext, late = c("robot-1", 7), c("robot-2", 7)
    src.push(0.1, ext, c(1, 7), c(0, 7), late, c("robot-3", 6))
    assert b.collect(7) == [c(0, 7), c(1, 7), ext]
    # the queued ones were drained after the own chunks were in; the old one is stale
    assert src.capped == [ext, late]
    assert src.stale_count == 1
    assert src.pending() == 0


def test_sync_dead_slots_are_not_waited_for_and_every_slot_dead_is_fatal() -> None:
    b, src, clock, _m = sync((S.UP, S.DEAD))
    src.push(0.1, c(0, 1))
    assert b.collect(1) == [c(0, 1)]
    assert b.left_out == 0
    assert clock.elapsed == pytest.approx(0.1)
    b, src, _, _ = sync((S.DEAD, S.DEAD))
    with pytest.raises(RuntimeError, match="every actor has died"):
        b.collect(0)


# --- async -----------------------------------------------------------------------------------
def batcher(*states: str, batch: int = 512, lag: int = 1) -> tuple[AsyncBatcher, Source]:
    clock = Clock()
    sl = slots(*states)
    src = Source(clock, sl)
    return AsyncBatcher(src, sl, batch, lag), src


def test_async_drops_chunks_beyond_the_policy_lag_and_counts_them() -> None:
    b, src = batcher(S.UP, S.UP, lag=1)
    src.push(0.0, c(0, 3), c(1, 4), c(0, 5), c(1, 5))
    assert b.collect(5) == [c(0, 5), c(1, 5)]  # the freshest first; 512 steps reached
    assert src.stale_count == 1  # version 3 is 2 versions old
    assert list(b.pool) == [c(1, 4)]  # within the lag: kept for later


def test_async_fills_with_older_chunks_within_the_lag_in_arrival_order() -> None:
    b, src = batcher(S.UP, S.UP, batch=512, lag=1)
    src.push(0.0, c(0, 4), c(1, 5))
    assert b.collect(5) == [c(0, 4), c(1, 5)]
    assert src.stale_count == 0


def test_async_leftovers_age_out() -> None:
    b, src = batcher(S.UP, S.UP, batch=512, lag=1)
    src.push(0.0, c(0, 4), c(1, 5), c(0, 5))
    assert b.collect(5) == [c(1, 5), c(0, 5)]  # the two freshest, in arrival order
    assert list(b.pool) == [c(0, 4)]
    src.push(1.0, c(0, 6), c(1, 6))
    assert b.collect(6) == [c(0, 6), c(1, 6)]
    assert src.stale_count == 1
    assert list(b.pool) == []


def test_async_external_chunks_go_through_the_cap_after_the_own_ones() -> None:
    b, src = batcher(S.UP, batch=768)
    src.cap = 1
    src.push(0.0, c("robot-1", 0), c(0, 0), c("robot-2", 0))
    assert b.collect(0) == [c(0, 0), c("robot-1", 0)]
    assert src.capped == [c("robot-1", 0), c("robot-2", 0)]


def test_async_every_slot_dead_is_fatal() -> None:
    b, _src = batcher(S.DEAD, S.DEAD)
    with pytest.raises(RuntimeError, match="every actor has died"):
        b.collect(0)
