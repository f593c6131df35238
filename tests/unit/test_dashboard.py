"""deploy/: the Grafana dashboard, provisioning, Prometheus config and alert rules.

Every metric name any PromQL expression uses must be exported by a live LearnerMetrics scrape.
With ``promtool`` / ``prometheus`` installed (Debian package ``prometheus``) the config and rules
are checked, the alerts' firing logic is unit-tested with ``promtool test rules``, and every
dashboard expression is evaluated by a real, short-lived Prometheus scraping a live learner.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import time
import urllib.parse
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from prometheus_client.parser import text_string_to_metric_families
from tests.conftest import find_tool, needs_tool

from trulyppo_learner import metrics as M
from trulyppo_learner.metrics import LearnerMetrics, free_port

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
DASHBOARD = DEPLOY / "grafana" / "dashboards" / "trulyppo.json"
DATASOURCE = DEPLOY / "grafana" / "provisioning" / "datasources" / "prometheus.yml"
PROVIDER = DEPLOY / "grafana" / "provisioning" / "dashboards" / "trulyppo.yml"
PROM_CONFIG = DEPLOY / "prometheus" / "prometheus.yml"
ALERTS = DEPLOY / "prometheus" / "alerts.yml"

NAME_RE = re.compile(r"\btrulyppo_[A-Za-z0-9_]+")
HIST_SUFFIXES = ("_bucket", "_sum", "_count")
BASE = {"run_id": "dash-run", "surrogate": "ppo", "env_id": "Hopper-v5"}
#: values Grafana substitutes for the dashboard's variables, for checking the PromQL elsewhere
GRAFANA_VARS = {
    "$__rate_interval": "1m",
    "$__interval": "15s",
    "$run_id": ".*",
    "$surrogate": ".*",
    "$env_id": ".*",
    "$eps": "0.2",
    "$delta": "0.03",
}
PROMTOOL = find_tool("promtool")
PROMETHEUS = find_tool("prometheus")
needs_promtool = needs_tool("promtool", "validates the alert rules and the dashboard queries")


# --------------------------------------------------------------------------------------- helpers
def feed(m: LearnerMetrics) -> None:
    """One realistic update plus some events, so every series has data."""
    rng = np.random.default_rng(0)
    log_r = rng.normal(0, 0.15, 2048)
    ratio, kl = np.exp(log_r), 0.5 * log_r**2
    record = {
        "update": 1,
        "env_steps": 2048,
        "wall_time": 1.0,
        "sps": 2048.0,
        "ratio_max": float(ratio.max()),
        "ratio_min": float(ratio.min()),
        "ratio_mean": float(ratio.mean()),
        "clip_fraction": float((abs(ratio - 1) >= 0.2).mean()),
        "kl_max": float(kl.max()),
        "kl_mean": float(kl.mean()),
        "trust_region_fraction": float((kl >= 0.03).mean()),
        "not_improved_fraction": 0.01,
        "entropy": 1.4,
        "explained_variance": 0.2,
        "policy_loss": -0.01,
        "value_loss": 1.0,
        "episode_return_mean": 250.0,
        "policy_version": 1,
        "mask_fraction": 0.1,
        "policy_lag_max": 1,
        "policy_lag_mean": 0.5,
    }
    m.observe_update(record, ratio, kl, 0.4, 1.2, np.array([0, 1, 1]))
    m.observe_episodes([120.0, 380.0])
    m.add_env_steps(2048)
    m.chunk_accepted()
    m.chunk_rejected("schema")
    m.set_actors_alive(2)
    m.set_last_chunk_times(time.time() - 1, time.time())


@pytest.fixture(scope="module")
def live() -> Iterator[tuple[LearnerMetrics, int]]:
    m = LearnerMetrics(**BASE)
    port = m.serve("127.0.0.1", free_port())
    feed(m)
    try:
        yield m, port
    finally:
        m.close()


@pytest.fixture(scope="module")
def exported(live: tuple[LearnerMetrics, int]) -> set[str]:
    """Every sample name of a real HTTP scrape (``*_total``, ``*_bucket``, ``*_sum``, ...)."""
    _, port = live
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10) as resp:
        text = resp.read().decode()
    return {s.name for f in text_string_to_metric_families(text) for s in f.samples}


def walk(node: Any) -> Iterator[dict[str, Any]]:
    if isinstance(node, dict):
        yield node
        for v in node.values():
            yield from walk(v)
    elif isinstance(node, list):
        for v in node:
            yield from walk(v)


def dashboard() -> dict[str, Any]:
    with DASHBOARD.open(encoding="utf-8") as f:
        data: dict[str, Any] = json.load(f)
    return data


def panels(dash: dict[str, Any]) -> list[dict[str, Any]]:
    return [p for p in walk(dash.get("panels", [])) if "type" in p and "gridPos" in p]


def panel_exprs(panel: dict[str, Any]) -> list[str]:
    return [t["expr"] for t in panel.get("targets", []) if "expr" in t]


def all_dashboard_exprs(dash: dict[str, Any]) -> list[str]:
    return [n["expr"] for n in walk(dash["panels"]) if isinstance(n.get("expr"), str)]


def variable_queries(dash: dict[str, Any]) -> list[str]:
    out = []
    for var in dash["templating"]["list"]:
        if var.get("type") == "query":
            q = var["query"]
            out.append(q["query"] if isinstance(q, dict) else q)
    return out


def substitute(expr: str) -> str:
    for k in sorted(GRAFANA_VARS, key=len, reverse=True):
        expr = expr.replace(k, GRAFANA_VARS[k])
    assert "$" not in expr, f"unknown Grafana variable in {expr!r}"
    return expr


def base_name(name: str) -> str:
    """The contract name: histogram series lose _bucket/_sum/_count (counters keep _total)."""
    for suffix in HIST_SUFFIXES:
        if name.endswith(suffix) and M.METRIC_TYPES.get(name.removesuffix(suffix)) == "histogram":
            return name.removesuffix(suffix)
    return name


def alert_rules() -> list[dict[str, Any]]:
    with ALERTS.open(encoding="utf-8") as f:
        data = yaml.safe_load(f)
    return [r for g in data["groups"] for r in g["rules"]]


def assert_names_exported(exprs: list[str], exported: set[str], where: str) -> set[str]:
    names: set[str] = set()
    for expr in exprs:
        for name in NAME_RE.findall(expr):
            names.add(name)
            assert base_name(name) in M.METRIC_TYPES, f"{where}: {name} is not a contract name"
            assert name in exported, f"{where}: {name} (in {expr!r}) is not exported by the learner"
    return names


# --------------------------------------------------------------------------------------- dashboard
def test_every_dashboard_metric_is_exported_by_the_learner(exported: set[str]) -> None:
    dash = dashboard()
    exprs = all_dashboard_exprs(dash)
    assert len(exprs) >= 20
    used = assert_names_exported(exprs + variable_queries(dash), exported, "dashboard")
    # the dashboard covers the core diagnostics (not only a few of them)
    for must in (
        M.EPISODE_RETURN_MEAN,
        M.EPISODE_RETURN_HIST + "_bucket",
        M.ENV_STEPS_PER_SECOND,
        M.RATIO_MAX,
        M.RATIO_MIN,
        M.CLIP_FRACTION,
        M.KL_MAX,
        M.KL_MEAN,
        M.TRUST_REGION_FRACTION,
        M.NOT_IMPROVED_FRACTION,
        M.POLICY_ENTROPY,
        M.POLICY_LAG + "_bucket",
        M.CHUNKS_REJECTED_TOTAL,
        M.ACTORS_ALIVE,
        M.UPDATE_DURATION + "_bucket",
        M.COLLECT_DURATION + "_bucket",
    ):
        assert must in used, f"the dashboard does not show {must}"


def test_dashboard_structure() -> None:
    dash = dashboard()
    assert dash["uid"] == "trulyppo"
    assert dash["title"]
    ids = [p["id"] for p in panels(dash)]
    assert len(ids) == len(set(ids)), "duplicate panel ids"
    for p in panels(dash):
        if p["type"] == "row":
            continue
        assert p["datasource"] == {"type": "prometheus", "uid": "prometheus"}, p["title"]
        assert p["targets"], p["title"]
        for t in p["targets"]:
            assert t["datasource"]["uid"] == "prometheus", p["title"]
        g = p["gridPos"]
        assert g["x"] >= 0, p["title"]
        assert g["x"] + g["w"] <= 24, p["title"]

    variables = {v["name"]: v for v in dash["templating"]["list"]}
    for name in ("run_id", "surrogate", "env_id"):
        v = variables[name]
        assert v["type"] == "query"
        q = v["query"]["query"] if isinstance(v["query"], dict) else v["query"]
        assert re.fullmatch(rf"label_values\(trulyppo_[a-z_]+,\s*{name}\)", q), q
        assert v["datasource"]["uid"] == "prometheus"
    assert variables["eps"]["current"]["value"] == "0.2"  # the paper's clip range

    # every expression filters on the three template variables, except constants and time()
    for p in panels(dash):
        for expr in panel_exprs(p):
            if NAME_RE.search(expr):
                for name in ("run_id", "surrogate", "env_id"):
                    assert f'{name}=~"${name}"' in expr, (p["title"], expr)


def find_panel(dash: dict[str, Any], *words: str) -> dict[str, Any]:
    for p in panels(dash):
        title = p.get("title", "").lower()
        if p["type"] != "row" and all(w in title for w in words):
            return p
    raise AssertionError(f"no panel titled with {words}")


def test_dashboard_draws_the_clip_range_and_delta() -> None:
    dash = dashboard()
    ratio = find_panel(dash, "ratio", "max")
    exprs = panel_exprs(ratio)
    assert any(M.RATIO_MAX in e for e in exprs)
    assert any(M.RATIO_MIN in e for e in exprs)
    assert "vector(1 + $eps)" in exprs
    assert "vector(1 - $eps)" in exprs
    assert ratio["fieldConfig"]["defaults"]["custom"]["scaleDistribution"]["type"] == "log"
    kl = find_panel(dash, "kl", "max")
    assert "vector($delta)" in panel_exprs(kl)
    assert any(M.KL_MAX in e for e in panel_exprs(kl))
    assert any(M.TRUST_REGION_FRACTION in e for e in panel_exprs(find_panel(dash, "trust")))
    assert any(M.CLIP_FRACTION in e for e in panel_exprs(find_panel(dash, "clip fraction")))
    lag = find_panel(dash, "policy lag")
    assert lag["type"] == "heatmap"
    assert lag["targets"][0]["format"] == "heatmap"
    assert M.POLICY_LAG + "_bucket" in lag["targets"][0]["expr"]
    rejected = find_panel(dash, "rejected")
    assert any("by (reason)" in e for e in panel_exprs(rejected))


# --------------------------------------------------------------------------------------- grafana
def test_grafana_provisioning_parses() -> None:
    ds = yaml.safe_load(DATASOURCE.read_text())
    assert ds["apiVersion"] == 1
    (prom,) = ds["datasources"]
    assert prom["uid"] == "prometheus"
    assert prom["type"] == "prometheus"
    assert prom["url"] == "http://prometheus:9090"
    prov = yaml.safe_load(PROVIDER.read_text())
    assert prov["apiVersion"] == 1
    (provider,) = prov["providers"]
    assert provider["type"] == "file"
    assert provider["options"]["path"] in ("/var/lib/grafana/dashboards", "/etc/grafana/dashboards")


# --------------------------------------------------------------------------------------- prometheus
def test_prometheus_config_has_the_learner_job() -> None:
    cfg = yaml.safe_load(PROM_CONFIG.read_text())
    jobs = {j["job_name"]: j for j in cfg["scrape_configs"]}
    job = jobs["trulyppo-learner"]
    assert job["static_configs"][0]["targets"] == ["learner:9464"]
    assert job.get("scrape_interval", cfg["global"]["scrape_interval"]) == "5s"
    assert cfg["rule_files"] == ["alerts.yml"]
    assert (PROM_CONFIG.parent / cfg["rule_files"][0]).is_file()
    assert M.DEFAULT_PORT == 9464


def test_alert_rules_use_only_exported_names(exported: set[str]) -> None:
    rules = alert_rules()
    names = {r["alert"] for r in rules}
    assert names >= {
        "TrulyppoStuck",
        "TrulyppoNoActors",
        "TrulyppoRejectedChunks",
        "TrulyppoRatioExplosion",
        "TrulyppoTransportDegraded",
    }
    assert_names_exported([r["expr"] for r in rules], exported, "alerts.yml")
    for r in rules:
        assert r["annotations"]["summary"], r["alert"]
        assert r["labels"]["severity"] in ("critical", "warning", "info"), r["alert"]


def rewritten_config(tmp_path: Path, target: str, interval: str = "5s") -> Path:
    """prometheus.yml with the learner target pointed at ``target`` (and alerts.yml beside it)."""
    cfg = yaml.safe_load(PROM_CONFIG.read_text())
    cfg["global"]["scrape_interval"] = interval
    for job in cfg["scrape_configs"]:
        if job["job_name"] == "trulyppo-learner":
            job["static_configs"][0]["targets"] = [target]
            job["scrape_interval"] = interval
    out = tmp_path / "prometheus.yml"
    out.write_text(yaml.safe_dump(cfg))
    shutil.copy(ALERTS, tmp_path / "alerts.yml")
    return out


def promtool(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    assert PROMTOOL is not None
    return subprocess.run(
        [PROMTOOL, *args], capture_output=True, text=True, timeout=60, cwd=cwd, check=False
    )


@needs_promtool
def test_promtool_check_config_and_rules(tmp_path: Path) -> None:
    res = promtool("check", "config", str(PROM_CONFIG))
    assert res.returncode == 0, res.stdout + res.stderr
    res = promtool("check", "rules", str(ALERTS))
    assert res.returncode == 0, res.stdout + res.stderr
    # the config as the tests rewrite it, too
    res = promtool("check", "config", str(rewritten_config(tmp_path, "127.0.0.1:9464")))
    assert res.returncode == 0, res.stdout + res.stderr


@needs_promtool
def test_every_dashboard_expression_is_valid_promql(tmp_path: Path) -> None:
    """promtool parses each expression (Grafana variables substituted) as a recording rule."""
    exprs = all_dashboard_exprs(dashboard())
    rules = [{"record": f"dashboard:expr_{i}", "expr": substitute(e)} for i, e in enumerate(exprs)]
    path = tmp_path / "dashboard_rules.yml"
    path.write_text(yaml.safe_dump({"groups": [{"name": "dashboard", "rules": rules}]}))
    res = promtool("check", "rules", str(path))
    assert res.returncode == 0, res.stdout + res.stderr


LBL = 'run_id="r1",surrogate="ppo",env_id="Hopper-v5"'
ALERT_LABELS = {"run_id": "r1", "surrogate": "ppo", "env_id": "Hopper-v5"}


@needs_promtool
def test_alerts_fire_when_they_should(tmp_path: Path) -> None:
    """``promtool test rules`` on synthetic series (annotations stripped: only the logic)."""
    groups = yaml.safe_load(ALERTS.read_text())
    severity = {r["alert"]: r["labels"]["severity"] for r in alert_rules()}
    for g in groups["groups"]:
        for r in g["rules"]:
            r.pop("annotations", None)
    (tmp_path / "alerts.yml").write_text(yaml.safe_dump(groups))

    def fired(alert: str, **extra: str) -> dict[str, Any]:
        return {"exp_labels": {**ALERT_LABELS, **extra, "severity": severity[alert]}}

    tests = [
        {  # stuck: last update at t=0, so time() - ts passes 600 s at 10 min, plus `for: 1m`
            "interval": "1m",
            "input_series": [
                {"series": f"trulyppo_last_update_timestamp_seconds{{{LBL}}}", "values": "0x30"},
                {
                    "series": 'trulyppo_last_update_timestamp_seconds{run_id="ok",'
                    'surrogate="ppo",env_id="Hopper-v5"}',
                    "values": "0+60x30",  # updates every minute: healthy
                },
            ],
            "alert_rule_test": [
                {"eval_time": "5m", "alertname": "TrulyppoStuck", "exp_alerts": []},
                {
                    "eval_time": "15m",
                    "alertname": "TrulyppoStuck",
                    "exp_alerts": [fired("TrulyppoStuck")],
                },
            ],
        },
        {
            "interval": "1m",
            "input_series": [{"series": f"trulyppo_actors_alive{{{LBL}}}", "values": "4 4 0x10"}],
            "alert_rule_test": [
                {"eval_time": "1m", "alertname": "TrulyppoNoActors", "exp_alerts": []},
                {"eval_time": "3m", "alertname": "TrulyppoNoActors", "exp_alerts": []},
                {
                    "eval_time": "6m",
                    "alertname": "TrulyppoNoActors",
                    "exp_alerts": [fired("TrulyppoNoActors")],
                },
            ],
        },
        {
            "interval": "1m",
            "input_series": [
                {  # 1 rejection per second with reason schema: fires
                    "series": f'trulyppo_trajectory_chunks_rejected_total{{{LBL},reason="schema"}}',
                    "values": "0+60x20",
                },
                {  # one per minute: background noise, does not fire
                    "series": "trulyppo_trajectory_chunks_rejected_total"
                    f'{{{LBL},reason="malformed"}}',
                    "values": "0+1x20",
                },
            ],
            "alert_rule_test": [
                {
                    "eval_time": "15m",
                    "alertname": "TrulyppoRejectedChunks",
                    "exp_alerts": [fired("TrulyppoRejectedChunks", reason="schema")],
                }
            ],
        },
        {
            "interval": "1m",
            "input_series": [
                {"series": f"trulyppo_ratio_max{{{LBL}}}", "values": "5x20"},
                {
                    "series": 'trulyppo_ratio_max{run_id="rb",surrogate="ppo-rb",'
                    'env_id="Hopper-v5"}',
                    "values": "1.6x20",
                },
            ],
            "alert_rule_test": [
                {"eval_time": "5m", "alertname": "TrulyppoRatioExplosion", "exp_alerts": []},
                {
                    "eval_time": "15m",
                    "alertname": "TrulyppoRatioExplosion",
                    "exp_alerts": [fired("TrulyppoRatioExplosion")],
                },
            ],
        },
        {
            "interval": "1m",
            "input_series": [
                {"series": f"trulyppo_transport_degraded{{{LBL}}}", "values": "0 0 1x10"}
            ],
            "alert_rule_test": [
                {"eval_time": "2m", "alertname": "TrulyppoTransportDegraded", "exp_alerts": []},
                {
                    "eval_time": "5m",
                    "alertname": "TrulyppoTransportDegraded",
                    "exp_alerts": [fired("TrulyppoTransportDegraded")],
                },
            ],
        },
    ]
    spec = {"rule_files": ["alerts.yml"], "evaluation_interval": "1m", "tests": tests}
    (tmp_path / "alerts_test.yml").write_text(yaml.safe_dump(spec, sort_keys=False))
    res = promtool("test", "rules", "alerts_test.yml", cwd=tmp_path)
    assert res.returncode == 0, res.stdout + res.stderr


# --------------------------------------------------------------------------------------- live
def prom_query(port: int, expr: str) -> dict[str, Any]:
    url = f"http://127.0.0.1:{port}/api/v1/query?" + urllib.parse.urlencode({"query": expr})
    with urllib.request.urlopen(url, timeout=10) as resp:
        data: dict[str, Any] = json.loads(resp.read())
    return data


@pytest.mark.integration
@needs_tool("prometheus", "a real Prometheus scrapes the learner")
def test_a_real_prometheus_scrapes_the_learner_and_evaluates_the_dashboard(
    live: tuple[LearnerMetrics, int], tmp_path: Path
) -> None:
    """A short-lived Prometheus scrapes a live learner; every dashboard query evaluates."""
    assert PROMETHEUS is not None
    _, learner_port = live
    config = rewritten_config(tmp_path, f"127.0.0.1:{learner_port}", interval="1s")
    port = free_port()
    proc = subprocess.Popen(
        [
            PROMETHEUS,
            f"--config.file={config}",
            f"--storage.tsdb.path={tmp_path / 'tsdb'}",
            f"--web.listen-address=127.0.0.1:{port}",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 60
        up: list[Any] = []
        while time.monotonic() < deadline:
            assert proc.poll() is None, f"prometheus exited: {proc.stderr and proc.stderr.read()}"
            try:
                up = prom_query(port, 'up{job="trulyppo-learner"} == 1')["data"]["result"]
                got = prom_query(port, "trulyppo_ratio_bucket")["data"]["result"]
                if up and got:
                    break
            except OSError:
                pass
            time.sleep(0.5)
        assert up, "prometheus never scraped the learner"
        time.sleep(2.5)  # a few more scrapes, so rate() windows have >= 2 points

        dash = dashboard()
        for expr in all_dashboard_exprs(dash):
            q = substitute(expr).replace("[1m]", "[30s]").replace("[5m]", "[30s]")
            res = prom_query(port, q)
            assert res["status"] == "success", (expr, res)
            if NAME_RE.search(expr) and not re.search(r"\b(rate|increase)\(", expr):
                assert res["data"]["result"], f"no data for {expr!r}"
        for q in ("trulyppo_info", "trulyppo_ratio_max", "trulyppo_actors_alive"):
            (series,) = prom_query(port, q)["data"]["result"]
            assert {k: series["metric"][k] for k in BASE} == BASE
        # the alert rules were loaded by the real server
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/v1/rules", timeout=10) as r:
            loaded = json.loads(r.read())["data"]["groups"]
        assert {rule["name"] for g in loaded for rule in g["rules"]} >= {
            "TrulyppoStuck",
            "TrulyppoNoActors",
        }
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


def test_docs_describe_every_contract_name() -> None:
    doc = (ROOT / "docs" / "metrics.md").read_text(encoding="utf-8")
    documented = set(NAME_RE.findall(doc))
    missing = sorted(set(M.METRIC_TYPES) - documented)
    assert not missing, f"docs/metrics.md does not describe {missing}"
    for alert in ("TrulyppoStuck", "TrulyppoNoActors", "TrulyppoRatioExplosion"):
        assert alert in doc
