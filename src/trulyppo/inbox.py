"""The learner's receive buffer: a thread-safe FIFO bounded in messages and bytes, fed by a
Zenoh subscriber callback (split from ``trulyppo.transport``, which re-exports it). Imports no
Zenoh: the batchers and their tests use it without a session."""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import zenoh


@dataclass(frozen=True, slots=True)
class Message:
    """One received sample: key, payload copy and when it arrived."""

    key: str
    payload: bytes
    #: ``time.monotonic()`` at reception (for in-process latencies)
    received_at: float
    #: ``time.time()`` at reception (comparable with timestamps from other processes)
    received_unix: float


class BoundedInbox:
    """Thread-safe FIFO bounded in messages and bytes; drops the OLDEST when full.

    Fed by a Zenoh subscriber callback (:func:`subscribe`), which only copies the payload and
    appends, so it never blocks Zenoh's receive thread. A single message larger than
    ``max_bytes`` can never fit; it is discarded and counted in ``dropped`` and ``oversized``.

    Optional priority lane: messages whose key satisfies ``priority`` (e.g. the keys of the
    learner's own actors) go to a second FIFO of ``priority_capacity`` messages, which ``get`` and
    ``drain`` serve first and which the byte bound evicts last. A flood on other keys then only
    evicts itself: it can never push the expected messages out.

    Optional admission test: ``admit(key, payload)`` False (e.g. a message whose mac does not
    verify) keeps a message out entirely, counted in ``refused``; it runs on the producer's
    thread.
    """

    def __init__(
        self,
        capacity: int = 64,
        max_bytes: int = 256 << 20,
        *,
        priority: Callable[[str], bool] | None = None,
        priority_capacity: int = 16,
        admit: Callable[[str, bytes], bool] | None = None,
    ) -> None:
        if capacity < 1 or max_bytes < 1 or priority_capacity < 1:
            raise ValueError("capacity, priority_capacity and max_bytes must be >= 1")
        #: most messages held at once (per lane)
        self.capacity = capacity
        self.priority_capacity = priority_capacity
        self.max_bytes = max_bytes
        self._priority = priority
        self._admit = admit
        #: messages the admission test kept out
        self.refused = 0
        self._q: collections.deque[Message] = collections.deque()
        self._hi: collections.deque[Message] = collections.deque()
        self._nbytes = 0
        self._cond = threading.Condition(threading.Lock())
        self._closed = False
        #: messages handed to the inbox (accepted or not)
        self.received = 0
        #: messages discarded: evicted oldest, or oversized
        self.dropped = 0
        self.oversized = 0
        #: of ``dropped``, those evicted from the priority lane
        self.dropped_priority = 0

    # --- producer side -----------------------------------------------------------------------
    def on_sample(self, sample: zenoh.Sample) -> None:
        """The Zenoh callback: copy the payload and key, stamp, append. Never raises."""
        try:
            self.put(str(sample.key_expr), sample.payload.to_bytes())
        except Exception:  # a callback must not raise into Zenoh
            with self._cond:
                self.dropped += 1

    def put(self, key: str, payload: bytes) -> None:
        if self._admit is not None and not self._admit(key, payload):
            with self._cond:
                self.received += 1
                self.refused += 1
            return
        msg = Message(key, payload, time.monotonic(), time.time())
        n = len(payload)
        hi = self._priority is not None and bool(self._priority(key))
        with self._cond:
            self.received += 1
            if self._closed:
                self.dropped += 1
                return
            if n > self.max_bytes:
                self.dropped += 1
                self.oversized += 1
                return
            q, cap = (self._hi, self.priority_capacity) if hi else (self._q, self.capacity)
            while q and len(q) >= cap:
                self._evict(q)
            while self._nbytes + n > self.max_bytes and (self._q or self._hi):
                self._evict(self._q if self._q else self._hi)
            q.append(msg)
            self._nbytes += n
            self._cond.notify()

    def _evict(self, q: collections.deque[Message]) -> None:
        self._nbytes -= len(q.popleft().payload)
        self.dropped += 1
        if q is self._hi:
            self.dropped_priority += 1

    # --- consumer side -----------------------------------------------------------------------
    def get(self, timeout: float) -> Message | None:
        """The oldest message (priority lane first), waiting at most ``timeout`` seconds; None
        if none came."""
        deadline = time.monotonic() + max(0.0, timeout)
        with self._cond:
            while not self._q and not self._hi:
                left = deadline - time.monotonic()
                if left <= 0 or self._closed:
                    return None
                self._cond.wait(left)
            msg = (self._hi or self._q).popleft()
            self._nbytes -= len(msg.payload)
            return msg

    def drain(self, max_items: int | None = None) -> list[Message]:
        """Everything queued now (priority lane first, then oldest first, at most
        ``max_items``), without waiting."""
        with self._cond:
            out: list[Message] = []
            for q in (self._hi, self._q):
                k = len(q) if max_items is None else min(max_items - len(out), len(q))
                out += [q.popleft() for _ in range(k)]
            self._nbytes -= sum(len(m.payload) for m in out)
            return out

    def __len__(self) -> int:
        with self._cond:
            return len(self._q) + len(self._hi)

    @property
    def nbytes(self) -> int:
        with self._cond:
            return self._nbytes

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Wake any waiter; later samples are counted as dropped."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
