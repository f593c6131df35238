"""Actor <-> learner transport over Zenoh on loopback, with the real ``trulyppo.wire`` and
``trulyppo.transport`` modules, in two processes set up as in a ``trulyppo train`` run.

The parent plays the learner with the runtime's own endpoint
(``trulyppo_learner.endpoint.LearnerEndpoint``, wired as ``DistributedRuntime`` wires it): a
peer session listening on 127.0.0.1 (a free port), the inbox on ``trulyppo/<run>/traj/**`` that
admits only chunks whose mac verifies under their slot's key, decode + validation + the
ownership and replay checks, and the weights broadcaster publishing
``Learner.weights_message()``. The child plays the actor of slot 0: a client session with the
Zenoh settings the learner gives that slot, ``Collector`` on Hopper-v5 (1 env x 1024 steps),
``wire.encode_chunk`` signed with the slot's key + the trajectory publisher, and a capacity-1
weights inbox whose messages it decodes and swaps in (``Collector.set_weights``: NumpyPolicy
build).

Measured:

1. chunks one at a time (30 ms apart, nothing queued): encode (mac included), put, transit
   (put start -> the learner's inbox, after its mac check), decode (and the endpoint's checks);
   their sum against the time to collect one 1024-step chunk in the same actor process (target:
   transport <= 5% of collection);
2. chunks back to back: MB/s and chunks/s from the first encode to the last decode;
3. weights broadcasts (40 ms apart): latency from the learner's publish call (encode
   included) to the actor's swap being done (decode + NumpyPolicy build), p50 / p90 / max
   (target p50 <= 10 ms).

Clocks: both processes read ``time.monotonic()`` (CLOCK_MONOTONIC, one clock per machine).

Usage: ``python benchmarks/bench_transport.py [--chunks 30] [--burst 100] [--weights 50]
[--repeats 3] [--json FILE]``
"""

from __future__ import annotations

import _common as C  # first: pins BLAS threads  # isort: skip

import argparse
import dataclasses
import hashlib
import json
import math
import subprocess
import sys
import time
from typing import Any

RUN_ID = "bench-transport"
#: the run key both sides of the benchmark share (a real learner makes a random one)
RUN_KEY = b"trulyppo-benchmark-run-key-32byt"
ACTOR_NAME = "actor-0.bench"
TARGET_SHARE = 0.05
TARGET_WEIGHTS_P50_S = 0.010


def _config() -> Any:
    from trulyppo.config import build_config

    return build_config({"env_id": "Hopper-v5", "checkpoint_every": 0}, discrete=False)


def _options(port: int) -> Any:
    from trulyppo_learner.runtime_options import RuntimeOptions

    # inbox capacity above the burst: this measures the link, not the drop-oldest policy
    return RuntimeOptions(zenoh_listen=(f"tcp/127.0.0.1:{port}",), inbox_capacity=4096)


def _slot_key() -> bytes:
    """Slot 0's signing key, known to both processes (a real learner issues a random one
    through Ray)."""
    return hashlib.sha256(RUN_KEY + b"/actor-0").digest()


