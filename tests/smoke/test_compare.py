"""`trulyppo compare`: a tiny real grid (Pendulum-v1), its report, skipping finished runs, and a
grid stopped mid-run that resumes without a gap or a duplicate."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from trulyppo_app import compare as C

CLI = [sys.executable, "-m", "trulyppo_app.cli"]


def _compare(out: Path, *extra: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*CLI, "compare", "--env", "Pendulum-v1", "--out", str(out), *extra],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, "TRULYPPO_LR": "0.5"},  # must NOT reach the runs (see _child_env)
    )


def _records(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


# --- parsing ------------------------------------------------------------------------------------
def test_parse_variants() -> None:
    vs = C.parse_variants("ppo,ppo:epsilon=0.6,truly-ppo:hidden=32,32:clip_actions=false,a2c")
    assert [v.surrogate for v in vs] == ["ppo", "ppo", "truly-ppo", "a2c"]
    assert vs[1].overrides == (("epsilon", 0.6),)
    assert vs[1].label == "ppo (epsilon=0.6)"
    assert vs[1].dirname == "ppo_epsilon-0.6"
    assert vs[2].overrides == (("hidden", [32, 32]), ("clip_actions", False))


def test_long_variants_get_valid_distinct_run_ids(tmp_path: Path) -> None:
    """Run ids follow the transport's id rule; two long variants that share the first 64
    characters still get different ids (the same id would share Zenoh keys)."""
    from trulyppo.wire import is_valid_id

    long = "truly-ppo:alpha=20:clip_actions=false:bootstrap_truncation=false:reset_reward_return="
    vs = C.parse_variants(f"{long}false,{long}true,ppo")
    ids = [C.RunPlan("HumanoidStandup-v5", v, 12, {}, tmp_path).run_id for v in vs]
    assert all(is_valid_id(i) for i in ids), ids
    assert len(set(ids)) == 3
    assert ids[2] == "cmp-HumanoidStandup-v5-ppo-s12"  # short ids are unchanged (resumable grids)


@pytest.mark.parametrize(
    ("surrogates", "sets", "message"),
    [
        ("ppo:bogus=1", [], "unknown setting 'bogus'"),
        ("ppo:seed=3", [], "seed is set by the grid"),
        ("nope", [], "surrogate must be one of .*got 'nope'"),
        ("ppo,ppo", [], "given twice"),
        ("ppo", ["lr=-1"], "lr must be > 0"),
        ("ppo:delta=0.1", [], "takes no parameter 'delta'"),
    ],
)
def test_bad_grid_fails_before_any_run(
    tmp_path: Path, surrogates: str, sets: list[str], message: str
) -> None:
    common = dict(C.parse_assignment(a) for a in sets)
    with pytest.raises(C.GridError, match=message):
        C.plan_grid(tmp_path, ["Pendulum-v1"], C.parse_variants(surrogates), [0], 4096, common)
    assert not (tmp_path / C.RUNS_DIR).exists()


def test_bad_grid_cli_is_one_line(tmp_path: Path) -> None:
    r = _compare(tmp_path / "g", "--surrogates", "ppo:bogus=1", "--total-steps", "4096")
    assert r.returncode == 2
    assert r.stderr.startswith("trulyppo: error: unknown setting 'bogus'")
    assert len(r.stderr.strip().splitlines()) == 1


# --- a tiny grid --------------------------------------------------------------------------------
def test_tiny_grid_report_and_rerun_skips_finished(tmp_path: Path) -> None:
    out = tmp_path / "grid"
    args = ("--surrogates", "ppo,truly-ppo", "--seeds", "2", "--total-steps", "4096")
    r = _compare(out, *args, "--jobs", "2")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "[grid] 4 runs: 0 finished before, 4 to run, 2 at a time" in r.stdout
    runs = sorted(p.parent for p in out.glob("runs/*/*/*/DONE"))
    assert len(runs) == 4
    for run in runs:
        ups = _records(run / "updates.jsonl")
        assert [u["update"] for u in ups] == [1, 2]
        # the paper's protocol: one deterministic episode after every update
        evals = _records(run / "evals.jsonl")
        assert [(e["update"], e["env_steps"]) for e in evals] == [(1, 2048), (2, 4096)]
        assert all(e["length"] == 200 for e in evals)  # Pendulum's time limit
        # the caller's TRULYPPO_LR=0.5 did not leak into the grid's runs
        cfg = (run / "config.yaml").read_text()
        assert "lr: 0.0003" in cfg
    md = (out / "results.md").read_text()
    for label in ("| ppo | 2 |", "| truly-ppo | 2 |"):
        assert label in md
    assert "Average return over the last 40% of training" in md
    png = out / "Pendulum-v1-figures.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "![Pendulum-v1](Pendulum-v1-figures.png)" in md

    stamps = {run: (run / "updates.jsonl").stat().st_mtime_ns for run in runs}
    again = _compare(out, *args)
    assert again.returncode == 0, again.stdout + again.stderr
    assert "4 finished before, 0 to run" in again.stdout
    assert "[grid] start" not in again.stdout
    assert {run: (run / "updates.jsonl").stat().st_mtime_ns for run in runs} == stamps


#: long enough to be stopped after update 6, short enough to finish on resume (CI time)
UPDATES = 14


def test_stopped_grid_resumes_without_gap_or_duplicate(tmp_path: Path) -> None:
    out = tmp_path / "grid"
    args = [
        "--surrogates",
        "truly-ppo",
        "--seeds",
        "1",
        "--total-steps",
        str(UPDATES * 2048),
        "--set",
        "checkpoint_every=2",
    ]
    proc = subprocess.Popen(
        [*CLI, "compare", "--env", "Pendulum-v1", "--out", str(out), *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    run = out / "runs" / "Pendulum-v1" / "truly-ppo" / "seed-0"
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if C.last_env_steps(run) >= 6 * 2048:
                break
            time.sleep(0.2)
        else:
            log = run / C.LOG_FILE
            pytest.fail(
                "the run never got to update 6: "
                + (log.read_text()[-2000:] if log.exists() else "no train.log")
            )
        proc.send_signal(signal.SIGTERM)
        text, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert "stopped by signal" in text, text
    assert proc.returncode == 130
    assert not (run / C.DONE_FILE).exists()
    stopped_at = C.last_env_steps(run)
    assert stopped_at < UPDATES * 2048
    time.sleep(1.0)  # the run's process is gone: its log does not grow any more
    assert C.last_env_steps(run) == stopped_at

    r = _compare(out, *args)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "resuming at" in r.stdout
    assert (run / C.DONE_FILE).exists()
    ups = _records(run / "updates.jsonl")
    assert [u["update"] for u in ups] == list(range(1, UPDATES + 1))
    assert [u["env_steps"] for u in ups] == [2048 * k for k in range(1, UPDATES + 1)]
    assert [e["update"] for e in _records(run / "evals.jsonl")] == list(range(1, UPDATES + 1))
    eps = [e["env_steps"] for e in _records(run / "episodes.jsonl")]
    # in order; 142 episodes of 200 steps (2 envs x 71 in 14 x 1024 steps), the ones cut by the
    # stop (their env restarts on resume) missing, none twice
    assert eps == sorted(eps)
    assert 132 <= len(eps) <= 142
