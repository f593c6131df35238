"""Transport and cluster settings of the learner (``trulyppo train``'s runtime flags).

Every field is a documented :func:`trulyppo.settings.setting`: its flag, its ``TRULYPPO_*``
environment variable and its key in the ``runtime_options:`` section of the ``--config`` YAML
are generated from it, with the precedence defaults < YAML < environment < flags. Secrets
(passwords, the run key) come only from files or from their environment variables.

Imports no Zenoh: the CLI's parser is built from this class for every command.
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from trulyppo import settings
from trulyppo.errors import ConfigError
from trulyppo.settings import setting
from trulyppo.transport_defaults import DEFAULT_ENDPOINT, DEFAULT_MAX_MESSAGE_BYTES
from trulyppo_learner.metric_names import DEFAULT_PORT

DEFAULT_LISTEN = DEFAULT_ENDPOINT
#: the learner's Prometheus /metrics port (the metrics contract's, docs/metrics.md)
DEFAULT_METRICS_PORT = DEFAULT_PORT
MIB = 1 << 20
#: argument-group titles of ``trulyppo train --help``, by the ``group`` of a field
GROUPS = {
    "cluster": "transport (Zenoh) and cluster (each flag also TRULYPPO_<FLAG>, and a key of "
    "the --config YAML's runtime_options: section)",
    "security": "transport security (Zenoh user/password and TLS; see docs/reliability.md)",
    "external": "external actors (`trulyppo actor` processes the learner did not start)",
    "faults": "fault tolerance",
}
_C, _S, _X, _F = "cluster", "security", "external", "faults"
#: --actor-placement: Ray's DEFAULT (hybrid) or SPREAD scheduling strategy for the actors
ACTOR_PLACEMENTS = ("default", "spread")
#: Ray's own resources: they have their own actor options, never a custom resource's name
RAY_OWN_RESOURCES = ("CPU", "GPU", "memory", "object_store_memory")
#: the smallest resource amount Ray resolves (it counts in units of 1e-4)
MIN_RESOURCE_AMOUNT = 1e-4


@dataclass(frozen=True)
class RuntimeOptions:
    """Transport and cluster settings of the learner (flags of ``trulyppo train``)."""

    zenoh_listen: tuple[str, ...] = setting(
        (DEFAULT_LISTEN,),
        "endpoint the learner listens on (peer mode; none when --zenoh-connect names a router)",
        group=_C,
    )
    zenoh_connect: tuple[str, ...] = setting(
        (),
        "Zenoh router endpoint to connect to; the learner and its actors become its clients",
        aliases=("--connect",),
        group=_C,
    )
    zenoh_config: str | None = setting(
        None, "a full Zenoh JSON5 config file, used by the learner and handed to the actors",
        metavar="FILE", group=_C,
    )  # fmt: skip
    ray_address: str | None = setting(
        None, "Ray cluster to join (none: start a local Ray runtime; auto: the one we run in)",
        group=_C,
    )  # fmt: skip
    metrics_host: str = setting("127.0.0.1", "address the /metrics server binds to", group=_C)
    metrics_port: int = setting(
        DEFAULT_METRICS_PORT, "Prometheus /metrics port on the learner (0 disables)", group=_C
    )
    actor_timeout: float = setting(
        60.0, "seconds without chunks before the learner reports the actors silent", group=_C
    )
    max_message_bytes: int = setting(
        DEFAULT_MAX_MESSAGE_BYTES, "largest accepted Zenoh message (flag and environment: MiB)",
        flag="--max-message-mb", scale=MIB, unit="MiB", group=_C,
    )  # fmt: skip
    inbox_capacity: int = setting(
        64, "inbox capacity in messages, per lane (own actors, external); async: drop-oldest",
        group=_C,
    )  # fmt: skip
    actor_num_cpus: float | None = setting(
        None, "CPUs each actor asks Ray for (none: 1, or less when actors outnumber CPUs)",
        group=_C,
    )  # fmt: skip
    actor_resources: str | None = setting(
        None, "Ray custom resources each actor asks for, a JSON object, e.g. '{\"actor_node\": "
        "1}': the actors run only on nodes that offer them (ray start --resources; a node's "
        "own node:<ip> pins one machine). The YAML key also takes a mapping",
        metavar="JSON", group=_C,
    )  # fmt: skip
    actor_placement: str = setting(
        "default", "how Ray places the actors on the nodes that fit: default (Ray's: fill "
        "nodes up to half their CPUs, then spread) or spread (over as many nodes as possible)",
        metavar="{default,spread}", group=_C,
    )  # fmt: skip
    # --- security ------------------------------------------------------------------------
    zenoh_username: str | None = setting(
        None, "Zenoh usrpwd user name the learner presents", flag="--zenoh-user", group=_S
    )
    zenoh_password: str | None = setting(
        None, "file holding the learner's Zenoh password (default: $TRULYPPO_ZENOH_PASSWORD; never "
        "put a password on the command line)",
        secret_file_flag="--zenoh-password-file", group=_S,
    )  # fmt: skip
    zenoh_actor_username: str | None = setting(
        None, "user the Ray actors present (none: the learner's; a separate one lets the "
        "router's ACL tell actors from the learner)", flag="--zenoh-actor-user", group=_S,
    )  # fmt: skip
    zenoh_actor_password: str | None = setting(
        None, "file holding their password (default: $TRULYPPO_ZENOH_ACTOR_PASSWORD, else the "
        "learner's)",
        secret_file_flag="--zenoh-actor-password-file", group=_S,
    )  # fmt: skip
    zenoh_auth_dictionary: str | None = setting(
        None, "listening learner (no router): file of user:password lines it accepts",
        metavar="FILE", group=_S,
    )  # fmt: skip
    zenoh_tls_root_ca: str | None = setting(
        None, "CA certificate that signed the other side's certificate (tls/ endpoints)",
        flag="--zenoh-tls-ca", metavar="PEM", group=_S,
    )  # fmt: skip
    zenoh_tls_cert: str | None = setting(
        None, "this node's TLS certificate (a listening learner; with --zenoh-mtls, clients too)",
        metavar="PEM", group=_S,
    )  # fmt: skip
    zenoh_tls_key: str | None = setting(None, "its private key", metavar="PEM", group=_S)
    zenoh_mtls: bool = setting(
        False, "mutual TLS: both sides present certificates signed by --zenoh-tls-ca", group=_S
    )
    zenoh_actor_credentials: tuple[tuple[str, str], ...] = setting(
        (), "file of one user:password line per actor slot (line i: actor-<i>), so the "
        "router's ACL can hold each slot to its own keys (deploy/README.md)",
        secret_file_flag="--zenoh-actor-credentials", group=_S,
    )  # fmt: skip
    zenoh_actor_tls_dir: str | None = setting(
        None, "with --zenoh-mtls: actor-<i>.pem/.key, a certificate per actor slot "
        "(deploy/zenoh/make-certs.sh; none: the actors present the learner's)",
        metavar="DIR", group=_S,
    )  # fmt: skip
    run_key: bytes | None = setting(
        None, "file holding the run key (hex, >= 32 bytes) that authenticates the weights "
        "(none: a new random key, kept in RUN_DIR/run.key for standalone actors and resumes)",
        secret_file_flag="--run-key-file", group=_S,
    )  # fmt: skip
    run_key_file: Path | None = setting(  # noqa: RUF009 (setting() is a dataclasses.field)
        None, "where the learner keeps the run key (set by trulyppo train: RUN_DIR/run.key)",
        derived=True,
    )  # fmt: skip
    # --- external actors -----------------------------------------------------------------
    external_actors: int = setting(
        0, "external actors admitted at once (0: their chunks are refused); their steps train "
        "but do not count toward --total-steps", group=_X,
    )  # fmt: skip
    external_max_steps: int | None = setting(
        None, "external steps per batch at most (none: one batch, actors x envs x steps)",
        group=_X,
    )  # fmt: skip
    external_max_reward: float = setting(
        1e3, "largest |reward| accepted from an external actor (checked before any statistic)",
        group=_X,
    )  # fmt: skip
    external_max_obs: float = setting(
        1e4, "largest |observation| accepted from an external actor", group=_X
    )
    # --- fault tolerance -----------------------------------------------------------------
    actor_max_restarts: int = setting(
        3, "times a crashed or hung actor is restarted before the run goes on without it",
        group=_F,
    )  # fmt: skip
    restart_backoff: float = setting(
        1.0, "seconds before a crashed slot runs again; doubles per restart", group=_F
    )
    restart_backoff_max: float = setting(30.0, "the longest such back-off, in seconds", group=_F)
    heartbeat_timeout: float = setting(
        10.0, "seconds without a heartbeat before an actor is declared hung and restarted",
        group=_F,
    )  # fmt: skip
    sync_wait: float = setting(
        10.0, "sync mode: seconds a batch waits for actors that are down (restarting, hung) "
        "after its first chunk arrived; then it trains on the live actors' chunks", group=_F,
    )  # fmt: skip
    startup_timeout: float = setting(
        120.0, "seconds an actor may take to report once its process runs (counted from when "
        "it answers Ray, not from its creation: a loaded node may take long to start it)",
        group=_F,
    )  # fmt: skip

    def __post_init__(self) -> None:
        # a Python caller may pass lists; frozen instances stay hashable
        for name in ("zenoh_listen", "zenoh_connect"):
            v = getattr(self, name)
            if isinstance(v, str | list):
                object.__setattr__(self, name, (v,) if isinstance(v, str) else tuple(v))
        if isinstance(self.actor_resources, Mapping):  # the YAML's mapping form
            object.__setattr__(
                self, "actor_resources", json.dumps(dict(self.actor_resources), default=str)
            )
        settings.check_types(self)
        if self.actor_max_restarts < 0:
            raise ConfigError("actor_max_restarts must be >= 0")
        positive = ("restart_backoff", "heartbeat_timeout", "actor_timeout", "startup_timeout")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0")
        if not self.restart_backoff_max >= self.restart_backoff:
            raise ConfigError("restart_backoff_max must be >= restart_backoff")
        if not self.sync_wait >= 0:
            raise ConfigError("sync_wait must be >= 0")
        if not 0 <= self.metrics_port <= 65535:
            raise ConfigError(f"metrics_port must be in 0..65535, got {self.metrics_port}")
        if self.max_message_bytes < 1024:
            raise ConfigError(f"max_message_bytes must be >= 1024, got {self.max_message_bytes}")
        if self.inbox_capacity < 1:
            raise ConfigError("inbox_capacity must be >= 1")
        if self.actor_num_cpus is not None and not self.actor_num_cpus > 0:
            raise ConfigError("actor_num_cpus must be > 0")
        if self.actor_resources is not None:
            canonical = json.dumps(parse_actor_resources(self.actor_resources), sort_keys=True)
            object.__setattr__(self, "actor_resources", canonical)
        if self.actor_placement not in ACTOR_PLACEMENTS:
            raise ConfigError(
                f"actor_placement must be one of {', '.join(ACTOR_PLACEMENTS)}, "
                f"got {self.actor_placement!r}"
            )
        if self.external_actors < 0:
            raise ConfigError("external_actors must be >= 0")
        if self.external_max_steps is not None and self.external_max_steps < 0:
            raise ConfigError("external_max_steps must be >= 0")
        if not (self.external_max_reward > 0 and self.external_max_obs > 0):
            raise ConfigError("external_max_reward and external_max_obs must be > 0")

    @property
    def actor_resource_amounts(self) -> dict[str, float]:
        """``actor_resources`` as Ray's ``resources=`` of each actor ({} when unset)."""
        return {} if self.actor_resources is None else parse_actor_resources(self.actor_resources)

    @classmethod
    def from_layers(
        cls,
        flags: Mapping[str, Any],
        yaml_section: Any = None,
        environ: Mapping[str, str] | None = None,
    ) -> RuntimeOptions:
        """defaults < YAML (the ``runtime_options:`` mapping) < environment < ``flags`` (field
        name -> value); secrets are not among them (see :func:`runtime_options_from_args`)."""
        values = {
            **settings.from_yaml(cls, yaml_section, settings.RUNTIME_SECTION),
            **settings.from_env(cls, environ),
            **flags,
        }
        if values.get("zenoh_connect") and "zenoh_listen" not in values:
            values["zenoh_listen"] = ()  # clients of a router listen nowhere themselves
        return cls(**values)


