"""Observability end to end (issue 4), against LIVE training runs, not synthetic data.

One ``trulyppo train`` subprocess (Hopper-v5, truly-ppo, the default distributed runtime: its own
local Ray, two actors, Zenoh on a free loopback port, /metrics on a free port with the default
``--metrics-host``) is shared by the module: its /metrics is scraped over HTTP and parsed with
prometheus_client's parser; a real Prometheus (Debian package) scrapes it with
deploy/prometheus/prometheus.yml (target rewritten to loopback) and answers ``trulyppo_kl_max``
through its HTTP API; every metric name of the Grafana dashboards is checked against its export.
``trulyppo plot`` is run through the CLI on two short real in-process runs.

The run trains for far more steps than the module needs and is stopped with SIGINT (the CLI shuts
its actors and its Ray down) at module teardown; SIGKILL of its process group is the fallback.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import os
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib.image as mpimg
import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families
from tests.conftest import find_tool, free_port, in_ci
from tests.unit.test_dashboard import (
    NAME_RE,
    alert_rules,
    all_dashboard_exprs,
    assert_names_exported,
    prom_query,
    rewritten_config,
    substitute,
    variable_queries,
)
from tests.unit.test_plot import panel_cells

import trulyppo
from trulyppo import wire
from trulyppo_learner import metrics as M
from trulyppo_learner.plot import PANEL_TITLES

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
DASHBOARDS = sorted((ROOT / "deploy" / "grafana" / "dashboards").glob("*.json"))
PROMETHEUS = find_tool("prometheus")

RUN_ID = "obs-live"
SURROGATE = "truly-ppo"
ENV_ID = "Hopper-v5"
BASE = {"run_id": RUN_ID, "surrogate": SURROGATE, "env_id": ENV_ID}
ACTORS = 2
STEPS_PER_ENV = 256
BATCH = ACTORS * 1 * STEPS_PER_ENV  # actors x envs_per_actor (default 1) x steps_per_env
#: far more than the module needs (~0.3-1 s per update): the fixture stops the run itself
TOTAL_STEPS = BATCH * 4000
#: bounds, not expectations: Ray + actor start-up on a loaded 2-core machine can take a minute
START_TIMEOUT = 150.0
UPDATE_TIMEOUT = 60.0

# The contract of issue 4, spelled out here (not taken from trulyppo_learner.metrics) so a rename
# in the code fails this test. Counters by their exposed ``_total`` names.
CONTRACT_GAUGES = (
    "trulyppo_ratio_max",
    "trulyppo_ratio_min",
    "trulyppo_ratio_mean",
    "trulyppo_clip_fraction",
    "trulyppo_kl_mean",
    "trulyppo_kl_max",
    "trulyppo_trust_region_fraction",
    "trulyppo_not_improved_fraction",
    "trulyppo_policy_entropy",
    "trulyppo_explained_variance",
    "trulyppo_policy_loss",
    "trulyppo_value_loss",
    "trulyppo_penalty_beta",
    "trulyppo_policy_version",
    "trulyppo_episode_return_mean",
    "trulyppo_actors_alive",
    "trulyppo_env_steps_per_second",
)
CONTRACT_COUNTERS = (
    "trulyppo_env_steps_total",
    "trulyppo_updates_total",
    "trulyppo_episodes_total",
    "trulyppo_trajectory_chunks_total",
    "trulyppo_trajectory_chunks_rejected_total",
    "trulyppo_trajectory_chunks_stale_total",
    "trulyppo_weights_published_total",
    "trulyppo_actor_restarts_total",
)
CONTRACT_HISTOGRAMS = (
    "trulyppo_ratio",
    "trulyppo_kl",
    "trulyppo_episode_return",
    "trulyppo_update_duration_seconds",
    "trulyppo_collect_duration_seconds",
    "trulyppo_policy_lag",
)
ALLOWED_LABELS = {"run_id", "surrogate", "env_id", "reason", "le", "version"}


# --------------------------------------------------------------------------------------- scraping
@dataclass(frozen=True)
class Scrape:
    """One parsed /metrics response."""

    text: str
    #: family name -> Prometheus type
    types: dict[str, str]
    #: (sample name, sorted label items) -> value
    samples: dict[tuple[str, tuple[tuple[str, str], ...]], float]

    @property
    def names(self) -> set[str]:
        return {name for name, _ in self.samples}

    def get(self, name: str, **labels: str) -> float:
        want = {**BASE, **labels}
        hits = [
            v
            for (n, items), v in self.samples.items()
            if n == name and dict(items).items() >= want.items() and "le" not in dict(items)
        ]
        assert len(hits) == 1, (name, labels, hits)
        return hits[0]

    def buckets(self, name: str) -> list[tuple[float, float]]:
        """(le, cumulative count) of a histogram, in increasing ``le``."""
        out = [
            (float(dict(items)["le"]), v)
            for (n, items), v in self.samples.items()
            if n == name + "_bucket"
        ]
        return sorted(out)


def parse(text: str) -> Scrape:
    types: dict[str, str] = {}
    samples: dict[tuple[str, tuple[tuple[str, str], ...]], float] = {}
    for family in text_string_to_metric_families(text):
        types[family.name] = family.type
        for s in family.samples:
            key = (s.name, tuple(sorted(s.labels.items())))
            assert key not in samples, f"duplicate series {key}"
            samples[key] = float(s.value)
    return Scrape(text, types, samples)


def scrape(port: int, host: str = "127.0.0.1") -> Scrape:
    with urllib.request.urlopen(f"http://{host}:{port}/metrics", timeout=10) as resp:
        assert resp.status == 200
        assert resp.headers.get_content_type() == "text/plain"
        return parse(resp.read().decode("utf-8"))


def wait_for(what: str, fn: Callable[[], Any], timeout: float, proc: LiveRun | None = None) -> Any:
    """Poll ``fn`` (OSError counts as not yet) until it returns a truthy value; bounded."""
    deadline = time.monotonic() + timeout
    while True:
        if proc is not None:
            proc.assert_running()
        try:
            got = fn()
        except OSError:
            got = None
        if got:
            return got
        if time.monotonic() > deadline:
            detail = proc.log_tail() if proc is not None else ""
            pytest.fail(f"timed out after {timeout:.0f} s waiting for {what}\n{detail}")
        time.sleep(0.25)


# --------------------------------------------------------------------------------------- processes
def stop_process_group(proc: subprocess.Popen[Any], grace: float) -> None:
    """SIGINT (the CLI's clean shutdown), then SIGKILL of the whole process group."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=grace)
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)  # anything left in the group (Ray's own processes)
    proc.wait(timeout=10)