# --------------------------------------------------------------------------------------------
# the actor process
# --------------------------------------------------------------------------------------------
def actor_main(port: int, n_chunks: int, n_burst: int, n_weights: int, n_collect: int) -> None:
    from trulyppo import pin_threads, transport, wire
    from trulyppo.actor_settings import ActorSettings
    from trulyppo_learner.endpoint import actor_zenoh

    pin_threads()
    cfg = _config()
    zcfg = actor_zenoh(_options(port))  # what the learner hands its slot 0
    settings = ActorSettings.for_run(cfg, RUN_ID, "actor-0", (0,), zcfg, RUN_KEY, _slot_key())
    zs = transport.ZenohSettings.from_dict(zcfg)
    session = transport.open_session(zs)
    pub = transport.declare_trajectory_publisher(
        session, transport.traj_key(RUN_ID, ACTOR_NAME), zs.max_message_bytes
    )
    winbox = transport.BoundedInbox(capacity=1, max_bytes=2 * zs.max_message_bytes)
    wsub = transport.subscribe(session, transport.weights_key(RUN_ID), winbox)
    collector, chunks, collect_s = _collect(cfg, settings, n_collect)
    deadline = time.monotonic() + 20
    while not pub.has_subscribers and time.monotonic() < deadline:
        time.sleep(0.01)
    print("READY", flush=True)
    sys.stdin.readline()  # the learner says go

    def send(seq: int) -> tuple[float, float, float, int]:
        chunk = dataclasses.replace(chunks[seq % len(chunks)], seq=seq)
        t0 = time.monotonic()
        payload = wire.encode_chunk(chunk, _slot_key())
        t1 = time.monotonic()
        pub.put(payload)
        t2 = time.monotonic()
        return t0, t1, t2, len(payload)

    one = []
    for seq in range(n_chunks):
        one.append(send(seq))
        time.sleep(0.03)
    time.sleep(0.5)
    burst = [send(n_chunks + i) for i in range(n_burst)]
    swaps = _swap_weights(winbox, collector, zs.max_message_bytes, n_weights)
    out = {
        "collect_s": collect_s,
        "collect_env_step_s": collector.times.env_step,
        "collect_inference_s": collector.times.inference,
        "one": one,
        "burst": burst,
        "swaps": swaps,
        "dropped_weights": winbox.dropped,
    }
    print("RESULT " + json.dumps(out), flush=True)
    wsub.undeclare()
    pub.close()
    session.close()
    collector.close()


def _collect(cfg: Any, settings: Any, n_collect: int) -> tuple[Any, list[Any], list[float]]:
    """The actor's collector under the initial weights, and ``n_collect`` timed chunks."""
    from trulyppo.rollout import Collector
    from trulyppo_learner.core import Learner

    collector = Collector(
        cfg.env_id,
        (0,),
        cfg.seed,
        settings.spec(),
        cfg.steps_per_env,
        RUN_ID,
        ACTOR_NAME,
        normalize=cfg.normalize_obs,
    )
    w0 = Learner(cfg, RUN_ID).weights_message()
    collector.set_weights(0, w0.state, w0.obs_norm)
    collect_s: list[float] = []
    chunks = []
    for _ in range(n_collect + 1):  # the first one warms up (allocations, MuJoCo caches)
        t0 = time.monotonic()
        chunks.append(collector.collect())
        collect_s.append(time.monotonic() - t0)
    return collector, chunks, collect_s[1:]


def _swap_weights(winbox: Any, collector: Any, max_bytes: int, n_weights: int) -> list[Any]:
    """Weights as a sync actor takes them between chunks: blocked on the inbox."""
    from trulyppo import wire

    swaps = []
    version = 0
    deadline = time.monotonic() + 60
    while version < n_weights and time.monotonic() < deadline:
        msg = winbox.get(1.0)
        if msg is None:
            continue
        t_recv = msg.received_at
        t0 = time.monotonic()
        w = wire.decode_weights(msg.payload, run_id=RUN_ID, max_bytes=max_bytes, key=RUN_KEY)
        t1 = time.monotonic()
        collector.set_weights(w.policy_version, w.state, w.obs_norm)
        t2 = time.monotonic()
        version = w.policy_version
        swaps.append((version, t_recv, t0, t1, t2, len(msg.payload)))
    return swaps


# --------------------------------------------------------------------------------------------
# the learner process
# --------------------------------------------------------------------------------------------
def learner_round(args: argparse.Namespace) -> dict[str, Any]:
    from trulyppo import pin_threads
    from trulyppo_learner.core import Learner
    from trulyppo_learner.endpoint import LearnerEndpoint
    from trulyppo_learner.supervisor import UP, Slot

    pin_threads()
    cfg = _config()
    port = C.free_port()
    # slot 0 is up from the start: the actor process below plays it
    ep = LearnerEndpoint(
        cfg,
        RUN_ID,
        _options(port),
        run_key=RUN_KEY,
        slot_keys=[_slot_key()],
        slots=[Slot(0, (0,), None, None, state=UP)],
    )
    ep.open()
    learner = Learner(cfg, RUN_ID)
    child = _start_actor(args, port)
    assert child.stdin is not None
    assert child.stdout is not None
    try:
        line = child.stdout.readline()
        if not line.startswith("READY"):
            raise RuntimeError(f"actor process failed: {line!r}")
        load = C.load_average()
        child.stdin.write("go\n")
        child.stdin.flush()
        recv = _receive(ep, args.chunks + args.burst)
        pubs = _broadcast(ep, learner, args.weights)
        result = None
        for line in child.stdout:
            if line.startswith("RESULT "):
                result = json.loads(line[len("RESULT ") :])
                break
        child.wait(timeout=30)
        if result is None:
            raise RuntimeError("the actor process sent no result")
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        ep.close()
    return analyse(result, recv, pubs, args, load, ep.inbox.dropped)


