"""Zenoh transport: key expressions, session settings, per-topic QoS, bounded inboxes.

Payloads are opaque ``bytes`` here (``trulyppo.wire`` owns the encoding); this module knows
nothing of Ray or msgpack.

Topics
======

=====================================  ================  ====================================
key expression                         direction         helper
=====================================  ================  ====================================
``trulyppo/<run_id>/traj/<actor_id>``  actor -> learner  :func:`traj_key`, :func:`traj_selector`
``trulyppo/<run_id>/weights``          learner -> actors :func:`weights_key` (+ a queryable)
``trulyppo/<run_id>/heartbeat/<id>``   actor -> learner  :func:`heartbeat_key`,
                                                         :func:`heartbeat_selector`
=====================================  ================  ====================================

QoS per topic, chosen on purpose
================================

================  ===========  ==========  ================  =======
topic             reliability  congestion  priority          express
================  ===========  ==========  ================  =======
weights           reliable     BLOCK       INTERACTIVE_HIGH  no
trajectories      reliable     BLOCK       DATA              no
heartbeats        reliable     DROP        INTERACTIVE_LOW   yes
================  ===========  ==========  ================  =======

* **Weights** must never be dropped (in sync mode an actor that misses a version would wait for
  it forever), so BLOCK + reliable. The highest priority of the three puts them in their own
  transmission queue, ahead of trajectory fragments on the same link. Replies to
  :func:`fetch_latest` inherit the query's QoS, which uses the same priority and BLOCK.
* **Trajectories: BLOCK, not DROP.** Measured on loopback (300 KB chunks, a consumer that
  takes 20 ms per chunk while the publisher sends 200 as fast as it can, ``indirect=False``
  callback): with DROP the publisher returns after 0.05 s and only 73 / 200 chunks arrive - the
  other 127 vanish inside Zenoh with no counter anywhere. With BLOCK the publisher is slowed to
  the consumer's pace (2.9 s, the longest single ``put`` 1.3 s) and all 200 arrive in order.
  Losing data inside the transport is invisible; losing it in the learner's
  :class:`BoundedInbox` is counted (``dropped``) and policy-aware (oldest first - PPO wants the
  freshest on-policy data). So the network path is lossless and the *one* place where
  trajectories are dropped is the inbox. Because the inbox callback never blocks, actors only
  feel back-pressure when the link or the learner *process* is saturated (the Zenoh receive
  thread waiting for the GIL), which is what back-pressure should mean.

  What happens under overload: a learner slower than its actors fills the inbox and drops the
  oldest chunks (``dropped`` grows, actors keep running). A learner process that stops reading
  the socket altogether (stopped in a debugger, GIL held for seconds) makes actors' ``put``
  block; after Zenoh's ``transport/link/tx/queue/congestion_control/block/wait_before_close``
  (5 s) the sender closes that transport, the data queued on it is lost, and the session
  reconnects by itself (measured: the put blocked 5.00 s, the link came back 0.6 s later). The
  same bound applies to the learner's weights broadcast if one actor wedges: at most 5 s of
  stall, then that actor is cut off and catches up with :func:`fetch_latest`.
* **Heartbeats** are tiny and periodic; a late one is worthless and the next one is a second
  away, so DROP + express (sent immediately, never batched). Their priority sits above
  trajectories so a congested data queue does not hold them back.

Subscriber callbacks run with ``indirect=False`` (on Zenoh's receive thread). zenoh-python's
default (``indirect=True``) hands every sample to a Python thread through an *unbounded*
internal queue: measured, a slow consumer then never slows the publisher (200 x 300 KB
published in 0.1 s against a 4 s consumer) and memory grows without bound. With
``indirect=False`` the :class:`BoundedInbox` really is the bound, and its callback only copies
the payload and appends (drop-oldest), so it never stalls the receive thread.

Shared memory is off by default: Zenoh's SHM transport allocates a 16 MiB pool per process in
``/dev/shm`` (where Ray's object store also lives, and Docker gives 64 MiB by default) and leaves
its files behind on SIGKILL; on loopback it showed no consistent gain for 300 KB messages
(one run: 661 MB/s with it, 607 MB/s without).

Measured on a shared 2-vCPU container, loopback TCP (``tests/integration/test_transport.py``
prints these): 200 x 300 KB trajectories peer -> peer or client -> peer at 125-690 MB/s
depending on load (typically 450-650), all in order and byte-identical; weights (100 KB)
publish -> subscriber callback p50 0.15-0.27 ms, p95 0.3-3.8 ms; after a router SIGKILL +
restart on the same port, both clients pass messages again 0.9 s after the restart (1 s
outage) and 1.9 s after it (6 s and 12 s outages: bounded by the 2 s retry cap).

Topologies
==========

* default (laptop): the learner is a peer *listening* on ``tcp/127.0.0.1:7447``; actors are
  peers (or clients) *connecting* to it. No router, multicast scouting off, loopback only.
* router: everybody connects to a ``zenohd`` - or to ``python -m trulyppo.transport router
  --listen tcp/0.0.0.0:7447`` (a router session from zenoh-python, no extra binary).
* ``config_file``: a full Zenoh JSON5 file; explicitly set fields still override it.

Reconnection: clients and peers keep retrying their ``connect`` endpoints forever once open
(``connect/retry``: 250 ms doubling to 2 s here, Zenoh's default is 1 s -> 4 s). A client must
reach its router within ``connect_timeout_s`` at open (``connect/timeout_ms`` +
``connect/exit_on_failure``) or :func:`open_session` raises :class:`TransportError`; a peer
opens at once and connects in the background (``connect/timeout_ms: -1``). Nothing is stored
and forwarded: what is published while disconnected is lost, whatever the QoS.

A Zenoh race worth knowing (measured 8 times in 10): when a subscriber is declared *after* two
peers connected, the publisher's ``matching_status`` turns true a few ms before the route
exists, and a put in that window is silently lost (20 ms later it is not). The learner
therefore subscribes to trajectories before it publishes weights, and actors publish only
after receiving weights; the wire format's sequence numbers expose any gap regardless.
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Self, TextIO

import zenoh

from trulyppo import wire
from trulyppo.errors import ConfigError, UserError
from trulyppo.inbox import BoundedInbox, Message
from trulyppo.transport_defaults import DEFAULT_ENDPOINT, DEFAULT_MAX_MESSAGE_BYTES, DEFAULT_PORT
from trulyppo.zenoh_settings import (
    ACTOR_PASSWORD_ENV,
    ACTOR_USER_ENV,
    PASSWORD_ENV,
    USER_ENV,
    ZenohSettings,
    credentials,
    read_password_file,
)

__all__ = [
    "ACTOR_PASSWORD_ENV",
    "ACTOR_USER_ENV",
    "DEFAULT_ENDPOINT",
    "DEFAULT_MAX_MESSAGE_BYTES",
    "DEFAULT_PORT",
    "HEARTBEAT_QOS",
    "KEY_PREFIX",
    "PASSWORD_ENV",
    "TRAJ_QOS",
    "USER_ENV",
    "WEIGHTS_QOS",
    "BoundedInbox",
    "LatestValueQueryable",
    "Message",
    "TopicPublisher",
    "TopicQoS",
    "TransportError",
    "WeightsBroadcaster",
    "ZenohSettings",
    "actor_id_from_key",
    "credentials",
    "declare_heartbeat_publisher",
    "declare_publisher",
    "declare_trajectory_publisher",
    "declare_weights_publisher",
    "fetch_latest",
    "heartbeat_key",
    "heartbeat_selector",
    "open_session",
    "read_password_file",
    "subscribe",
    "traj_key",
    "traj_selector",
    "wait_connected",
    "weights_key",
]

KEY_PREFIX = "trulyppo"


class TransportError(UserError, RuntimeError):
    """A Zenoh session or operation failed (cannot listen, cannot connect, closed session)."""


# --------------------------------------------------------------------------------------------
# key expressions

#: run ids and actor ids become single key segments (wire.ID_RE: no '/', '*', '$', '#', '?')
_ID_RE = wire.ID_RE


def _check_id(what: str, value: str) -> str:
    if not wire.is_valid_id(value):
        raise ConfigError(
            f"invalid {what} {value!r}: expected {wire.ID_RULE} (it becomes one Zenoh key segment)"
        )
    return value


def traj_key(run_id: str, actor_id: str) -> str:
    """``trulyppo/<run_id>/traj/<actor_id>``: where one actor publishes its chunks."""
    return f"{KEY_PREFIX}/{_check_id('run_id', run_id)}/traj/{_check_id('actor_id', actor_id)}"


def traj_selector(run_id: str) -> str:
    """``trulyppo/<run_id>/traj/**``: every actor's chunks (the learner subscribes to this)."""
    return f"{KEY_PREFIX}/{_check_id('run_id', run_id)}/traj/**"


def weights_key(run_id: str) -> str:
    """``trulyppo/<run_id>/weights``: the learner's broadcast and its latest-value queryable."""
    return f"{KEY_PREFIX}/{_check_id('run_id', run_id)}/weights"


def heartbeat_key(run_id: str, actor_id: str) -> str:
    """``trulyppo/<run_id>/heartbeat/<actor_id>``."""
    rid = _check_id("run_id", run_id)
    return f"{KEY_PREFIX}/{rid}/heartbeat/{_check_id('actor_id', actor_id)}"


def heartbeat_selector(run_id: str) -> str:
    """``trulyppo/<run_id>/heartbeat/**``."""
    return f"{KEY_PREFIX}/{_check_id('run_id', run_id)}/heartbeat/**"


def actor_id_from_key(key: str) -> str:
    """The actor id of a ``traj`` or ``heartbeat`` key (ValueError for anything else)."""
    parts = key.split("/")
    if (
        len(parts) != 4
        or parts[0] != KEY_PREFIX
        or parts[2] not in ("traj", "heartbeat")
        or _ID_RE.fullmatch(parts[1]) is None
        or _ID_RE.fullmatch(parts[3]) is None
    ):
        raise ValueError(f"not a trulyppo actor key: {key!r}")
    return parts[3]


# --------------------------------------------------------------------------------------------
# settings

# --------------------------------------------------------------------------------------------
# session


def open_session(settings: ZenohSettings, timeout_s: float | None = None) -> zenoh.Session:
    """Open a session, bounded in time; :class:`TransportError` if Zenoh cannot.

    A listen endpoint already in use fails at once; a client that cannot reach its router fails
    after ``settings.connect_timeout_s``. ``timeout_s`` (default: connect timeout + 5 s) bounds
    the whole call even if a custom config file asks Zenoh to wait forever.
    """
    config = settings.to_config()
    bound = settings.connect_timeout_s + 5.0 if timeout_s is None else timeout_s
    box: dict[str, Any] = {}
    lock = threading.Lock()

    def _open() -> None:
        try:
            session = zenoh.open(config)
        except BaseException as err:  # handed to the caller below
            with lock:
                box["error"] = err
            return
        with lock:
            if box.get("abandoned"):
                session.close()  # the caller gave up on us
            else:
                box["session"] = session

    t = threading.Thread(target=_open, name="zenoh-open", daemon=True)
    t.start()
    t.join(bound)
    with lock:
        if "session" in box:
            session: zenoh.Session = box["session"]
            return session
        err = box.get("error")
        if err is None:
            box["abandoned"] = True
            raise TransportError(
                f"opening a Zenoh session ({settings.describe()}) took longer than {bound:.1f} s"
            )
    hint = ""
    text = str(err)
    if "Address already in use" in text:
        hint = " (the listen port is already in use: another learner or router?)"
    elif "Unable to connect" in text:
        hint = " (is the router/learner up, and are the credentials/certificates right?)"
    first_line = text.splitlines()[0] if text else type(err).__name__
    raise TransportError(
        f"cannot open Zenoh session ({settings.describe()}): {first_line}{hint}"
    ) from err


def wait_connected(session: zenoh.Session, timeout: float) -> bool:
    """Wait (bounded) until the session has at least one router or peer; False on timeout."""
    deadline = time.monotonic() + timeout
    while True:
        info = session.info
        if info.routers_zid() or info.peers_zid():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.02)


# --------------------------------------------------------------------------------------------
# publishing


@dataclass(frozen=True)
class TopicQoS:
    congestion_control: zenoh.CongestionControl
    priority: zenoh.Priority
    express: bool
    reliability: zenoh.Reliability


WEIGHTS_QOS = TopicQoS(
    zenoh.CongestionControl.BLOCK,
    zenoh.Priority.INTERACTIVE_HIGH,
    False,
    zenoh.Reliability.RELIABLE,
)
TRAJ_QOS = TopicQoS(
    zenoh.CongestionControl.BLOCK, zenoh.Priority.DATA, False, zenoh.Reliability.RELIABLE
)
HEARTBEAT_QOS = TopicQoS(
    zenoh.CongestionControl.DROP,
    zenoh.Priority.INTERACTIVE_LOW,
    True,
    zenoh.Reliability.RELIABLE,
)


class _Closing:
    """``with`` support for the handles below: leaving the block closes them."""

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


class _Declared(_Closing):
    """A declared Zenoh entity: ``close()`` undeclares it once (``undeclare`` is an alias)."""

    _closed = False

    def _undeclare(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(zenoh.ZError):
            self._undeclare()

    def undeclare(self) -> None:
        self.close()


class TopicPublisher(_Declared):
    """A declared Zenoh publisher with a size check and counters.

    ``put`` may block (BLOCK topics) while the link is saturated; ``put_seconds`` accumulates
    that time, so callers can export back-pressure as a metric.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        qos: TopicQoS,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    ) -> None:
        self.key = key
        self.qos = qos
        self.max_message_bytes = max_message_bytes
        self.sent = 0
        self.sent_bytes = 0
        self.put_seconds = 0.0
        self.max_put_seconds = 0.0
        self._closed = False
        try:
            self._pub = session.declare_publisher(
                key,
                congestion_control=qos.congestion_control,
                priority=qos.priority,
                express=qos.express,
                reliability=qos.reliability,
            )
        except zenoh.ZError as err:
            raise TransportError(f"cannot declare publisher on {key}: {err}") from err

    def put(self, payload: bytes) -> None:
        """Publish one message (ValueError if larger than ``max_message_bytes``)."""
        n = len(payload)
        if n > self.max_message_bytes:
            # receivers would silently drop it (their defragmentation limit)
            raise ConfigError(
                f"message of {n} bytes on {self.key} exceeds max_message_bytes "
                f"{self.max_message_bytes}"
            )
        if self._closed:
            raise TransportError(f"publisher on {self.key} is closed")
        t0 = time.monotonic()
        try:
            self._pub.put(payload)
        except zenoh.ZError as err:
            raise TransportError(f"put on {self.key} failed: {err}") from err
        dt = time.monotonic() - t0
        self.put_seconds += dt
        self.max_put_seconds = max(self.max_put_seconds, dt)
        self.sent += 1
        self.sent_bytes += n

    @property
    def has_subscribers(self) -> bool:
        """Whether any subscriber currently matches (False after close)."""
        if self._closed:
            return False
        try:
            return bool(self._pub.matching_status)
        except zenoh.ZError:
            return False

    def _undeclare(self) -> None:
        self._pub.undeclare()


def declare_publisher(
    session: zenoh.Session,
    key: str,
    qos: TopicQoS,
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
) -> TopicPublisher:
    return TopicPublisher(session, key, qos, max_message_bytes)


def declare_trajectory_publisher(
    session: zenoh.Session, key: str, max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES
) -> TopicPublisher:
    """Reliable, BLOCK, DATA priority: back-pressure instead of silent loss."""
    return TopicPublisher(session, key, TRAJ_QOS, max_message_bytes)


def declare_weights_publisher(
    session: zenoh.Session, key: str, max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES
) -> TopicPublisher:
    """Reliable, BLOCK, INTERACTIVE_HIGH: never dropped, ahead of trajectories."""
    return TopicPublisher(session, key, WEIGHTS_QOS, max_message_bytes)


def declare_heartbeat_publisher(
    session: zenoh.Session, key: str, max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES
) -> TopicPublisher:
    """DROP, express: a late heartbeat is worthless."""
    return TopicPublisher(session, key, HEARTBEAT_QOS, max_message_bytes)


# --------------------------------------------------------------------------------------------
# receiving


def subscribe(session: zenoh.Session, selector: str, inbox: BoundedInbox) -> zenoh.Subscriber:
    """Subscribe ``inbox`` to ``selector``. Keep the handle; ``undeclare()`` it to stop.

    The callback runs on Zenoh's receive thread (``indirect=False``): no hidden unbounded
    queue between Zenoh and the inbox (see the module docstring).
    """
    try:
        return session.declare_subscriber(
            selector, zenoh.handlers.Callback(inbox.on_sample, indirect=False)
        )
    except zenoh.ZError as err:
        raise TransportError(f"cannot subscribe to {selector}: {err}") from err


# --------------------------------------------------------------------------------------------
# latest value (late joiners)


class LatestValueQueryable(_Declared):
    """Learner side: holds the latest payload and answers ``session.get(key)`` with it.

    No value yet means no reply (the query finishes empty, :func:`fetch_latest` returns None).
    """

    def __init__(self, session: zenoh.Session, key: str, initial: bytes | None = None) -> None:
        self.key = key
        self._lock = threading.Lock()
        self._value = initial
        self.queries = 0
        self.replies = 0
        self._closed = False
        try:
            self._queryable = session.declare_queryable(
                key, zenoh.handlers.Callback(self._on_query), complete=True
            )
        except zenoh.ZError as err:
            raise TransportError(f"cannot declare queryable on {key}: {err}") from err

    def set(self, payload: bytes) -> None:
        with self._lock:
            self._value = payload

    @property
    def latest(self) -> bytes | None:
        with self._lock:
            return self._value

    def _on_query(self, query: zenoh.Query) -> None:
        with query:  # finalises the query even if the reply fails
            self.queries += 1
            value = self.latest
            if value is not None:
                try:
                    query.reply(self.key, value)
                    self.replies += 1
                except zenoh.ZError:
                    pass

    def _undeclare(self) -> None:
        self._queryable.undeclare()


#: most replies a query for the latest weights looks at
MAX_QUERY_REPLIES = 16


def fetch_latest(
    session: zenoh.Session,
    key: str,
    timeout: float,
    accept: Callable[[bytes], bool] | None = None,
) -> bytes | None:
    """Actor side: ask every queryable of ``key`` for its latest value; the first reply that
    ``accept`` takes (the first one, without ``accept``), or None if none in time. Every
    answerer is asked, so a queryable of somebody else's cannot shadow the learner's."""
    try:
        replies = session.get(
            key,
            target=zenoh.QueryTarget.ALL,
            timeout=max(0.01, timeout),
            # the reply inherits the query's QoS: weights must not be dropped
            congestion_control=WEIGHTS_QOS.congestion_control,
            priority=WEIGHTS_QOS.priority,
        )
        for n, reply in enumerate(replies):  # ends when the query is finalised, or at `timeout`
            if n >= MAX_QUERY_REPLIES:
                break
            sample = reply.ok
            if sample is not None:
                data = sample.payload.to_bytes()
                if accept is None or accept(data):
                    return data
    except zenoh.ZError as err:
        raise TransportError(f"query on {key} failed: {err}") from err
    return None


class WeightsBroadcaster(_Closing):
    """Learner side: publish weights and keep answering late joiners with the latest."""

    def __init__(
        self,
        session: zenoh.Session,
        run_id: str,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    ) -> None:
        self.key = weights_key(run_id)
        self.queryable = LatestValueQueryable(session, self.key)
        try:
            self.publisher = declare_weights_publisher(session, self.key, max_message_bytes)
        except BaseException:
            self.queryable.close()
            raise

    def publish(self, payload: bytes) -> None:
        """Make ``payload`` the latest (for queries) and broadcast it."""
        if len(payload) > self.publisher.max_message_bytes:
            raise ConfigError(
                f"weights of {len(payload)} bytes exceed max_message_bytes "
                f"{self.publisher.max_message_bytes}"
            )
        self.queryable.set(payload)
        self.publisher.put(payload)

    @property
    def latest(self) -> bytes | None:
        return self.queryable.latest

    def close(self) -> None:
        self.publisher.close()
        self.queryable.close()


# --------------------------------------------------------------------------------------------
# a router without zenohd: python -m trulyppo.transport router --listen tcp/127.0.0.1:7447


def run_router(
    settings: ZenohSettings,
    stop: threading.Event | None = None,
    out: TextIO | None = None,
) -> None:
    """Run a Zenoh router session until ``stop`` is set (or SIGTERM/SIGINT in ``main``).

    Prints ``READY <zid>`` on ``out`` once listening, so a parent process can wait for it.
    """
    stop = stop or threading.Event()
    session = open_session(settings)
    try:
        print(f"READY {session.zid()}", file=out or sys.stdout, flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        session.close()


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m trulyppo.transport")
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("router", help="run a Zenoh router (a zenohd stand-in)")
    r.add_argument("--listen", action="append", default=None, help="endpoint; repeatable")
    r.add_argument("--connect", action="append", default=None, help="other routers")
    r.add_argument("--config", default=None, help="Zenoh JSON5 config file")
    r.add_argument("--auth-dictionary", default=None, help="usrpwd user:password file")
    args = p.parse_args(argv)
    try:
        settings = ZenohSettings(
            mode="router",
            listen=tuple(args.listen or (() if args.config else (DEFAULT_ENDPOINT,))),
            connect=tuple(args.connect or ()),
            config_file=args.config,
            auth_dictionary_file=args.auth_dictionary,
        )
    except ValueError as err:
        p.error(str(err))
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    try:
        run_router(settings, stop)
    except TransportError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
