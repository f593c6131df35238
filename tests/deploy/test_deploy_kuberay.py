"""deploy/kuberay/*.yaml: the KubeRay (ray.io/v1) RayCluster and RayJob and the Zenoh router,
checked against the CRD's field names (ray-operator/apis/ray/v1) and against docker-compose.yml,
so the Kubernetes deployment runs the same commands as the tested compose stack."""

from __future__ import annotations

import json
import shlex
from pathlib import Path
from typing import Any

import yaml

from tests.deploy._compose import (
    KUBERAY,
    command_of,
    image_tag,
    load_compose,
    project_version,
    pyproject_pins,
)

#: spec fields the ray.io/v1 CRD defines (RayClusterSpec, RayJobSpec, group specs)
RAYCLUSTER_SPEC = {
    "upgradeStrategy", "authOptions", "suspend", "managedBy", "autoscalerOptions",
    "headServiceAnnotations", "enableInTreeAutoscaling", "gcsFaultToleranceOptions",
    "headGroupSpec", "rayVersion", "workerGroupSpecs", "networkPolicy", "tlsOptions",
}  # fmt: skip
HEAD_GROUP = {
    "template", "headService", "enableIngress", "resources", "labels", "rayStartParams",
    "serviceType",
}  # fmt: skip
WORKER_GROUP = {
    "suspend", "groupName", "replicas", "minReplicas", "maxReplicas", "idleTimeoutSeconds",
    "resources", "labels", "rayStartParams", "template", "scaleStrategy", "numOfHosts",
}  # fmt: skip
RAYJOB_SPEC = {
    "activeDeadlineSeconds", "backoffLimit", "rayClusterSpec", "submitterPodTemplate",
    "metadata", "clusterSelector", "submitterConfig", "managedBy", "deletionStrategy",
    "entrypoint", "runtimeEnvYAML", "jobId", "submissionMode", "entrypointResources",
    "entrypointNumCpus", "entrypointNumGpus", "ttlSecondsAfterFinished",
    "shutdownAfterJobFinishes", "suspend", "schedule",
}  # fmt: skip


def docs() -> list[dict[str, Any]]:
    out = []
    files = sorted(KUBERAY.glob("*.yaml"))
    assert {p.name for p in files} >= {"raycluster.yaml", "rayjob.yaml", "zenoh-router.yaml"}
    for path in files:
        out += [d for d in yaml.safe_load_all(path.read_text()) if d]
    return out


def one(kind: str) -> dict[str, Any]:
    (doc,) = [d for d in docs() if d["kind"] == kind]
    return doc


def containers(pod_template: dict[str, Any]) -> list[dict[str, Any]]:
    """The pod's containers, init containers first."""
    cs: list[dict[str, Any]] = pod_template["spec"]["containers"]
    assert cs
    return [*(pod_template["spec"].get("initContainers") or []), *cs]


def compose_entrypoint() -> list[str]:
    cmd = command_of(load_compose()["services"]["learner-job"])
    return cmd[cmd.index("--") + 1 :]


def test_every_manifest_parses_and_has_the_basics() -> None:
    kinds = [(d["apiVersion"], d["kind"]) for d in docs()]
    assert ("ray.io/v1", "RayCluster") in kinds
    assert ("ray.io/v1", "RayJob") in kinds
    for d in docs():
        assert d["metadata"]["name"]
        assert d["metadata"]["labels"]["app.kubernetes.io/name"] == "trulyppo"


def test_raycluster_fields_exist_in_the_crd_and_values_are_typed() -> None:
    rc = one("RayCluster")
    spec = rc["spec"]
    assert set(spec) <= RAYCLUSTER_SPEC, set(spec) - RAYCLUSTER_SPEC
    assert set(spec["headGroupSpec"]) <= HEAD_GROUP
    assert spec["rayVersion"] == pyproject_pins()["ray"]
    assert spec["authOptions"]["mode"] == "token"
    assert spec["headGroupSpec"]["serviceType"] == "ClusterIP"
    groups = {g["groupName"]: g for g in spec["workerGroupSpecs"]}
    assert set(groups) == {"learner", "actors"}
    for g in [spec["headGroupSpec"], *groups.values()]:
        if "groupName" in g:
            assert set(g) <= WORKER_GROUP, set(g) - WORKER_GROUP
            assert g["minReplicas"] <= g["replicas"] <= g["maxReplicas"], g["groupName"]
        # rayStartParams and resources are map[string]string in the CRD
        for key in ("rayStartParams", "resources"):
            for k, v in (g.get(key) or {}).items():
                assert isinstance(v, str), f"{key}.{k} must be a string, got {v!r}"
    assert spec["headGroupSpec"]["rayStartParams"]["num-cpus"] == "0"
    assert groups["learner"]["resources"] == {"learner": "1"}
    assert groups["learner"]["replicas"] == groups["learner"]["maxReplicas"] == 1
    assert "learner" not in (groups["actors"].get("resources") or {})
    # an actor pod gets the CPUs it tells Ray it has
    actor_cpus = groups["actors"]["rayStartParams"]["num-cpus"]
    (actor_c,) = containers(groups["actors"]["template"])
    assert actor_c["resources"]["limits"]["cpu"] == actor_cpus