def _start_actor(args: argparse.Namespace, port: int) -> subprocess.Popen[str]:
    cmd = [sys.executable, __file__, "--_actor", str(port), "--chunks", str(args.chunks)]
    cmd += ["--burst", str(args.burst), "--weights", str(args.weights)]
    cmd += ["--collect", str(args.collect)]
    return subprocess.Popen(
        cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=C.bench_env()
    )


def _receive(ep: Any, total: int) -> dict[int, tuple[float, float, float]]:
    """Every chunk through the endpoint's decode and checks: seq -> (arrival, t0, t1)."""
    recv: dict[int, tuple[float, float, float]] = {}
    deadline = time.monotonic() + 120
    while len(recv) < total and time.monotonic() < deadline:
        msg = ep.inbox.get(1.0)
        if msg is None:
            continue
        t0 = time.monotonic()
        chunk = ep.decode(msg, 0)
        t1 = time.monotonic()
        if chunk is None:
            raise RuntimeError(f"the learner's endpoint rejected a chunk: {ep.stats}")
        recv[chunk.seq] = (msg.received_at, t0, t1)
    return recv


def _broadcast(ep: Any, learner: Any, n: int) -> dict[int, tuple[float, float, float]]:
    """``n`` weights versions, 40 ms apart, once the actor listens: v -> (t0, encoded, sent)."""
    from trulyppo import wire

    deadline = time.monotonic() + 20
    while not ep.weights.publisher.has_subscribers and time.monotonic() < deadline:
        time.sleep(0.01)
    pubs: dict[int, tuple[float, float, float]] = {}
    base = learner.weights_message()
    for v in range(1, n + 1):
        msg_w = dataclasses.replace(base, policy_version=v)
        t0 = time.monotonic()
        payload = wire.encode_weights(msg_w, RUN_KEY)
        t1 = time.monotonic()
        ep.weights.publish(payload)
        t2 = time.monotonic()
        pubs[v] = (t0, t1, t2)
        time.sleep(0.04)
    return pubs