@dataclass
class LiveRun:
    proc: subprocess.Popen[bytes]
    run_dir: Path
    log_path: Path
    metrics_port: int

    def assert_running(self) -> None:
        assert self.proc.poll() is None, f"trulyppo train exited early:\n{self.log_tail()}"

    def log_tail(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-3000:]
        except OSError:
            return ""

    def records(self) -> list[dict[str, Any]]:
        lines = (self.run_dir / "updates.jsonl").read_text().splitlines()
        out = []
        for line in lines:
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                break  # a line being written
        return out

    def settled(self, s: Scrape) -> bool:
        """Not taken in the middle of the learner's bookkeeping of an update: the gauges are the
        updates.jsonl record of the update the counter counts, and the counters agree."""
        n = s.get("trulyppo_updates_total")
        rec = next((r for r in self.records() if r["update"] == int(n)), None)
        return (
            rec is not None
            and s.get("trulyppo_kl_max") == float(rec["kl_max"])
            and s.get("trulyppo_policy_version") == float(rec["policy_version"])
            and s.get("trulyppo_env_steps_total") == BATCH * n
            and s.get("trulyppo_episode_return_count") == s.get("trulyppo_episodes_total")
        )

    def scrape_after_update(self, after: float = 0.0) -> Scrape:
        """A scrape showing more than ``after`` finished updates (waits, bounded).

        A scrape can land while the learner is between its first and last metric call of an
        update (a fraction of a millisecond every update); such a scrape is retried a few times
        so the value checks compare one update's numbers. A learner whose numbers never agree
        still gets its last scrape checked (and failed) by the caller.
        """

        def ready() -> Scrape | None:
            s = scrape(self.metrics_port)
            return s if s.get("trulyppo_updates_total") > after else None

        result: Scrape = wait_for(f"update > {after:.0f}", ready, UPDATE_TIMEOUT, self)
        for _ in range(10):
            if self.settled(result):
                break
            time.sleep(0.05)
            result = scrape(self.metrics_port)
        return result