def test_every_pod_runs_the_pinned_image_as_non_root() -> None:
    version = project_version()
    zenoh_pin = pyproject_pins()["eclipse-zenoh"]
    templates = []
    rc = one("RayCluster")["spec"]
    templates.append(rc["headGroupSpec"]["template"])
    templates += [g["template"] for g in rc["workerGroupSpecs"]]
    templates.append(one("RayJob")["spec"]["submitterPodTemplate"])
    templates.append(one("Deployment")["spec"]["template"])
    for t in templates:
        psc = t["spec"]["securityContext"]
        assert psc["runAsNonRoot"] is True
        assert psc["runAsUser"] != 0
        for c in containers(t):
            repo, tag, digest = image_tag(c["image"])
            assert digest or (tag and tag != "latest"), c["image"]
            if repo.endswith("/trulyppo"):
                assert tag == version, c["image"]
                assert psc["runAsUser"] == 10001  # the image's user (volumes, fsGroup)
            else:
                assert (repo, tag) == ("eclipse/zenoh", zenoh_pin), c["image"]
            csc = c["securityContext"]
            assert csc["allowPrivilegeEscalation"] is False
            assert csc["capabilities"]["drop"] == ["ALL"]
            assert not csc.get("privileged", False)


def test_rayjob_submits_the_same_learner_as_compose() -> None:
    job = one("RayJob")["spec"]
    assert set(job) <= RAYJOB_SPEC, set(job) - RAYJOB_SPEC
    rc = one("RayCluster")
    assert job["clusterSelector"] == {"ray.io/cluster": rc["metadata"]["name"]}
    assert "rayClusterSpec" not in job
    assert not job.get("shutdownAfterJobFinishes", False)
    entry = shlex.split(job["entrypoint"])
    for tok in entry:
        assert shlex.quote(tok) == tok, tok
    from trulyppo_app.cli import build_parser

    args = build_parser().parse_args(entry[1:])
    assert args.command == "train"
    # token for token: the compose submission with its defaults, the router's Service name
    services = {d["metadata"]["name"]: d for d in docs() if d["kind"] == "Service"}
    zsvc = services["trulyppo-zenoh"]
    (zport,) = zsvc["spec"]["ports"]
    expected = [
        t.replace("tcp/zenoh:7447", f"tcp/trulyppo-zenoh:{zport['port']}")
        for t in compose_entrypoint()
    ]
    assert entry == expected
    # the driver's placement and reservation, as compose submits it
    groups = {g["groupName"]: g for g in rc["spec"]["workerGroupSpecs"]}
    res = {k: float(v) for k, v in groups["learner"]["resources"].items()}
    assert json.loads(job["entrypointResources"]) == res
    assert 0 < job["entrypointNumCpus"] <= float(groups["learner"]["rayStartParams"]["num-cpus"])
    # the run directory lives on the learner pod's volume
    learner_c = containers(groups["learner"]["template"])[-1]  # after its init container
    mounts = {m["mountPath"] for m in learner_c["volumeMounts"]}
    assert any(str(args.run_dir).startswith(m + "/") for m in mounts), (args.run_dir, mounts)
    # metrics: the Service Prometheus scrapes selects the learner pod, on the served port
    msvc = services["trulyppo-learner-metrics"]
    assert msvc["spec"]["selector"]["ray.io/group"] == "learner"
    assert msvc["spec"]["ports"][0]["targetPort"] == args.metrics_port
    assert args.metrics_host == "0.0.0.0"
    # the submitter authenticates with the cluster's token Secret
    (sub,) = containers(job["submitterPodTemplate"])
    env = {e["name"]: e for e in sub["env"]}
    assert env["RAY_AUTH_MODE"]["value"] == "token"
    ref = env["RAY_AUTH_TOKEN"]["valueFrom"]["secretKeyRef"]
    assert ref == {"name": rc["spec"]["authOptions"]["secretName"], "key": "auth_token"}
    # and the learner node gets the Zenoh credentials the router's Secret holds
    lenv = {e["name"]: e for e in learner_c["env"]}
    compose_env = load_compose()["services"]["learner"]["environment"]
    zenoh_vars = sorted(k for k in compose_env if k.startswith("TRULYPPO_ZENOH_"))
    assert len(zenoh_vars) == 4, zenoh_vars
    assert sorted(k for k in lenv if k.startswith("TRULYPPO_ZENOH_")) == zenoh_vars
    for name in zenoh_vars:
        assert lenv[name]["valueFrom"]["secretKeyRef"]["name"] == "trulyppo-zenoh"


