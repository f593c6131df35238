"""Atari through the whole service (issue 13): two Ray actors step a real ALE game with the
CNN's batched inference and publish uint8 frame chunks over Zenoh on loopback, the learner
trains the CNN with truly-ppo, and its /metrics is scraped over HTTP while the run lasts.

Meanwhile an insider with the run key (a real attacker process, posing as an admitted external
actor) sends correctly signed chunks that break the frame schema in valid-looking ways (float
frames, cropped or flattened frames, a fake whole-game record): every one is refused with its
reason and none reaches a batch (docs/reliability.md "Threat model")."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families
from tests.conftest import free_port

import trulyppo_app
from trulyppo import runkey
from trulyppo_learner.runtime_options import RuntimeOptions

pytestmark = pytest.mark.integration

UPDATES = 4
ROOT = Path(__file__).resolve().parents[2]


def _scrape(port: int) -> dict[str, float]:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10) as r:
        text = r.read().decode()
    # one run per learner: each name's sample (every sample carries the run_id label)
    out: dict[str, float] = {}
    for fam in text_string_to_metric_families(text):
        for s in fam.samples:
            if "reason" in s.labels:  # rejections by reason: "<name>:<reason>"
                out[f"{s.name}:{s.labels['reason']}"] = s.value
            elif not {"le", "quantile"} & set(s.labels):
                out.setdefault(s.name, s.value)
    return out


def test_breakout_trains_through_ray_and_zenoh(ray_runtime: None, tmp_path: Path) -> None:
    # the Atari preset with a short batch (2 actors x 4 envs x 64 steps) and 2 epochs, so a
    # CI machine makes 3 updates in seconds; everything else is the preset's
    cfg = trulyppo_app.config(
        "ALE/Breakout-v5",
        "truly-ppo",
        steps_per_env=64,
        epochs=2,
        total_steps=UPDATES * 512,
        seed=5,
        checkpoint_every=0,
    )
    assert cfg.engine == "autograd"
    assert cfg.num_envs == 8
    assert not cfg.normalize_obs
    port, zport = free_port(), free_port()
    key = runkey.new_key()
    key_file = tmp_path / "run.key"
    runkey.write_key_file(key_file, key)
    scraped: list[dict[str, float]] = []
    attacker: list[subprocess.Popen[str]] = []

    def on_update(_learner: Any, rec: dict[str, Any]) -> None:
        if not attacker:  # the learner's endpoint is up: attack for the rest of the run
            cmd = [sys.executable, "-m", "tests.reliability.attacker", "frames",
                   "--connect", f"tcp/127.0.0.1:{zport}", "--run-id", "atari-smoke",
                   "--seconds", "4", "--rate", "20", "--key-file", str(key_file)]  # fmt: skip
            pipe = subprocess.PIPE
            attacker.append(subprocess.Popen(cmd, cwd=ROOT, stdout=pipe, stderr=pipe, text=True))
        elif rec["update"] == UPDATES - 1:
            attacker[0].wait(timeout=60)  # its last messages land before the last update
        scraped.append(_scrape(port))

    run = trulyppo_app.train(
        cfg,
        RuntimeOptions(
            zenoh_listen=(f"tcp/127.0.0.1:{zport}",), actor_timeout=60.0, external_actors=1
        ),
        run_dir=tmp_path / "run",
        run_id="atari-smoke",
        metrics_port=port,
        run_key=key,
        on_update=on_update,
    )
    out, err = attacker[0].communicate(timeout=60)
    assert attacker[0].returncode == 0, err
    sent = json.loads(out.strip().splitlines()[-1])
    assert run.summary.updates == UPDATES
    assert run.summary.env_steps == UPDATES * 512
    recs = run.updates
    for r in recs:
        assert r["external_chunks"] == 0  # no hostile chunk reached a batch
        assert r["chunks"] == 2
        assert r["samples"] == 512
        for k in ("kl_max", "ratio_max", "entropy", "value_loss", "policy_loss", "grad_norm"):
            assert math.isfinite(r[k]), (k, r[k])
        assert r["first_minibatch_ratio_dev"] < 1e-5  # sync: the behaviour policy is pi_old
        assert r["policy_lag_max"] == 0.0
    # 4 actions: the fresh CNN is near uniform
    assert recs[0]["entropy"] == pytest.approx(math.log(4), abs=0.02)
    # truly-ppo's delta anneals from 0.0008 (the diagnostics use the annealed value)
    assert np.all(np.diff([r.get("kl_max") for r in recs]) != 0)
    # the learner's live /metrics, scraped during the run
    last = scraped[-1]
    assert len(scraped) == UPDATES, scraped
    assert last["trulyppo_updates_total"] == UPDATES, sorted(last)
    assert last["trulyppo_kl_max"] == pytest.approx(recs[-1]["kl_max"])
    assert last["trulyppo_ratio_max"] == pytest.approx(recs[-1]["ratio_max"])
    assert last["trulyppo_trajectory_chunks_total"] >= 2 * UPDATES
    # each hostile variant refused under its reason (counted in /metrics)
    assert min(sent.values()) >= 20, sent
    rejected = "trulyppo_trajectory_chunks_rejected_total"
    assert last[f"{rejected}:dtype"] >= 0.5 * sent["float_frames"], (sent, last)
    assert last[f"{rejected}:shape"] >= 0.5 * (sent["cropped_frames"] + sent["flat_frames"])
    assert last[f"{rejected}:episode"] >= 0.5 * sent["fake_game"]
    # episodes, when a game ended, are whole games with their raw (integer) score
    for line in (tmp_path / "run" / "episodes.jsonl").read_text().splitlines():
        ep = json.loads(line)
        assert float(ep["return"]).is_integer()
        assert ep["length"] >= 5
    # the trained CNN acts through the API
    action = run.policy().predict(np.zeros((4, 84, 84), np.uint8))
    assert 0 <= int(action) < 4