def train_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "trulyppo_app.cli", "--log-level", "INFO", "train", *args]


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveRun]:
    """A distributed truly-ppo run on Hopper-v5 that has finished at least one update."""
    tmp = tmp_path_factory.mktemp("live")
    run_dir = tmp / "run"
    log_path = tmp / "train.log"
    metrics_port = free_port()
    cmd = train_cmd(
        "--env", ENV_ID,
        "--surrogate", SURROGATE,
        "--run-id", RUN_ID,
        "--run-dir", str(run_dir),
        "--actors", str(ACTORS),
        "--steps-per-env", str(STEPS_PER_ENV),
        "--minibatches", "8",
        "--total-steps", str(TOTAL_STEPS),
        "--checkpoint-every", "0",
        "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}",
        "--metrics-port", str(metrics_port),
        "--no-progress",
    )  # fmt: skip
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with log_path.open("wb") as log:
        proc = subprocess.Popen(
            cmd,
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=env,
            cwd=tmp,
            start_new_session=True,  # its own process group: teardown reaches Ray's children
        )
    run = LiveRun(proc, run_dir, log_path, metrics_port)
    try:
        wait_for("the metrics endpoint", lambda: scrape(metrics_port), START_TIMEOUT, run)
        wait_for(
            "the first update",
            lambda: scrape(metrics_port).get("trulyppo_updates_total") >= 1,
            START_TIMEOUT,
            run,
        )
        yield run
    finally:
        stop_process_group(proc, grace=30)


# ------------------------------------------------------------------ without the live learner
# These two come first (pytest keeps the file's order): the module's live run only starts with
# the first test that needs it, so they do not compete with it for the machine's two cores.
def test_metrics_port_0_disables_the_endpoint(tmp_path: Path) -> None:
    """--metrics-port 0: the learner trains but listens on no TCP port at all."""
    run_dir = tmp_path / "run"
    log_path = tmp_path / "train.log"
    cmd = train_cmd(
        "--env", ENV_ID,
        "--runtime", "inprocess",
        "--run-dir", str(run_dir),
        "--steps-per-env", "256",
        "--minibatches", "8",
        "--total-steps", str(512 * 2000),
        "--checkpoint-every", "0",
        "--metrics-port", "0",
        "--no-progress",
    )  # fmt: skip
    with log_path.open("wb") as log:
        proc = subprocess.Popen(
            cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            cwd=tmp_path, start_new_session=True,
        )  # fmt: skip
    try:
        updates = run_dir / "updates.jsonl"

        def trained() -> bool:
            assert proc.poll() is None, log_path.read_text()[-3000:]
            return updates.is_file() and updates.read_text().count("\n") >= 2

        wait_for("two updates of the in-process run", trained, START_TIMEOUT)
        assert listening_ports_of(proc.pid) == set()
        assert "metrics on" not in log_path.read_text()
    finally:
        stop_process_group(proc, grace=15)