def test_zenoh_router_runs_the_compose_routers_flags() -> None:
    dep = one("Deployment")
    (c,) = containers(dep["spec"]["template"])
    compose_router = load_compose()["services"]["zenoh"]
    assert c["image"] == compose_router["image"]
    assert c["args"] == command_of(compose_router)
    mounts = {m["mountPath"]: m for m in c["volumeMounts"]}
    vols = {v["name"]: v for v in dep["spec"]["template"]["spec"]["volumes"]}
    cfg = next(a.split("=", 1)[1] for a in c["args"] if a.startswith("--config="))
    assert str(Path(cfg).parent) in mounts
    assert vols[mounts[str(Path(cfg).parent)]["name"]]["configMap"]["name"]
    dict_file = next(a for a in c["args"] if "dictionary_file" in a).split(":", 1)[1].strip('"')
    users = mounts[str(Path(dict_file).parent)]
    secret = vols[users["name"]]["secret"]
    assert secret["items"] == [{"key": Path(dict_file).name, "path": Path(dict_file).name}]
    # readable by the pod's group (fsGroup), by nobody else
    assert secret["defaultMode"] & 0o007 == 0
    assert secret["defaultMode"] & 0o040
    svc = next(
        d for d in docs() if d["kind"] == "Service" and d["metadata"]["name"] == "trulyppo-zenoh"
    )
    assert svc["spec"]["type"] == "ClusterIP"
    assert svc["spec"]["selector"] == dep["spec"]["template"]["metadata"]["labels"]


def test_nothing_is_exposed_outside_the_cluster() -> None:
    for d in docs():
        if d["kind"] == "Service":
            assert d["spec"].get("type", "ClusterIP") == "ClusterIP", d["metadata"]["name"]
    rc = one("RayCluster")["spec"]
    assert not rc["headGroupSpec"].get("enableIngress", False)


def test_ray_pods_refuse_placeholder_secrets_before_starting() -> None:
    """The head and the learner pods run `trulyppo preflight` as an init container over the
    secrets they use; run here as a local process it refuses placeholders and short ones."""
    import secrets as _secrets
    import subprocess
    import sys
    from pathlib import Path

    rc = one("RayCluster")["spec"]
    groups = {g["groupName"]: g for g in rc["workerGroupSpecs"]}
    for template, must in (
        (rc["headGroupSpec"]["template"], {"RAY_AUTH_TOKEN"}),
        (
            groups["learner"]["template"],
            {"RAY_AUTH_TOKEN", "TRULYPPO_ZENOH_PASSWORD", "TRULYPPO_ZENOH_ACTOR_PASSWORD"},
        ),
    ):
        (init,) = template["spec"]["initContainers"]
        cmd = init["command"]
        assert cmd[:2] == ["trulyppo", "preflight"]
        checked = {cmd[i + 1] for i, t in enumerate(cmd) if t == "--secret"}
        assert checked == must
        assert {e["name"] for e in init["env"]} == must
        for e in init["env"]:
            assert "secretKeyRef" in e["valueFrom"]
        exe = str(Path(sys.executable).parent / "trulyppo")
        for values, ok in (
            ({k: "change-me" for k in must}, False),
            ({k: _secrets.token_hex(8) for k in must}, False),
            ({k: _secrets.token_hex(32) for k in must}, True),
        ):
            res = subprocess.run(
                [exe, *cmd[1:]], capture_output=True, text=True, timeout=60, env=values
            )
            assert (res.returncode == 0) == ok, res.stderr
