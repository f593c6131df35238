"""Every wait is bounded: all actors silent at once, a live actor whose every chunk is rejected,
and a standalone actor in async mode whose learner went away (real Ray actors and processes)."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from tests.reliability import _helpers as H
from tests.reliability.broken_actor import BrokenSlotActor
from trulyppo import runkey
from trulyppo_learner.distributed import DistributedRuntime
from trulyppo_learner.run import train
from trulyppo_learner.runtime_options import RuntimeOptions

pytestmark = pytest.mark.integration


def test_all_actors_silent_is_bounded(ray_runtime: None, tmp_path: Path) -> None:
    """Both actors SIGSTOPped at once: it first looks like a transport fault (hang checks
    paused), but only for --actor-timeout; then both are treated as hung, restarted, and the
    run completes."""
    run_id = "all-silent"
    cfg = H.small_cfg(total_steps=8 * 512, seed=21)
    rt = H.distributed(cfg, run_id, actor_timeout=6.0, heartbeat_timeout=2.0, sync_wait=3.0)
    stopped: dict[str, Any] = {}

    def on_update(learner: Any, rec: dict[str, Any]) -> None:
        if rec["update"] == 2:
            pids = [H.actor_pid(rt, i) for i in range(2)]
            for pid in pids:
                os.kill(pid, signal.SIGSTOP)
            stopped.update(pids=pids, at=time.monotonic())

    t0 = time.monotonic()
    try:
        learner = train(cfg, tmp_path / "run", run_id, rt, progress=False, on_update=on_update)
    finally:
        for pid in stopped.get("pids", []):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGCONT)
    took = time.monotonic() - t0
    assert learner.env_steps >= cfg.total_steps
    assert rt.restarts >= 1
    print(f"\n[figures] both actors stopped: run completed {took:.1f} s after start, "
          f"restarts {rt.restarts} (--actor-timeout 6, --heartbeat-timeout 2)")  # fmt: skip
    assert took < 120


def test_a_slot_whose_chunks_are_all_rejected_does_not_stall_sync(
    ray_runtime: None, tmp_path: Path
) -> None:
    run_id = "broken-slot"
    cfg = H.small_cfg(total_steps=3 * 512, seed=22)
    from tests.conftest import free_port

    opts = RuntimeOptions(
        zenoh_listen=(f"tcp/127.0.0.1:{free_port()}",), actor_timeout=30.0, sync_wait=2.0
    )
    rt = DistributedRuntime(cfg, run_id, BrokenSlotActor, opts)
    t0 = time.monotonic()
    learner = train(cfg, tmp_path / "run", run_id, rt, progress=False)
    took = time.monotonic() - t0
    recs = H.records(tmp_path / "run")
    # 3 x 512 samples from the one usable actor: every update trained without actor-1
    assert learner.updates == 6
    assert all(r["chunks"] == 1 for r in recs)
    assert all(r["actors_left_out"] == 1 for r in recs)
    assert rt.stats["rejected"] >= len(recs)
    assert took < 6 * (2.0 + 5.0)
    print(f"\n[figures] actor-1 sends only NaN chunks: {learner.updates} updates in {took:.1f} s, "
          f"each without it (--sync-wait 2); rejected {rt.stats['rejected']}")  # fmt: skip


def test_standalone_async_actor_stops_when_the_learner_is_gone(
    ray_runtime: None, tmp_path: Path
) -> None:
    """A standalone actor in async mode never waits for weights; with --idle-timeout it still
    stops once no new version has come for that long (the learner stopped)."""
    run_id = "idle-async"
    cfg = H.small_cfg(mode="async", actors=1, total_steps=4000 * 256, steps_per_env=256, seed=23)
    rt = H.distributed(cfg, run_id, external_actors=1,
                       run_key_file=tmp_path / "run" / runkey.KEY_FILE)  # fmt: skip
    proc: list[subprocess.Popen[str]] = []
    log = tmp_path / "actor.log"
    last_update: list[float] = []

    class _Done(Exception):
        pass

    def on_update(learner: Any, rec: dict[str, Any]) -> None:
        # the weights of this update were published just before this hook ran
        last_update[:] = [time.monotonic()]
        if rec["update"] == 2:
            cmd = [sys.executable, "-m", "trulyppo_app.cli", "actor", "--connect",
                   rt.opts.zenoh_listen[0], "--run-id", run_id, "--env", "Hopper-v5",
                   "--steps-per-env", "64", "--idle-timeout", "4", "--run-key-file",
                   str(tmp_path / "run" / runkey.KEY_FILE)]  # fmt: skip
            proc.append(subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=log.open("w"),
                                         text=True))  # fmt: skip
        if rec["external_chunks"] > 0 and rec["update"] > 5:
            raise _Done  # the learner goes away while the actor is collecting
        if rec["update"] > 3000:
            raise AssertionError("the standalone actor never contributed")

    with pytest.raises(_Done):
        train(cfg, tmp_path / "run", run_id, rt, progress=False, on_update=on_update)
    assert proc[0].poll() is None, "the actor stopped while the learner was still training"
    deadline = time.monotonic() + 60
    while proc[0].poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    # the actor's idle clock starts when it received the last version, not when the learner's
    # teardown ended (seconds later on a loaded machine): measure from the last publication
    gone = time.monotonic() - last_update[0]
    if proc[0].poll() is None:
        proc[0].kill()
    err = log.read_text()
    assert proc[0].wait(timeout=10) == 0, err[-2000:]
    assert "no new weights" in err
    # not before --idle-timeout 4 (less up to 1 s between the publication and this hook), and
    # at most 20 s after it on 2 busy cores (the actor checks once per 64-step chunk)
    assert 4.0 - 1.0 < gone < 4.0 + 20.0, gone
    print(
        f"\n[figures] async standalone actor exited {gone:.1f} s after the learner's last "
        "publication (--idle-timeout 4)"
    )
