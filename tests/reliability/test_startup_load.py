"""Start-up under CPU load: busy processes on every core, slow-starting actors; no healthy
actor is restarted, every update after start-up uses every actor's chunk, the run completes.
The cluster path (`ray start --head` + `ray job submit`) and the local path, real processes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.conftest import free_port
from tests.reliability import _helpers as H
from tests.reliability.slow_actor import START_SECONDS, SlowStartActor
from trulyppo_learner.distributed import DistributedRuntime
from trulyppo_learner.run import train
from trulyppo_learner.runtime_options import RuntimeOptions

pytestmark = pytest.mark.integration


@pytest.fixture
def cpu_load() -> Iterator[int]:
    """One busy process per core, for at most 5 minutes (killed at teardown)."""
    n = os.cpu_count() or 2
    code = "import time\nend = time.time() + 300\nwhile time.time() < end:\n    pass\n"
    procs = [subprocess.Popen([sys.executable, "-c", code]) for _ in range(n)]
    yield n
    for p in procs:
        p.kill()
        p.wait()


# ~100 s (the loaded cores slow every actor's start, by design): the slow tier; the CI tier keeps
# the cluster path under the same load below, the issue's own scenario
@pytest.mark.slow
def test_local_path_slow_actors_under_load_are_not_restarted(
    ray_runtime: None, tmp_path: Path, cpu_load: int
) -> None:
    """Actors whose construction takes 8 s (longer than --actor-timeout 5) on fully loaded
    cores: the first-report deadline counts from when their process runs, so none is
    restarted, and every update trains on both."""
    cfg = H.small_cfg(total_steps=3 * 512, seed=31)
    opts = RuntimeOptions(
        zenoh_listen=(f"tcp/127.0.0.1:{free_port()}",),
        actor_timeout=5.0,
        startup_timeout=120.0,
        heartbeat_timeout=10.0,
    )
    rt = DistributedRuntime(cfg, "slow-start", SlowStartActor, opts)
    rec = H.Recorder(rt)
    t0 = time.monotonic()
    train(cfg, tmp_path / "run", "slow-start", rec, progress=False)
    took = time.monotonic() - t0
    recs = H.records(tmp_path / "run")
    assert rt.restarts == 0
    assert len(recs) == 3  # the run completed: 3 x 512 samples from 2 actors x 256 steps
    assert [r["chunks"] for r in recs] == [2] * len(recs)
    assert all(r["actors_left_out"] == 0 for r in recs)
    first = recs[0]["wall_time"]
    assert first > START_SECONDS * 0.9
    print(f"\n[figures] local path, {cpu_load} busy processes, actors starting in "
          f"{START_SECONDS:.0f} s: first update after {first:.1f} s, restarts {rt.restarts}, "
          f"{len(recs)}/{len(recs)} updates with all actors, {took:.1f} s in all")  # fmt: skip


def test_cluster_path_under_load_uses_every_actor(
    ray_head: dict, tmp_path: Path, cpu_load: int
) -> None:
    run_dir = tmp_path / "job"
    entry = [str(Path(sys.executable).parent / "trulyppo"), "train", "--env", "Hopper-v5",
             "--total-steps", str(8 * 512), "--steps-per-env", "256", "--minibatches", "4",
             "--epochs", "2", "--hidden", "32,32", "--ray-address", "auto", "--metrics-port",
             "0", "--no-progress", "--run-dir", str(run_dir), "--zenoh-listen",
             f"tcp/127.0.0.1:{free_port()}"]  # fmt: skip
    t0 = time.monotonic()
    res = subprocess.run(
        [str(Path(sys.executable).parent / "ray"), "job", "submit", "--address",
         ray_head["address"], "--", *entry],
        capture_output=True, text=True, timeout=600,
        env={**os.environ, "RAY_AUTH_MODE": "token"},
    )  # fmt: skip
    took = time.monotonic() - t0
    assert res.returncode == 0, (res.stdout + res.stderr)[-3000:]
    recs = [json.loads(x) for x in (run_dir / "updates.jsonl").read_text().splitlines()]
    assert len(recs) == 8
    assert all(r["actor_restarts"] == 0 for r in recs)
    assert [r["chunks"] for r in recs] == [2] * 8
    assert all(r["actors_left_out"] == 0 for r in recs)
    print(
        f"\n[figures] cluster path, {cpu_load} busy processes: job {took:.1f} s, first update "
        f"after {recs[0]['wall_time']:.1f} s, restarts 0, 8/8 updates with both actors"
    )