def parse_actor_resources(text: str) -> dict[str, float]:
    """The ``--actor-resources`` JSON as resource name -> amount (a one-line ConfigError for
    anything Ray would refuse, or for Ray's own resources, which have their own options)."""
    what = "actor_resources must be a JSON object of Ray resource names to amounts"
    try:
        loaded = json.loads(text)
    except ValueError as e:
        raise ConfigError(f"{what}, e.g. '{{\"actor_node\": 1}}'; got {text!r} ({e})") from None
    if not isinstance(loaded, dict):
        raise ConfigError(f"{what}, e.g. '{{\"actor_node\": 1}}'; got {text!r}")
    out: dict[str, float] = {}
    for name, amount in loaded.items():
        if not name or name != name.strip():
            raise ConfigError(f"actor_resources: resource name {name!r} is empty or padded")
        if name in RAY_OWN_RESOURCES:
            raise ConfigError(
                f"actor_resources: {name} is one of Ray's own resources, not a custom one "
                "(CPUs per actor: --actor-num-cpus)"
            )
        if isinstance(amount, bool) or not isinstance(amount, int | float):
            raise ConfigError(f"actor_resources: {name} must be a number, got {amount!r}")
        if not (math.isfinite(amount) and amount >= MIN_RESOURCE_AMOUNT):
            raise ConfigError(
                f"actor_resources: {name} must be >= {MIN_RESOURCE_AMOUNT} (Ray's precision), "
                f"got {amount!r}"
            )
        out[name] = amount
    return out


