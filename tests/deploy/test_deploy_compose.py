"""docker-compose.yml, .env.example, the Dockerfile and .dockerignore, checked without Docker.

Every command a service runs is parsed by the real parser of the program it starts
(``trulyppo_app.cli.build_parser``, Ray's click CLI, zenohd's flags applied to a real
``zenoh.Config``), with ``${VAR:-default}`` resolved from .env.example.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path
from typing import Any

import click
import pytest
import yaml

from tests.conftest import find_tool
from tests.deploy._compose import (
    COMPOSE_FILE,
    DOCKERFILE,
    ENV_EXAMPLE,
    ROOT,
    MissingVariable,
    build_args,
    command_of,
    context_files,
    dockerfile_instructions,
    dockerignore_rules,
    flag_value,
    host_path_of,
    image_tag,
    included_in_context,
    interpolate_tree,
    is_trulyppo_image,
    load_compose,
    load_compose_raw,
    mounts_of,
    project_version,
    published_ports,
    pyproject_pins,
    read_env_file,
    run_commands,
    variables_in,
    walk_strings,
    zenohd_config,
)

#: the one-shot services; everything else runs until stopped and has a healthcheck
ONE_SHOT = {"learner-job", "volumes-init", "preflight"}
#: (service, container port) pairs that may be published on the host, and only on loopback
PUBLISHED = {("grafana", 3000), ("prometheus", 9090), ("ray-head", 8265)}
ZENOH_CREDENTIALS = (
    "TRULYPPO_ZENOH_USER",
    "TRULYPPO_ZENOH_PASSWORD",
    "TRULYPPO_ZENOH_ACTOR_USER",
    "TRULYPPO_ZENOH_ACTOR_PASSWORD",
)
SECRETS = ("RAY_AUTH_TOKEN", *ZENOH_CREDENTIALS)


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    return load_compose()


@pytest.fixture(scope="module")
def services(compose: dict[str, Any]) -> dict[str, Any]:
    svcs: dict[str, Any] = compose["services"]
    return svcs


def ray_cli() -> click.Group:
    from ray.scripts.scripts import cli

    return cli


def parse_ray(argv: list[str]) -> tuple[str, dict[str, Any]]:
    """Parse ``ray <cmd> [<sub>] ...`` with Ray's own click CLI (no side effects): returns the
    command path and its parameters; unknown flags or bad values raise click.UsageError."""
    assert argv[0] == "ray", argv
    group: click.Command = ray_cli()
    path, rest = [], argv[1:]
    while isinstance(group, click.Group):
        ctx = click.Context(group, info_name=" ".join(["ray", *path]))
        name, rest = rest[0], rest[1:]
        cmd = group.get_command(ctx, name)
        assert cmd is not None, f"ray has no command {' '.join([*path, name])!r}"
        path.append(name)
        group = cmd
    ctx = group.make_context(" ".join(["ray", *path]), list(rest))
    return " ".join(path), dict(ctx.params)


def parse_trulyppo(argv: list[str]) -> Any:
    from trulyppo_app.cli import build_parser

    assert argv[0] == "trulyppo", argv
    return build_parser().parse_args(argv[1:])


def submitted_entrypoint(services: dict[str, Any]) -> list[str]:
    cmd = command_of(services["learner-job"])
    path, params = parse_ray(cmd)
    assert path == "job submit"
    return list(params["entrypoint"])


# ------------------------------------------------------------------------------- variables
def test_every_variable_is_documented_in_env_example() -> None:
    raw = load_compose_raw()
    env = read_env_file()
    uses = [u for s in walk_strings(raw) for u in variables_in(s)]
    assert uses, "docker-compose.yml uses no variables?"
    defaults: dict[str, set[str]] = {}
    for u in uses:
        assert u.name in env, f"${{{u.name}}} is used by docker-compose.yml but not in .env.example"
        if u.op in (":-", "-"):
            defaults.setdefault(u.name, set()).add(u.arg)
            # the example documents the same value the file falls back to
            assert env[u.name] == u.arg, (u.name, env[u.name], u.arg)
    for name, values in defaults.items():
        assert len(values) == 1, f"${{{name}}} has different defaults: {sorted(values)}"
    # secrets have no default: compose refuses to start without them
    for name in SECRETS:
        ops = {u.op for u in uses if u.name == name}
        assert ops == {":?"}, (name, ops)
    for name in (
        "RAY_AUTH_TOKEN",
        "TRULYPPO_ZENOH_PASSWORD",
        "TRULYPPO_ZENOH_ACTOR_PASSWORD",
        "GRAFANA_ADMIN_PASSWORD",
    ):
        assert env[name] == "change-me", f".env.example must not ship a real {name}"
    # with the secrets missing, interpolation fails (as `docker compose up` would)
    with pytest.raises(MissingVariable):
        interpolate_tree(raw, {k: v for k, v in env.items() if k != "RAY_AUTH_TOKEN"})


def test_env_file_is_ignored_by_git_and_docker() -> None:
    gitignore = (ROOT / ".gitignore").read_text().splitlines()
    assert ".env" in [line.strip() for line in gitignore]
    if shutil.which("git") and (ROOT / ".git").exists():
        res = subprocess.run(
            ["git", "check-ignore", "-q", ".env"], cwd=ROOT, capture_output=True, timeout=30
        )
        assert res.returncode == 0, "git does not ignore .env"
        tracked = subprocess.run(
            ["git", "ls-files", "--", ".env"], cwd=ROOT, capture_output=True, text=True, timeout=30
        )
        assert tracked.stdout.strip() == "", ".env is committed"
    assert not included_in_context(".env", dockerignore_rules()), ".env would enter the image"
    assert not included_in_context(".git/config", dockerignore_rules())


# ------------------------------------------------------------------------------- files
def test_build_contexts_dockerfiles_configs_and_volume_sources_exist(
    compose: dict[str, Any], services: dict[str, Any]
) -> None:
    base = COMPOSE_FILE.parent
    named = set(compose.get("volumes") or {})
    used_named: set[str] = set()
    for name, svc in services.items():
        build = svc.get("build")
        if build is not None:
            ctx = base / (build if isinstance(build, str) else build.get("context", "."))
            assert ctx.is_dir(), f"{name}: build context {ctx} missing"
            dockerfile = "Dockerfile" if isinstance(build, str) else build["dockerfile"]
            assert (ctx / dockerfile).is_file(), f"{name}: {dockerfile} missing"
        for m in mounts_of(svc):
            if m.kind == "bind":
                src = (base / m.source).resolve()
                assert src.exists(), f"{name}: bind source {m.source} missing"
                assert src.is_relative_to(ROOT / "deploy"), f"{name}: mounts {m.source}"
                assert m.read_only, f"{name}: {m.source} should be mounted read-only"
            else:
                assert m.source in named, f"{name}: volume {m.source} not declared"
                used_named.add(m.source)
        for c in svc.get("configs", []):
            src = c if isinstance(c, str) else c["source"]
            assert src in (compose.get("configs") or {}), f"{name}: config {src} not declared"
    assert used_named == named, f"declared but unused volumes: {named - used_named}"
    assert {"runs", "checkpoints"} <= named
    for name, cfg in (compose.get("configs") or {}).items():
        if "file" in cfg:
            assert (base / cfg["file"]).is_file(), f"config {name}: {cfg['file']} missing"
        else:
            assert "content" in cfg, name


def test_checkpoints_volume_sits_in_the_run_directory(services: dict[str, Any]) -> None:
    """The learner writes RUN_DIR/checkpoints; the `checkpoints` volume must be exactly there,
    and the init job must have created RUN_DIR (so Docker does not make it root's)."""
    run_dir = flag_value(submitted_entrypoint(services), "--run-dir")
    assert run_dir is not None
    mounts = {m.source: m.target for m in mounts_of(services["learner"])}
    assert mounts["checkpoints"] == run_dir + "/checkpoints"
    assert run_dir.startswith(mounts["runs"] + "/")
    init = command_of(services["volumes-init"])
    assert init[:2] == ["install", "-d"]
    assert run_dir in init
    init_mounts = {m.source: m.target for m in mounts_of(services["volumes-init"])}
    assert init_mounts["runs"] == mounts["runs"]
    assert init_mounts["checkpoints"] in init


# ------------------------------------------------------------------------------- ports
def test_only_grafana_prometheus_and_ray_dashboard_are_published_on_loopback(
    services: dict[str, Any],
) -> None:
    seen = set()
    for name, svc in services.items():
        for p in published_ports(svc):
            assert p.host_ip == "127.0.0.1", f"{name}: port {p} is not bound to 127.0.0.1"
            assert p.host_port, f"{name}: {p} has a random host port"
            seen.add((name, p.container_port))
        assert svc.get("network_mode") in (None, "none"), f"{name}: network_mode host?"
    assert seen == PUBLISHED


# ------------------------------------------------------------------------------- images
def test_images_are_pinned(services: dict[str, Any]) -> None:
    pins = pyproject_pins()
    for name, svc in services.items():
        ref = svc.get("image")
        assert ref, f"{name} has no image"
        _, tag, digest = image_tag(ref)
        assert digest or (tag and tag != "latest"), f"{name}: {ref} is not pinned"
        assert tag is None or re.search(r"\d", tag), f"{name}: tag {tag!r} is not a version"
    _, zenoh_tag, _ = image_tag(services["zenoh"]["image"])
    assert image_tag(services["zenoh"]["image"])[0] == "eclipse/zenoh"
    assert zenoh_tag == pins["eclipse-zenoh"], "router image and eclipse-zenoh differ"
    trulyppo = {svc["image"] for svc in services.values() if is_trulyppo_image(svc)}
    assert trulyppo == {f"trulyppo:{project_version()}"}
    # the Dockerfile's base: exact patch version of the interpreter the project targets
    base = build_args(dockerfile_instructions())["PYTHON_IMAGE"]
    assert re.fullmatch(r"python:3\.11\.\d+-slim-bookworm(@sha256:[0-9a-f]{64})?", base), base
    for ins in dockerfile_instructions():
        if ins.op == "FROM":
            assert "latest" not in ins.args, ins.args


# ------------------------------------------------------------------------------- commands
def test_ray_node_commands_parse_with_rays_cli(services: dict[str, Any]) -> None:
    head_path, head = parse_ray(command_of(services["ray-head"]))
    assert head_path == "start"
    assert head["head"]
    assert head["block"]
    assert head["num_cpus"] == 0, "actors must not land on the head"
    gcs_port = head["port"]
    for name in ("ray-worker", "learner"):
        path, params = parse_ray(command_of(services[name]))
        assert path == "start", name
        assert not params["head"], name
        assert params["block"], name
        assert params["address"] == f"ray-head:{gcs_port}", name
    worker = parse_ray(command_of(services["ray-worker"]))[1]
    assert "learner" not in json.loads(worker["resources"] or "{}")
    assert worker["num_cpus"] >= 1
    learner = parse_ray(command_of(services["learner"]))[1]
    assert json.loads(learner["resources"]) == {"learner": 1}
    # every node's healthcheck is a real Ray command against the head
    for name in ("ray-head", "ray-worker", "learner"):
        test = services[name]["healthcheck"]["test"]
        assert test[0] == "CMD", name
        path, params = parse_ray(test[1:])
        assert path == "health-check"
        host = "127.0.0.1" if name == "ray-head" else "ray-head"
        assert params["address"] == f"{host}:{gcs_port}", name


def test_the_learner_is_submitted_to_the_learner_node_as_a_ray_job(
    services: dict[str, Any],
) -> None:
    path, job = parse_ray(command_of(services["learner-job"]))
    assert path == "job submit"
    head = parse_ray(command_of(services["ray-head"]))[1]
    assert job["address"] == f"http://ray-head:{head['dashboard_port']}"
    learner = parse_ray(command_of(services["learner"]))[1]
    # the driver needs the resource only the learner node has, and fits in its CPUs
    assert json.loads(job["entrypoint_resources"]) == json.loads(learner["resources"])
    assert 0 < job["entrypoint_num_cpus"] <= learner["num_cpus"]
    entry = list(job["entrypoint"])
    # Ray runs the entrypoint through a shell: every token must survive that unchanged
    for tok in entry:
        assert shlex.quote(tok) == tok, f"entrypoint token {tok!r} needs shell quoting"
    args = parse_trulyppo(entry)
    assert args.command == "train"
    assert args.ray_address == "auto"
    assert args.zenoh_connect == ["tcp/zenoh:7447"]
    assert args.metrics_host == "0.0.0.0"
    assert args.metrics_port == 9464


def test_the_submitted_run_has_the_papers_defaults_and_follows_env_vars(
    services: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    from trulyppo_app.cli import config_from_args

    for var in [v for v in os.environ if v.startswith("TRULYPPO_")]:
        monkeypatch.delenv(var)
    env = read_env_file()
    # no .env at all (only the secrets): compose's own defaults are the paper's setting
    bare = load_compose_raw()
    secrets_only = {k: env[k] for k in (*SECRETS, "GRAFANA_ADMIN_PASSWORD")}
    cfg = config_from_args(
        parse_trulyppo(submitted_entrypoint(interpolate_tree(bare, secrets_only)["services"]))
    )
    assert (cfg.env_id, cfg.surrogate, cfg.total_steps) == ("Hopper-v5", "truly-ppo", 1_000_000)
    assert (cfg.actors, cfg.batch_size, cfg.mode) == (2, 2048, "sync")
    # the variables steer the run
    over = {
        **env,
        "TRULYPPO_ENV": "Walker2d-v5",
        "TRULYPPO_SURROGATE": "ppo",
        "TRULYPPO_TOTAL_STEPS": "4096",
        "TRULYPPO_ACTORS": "4",
        "TRULYPPO_RUN_ID": "w2d-ppo",
    }
    entry = submitted_entrypoint(interpolate_tree(bare, over)["services"])
    args = parse_trulyppo(entry)
    cfg = config_from_args(args)
    assert (cfg.env_id, cfg.surrogate, cfg.total_steps, cfg.actors) == (
        "Walker2d-v5",
        "ppo",
        4096,
        4,
    )
    assert args.run_id == "w2d-ppo"
    assert str(args.run_dir) == "/data/runs/w2d-ppo"


def test_the_router_command_builds_a_valid_zenoh_router_config(
    services: dict[str, Any], tmp_path: Path
) -> None:
    svc = services["zenoh"]
    assert svc["image"].startswith("eclipse/zenoh:")
    users = tmp_path / "users.txt"
    users.write_text("u:p\n")
    targets = {c["target"]: str(users) for c in svc["configs"]}
    config = zenohd_config(svc, targets)  # zenoh itself validates every key and value
    get = lambda key: json.loads(config.get_json(key))  # noqa: E731
    assert get("mode") == "router"
    assert get("listen/endpoints") in (["tcp/0.0.0.0:7447"], {"router": ["tcp/0.0.0.0:7447"]})
    assert get("scouting/multicast/enabled") is False
    assert get("adminspace/permissions") == {"read": False, "write": False}
    assert get("transport/auth/usrpwd/dictionary_file") == str(users)
    # the learner (and through it the actors) connect to this router by service name
    entry = parse_trulyppo(submitted_entrypoint(services))
    assert entry.zenoh_connect == ["tcp/zenoh:7447"]
    # the credentials the router accepts are the ones the learner node presents: its own and
    # the actors' (which it hands to the Ray actors)
    (config_name,) = [c["source"] for c in svc["configs"]]
    content = load_compose()["configs"][config_name]["content"]
    env = read_env_file()
    assert content.splitlines() == [
        f"{env['TRULYPPO_ZENOH_USER']}:{env['TRULYPPO_ZENOH_PASSWORD']}",
        f"{env['TRULYPPO_ZENOH_ACTOR_USER']}:{env['TRULYPPO_ZENOH_ACTOR_PASSWORD']}",
    ]
    lenv = services["learner"]["environment"]
    for name in ZENOH_CREDENTIALS:
        assert lenv[name] == env[name], name
    # and their user names are the subjects the router's access control knows, by role
    if get("access_control/enabled"):
        subjects = {s["id"]: s.get("usernames", []) for s in get("access_control/subjects")}
        policies = {p["id"]: set(p["subjects"]) for p in get("access_control/policies")}
        by_user = {u: sid for sid, users in subjects.items() for u in users}
        learner_subject = by_user[env["TRULYPPO_ZENOH_USER"]]
        actor_subject = by_user[env["TRULYPPO_ZENOH_ACTOR_USER"]]
        assert learner_subject != actor_subject
        for sid in (learner_subject, actor_subject):
            assert any(sid in subs for subs in policies.values()), f"no ACL policy for {sid}"


def test_every_ray_process_has_the_token(services: dict[str, Any]) -> None:
    token = read_env_file()["RAY_AUTH_TOKEN"]
    for name, svc in services.items():
        if is_trulyppo_image(svc) and name not in ("volumes-init", "preflight"):
            env = svc.get("environment") or {}
            assert env.get("RAY_AUTH_MODE") == "token", name
            assert env.get("RAY_AUTH_TOKEN") == token, name
        elif name == "preflight":  # it checks the token, and has no network to use it on
            assert svc["environment"]["RAY_AUTH_TOKEN"] == token
            assert svc.get("network_mode") == "none"
        else:
            assert "RAY_AUTH_TOKEN" not in (svc.get("environment") or {}), name


def test_every_command_resolves_to_a_real_entry_point(services: dict[str, Any]) -> None:
    """Each service's command is parsed by the program it starts."""
    for name, svc in services.items():
        if is_trulyppo_image(svc):
            cmd = command_of(svc)
            assert cmd[0] in ("ray", "trulyppo", "install"), (name, cmd[0])
            if cmd[0] == "ray":
                parse_ray(cmd)
            elif cmd[0] == "trulyppo":
                parse_trulyppo(cmd)
        elif name == "zenoh":
            zenohd_config(svc, {c["target"]: str(COMPOSE_FILE) for c in svc["configs"]})
        elif name == "prometheus":
            cmd = command_of(svc)
            assert all(c.startswith("--") for c in cmd)
            prom = find_tool("prometheus")
            if prom:  # the flags exist in (this machine's) Prometheus
                res = subprocess.run([prom, "--help"], capture_output=True, text=True, timeout=30)
                help_text = res.stdout + res.stderr
                for c in cmd:
                    assert c.split("=")[0] in help_text, c
        elif name == "grafana":
            assert "command" not in svc
        elif name == "alertmanager":
            cmd = command_of(svc)
            assert all(c.startswith("--") for c in cmd)
            assert "--config.file=/etc/alertmanager/alertmanager.yml" in cmd
        else:
            raise AssertionError(f"no check for service {name}")


def test_services_run_as_non_root(services: dict[str, Any]) -> None:
    """The trulyppo image's USER is non-root (Dockerfile test); only the one-shot volumes-init
    overrides it (to chown the run directory), and the router leaves its image's root."""
    for name, svc in services.items():
        user = str(svc.get("user", ""))
        if name == "volumes-init":
            assert user == "0:0"
            assert svc.get("network_mode") == "none", "the root one-shot needs no network"
        elif name == "alertmanager":
            assert not user  # the image runs as nobody
        elif is_trulyppo_image(svc):
            assert not user, f"{name} overrides the image's non-root user"
        elif name == "zenoh":
            assert user.split(":")[0] not in ("", "0", "root"), user


def test_long_running_services_have_healthchecks_and_one_shots_do_not_restart(
    services: dict[str, Any],
) -> None:
    for name, svc in services.items():
        if name in ONE_SHOT:
            assert svc.get("restart") == "no", name
        else:
            hc = svc.get("healthcheck")
            assert hc, f"{name} has no healthcheck"
            assert hc["test"][0] in ("CMD", "CMD-SHELL"), name
            assert svc.get("restart") == "unless-stopped", name
    deps = services["learner-job"]["depends_on"]
    for dep in ("ray-head", "learner", "ray-worker", "zenoh"):
        assert deps[dep]["condition"] == "service_healthy", dep
    assert services["learner"]["depends_on"]["volumes-init"]["condition"] == (
        "service_completed_successfully"
    )


# ------------------------------------------------------------------------ monitoring wiring
def test_prometheus_and_grafana_are_wired_to_the_learner_and_each_other(
    services: dict[str, Any],
) -> None:
    prom = services["prometheus"]
    cmd = command_of(prom)
    config_file = flag_value(cmd, "--config.file")
    assert config_file is not None
    host_cfg = host_path_of(prom, config_file)
    assert host_cfg == ROOT / "deploy" / "prometheus" / "prometheus.yml"
    cfg = yaml.safe_load(host_cfg.read_text())
    for rule_file in cfg.get("rule_files", []):
        assert (host_cfg.parent / rule_file).is_file(), rule_file
    (job,) = [j for j in cfg["scrape_configs"] if j["job_name"] == "trulyppo-learner"]
    (target,) = job["static_configs"][0]["targets"]
    host, port = target.rsplit(":", 1)
    # the target is the learner node (its hostname), where the job's driver serves /metrics
    assert host == "learner"
    assert host in services
    assert services["learner"]["hostname"] == host
    entry = parse_trulyppo(submitted_entrypoint(services))
    assert int(port) == entry.metrics_port
    assert str(entry.metrics_port) in [str(p) for p in services["learner"]["expose"]]
    listen = flag_value(cmd, "--web.listen-address")
    assert listen is not None
    prom_port = int(listen.rsplit(":", 1)[1])

    graf = services["grafana"]
    gdir = ROOT / "deploy" / "grafana"
    assert host_path_of(graf, "/etc/grafana/provisioning") == gdir / "provisioning"
    ds = yaml.safe_load((gdir / "provisioning" / "datasources" / "prometheus.yml").read_text())
    assert ds["datasources"][0]["url"] == f"http://prometheus:{prom_port}"
    prov = yaml.safe_load((gdir / "provisioning" / "dashboards" / "trulyppo.yml").read_text())
    dash_path = prov["providers"][0]["options"]["path"]
    assert host_path_of(graf, dash_path) == gdir / "dashboards"
    env = graf["environment"]
    assert env["GF_AUTH_ANONYMOUS_ENABLED"] == "true"
    assert env["GF_AUTH_ANONYMOUS_ORG_ROLE"] == "Viewer"
    assert env["GF_USERS_ALLOW_SIGN_UP"] == "false"
    home = env["GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH"]
    assert host_path_of(graf, home) == gdir / "dashboards" / "trulyppo.json"


def test_the_provisioned_dashboards_query_only_exported_names() -> None:
    """Every dashboard Grafana is given (the mounted directory) uses names a live learner
    exports (the helpers of tests/unit/test_dashboard.py, on the files compose mounts)."""
    from tests.unit import test_dashboard as td
    from trulyppo_learner.metrics import LearnerMetrics, free_port

    graf = load_compose()["services"]["grafana"]
    dash_dir = host_path_of(graf, "/var/lib/grafana/dashboards")
    assert dash_dir is not None
    files = sorted(dash_dir.glob("*.json"))
    assert files
    m = LearnerMetrics(**td.BASE)
    port = m.serve("127.0.0.1", free_port())
    try:
        td.feed(m)
        import urllib.request

        from prometheus_client.parser import text_string_to_metric_families

        with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10) as r:
            text = r.read().decode()
        exported = {s.name for f in text_string_to_metric_families(text) for s in f.samples}
    finally:
        m.close()
    for path in files:
        dash = json.loads(path.read_text())
        exprs = td.all_dashboard_exprs(dash) + td.variable_queries(dash)
        assert td.assert_names_exported(exprs, exported, path.name)


# ------------------------------------------------------------------------------- Dockerfile
def test_dockerfile_is_multi_stage_non_root_and_copies_existing_sources() -> None:
    instrs = dockerfile_instructions()
    froms = [i for i in instrs if i.op == "FROM"]
    assert len(froms) >= 2, "multi-stage build expected"
    final = froms[-1].stage
    names = {i.args.split()[-1]: i.stage for i in froms if " AS " in i.args.upper()}
    users = [i.args for i in instrs if i.op == "USER" and i.stage == final]
    assert users, "the final stage must set USER"
    assert users[-1].split(":")[0] not in ("root", "0"), users[-1]
    rules = dockerignore_rules()
    for ins in instrs:
        if ins.op != "COPY":
            continue
        toks = ins.args.split()
        opts = [t for t in toks if t.startswith("--")]
        srcs = [t for t in toks if not t.startswith("--")][:-1]
        frm = [o.split("=", 1)[1] for o in opts if o.startswith("--from=")]
        if frm:
            # the final stage only takes the virtualenv from the build stage
            assert ins.stage == final, ins.args
            assert frm[0] in names, ins.args
            assert names[frm[0]] < final, ins.args
            assert srcs == ["/opt/trulyppo"], srcs
            continue
        assert ins.stage < final, f"COPY of repo files into the final stage: {ins.args}"
        for src in srcs:
            assert (ROOT / src).exists(), f"COPY source {src} does not exist"
            assert included_in_context(src, rules), f"COPY source {src} is in .dockerignore"
            assert context_files(ROOT, src), f"nothing of {src} reaches the build context"
    # no compiler or package manager install anywhere; nothing but users/dirs in the final stage
    for cmd in run_commands(instrs):
        assert cmd[0] not in ("apt-get", "apt", "apk", "yum", "dnf"), cmd
        assert not {"gcc", "g++", "build-essential", "make"} & set(cmd), cmd
    for cmd in run_commands(instrs, final):
        assert cmd[0] in ("groupadd", "useradd", "mkdir", "chown"), cmd


def test_dockerfile_installs_the_cpu_torch_pin_and_the_package() -> None:
    pins = pyproject_pins()
    installs = [c for c in run_commands(dockerfile_instructions()) if c[:2] == ["pip", "install"]]
    torch = [c for c in installs if any(t.startswith("torch==") for t in c)]
    assert len(torch) == 1, installs
    assert f"torch=={pins['torch']}" in torch[0]
    url = torch[0][torch[0].index("--index-url") + 1]
    assert url == "https://download.pytorch.org/whl/cpu"
    project = [c for c in installs if c[-1] == "."]
    assert project == [["pip", "install", "--only-binary=:all:", "."]], installs
    assert installs.index(torch[0]) < installs.index(project[0]), "torch must come first"


def test_the_images_install_command_builds_the_package_from_the_copied_files(
    tmp_path: Path,
) -> None:
    """Recreate the build stage's /src from the Dockerfile's COPY lines and .dockerignore, then
    run the Dockerfile's own project install command there (as `pip wheel --no-deps`, offline):
    the files the image gets are enough to build trulyppo with all three packages."""
    instrs = dockerfile_instructions()
    workdir = Path("/")
    src_root = tmp_path / "ctx"
    for ins in instrs:
        if ins.op == "WORKDIR":
            workdir = Path(ins.args)
        if ins.op != "COPY" or "--from=" in ins.args:
            continue
        *srcs, dest = ins.args.split()
        dest_dir = src_root / (workdir / dest).relative_to(workdir)
        for src in srcs:
            for f in context_files(ROOT, src):
                rel = f.relative_to(ROOT / src) if (ROOT / src).is_dir() else Path(f.name)
                out = dest_dir / rel
                out.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(f, out)
    (project,) = [c for c in run_commands(instrs) if c[:2] == ["pip", "install"] and c[-1] == "."]
    cmd = [
        sys.executable,
        "-m",
        "pip",
        "wheel",
        *project[2:-1],
        "--no-deps",
        "--no-build-isolation",
        "--no-index",
        "-w",
        str(tmp_path / "wheels"),
        ".",
    ]
    res = subprocess.run(cmd, cwd=src_root, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    (wheel,) = (tmp_path / "wheels").glob("trulyppo-*.whl")
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        entry_points = next(n for n in names if n.endswith("entry_points.txt"))
        eps = z.read(entry_points).decode()
    for mod in (
        "trulyppo_app/cli.py",
        "trulyppo_app/api.py",
        "trulyppo/transport.py",
        "trulyppo_actor/actor.py",
        "trulyppo_learner/distributed.py",
        "trulyppo/py.typed",
    ):
        assert mod in names, f"{mod} missing from the wheel built in the image"
    assert "trulyppo = trulyppo_app.cli:main" in eps
    assert not any("test" in n.split("/")[0] for n in names)


def test_env_example_parses_and_has_no_duplicates() -> None:
    keys = [
        line.split("=", 1)[0].strip()
        for line in ENV_EXAMPLE.read_text().splitlines()
        if line.strip() and not line.lstrip().startswith("#")
    ]
    assert len(keys) == len(set(keys)), "duplicate keys in .env.example"
    assert DOCKERFILE.is_file()


def test_nothing_starts_before_the_preflight_succeeds(services: dict[str, Any]) -> None:
    """Every service waits, directly or through its dependencies, for `preflight` to complete
    successfully: placeholder secrets stop the stack before anything runs."""

    def waits(name: str, seen: frozenset[str] = frozenset()) -> bool:
        deps = services[name].get("depends_on") or {}
        if deps.get("preflight", {}).get("condition") == "service_completed_successfully":
            return True
        return any(waits(d, seen | {name}) for d in deps if d not in seen)

    for name in services:
        if name != "preflight":
            assert waits(name), f"{name} can start before the preflight"


@pytest.mark.parametrize(
    ("overrides", "ok"),
    [
        ({}, False),  # .env.example as shipped: every secret is change-me
        ({"RAY_AUTH_TOKEN": "x" * 40}, False),  # one character repeated, the others change-me
        ("generated", True),
        ("short", False),
    ],
)
def test_the_compose_preflight_refuses_placeholder_secrets(
    services: dict[str, Any], overrides: Any, ok: bool
) -> None:
    """The preflight service's own command, as a local process, with its environment."""
    import secrets as _secrets

    svc = services["preflight"]
    env = {k: str(v) for k, v in (svc.get("environment") or {}).items()}
    names = list(env)
    if overrides == "generated":
        env = {k: _secrets.token_hex(32) for k in names}
    elif overrides == "short":
        env = {k: _secrets.token_hex(8) for k in names}
    else:
        env.update(overrides)
    cmd = command_of(svc)
    res = subprocess.run(
        [str(Path(sys.executable).parent / cmd[0]), *cmd[1:]],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, **env},
    )
    assert (res.returncode == 0) == ok, res.stderr
    if not ok:
        assert "trulyppo: error:" in res.stderr
        assert "Traceback" not in res.stderr
