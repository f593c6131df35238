"""Security for real: usrpwd authentication in a training run, the shipped Zenoh access-control
config enforced by a real router, and the CLI's credential/TLS flags."""

from __future__ import annotations

import json
import os
import selectors
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from tests.conftest import free_port, needs_tool
from tests.reliability import _helpers as H
from trulyppo import transport as tp
from trulyppo_app.cli import build_parser
from trulyppo_learner.run import train
from trulyppo_learner.runtime_options import runtime_options_from_args

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy" / "zenoh"


def _credentials(tmp: Path) -> dict[str, Path]:
    (tmp / "credentials.txt").write_text("learner:learner-secret\nactor:actor-secret\n")
    out = {"dictionary": tmp / "credentials.txt"}
    for name, pw in (("learner", "learner-secret"), ("actor", "actor-secret"), ("bad", "guess")):
        p = tmp / f"{name}.pw"
        p.write_text(pw + "\n")
        p.chmod(0o600)
        out[name] = p
    return out


def test_wrong_credentials_are_refused_and_the_run_goes_on(
    ray_runtime: None, tmp_path: Path, zenoh_router: Any
) -> None:
    """Router with usrpwd on; learner and Ray actors are clients with their own users. A
    ``trulyppo actor`` with a wrong password (and one with none) cannot even open a session,
    and the run finishes on its own actors."""
    cred = _credentials(tmp_path)
    router = zenoh_router(auth_dictionary=cred["dictionary"])
    run_id = "auth-run"
    cfg = H.small_cfg(total_steps=6 * 512)
    rt = H.distributed(
        cfg,
        run_id,
        zenoh_listen=(),
        zenoh_connect=(router.endpoint,),
        zenoh_username="learner",
        zenoh_password="learner-secret",
        zenoh_actor_username="actor",
        zenoh_actor_password="actor-secret",
        run_key_file=tmp_path / "run" / "run.key",
    )
    intruders: list[subprocess.CompletedProcess[str]] = []

    def intrude(extra: list[str]) -> None:
        cmd = [sys.executable, "-m", "trulyppo_app.cli", "actor", "--connect", router.endpoint]
        cmd += ["--run-id", run_id, "--env", "Hopper-v5", "--join-timeout", "3", *extra]
        cmd += ["--run-key-file", str(tmp_path / "run" / "run.key")]  # even with the key
        intruders.append(
            subprocess.run(cmd, capture_output=True, text=True, timeout=90, cwd=tmp_path)
        )

    threads: list[threading.Thread] = []

    def on_update(learner: Any, rec: dict[str, Any]) -> None:
        if rec["update"] == 1:
            for extra in (
                ["--zenoh-user", "actor", "--zenoh-password-file", str(cred["bad"])],
                [],
            ):
                th = threading.Thread(target=intrude, args=(extra,), daemon=True)
                th.start()
                threads.append(th)
        if rec["update"] == 4:
            for th in threads:
                th.join(timeout=90)

    learner = train(cfg, tmp_path / "run", run_id, rt, progress=False, on_update=on_update)
    assert learner.env_steps >= cfg.total_steps
    assert len(intruders) == 2
    for res in intruders:
        assert res.returncode != 0
        assert "cannot open Zenoh session" in res.stderr, res.stderr[-2000:]
        assert "Traceback" not in res.stderr
    recs = H.records(tmp_path / "run")
    assert all(r["external_chunks"] == 0 for r in recs)
    assert rt.stats["rejected"] == 0  # nothing of theirs even reached the learner


# --- the shipped ACL, enforced by a real router -----------------------------------------------


class _Router:
    """``python -m trulyppo.transport router --config deploy/zenoh/router.json5`` on loopback."""

    def __init__(
        self, config: Path, dictionary: Path, log: Path, scheme: str = "tcp/127.0.0.1"
    ) -> None:
        self.port = free_port()
        self.endpoint = f"{scheme}:{self.port}"
        cmd = [sys.executable, "-m", "trulyppo.transport", "router", "--config", str(config)]
        cmd += ["--listen", self.endpoint, "--auth-dictionary", str(dictionary)]
        self.log = log.open("w")
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=self.log, text=True)
        assert self.proc.stdout is not None
        deadline = time.monotonic() + 20
        with selectors.DefaultSelector() as sel:
            sel.register(self.proc.stdout, selectors.EVENT_READ)
            while time.monotonic() < deadline and self.proc.poll() is None:
                if sel.select(timeout=0.5) and self.proc.stdout.readline().startswith("READY"):
                    return
        self.close()
        raise RuntimeError(f"router did not start: {log.read_text()[-2000:]}")

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        self.log.close()