def analyse(
    a: dict[str, Any],
    recv: dict[int, tuple[float, float, float]],
    pubs: dict[int, tuple[float, float, float]],
    args: argparse.Namespace,
    load: tuple[float, float, float],
    dropped: int,
) -> dict[str, Any]:
    one = a["one"]
    enc = [t1 - t0 for t0, t1, _, _ in one]
    put = [t2 - t1 for _, t1, t2, _ in one]
    transit = [recv[s][0] - one[s][1] for s in range(len(one)) if s in recv]
    dec = [recv[s][2] - recv[s][1] for s in range(len(one)) if s in recv]
    end_to_end = [recv[s][2] - one[s][0] for s in range(len(one)) if s in recv]
    nbytes = one[0][3]
    collect = C.median(a["collect_s"])
    burst = a["burst"]
    b0 = burst[0][0]
    last = [recv[args.chunks + i][2] for i in range(len(burst)) if args.chunks + i in recv]
    span = max(last) - b0 if last else math.nan
    burst_bytes = sum(b[3] for b in burst)
    swaps = a["swaps"]
    lat = [s[4] - pubs[s[0]][0] for s in swaps if s[0] in pubs]
    w_enc = [pubs[s[0]][1] - pubs[s[0]][0] for s in swaps if s[0] in pubs]
    w_transit = [s[1] - pubs[s[0]][1] for s in swaps if s[0] in pubs]
    w_dec = [s[3] - s[2] for s in swaps]
    w_build = [s[4] - s[3] for s in swaps]
    pipeline = C.median(enc) + C.median(put) + C.median(transit) + C.median(dec)
    return {
        "load": list(load),
        "chunk_bytes": nbytes,
        "collect_s": collect,
        "collect_samples_s": a["collect_s"],
        "encode_s": C.median(enc),
        "put_s": C.median(put),
        "transit_s": C.median(transit),
        "decode_s": C.median(dec),
        "end_to_end_s": C.median(end_to_end),
        "end_to_end_p90_s": C.percentile(end_to_end, 90),
        "pipeline_s": pipeline,
        "actor_side_s": C.median(enc) + C.median(put),
        "share_of_collect": pipeline / collect,
        "actor_share_of_collect": (C.median(enc) + C.median(put)) / collect,
        "chunks_received": len(recv),
        "inbox_dropped": dropped,
        "burst_chunks": len(burst),
        "burst_received": len(last),
        "burst_mb_per_s": burst_bytes / span / 1e6 if last else math.nan,
        "burst_chunks_per_s": len(last) / span if last else math.nan,
        "weights_bytes": swaps[0][5] if swaps else 0,
        "weights_received": len(swaps),
        "weights_dropped": a["dropped_weights"],
        "weights_latency_p50_s": C.percentile(lat, 50),
        "weights_latency_p90_s": C.percentile(lat, 90),
        "weights_latency_max_s": max(lat) if lat else math.nan,
        "weights_encode_s": C.median(w_enc),
        "weights_transit_s": C.median(w_transit),
        "weights_decode_s": C.median(w_dec),
        "weights_build_s": C.median(w_build),
    }


