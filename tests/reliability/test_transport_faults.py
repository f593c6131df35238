"""Transport faults for real: the Zenoh router that the learner and the actors are clients of is
SIGKILLed mid-run and restarted on the same port; the run finishes its step budget."""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from tests.reliability import _helpers as H
from trulyppo_learner import metrics as M
from trulyppo_learner.metrics import LearnerMetrics
from trulyppo_learner.run import train

pytestmark = pytest.mark.integration


@pytest.mark.parametrize(
    ("mode", "outage"), [("sync", 3.0), pytest.param("async", 6.0, marks=pytest.mark.slow)]
)
def test_router_killed_and_restarted_mid_run(
    ray_runtime: None,
    tmp_path: Path,
    zenoh_router: Any,
    caplog: pytest.LogCaptureFixture,
    mode: str,
    outage: float,
) -> None:
    router = zenoh_router()
    run_id = f"router-restart-{mode}"
    cfg = H.small_cfg(mode=mode, total_steps=10 * 512)
    m = LearnerMetrics(run_id, cfg.surrogate, cfg.env_id)
    rt = H.distributed(
        cfg,
        run_id,
        m,
        zenoh_listen=(),
        zenoh_connect=(router.endpoint,),
        heartbeat_timeout=5.0,
        sync_wait=5.0,
    )
    sampler = H.Sampler(lambda: H.metric(m, M.TRANSPORT_DEGRADED), period=0.1)
    done: dict[int, float] = {}
    events: dict[str, float] = {}

    def cut() -> None:
        router.kill()  # SIGKILL: no goodbye to anyone
        events["killed"] = time.monotonic()
        time.sleep(outage)
        router.start()
        events["restarted"] = time.monotonic()

    cutter = threading.Thread(target=cut, daemon=True)

    def on_update(learner: Any, rec: dict[str, Any]) -> None:
        done[rec["update"]] = time.monotonic()
        if rec["update"] == 3:
            cutter.start()

    caplog.set_level(logging.INFO, logger="trulyppo")
    try:
        learner = train(cfg, tmp_path / "run", run_id, rt, progress=False, on_update=on_update)
    finally:
        cutter.join(timeout=60)
        samples = sampler.stop()
    recs = H.records(tmp_path / "run")
    assert learner.env_steps >= cfg.total_steps
    assert [r["update"] for r in recs] == list(range(1, len(recs) + 1))
    H.assert_finite_records(recs)
    assert "restarted" in events
    # degraded while the router was gone, healthy again at the end; both logged
    flagged = [t for t, v in samples if v == 1.0]
    assert flagged, "trulyppo_transport_degraded never went to 1"
    assert events["killed"] - 0.5 <= flagged[0] <= events["restarted"] + 5.0
    assert samples[-1][1] == 0.0
    assert "transport degraded: no connection to the Zenoh router" in caplog.text
    assert "transport recovered after" in caplog.text
    # nobody was declared hung or restarted for the outage
    assert rt.restarts == 0
    assert "is hung" not in caplog.text
    after = min(u for u, t in done.items() if t > events["restarted"])
    recovery = done[after] - events["restarted"]
    degraded_s = flagged[-1] - flagged[0]
    print(
        f"\n[figures] {mode}: router SIGKILLed after update 3, down {outage:.0f} s; degraded "
        f"flag up for {degraded_s:.1f} s; first update after the restart finished "
        f"{recovery:.1f} s after it; 0 actor restarts; {len(recs)} updates"
    )
    m.close()