@pytest.fixture
def acl_router(tmp_path: Path) -> Iterator[tuple[_Router, dict[str, Path]]]:
    cred = _credentials(tmp_path)
    r = _Router(DEPLOY / "router.json5", cred["dictionary"], tmp_path / "router.log")
    yield r, cred
    r.close()


def _client(ep: str, user: str, password: str) -> zenoh.Session:
    return tp.open_session(
        tp.ZenohSettings(mode="client", connect=(ep,), username=user, password=password)
    )


def test_shipped_configs_load_and_share_one_acl() -> None:
    acl = json.loads(zenoh.Config.from_file(str(DEPLOY / "acl.json5")).get_json("access_control"))
    assert acl["enabled"] is True
    assert acl["default_permission"] == "deny"
    for name in ("router.json5", "router-tls.json5"):
        cfg = zenoh.Config.from_file(str(DEPLOY / name))
        assert json.loads(cfg.get_json("mode")) == "router"
        assert json.loads(cfg.get_json("access_control")) == acl, name


def test_acl_lets_actors_publish_experience_and_receive_weights_only(
    acl_router: tuple[_Router, dict[str, Path]],
) -> None:
    router, _ = acl_router
    ep, run = router.endpoint, "acl-run"
    sessions = [
        _client(ep, "learner", "learner-secret"),
        _client(ep, "actor", "actor-secret"),
        _client(ep, "actor", "actor-secret"),
    ]
    learner, actor, other = sessions
    subs: list[Any] = []
    try:
        # the learner: trajectories + heartbeats in, weights out (publication and queryable)
        traj_in, hb_in = tp.BoundedInbox(64), tp.BoundedInbox(64)
        subs += [tp.subscribe(learner, tp.traj_selector(run), traj_in)]
        subs += [tp.subscribe(learner, tp.heartbeat_selector(run), hb_in)]
        weights = tp.WeightsBroadcaster(learner, run)
        # another actor trying to eavesdrop on trajectories and to receive weights
        spy_traj, other_weights = tp.BoundedInbox(64), tp.BoundedInbox(64)
        subs += [tp.subscribe(other, tp.traj_selector(run), spy_traj)]
        subs += [tp.subscribe(other, tp.weights_key(run), other_weights)]
        time.sleep(1.0)  # declarations propagate through the router

        pub = tp.declare_trajectory_publisher(actor, tp.traj_key(run, "actor-0.abc"))
        hb = tp.declare_heartbeat_publisher(actor, tp.heartbeat_key(run, "actor-0.abc"))
        assert H.wait_for(lambda: pub.has_subscribers, 10), "the learner's subscriber is hidden"
        for i in range(8):  # spaced: a stream, not one batch (a too-narrow rule passes one)
            pub.put(b"chunk-%d" % i)
            hb.put(b"beat")
            time.sleep(0.1)
        assert H.wait_for(lambda: len(traj_in) == 8 and len(hb_in) >= 4, 10), (
            len(traj_in),
            len(hb_in),
        )
        # a trajectory is for the learner only
        assert spy_traj.get(1.0) is None
        # weights reach actors, by publication and by query
        for _ in range(3):
            weights.publish(b"real-weights")
            time.sleep(0.1)
        assert H.wait_for(lambda: len(other_weights) == 3, 5), len(other_weights)
        assert {m.payload for m in other_weights.drain()} == {b"real-weights"}
        assert tp.fetch_latest(actor, tp.weights_key(run), 5.0) == b"real-weights"
        # an actor can neither publish weights nor answer for them
        fake = tp.declare_weights_publisher(actor, tp.weights_key(run))
        fake_q = tp.LatestValueQueryable(actor, tp.weights_key(run), b"fake-weights")
        for _ in range(3):
            fake.put(b"fake-weights")
            time.sleep(0.1)
        # positive control after the denied puts: the route to `other` works (a real message
        # published after the fakes arrives), so their absence is the ACL, not a slow route
        weights.publish(b"real-after-fake")
        assert H.wait_for(lambda: len(other_weights) >= 1, 10), "the route itself is down"
        time.sleep(0.5)
        got = [m.payload for m in other_weights.drain()]
        assert b"real-after-fake" in got
        assert b"fake-weights" not in got
        weights.publish(b"real-weights")
        for _ in range(3):
            assert tp.fetch_latest(other, tp.weights_key(run), 3.0) == b"real-weights"
        fake_q.close()
        fake.close()
        weights.close()
        pub.close()
        hb.close()
    finally:
        for s in subs:
            s.undeclare()
        for sess in sessions:
            sess.close()