# (long: one table row per measured quantity, nothing worth factoring out)
def print_report(rounds: list[dict[str, Any]], args: argparse.Namespace) -> dict[str, Any]:
    def med(k: str) -> float:
        return C.median([r[k] for r in rounds])

    def rng(k: str, scale: float = 1e3, spec: str = ".2f") -> str:
        vals = [r[k] * scale for r in rounds]
        return f"{C.fmt(min(vals), spec)}-{C.fmt(max(vals), spec)}"

    r0 = rounds[0]
    print(
        f"\ntransport over Zenoh on loopback (tcp/127.0.0.1), Hopper-v5 1024-step chunk of "
        f"{r0['chunk_bytes'] / 1e3:.0f} kB, weights message of {r0['weights_bytes'] / 1e3:.1f} kB;"
        f" median of {len(rounds)} rounds (each: {args.chunks} paced chunks, a burst of "
        f"{args.burst}, {args.weights} weights broadcasts); loads "
        + ", ".join(f"{r['load'][0]:.1f}" for r in rounds)
        + f" on {C.CORES} cores\n"
    )
    rows = [
        [
            "encode_chunk + mac (actor)",
            f"{1e3 * med('encode_s'):.3f}",
            rng("encode_s", spec=".3f"),
        ],
        ["publisher put (actor)", f"{1e3 * med('put_s'):.3f}", rng("put_s", spec=".3f")],
        [
            "transit: put -> learner inbox (mac checked)",
            f"{1e3 * med('transit_s'):.3f}",
            rng("transit_s", spec=".3f"),
        ],
        [
            "decode + validation + checks (learner)",
            f"{1e3 * med('decode_s'):.3f}",
            rng("decode_s", spec=".3f"),
        ],
        [
            "sum: encode+put+transit+decode",
            f"{1e3 * med('pipeline_s'):.3f}",
            rng("pipeline_s", spec=".3f"),
        ],
        [
            "end to end, one chunk (p90)",
            f"{1e3 * med('end_to_end_s'):.3f} ({1e3 * med('end_to_end_p90_s'):.3f})",
            rng("end_to_end_s", spec=".3f"),
        ],
        [
            "collect one 1024-step chunk (actor)",
            f"{1e3 * med('collect_s'):.1f}",
            rng("collect_s", spec=".1f"),
        ],
    ]
    print(C.table(["chunk, paced", "median ms", "range ms"], rows))
    share = med("share_of_collect")
    print(
        f"\ntransport share of an actor's time per chunk: {100 * share:.2f}% (encode+put+"
        f"transit+decode / collection; actor-side encode+put alone "
        f"{100 * med('actor_share_of_collect'):.2f}%)"
    )
    print(
        f"burst of {args.burst} back-to-back chunks: {med('burst_mb_per_s'):.0f} MB/s, "
        f"{med('burst_chunks_per_s'):.0f} chunks/s (first encode -> last decode; received "
        f"{min(r['burst_received'] for r in rounds)}/{args.burst}, inbox drops "
        f"{max(r['inbox_dropped'] for r in rounds)})"
    )
    rows = [
        [
            "encode_weights (learner)",
            f"{1e3 * med('weights_encode_s'):.3f}",
            rng("weights_encode_s", spec=".3f"),
        ],
        [
            "transit: publish -> actor callback",
            f"{1e3 * med('weights_transit_s'):.3f}",
            rng("weights_transit_s", spec=".3f"),
        ],
        [
            "decode_weights (actor)",
            f"{1e3 * med('weights_decode_s'):.3f}",
            rng("weights_decode_s", spec=".3f"),
        ],
        [
            "set_weights: NumpyPolicy build",
            f"{1e3 * med('weights_build_s'):.3f}",
            rng("weights_build_s", spec=".3f"),
        ],
        [
            "publish -> swapped, p50",
            f"{1e3 * med('weights_latency_p50_s'):.3f}",
            rng("weights_latency_p50_s", spec=".3f"),
        ],
        [
            "publish -> swapped, p90",
            f"{1e3 * med('weights_latency_p90_s'):.3f}",
            rng("weights_latency_p90_s", spec=".3f"),
        ],
        [
            "publish -> swapped, max",
            f"{1e3 * med('weights_latency_max_s'):.3f}",
            rng("weights_latency_max_s", spec=".3f"),
        ],
    ]
    print()
    print(C.table(["weights broadcast", "median ms", "range ms"], rows))
    p50 = med("weights_latency_p50_s")
    got = min(r["weights_received"] for r in rounds)
    print(
        f"(received {got}/{args.weights} broadcasts per round, actor-side drops "
        f"{max(r['weights_dropped'] for r in rounds)})"
    )
    v1 = C.verdict(share, TARGET_SHARE, higher_is_better=False)
    v2 = C.verdict(p50, TARGET_WEIGHTS_P50_S, higher_is_better=False)
    print(
        f"\ntarget transport <= {100 * TARGET_SHARE:.0f}% of collection: {v1} ({100 * share:.2f}%)"
    )
    print(
        f"target weights broadcast p50 <= {1e3 * TARGET_WEIGHTS_P50_S:.0f} ms: {v2} "
        f"({1e3 * p50:.2f} ms)"
    )
    return {
        "share_of_collect": share,
        "share_verdict": v1,
        "weights_p50_s": p50,
        "weights_verdict": v2,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--chunks", type=int, default=30, help="paced chunks per round")
    p.add_argument("--burst", type=int, default=100, help="back-to-back chunks per round")
    p.add_argument("--weights", type=int, default=50, help="weights broadcasts per round")
    p.add_argument("--collect", type=int, default=3, help="chunks collected to time collection")
    p.add_argument("--repeats", type=int, default=3, help="rounds (fresh processes; median)")
    p.add_argument("--json", metavar="FILE", default=None)
    p.add_argument("--_actor", dest="actor_port", type=int, default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.actor_port is not None:
        actor_main(args.actor_port, args.chunks, args.burst, args.weights, args.collect)
        return 0
    rounds = []
    for r in range(args.repeats):
        C.log(f"round {r + 1}/{args.repeats} ({C.load_str()})")
        rounds.append(learner_round(args))
    summary = print_report(rounds, args)
    C.write_json(
        args.json,
        {
            "rounds": rounds,
            "summary": summary,
            "config": {k: v for k, v in vars(args).items() if k != "actor_port"},
        },
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