def resolve_args(args: argparse.Namespace, environ: Mapping[str, str] | None = None) -> None:
    """Layer the YAML (``--config``) and the environment under the flags in ``args``, validate,
    and write the result back into ``args`` (ConfigError for any bad value)."""
    opts = RuntimeOptions.from_layers(
        settings.from_namespace(RuntimeOptions, args), _yaml_section(args), environ
    )
    settings.write_back(opts, args)


def _yaml_section(args: Any) -> Any:
    path = getattr(args, "config", None)
    return None if path is None else settings.read_yaml(path).get(settings.RUNTIME_SECTION)


def runtime_options_from_args(args: Any) -> RuntimeOptions:
    """The options of parsed ``trulyppo train`` flags over the environment and the YAML (the
    parser has layered them already; a namespace built otherwise gets the same), with the
    secrets read from their files or environment variables."""
    from trulyppo import transport

    user, password = transport.credentials(
        getattr(args, "zenoh_user", None), getattr(args, "zenoh_password_file", None)
    )
    actor_user, actor_password = transport.credentials(
        getattr(args, "zenoh_actor_user", None),
        getattr(args, "zenoh_actor_password_file", None),
        user_env=transport.ACTOR_USER_ENV,
        password_env=transport.ACTOR_PASSWORD_ENV,
        flags="--zenoh-actor-user / --zenoh-actor-password-file",
    )
    flags = settings.from_namespace(RuntimeOptions, args)
    flags.update(
        zenoh_username=user,
        zenoh_password=password,
        zenoh_actor_username=actor_user,
        zenoh_actor_password=actor_password,
        zenoh_actor_credentials=_actor_credentials(getattr(args, "zenoh_actor_credentials", None)),
    )
    return RuntimeOptions.from_layers(flags, _yaml_section(args))


def _actor_credentials(path: str | None) -> tuple[tuple[str, str], ...]:
    """``user:password`` lines of a file (mode 0600 advised), line i for actor slot i."""
    if not path:
        return ()
    out = []
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        if not line.strip():
            continue
        user, sep, password = line.strip().partition(":")
        if not sep or not user or not password:
            raise ConfigError(f"{path}:{n}: expected user:password")
        out.append((user, password))
    return tuple(out)