def test_example_credentials_are_a_valid_dictionary(tmp_path: Path) -> None:
    r = _Router(DEPLOY / "router.json5", DEPLOY / "credentials.example.txt", tmp_path / "log")
    try:
        _client(r.endpoint, "actor", "CHANGE-ME-actor-password").close()
    finally:
        r.close()


def test_acl_router_refuses_unknown_users(acl_router: tuple[_Router, dict[str, Path]]) -> None:
    router, _ = acl_router
    for user, pw in (("actor", "wrong"), ("mallory", "actor-secret"), (None, None)):
        with pytest.raises(tp.TransportError, match="Unable to connect"):
            tp.open_session(
                tp.ZenohSettings(
                    mode="client",
                    connect=(router.endpoint,),
                    username=user,
                    password=pw,
                    connect_timeout_s=1.0,
                )
            )


# --- CLI flags ----------------------------------------------------------------------------------


def test_cli_security_flags_reach_both_sides(tmp_path: Path, monkeypatch: Any) -> None:
    """train: the learner's and the actors' Zenoh settings get user/password and TLS; the
    password comes from a file or the environment, never from a flag value."""
    from trulyppo.config import build_config
    from trulyppo_actor.actor import RolloutActor
    from trulyppo_learner.distributed import DistributedRuntime

    cred = _credentials(tmp_path)
    for name in ("ca.pem", "node.pem", "node.key"):
        (tmp_path / name).write_text("x")
    monkeypatch.delenv(tp.USER_ENV, raising=False)
    monkeypatch.delenv(tp.PASSWORD_ENV, raising=False)
    args = build_parser().parse_args(
        [
            "train",
            "--zenoh-connect",
            "tls/localhost:7447",
            "--zenoh-user",
            "learner",
            "--zenoh-password-file",
            str(cred["learner"]),
            "--zenoh-actor-user",
            "actor",
            "--zenoh-actor-password-file",
            str(cred["actor"]),
            "--zenoh-tls-ca",
            str(tmp_path / "ca.pem"),
            "--zenoh-tls-cert",
            str(tmp_path / "node.pem"),
            "--zenoh-tls-key",
            str(tmp_path / "node.key"),
            "--zenoh-mtls",
            "--actor-max-restarts",
            "5",
            "--heartbeat-timeout",
            "7",
            "--sync-wait",
            "4",
        ]
    )
    opts = runtime_options_from_args(args)
    assert (opts.actor_max_restarts, opts.heartbeat_timeout, opts.sync_wait) == (5, 7.0, 4.0)
    assert "secret" not in repr(opts)
    cfg = build_config({"env_id": "Hopper-v5"}, discrete=False)
    rt = DistributedRuntime(cfg, "flags", RolloutActor, opts)
    learner = rt._learner_zenoh()
    assert (learner.username, learner.password) == ("learner", "learner-secret")
    assert learner.tls_enable_mtls
    assert learner.tls_cert == str(tmp_path / "node.pem")
    actor = tp.ZenohSettings.from_dict(rt._actor_zenoh())
    assert (actor.username, actor.password) == ("actor", "actor-secret")
    assert actor.tls_root_ca == str(tmp_path / "ca.pem")
    assert actor.tls_enable_mtls
    assert actor.tls_cert == str(tmp_path / "node.pem")
    # environment fallback, and both-or-neither
    monkeypatch.setenv(tp.USER_ENV, "envuser")
    monkeypatch.setenv(tp.PASSWORD_ENV, "envpw")
    assert tp.credentials(None, None) == ("envuser", "envpw")
    monkeypatch.delenv(tp.PASSWORD_ENV)
    with pytest.raises(ValueError, match="needs both"):
        tp.credentials(None, None)
    # the standalone actor takes the same flags
    actor_args = ["actor", "--run-id", "r", "--connect", "tcp/127.0.0.1:7447"]
    actor_args += ["--zenoh-user", "actor", "--zenoh-password-file", str(cred["actor"])]
    a = build_parser().parse_args([*actor_args, "--zenoh-tls-ca", "ca.pem"])
    assert (a.zenoh_user, a.zenoh_password_file, a.zenoh_tls_ca) == (
        "actor",
        str(cred["actor"]),
        "ca.pem",
    )
    assert os.stat(cred["actor"]).st_mode & 0o077 == 0


