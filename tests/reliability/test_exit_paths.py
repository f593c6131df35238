"""Every exit path exits, and a local run works whatever runs beside it (real `trulyppo train`
processes with their own Ray runtime, real Zenoh on 127.0.0.1, each under a deadline)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.conftest import free_port

pytestmark = pytest.mark.integration

TRULYPPO = str(Path(sys.executable).parent / "trulyppo")
RAY = str(Path(sys.executable).parent / "ray")
SMALL = ["--env", "Hopper-v5", "--steps-per-env", "256", "--minibatches", "4", "--epochs", "1",
         "--hidden", "32,32", "--metrics-port", "0", "--no-progress"]  # fmt: skip


def _train(tmp: Path, *extra: str, steps: int = 1024) -> list[str]:
    return [TRULYPPO, "train", *SMALL, "--total-steps", str(steps), "--run-dir",
            str(tmp / "run"), "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}", *extra]  # fmt: skip


def _updates(run: Path) -> list[dict]:
    f = run / "updates.jsonl"
    return [json.loads(x) for x in f.read_text().splitlines()] if f.exists() else []


@pytest.fixture
def cluster_beside() -> Iterator[str]:
    """A `ray start --head` in Ray's default temp dir (so its ray_current_cluster file is where a
    plain ray.init() would look), as a user would have it running."""
    port = free_port()
    marker = Path("/tmp/ray/ray_current_cluster")
    saved = marker.read_text() if marker.exists() else None
    cmd = [RAY, "start", "--head", "--block", f"--port={port}", "--include-dashboard=false",
           "--num-cpus=1", "--disable-usage-stats"]  # fmt: skip
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env={**os.environ, "RAY_AUTH_MODE": "token"},
        start_new_session=True,
    )
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and f":{port}" not in (
        marker.read_text() if marker.exists() else ""
    ):
        time.sleep(0.5)
    assert f":{port}" in marker.read_text(), "the cluster beside did not come up"
    yield marker.read_text().strip()
    os.killpg(proc.pid, signal.SIGTERM)
    try:
        # `ray start --block` takes ~20 s to act on SIGTERM; the cluster only has to be gone
        proc.wait(timeout=5)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    # a killed head leaves its address file behind, pointing at nothing: that would break a
    # plain ray.init() of anything else on this machine afterwards (the second case)
    if saved is None:
        marker.unlink(missing_ok=True)
    else:
        marker.write_text(saved)


def test_a_local_run_works_beside_a_running_cluster(cluster_beside: str, tmp_path: Path) -> None:
    """The issue's case: `ray start --head` runs, `trulyppo train` (no --ray-address) used to
    try to join it ("num_cpus and num_gpus must not be provided") and then hang."""
    t0 = time.monotonic()
    res = subprocess.run(_train(tmp_path), capture_output=True, text=True, timeout=180)
    assert res.returncode == 0, res.stderr[-3000:]
    assert len(_updates(tmp_path / "run")) == 2
    print(f"\n[figures] local run beside the cluster at {cluster_beside}: "
          f"{time.monotonic() - t0:.1f} s, exit 0")  # fmt: skip


# the same isolation as the run beside a live cluster above (a private runtime that ignores
# what ray_current_cluster points at), with the cluster gone: the slow tier (~25 s, CI time)
@pytest.mark.slow
def test_a_local_run_works_after_a_stale_cluster_file(tmp_path: Path) -> None:
    """A head killed without `ray stop` leaves ray_current_cluster behind, pointing nowhere."""
    marker = Path("/tmp/ray/ray_current_cluster")
    saved = marker.read_text() if marker.exists() else None
    marker.parent.mkdir(parents=True, exist_ok=True)
    marker.write_text(f"127.0.0.1:{free_port()}")  # nobody listens there
    try:
        res = subprocess.run(_train(tmp_path), capture_output=True, text=True, timeout=180)
    finally:
        if saved is None:
            marker.unlink(missing_ok=True)
        else:
            marker.write_text(saved)
    assert res.returncode == 0, res.stderr[-3000:]
    assert len(_updates(tmp_path / "run")) == 2


# the resume after a stop is the same path for both signals: SIGTERM's run checks it
@pytest.mark.parametrize(
    ("sig", "code", "resume"),
    # SIGINT goes through the same handler as SIGTERM: the slow tier checks it (~25 s)
    [(signal.SIGTERM, 143, True), pytest.param(signal.SIGINT, 130, False, marks=pytest.mark.slow)],
)
def test_a_signal_stops_cleanly_and_the_run_resumes(
    tmp_path: Path, sig: signal.Signals, code: int, resume: bool
) -> None:
    run = tmp_path / "run"
    total = 14 * 512  # long enough to be stopped mid-run, short enough to finish on resume
    proc = subprocess.Popen(_train(tmp_path, steps=total), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while len(_updates(run)) < 2 and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.2)
        assert len(_updates(run)) >= 2, proc.stderr.read() if proc.poll() is not None else ""
        t0 = time.monotonic()
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=30)
        took = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == code, err[-3000:]
    assert took < 15, took
    assert "final checkpoint and logs written" in err
    n = len(_updates(run))
    ckpts = sorted((run / "checkpoints").glob("ckpt-*.pt"))
    assert ckpts[-1].name == f"ckpt-{n:08d}.pt"  # the last complete update, and logs to it
    assert n < 14, "the run finished before the signal"
    print(f"\n[figures] {sig.name}: exit {proc.returncode} {took:.1f} s after the signal, "
          f"final checkpoint at update {n}")  # fmt: skip
    if not resume:
        return
    res = subprocess.run(
        [TRULYPPO, "train", "--resume", str(run), "--metrics-port", "0", "--no-progress",
         "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    assert [u["update"] for u in _updates(run)] == list(range(1, 15))  # no gap, no duplicate


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--zenoh-connect", "tcp/127.0.0.1:1"], "trulyppo: error:"),  # nothing listens there
        (["--ray-address", "127.0.0.1:1"], "trulyppo: error:"),  # no such Ray cluster
    ],
)
def test_transport_and_ray_failures_exit_in_one_line(
    tmp_path: Path, extra: list[str], needle: str
) -> None:
    t0 = time.monotonic()
    res = subprocess.run(_train(tmp_path, *extra), capture_output=True, text=True, timeout=120)
    took = time.monotonic() - t0
    assert res.returncode != 0
    lines = [x for x in res.stderr.splitlines() if x.startswith("trulyppo:")]
    assert lines, res.stderr[-3000:]
    assert lines[-1].startswith(needle)
    assert "Traceback" not in res.stderr
    assert took < 90, took


def test_a_taken_zenoh_port_is_an_error_not_a_hang(tmp_path: Path) -> None:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        cmd = [TRULYPPO, "train", *SMALL, "--total-steps", "512", "--run-dir",
               str(tmp_path / "run"), "--zenoh-listen", f"tcp/127.0.0.1:{port}"]  # fmt: skip
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert res.returncode != 0
    assert "trulyppo: error:" in res.stderr
    assert "Traceback" not in res.stderr