def test_trulyppo_plot_of_two_real_runs(tmp_path: Path) -> None:
    """Two short real Hopper-v5 runs (ppo, truly-ppo; in-process), plotted through the CLI."""
    procs = []
    runs = []
    for surrogate in ("ppo", "truly-ppo"):
        run_dir = tmp_path / surrogate
        runs.append(run_dir)
        cmd = train_cmd(
            "--env", ENV_ID,
            "--surrogate", surrogate,
            "--runtime", "inprocess",
            "--run-dir", str(run_dir),
            "--steps-per-env", "512",
            "--minibatches", "8",
            "--total-steps", str(1024 * 5),
            "--checkpoint-every", "0",
            "--metrics-port", "0",
            "--no-progress",
        )  # fmt: skip
        procs.append(
            subprocess.Popen(
                cmd,
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                cwd=tmp_path,
                start_new_session=True,
            )
        )
    try:
        for p in procs:
            out, _ = p.communicate(timeout=180)
            assert p.returncode == 0, out.decode(errors="replace")[-3000:]
    finally:
        for p in procs:
            stop_process_group(p, grace=5)
    for run_dir in runs:
        assert (run_dir / "updates.jsonl").read_text().count("\n") == 5
        assert (run_dir / "episodes.jsonl").read_text().count("\n") > 10

    out_png = tmp_path / "figs" / "hopper.png"
    res = subprocess.run(
        [sys.executable, "-m", "trulyppo_app.cli", "plot", *map(str, runs), "--out", str(out_png)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert res.returncode == 0, res.stdout + res.stderr
    assert res.stdout.strip() == (
        f"wrote {out_png} (1800x1000, {len(PANEL_TITLES)} panels, surrogates: ppo, truly-ppo)"
    )
    assert out_png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = mpimg.imread(out_png)
    assert img.shape[:2] == (1000, 1800)
    rgb = img[..., :3]
    cells = panel_cells(rgb)
    assert len(cells) == len(PANEL_TITLES) == 6
    for title, cell in zip(PANEL_TITLES, cells, strict=True):
        non_white = np.any(cell < 0.95, axis=-1).mean()
        assert non_white > 0.03, (title, non_white)
        # each surrogate's colour (tab10 blue: ppo, orange: truly-ppo) is drawn in every panel
        for colour in ((0.122, 0.467, 0.706), (1.0, 0.498, 0.055)):
            n = np.all(np.abs(cell - np.array(colour)) < 0.06, axis=-1).sum()
            assert n > 50, (title, colour, n)
        # an axes frame: a long dark horizontal line (the x axis) in every cell
        dark_rows = (np.all(cell < 0.3, axis=-1).mean(axis=1) > 0.5).sum()
        assert dark_rows >= 1, title


# --------------------------------------------------------------------------------- 1: scrape
def listening_sockets(port: int) -> list[tuple[str, str, int]]:
    """(table, local address hex, inode) of every LISTEN socket on ``port`` (/proc/net/tcp*)."""
    out = []
    for table in ("tcp", "tcp6"):
        with open(f"/proc/net/{table}") as f:
            next(f)
            for line in f:
                cols = line.split()
                addr, port_hex = cols[1].rsplit(":", 1)
                if int(port_hex, 16) == port and cols[3] == "0A":  # 0A = TCP_LISTEN
                    out.append((table, addr, int(cols[9])))
    return out


def socket_inodes(pid: int) -> set[int]:
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if m := re.fullmatch(r"socket:\[(\d+)\]", target):
            inodes.add(int(m.group(1)))
    return inodes


def listening_ports_of(pid: int) -> set[int]:
    """TCP ports ``pid`` itself listens on."""
    mine = socket_inodes(pid)
    ports = set()
    for table in ("tcp", "tcp6"):
        with open(f"/proc/net/{table}") as f:
            next(f)
            for line in f:
                cols = line.split()
                if cols[3] == "0A" and int(cols[9]) in mine:
                    ports.add(int(cols[1].rsplit(":", 1)[1], 16))
    return ports


def test_live_scrape_has_the_whole_contract_with_sane_values(live: LiveRun) -> None:
    first = live.scrape_after_update()
    n1 = first.get("trulyppo_updates_total")
    second = live.scrape_after_update(after=n1)

    # --- every contract name, with its type
    for name in CONTRACT_GAUGES:
        assert second.types.get(name) == "gauge", (name, second.types.get(name))
        assert name in second.names
    for name in CONTRACT_COUNTERS:
        family = name.removesuffix("_total")
        assert second.types.get(family) == "counter", (name, second.types.get(family))
        assert name in second.names
    for name in CONTRACT_HISTOGRAMS:
        assert second.types.get(name) == "histogram", (name, second.types.get(name))
        assert {name + "_bucket", name + "_count"} <= second.names, name
    # ... and every name the code declares is exported too (the docs list them all)
    for name, kind in M.METRIC_TYPES.items():
        family = name.removesuffix("_total") if kind == "counter" else name
        assert second.types.get(family) == kind, (name, kind)

    for s in (first, second):
        check_values(s, live)

    # --- labels: present on every series, bounded, the same set of series in both scrapes
    for s in (first, second):
        for name, items in s.samples:
            labels = dict(items)
            if not name.startswith("trulyppo_"):
                continue
            assert {k: labels.get(k) for k in BASE} == BASE, (name, labels)
            assert set(labels) <= ALLOWED_LABELS, (name, labels)
        reasons = {
            dict(items)["reason"]
            for name, items in s.samples
            if name == "trulyppo_trajectory_chunks_rejected_total"
        }
        assert set(M.REJECTION_REASONS) <= reasons
        assert len(reasons) <= M.MAX_REASONS + 1
        env_reasons = {
            dict(items)["reason"]
            for name, items in s.samples
            if name == "trulyppo_env_errors_total"
        }
        assert env_reasons == {*wire.ENV_ERROR_REASONS, M.OTHER_REASON}  # what actors report
    trulyppo_series = {k for k in first.samples if k[0].startswith("trulyppo_")}
    assert trulyppo_series == {k for k in second.samples if k[0].startswith("trulyppo_")}, (
        "the set of series changed between scrapes (an unbounded label?)"
    )

    # --- counters (and cumulative histograms' counts) never go down; the work ones went up
    monotone = [
        k
        for k in first.samples
        if k[0].endswith("_total")
        or (
            k[0].endswith(("_count", "_bucket"))
            and not k[0].startswith(("trulyppo_ratio_", "trulyppo_kl_"))  # snapshots
        )
    ]
    assert len(monotone) > 50
    for k in monotone:
        assert second.samples[k] >= first.samples[k], (k, first.samples[k], second.samples[k])
    for name in (
        "trulyppo_updates_total",
        "trulyppo_env_steps_total",
        "trulyppo_weights_published_total",
        "trulyppo_update_duration_seconds_count",
        "trulyppo_collect_duration_seconds_count",
    ):
        assert second.get(name) > first.get(name), name
    assert second.get("trulyppo_policy_version") > first.get("trulyppo_policy_version")
    # chunks are counted on arrival, before their update: a scrape can fall between the two,
    # so the chunk counter need not have moved, but it always covers every finished update
    for scrape in (first, second):
        chunks, updates = (
            scrape.get("trulyppo_trajectory_chunks_total"),
            scrape.get("trulyppo_updates_total"),
        )
        assert chunks >= 2 * updates, (chunks, updates)


def check_values(s: Scrape, live: LiveRun) -> None:
    g = s.get
    updates = g("trulyppo_updates_total")
    assert updates >= 1
    # the gauges are the updates.jsonl record of the update the counter counted
    rec = next(r for r in live.records() if r["update"] == int(updates))
    for metric, key in (
        ("trulyppo_ratio_max", "ratio_max"),
        ("trulyppo_kl_max", "kl_max"),
        ("trulyppo_clip_fraction", "clip_fraction"),
        ("trulyppo_policy_entropy", "entropy"),
        ("trulyppo_policy_version", "policy_version"),
    ):
        assert g(metric) == pytest.approx(float(rec[key]), rel=1e-12), (metric, rec)

    assert g("trulyppo_ratio_max") >= 1.0 >= g("trulyppo_ratio_min") > 0.0
    assert g("trulyppo_ratio_min") <= g("trulyppo_ratio_mean") <= g("trulyppo_ratio_max")
    assert 0.0 <= g("trulyppo_kl_mean") <= g("trulyppo_kl_max")
    for fraction in (
        "trulyppo_clip_fraction",
        "trulyppo_trust_region_fraction",
        "trulyppo_not_improved_fraction",
        "trulyppo_surrogate_mask_fraction",
    ):
        assert 0.0 <= g(fraction) <= 1.0, fraction
    assert math.isfinite(g("trulyppo_policy_entropy"))
    assert g("trulyppo_explained_variance") <= 1.0
    assert math.isfinite(g("trulyppo_policy_loss"))
    assert g("trulyppo_value_loss") >= 0.0
    assert math.isnan(g("trulyppo_penalty_beta"))  # only ppo-penalty has a beta
    assert g("trulyppo_policy_version") >= 1
    assert g("trulyppo_actors_alive") == ACTORS
    assert g("trulyppo_env_steps_per_second") > 0
    assert g("trulyppo_transport_degraded") == 0
    assert g("trulyppo_info", version=trulyppo.__version__) == 1

    # counters agree with each other: one batch of BATCH steps and ACTORS chunks per update
    steps = g("trulyppo_env_steps_total")
    assert steps > 0
    assert g("trulyppo_trajectory_chunks_total") >= ACTORS * updates
    assert g("trulyppo_weights_published_total") >= updates
    assert g("trulyppo_episodes_total") > 0  # Hopper's early episodes last ~20 steps
    assert math.isfinite(g("trulyppo_episode_return_mean"))
    assert g("trulyppo_episode_return_count") == g("trulyppo_episodes_total")
    assert steps == BATCH * updates
    assert g("trulyppo_update_duration_seconds_count") >= updates
    assert g("trulyppo_trajectory_chunks_rejected_total", reason="schema") == 0
    assert g("trulyppo_actor_restarts_total") == 0

    # the last update's distributions: cumulative buckets over exactly one batch
    for name, bounds in (("trulyppo_ratio", M.RATIO_BUCKETS), ("trulyppo_kl", M.KL_BUCKETS)):
        buckets = s.buckets(name)
        les = [le for le, _ in buckets]
        assert les == [*bounds, math.inf], name
        counts = [c for _, c in buckets]
        assert all(a <= b for a, b in itertools.pairwise(counts)), (name, counts)
        assert counts[-1] == g(name + "_count") == BATCH, name
        assert g(name + "_sum") > 0
    ratio = dict(s.buckets("trulyppo_ratio"))
    # consistent with the gauges: nothing above ratio_max, nothing below ratio_min
    above = min(b for b in [*M.RATIO_BUCKETS, math.inf] if b >= g("trulyppo_ratio_max"))
    assert ratio[above] == BATCH
    below = [b for b in M.RATIO_BUCKETS if b < g("trulyppo_ratio_min")]
    if below:
        assert ratio[max(below)] == 0
    # inside the clip range [0.8, 1.2]: about 1 - clip_fraction of the batch
    inside = (ratio[1.2] - ratio[0.8]) / BATCH
    assert inside == pytest.approx(1 - g("trulyppo_clip_fraction"), abs=3 / BATCH)
    assert g("trulyppo_ratio_sum") / BATCH == pytest.approx(g("trulyppo_ratio_mean"), rel=1e-5)
    assert g("trulyppo_kl_sum") / BATCH == pytest.approx(g("trulyppo_kl_mean"), rel=1e-5)
    lag = s.buckets("trulyppo_policy_lag")
    assert lag[0] == (0.0, lag[-1][1]), "sync mode: every chunk has policy lag 0"


def test_metrics_bind_loopback_by_default(live: LiveRun) -> None:
    sockets = listening_sockets(live.metrics_port)
    assert sockets, "nothing listens on the metrics port"
    # 0100007F is 127.0.0.1 in /proc/net/tcp's little-endian hex; no IPv6 / wildcard listener
    assert [(t, a) for t, a, _ in sockets] == [("tcp", "0100007F")], sockets
    assert {inode for _, _, inode in sockets} <= socket_inodes(live.proc.pid), (
        "the metrics socket is not the learner process's own"
    )
    # another local address (still loopback, so nothing leaves the machine) is refused
    with pytest.raises(ConnectionRefusedError):
        socket.create_connection(("127.0.0.2", live.metrics_port), timeout=5).close()


def test_the_listening_socket_check_sees_a_real_listener(live: LiveRun) -> None:
    """Positive control for test_metrics_port_0_disables_the_endpoint: the live learner does
    own its metrics listener, so "no listener" there is not a blind check."""
    assert live.metrics_port in listening_ports_of(live.proc.pid)


# ----------------------------------------------------------------------------- 2: prometheus
@pytest.fixture(scope="module")
def prometheus(
    live: LiveRun, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[tuple[int, subprocess.Popen[bytes]]]:
    """A real Prometheus on a free loopback port scraping the live learner every second."""
    if PROMETHEUS is None:
        if in_ci():  # setup-dev.sh provides it: CI fails
            pytest.fail("prometheus not installed in CI (scripts/setup-dev.sh installs it)")
        pytest.skip("prometheus not installed (Debian package `prometheus`)")
    tmp = tmp_path_factory.mktemp("prometheus")
    config = rewritten_config(tmp, f"127.0.0.1:{live.metrics_port}", interval="1s")
    port = free_port()
    log_path = tmp / "prometheus.log"
    with log_path.open("wb") as log:
        proc = subprocess.Popen(
            [
                PROMETHEUS,
                f"--config.file={config}",
                f"--storage.tsdb.path={tmp / 'tsdb'}",
                f"--web.listen-address=127.0.0.1:{port}",
            ],
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
        )
    try:

        def scraped() -> bool:
            assert proc.poll() is None, log_path.read_text()[-3000:]
            up = prom_query(port, 'up{job="trulyppo-learner"} == 1')["data"]["result"]
            kl = prom_query(port, "trulyppo_kl_max")["data"]["result"]
            return bool(up) and bool(kl) and kl[0]["value"][1] != "NaN"

        wait_for("prometheus to scrape the learner", scraped, 60)
        yield port, proc
    finally:
        stop_process_group(proc, grace=20)


def test_prometheus_answers_kl_max_of_the_last_update(
    live: LiveRun, prometheus: tuple[int, subprocess.Popen[bytes]]
) -> None:
    port, _ = prometheus
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/v1/targets", timeout=10) as r:
        targets = json.loads(r.read())["data"]["activeTargets"]
    (learner,) = [t for t in targets if t["labels"]["job"] == "trulyppo-learner"]
    assert learner["health"] == "up", learner
    assert learner["scrapeUrl"] == f"http://127.0.0.1:{live.metrics_port}/metrics"

    # one instant query, so kl_max and the update counter come from the same scrape; a scrape
    # that landed inside the learner's bookkeeping of an update is retried on the next one
    names = "trulyppo_kl_max|trulyppo_updates_total|trulyppo_policy_version"
    for _ in range(3):
        res = prom_query_at(port, f'{{__name__=~"{names}", run_id="{RUN_ID}"}}', time.time())
        assert res["status"] == "success", res
        got = {s["metric"]["__name__"]: s for s in res["data"]["result"]}
        assert set(got) == set(names.split("|")), got
        kl_max = float(got["trulyppo_kl_max"]["value"][1])
        update = int(float(got["trulyppo_updates_total"]["value"][1]))
        rec = next(r for r in live.records() if r["update"] == update)
        if kl_max == float(rec["kl_max"]):
            break
        time.sleep(1.1)  # the next scrape
    for s in got.values():
        assert {k: s["metric"][k] for k in BASE} == BASE
        assert s["metric"]["job"] == "trulyppo-learner"
    # the learner's last update as of that scrape: updates.jsonl's kl_max, to float formatting
    assert kl_max == pytest.approx(float(rec["kl_max"]), rel=1e-12, abs=0)
    assert float(got["trulyppo_policy_version"]["value"][1]) == rec["policy_version"]
    assert kl_max >= 0

    # the alert rules of deploy/prometheus/alerts.yml are loaded and healthy
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/v1/rules", timeout=10) as r:
        groups = json.loads(r.read())["data"]["groups"]
    loaded = {rule["name"]: rule for g in groups for rule in g["rules"]}
    assert set(loaded) >= {r["alert"] for r in alert_rules()}
    for name, rule in loaded.items():
        assert rule["health"] != "err", (name, rule.get("lastError"))


def prom_query_at(port: int, expr: str, at: float) -> dict[str, Any]:
    url = f"http://127.0.0.1:{port}/api/v1/query?" + urllib.parse.urlencode(
        {"query": expr, "time": f"{at:.3f}"}
    )
    with urllib.request.urlopen(url, timeout=10) as resp:
        data: dict[str, Any] = json.loads(resp.read())
    return data


# ------------------------------------------------------------------------------ 3: dashboard
def test_every_dashboard_metric_is_exported_by_the_live_learner(live: LiveRun) -> None:
    assert DASHBOARDS, "no dashboard JSON in deploy/grafana/dashboards"
    exported = live.scrape_after_update().names
    for path in DASHBOARDS:
        dash = json.loads(path.read_text(encoding="utf-8"))
        exprs = all_dashboard_exprs(dash) + variable_queries(dash)
        used = assert_names_exported(exprs, exported, path.name)
        assert len(used) >= 10, (path.name, used)
    # the alert rules, too
    assert_names_exported([r["expr"] for r in alert_rules()], exported, "alerts.yml")


def test_every_dashboard_query_returns_live_data(
    live: LiveRun, prometheus: tuple[int, subprocess.Popen[bytes]]
) -> None:
    """Each dashboard expression, evaluated by the real Prometheus on the live run's series."""
    port, _ = prometheus

    def scrapes() -> int:
        q = f'trulyppo_updates_total{{run_id="{RUN_ID}"}}[30s]'
        result = prom_query(port, q)["data"]["result"]
        return len(result[0]["values"]) if result else 0

    wait_for("a few more scrapes", lambda: scrapes() >= 3, 30)
    for path in DASHBOARDS:
        for expr in all_dashboard_exprs(json.loads(path.read_text(encoding="utf-8"))):
            q = substitute(expr)
            q = re.sub(r"\[(1|5)m\]", "[30s]", q)
            res = prom_query(port, q)
            assert res["status"] == "success", (expr, res)
            if NAME_RE.search(expr):
                assert res["data"]["result"], f"{path.name}: no live data for {expr!r}"