@needs_tool("openssl", "the TLS tests make certificates")
def test_training_over_mtls_with_a_certificate_per_actor(ray_runtime: None, tmp_path: Path) -> None:
    """deploy/zenoh/make-certs.sh makes a CA, the router's, the learner's and one certificate
    per actor slot; with --zenoh-actor-tls-dir each Ray actor presents its own (never the
    learner's key) and the run trains through the shipped mTLS router; a client whose
    certificate another CA signed is refused."""
    certs = tmp_path / "tls"
    subprocess.run(
        ["bash", str(DEPLOY / "make-certs.sh"), str(certs), "localhost", "2", "2"],
        check=True, capture_output=True, timeout=120,
    )  # fmt: skip
    for name in ("ca", "router", "learner", "actor-0", "actor-1"):
        assert (certs / f"{name}.pem").is_file()
        assert os.stat(certs / f"{name}.key").st_mode & 0o077 == 0
    cred = _credentials(tmp_path)
    text = (DEPLOY / "router-tls.json5").read_text()
    for name, path in (("ca.pem", "ca.pem"), ("router.pem", "router.pem"),
                       ("router.key", "router.key")):  # fmt: skip
        text = text.replace(f"/etc/zenoh/tls/{name}", str(certs / path))
    config = tmp_path / "router-tls.json5"
    config.write_text(text)
    r = _Router(config, cred["dictionary"], tmp_path / "router.log", scheme="tls/localhost")
    try:
        cfg = H.small_cfg(total_steps=3 * 512)
        rt = H.distributed(
            cfg,
            "mtls-per-actor",
            zenoh_listen=(),
            zenoh_connect=(r.endpoint,),
            zenoh_username="learner",
            zenoh_password="learner-secret",
            zenoh_actor_username="actor",
            zenoh_actor_password="actor-secret",
            zenoh_tls_root_ca=str(certs / "ca.pem"),
            zenoh_tls_cert=str(certs / "learner.pem"),
            zenoh_tls_key=str(certs / "learner.key"),
            zenoh_mtls=True,
            zenoh_actor_tls_dir=str(certs),
        )
        for i in range(2):
            s = tp.ZenohSettings.from_dict(rt._actor_zenoh(i))
            assert s.tls_cert == str(certs / f"actor-{i}.pem")
            assert s.tls_key == str(certs / f"actor-{i}.key")
        learner = train(cfg, tmp_path / "run", "mtls-per-actor", rt, progress=False)
        assert learner.updates == 3

        def refused(**tls: Any) -> None:
            with pytest.raises(tp.TransportError):
                tp.open_session(
                    tp.ZenohSettings(mode="client", connect=(r.endpoint,),
                                     tls_root_ca=str(certs / "ca.pem"), username="actor",
                                     password="actor-secret", connect_timeout_s=2.0, **tls)
                )  # fmt: skip

        # without a client certificate the router refuses the session
        refused()
        # and a certificate of another CA too
        other = tmp_path / "other"
        subprocess.run(
            ["bash", str(DEPLOY / "make-certs.sh"), str(other), "localhost", "1", "2"],
            check=True, capture_output=True, timeout=120,
        )  # fmt: skip
        refused(tls_cert=str(other / "actor-0.pem"), tls_key=str(other / "actor-0.key"),
                tls_enable_mtls=True)  # fmt: skip
    finally:
        r.close()


def test_per_slot_zenoh_credentials_reach_each_actor(tmp_path: Path) -> None:
    from trulyppo.config import build_config
    from trulyppo_actor.actor import RolloutActor
    from trulyppo_learner.distributed import DistributedRuntime

    creds = tmp_path / "actors.txt"
    creds.write_text("actor0:pw-zero\nactor1:pw-one\n")
    args = build_parser().parse_args(
        ["train", "--zenoh-connect", "tcp/127.0.0.1:7447", "--zenoh-actor-credentials", str(creds)]
    )
    opts = runtime_options_from_args(args)
    assert "pw-zero" not in repr(opts)
    cfg = build_config({"env_id": "Hopper-v5"}, discrete=False)
    rt = DistributedRuntime(cfg, "slots", RolloutActor, opts)
    for i, (user, pw) in enumerate((("actor0", "pw-zero"), ("actor1", "pw-one"))):
        s = tp.ZenohSettings.from_dict(rt._actor_zenoh(i))
        assert (s.username, s.password) == (user, pw)
    three = build_config({"env_id": "Hopper-v5", "actors": 3}, discrete=False)
    with pytest.raises(ValueError, match="2 lines for 3 actors"):
        DistributedRuntime(three, "slots", RolloutActor, opts)._actor_zenoh(2)
