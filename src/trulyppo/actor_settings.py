"""What an actor is told at start: the shared schema between the learner and the actor service.

Plain data (it crosses into a Ray actor as a dict, or is rebuilt from flags by a standalone
actor), so neither service has to import the other. :class:`StandaloneOptions` are the settings
of ``trulyppo actor`` (its flags and ``TRULYPPO_*`` variables come from :mod:`trulyppo.settings`).
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping
from dataclasses import MISSING, asdict, dataclass, field
from typing import Any

from trulyppo import settings, wire
from trulyppo.config import TrainConfig
from trulyppo.envs import probe_env
from trulyppo.errors import ConfigError
from trulyppo.policy import PolicySpec
from trulyppo.settings import setting


@dataclass(frozen=True)
class ActorSettings:
    """Everything an actor needs to collect for one run."""

    run_id: str
    #: stable name of this actor slot (e.g. "actor-0"); each incarnation appends ".<token>"
    name: str
    env_id: str
    #: global env indices this actor owns; env i is seeded seed + i
    env_ids: tuple[int, ...]
    seed: int
    steps_per_env: int
    obs_dim: int
    action_kind: str
    act_dim: int
    hidden: tuple[int, ...]
    init_log_std: float
    normalize_obs: bool
    #: "sync": one chunk per policy version, then wait; "async": never wait
    mode: str
    #: trulyppo.transport.ZenohSettings as a dict
    zenoh: dict[str, Any] = field(default_factory=dict)
    #: seconds between heartbeats
    heartbeat_interval: float = 1.0
    #: seconds of one bounded wait for weights before re-asking the learner
    weights_poll: float = 1.0
    #: clip Box actions to the action bounds before env.step (TrainConfig.clip_actions)
    clip_actions: bool = True
    #: the run key as hex (trulyppo.runkey): weights that do not verify under it are refused
    run_key: str = ""
    #: this actor's own signing key as hex (a Ray slot's, issued by the learner); empty: the
    #: standalone actor's key derived from the run key and the actor id
    actor_key: str = ""
    #: image observations' frame shape [C, H, W] (the CNN policy); () for vectors
    obs_shape: tuple[int, ...] = ()

    def spec(self) -> PolicySpec:
        return PolicySpec(
            self.obs_dim,
            self.action_kind,
            self.act_dim,
            tuple(self.hidden),
            self.init_log_std,
            obs_shape=tuple(self.obs_shape),
        )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ActorSettings:
        kw = dict(d)
        kw["env_ids"] = tuple(int(i) for i in kw["env_ids"])
        kw["hidden"] = tuple(int(h) for h in kw["hidden"])
        kw["obs_shape"] = tuple(int(n) for n in kw.get("obs_shape", ()))
        return cls(**kw)

    @classmethod
    def for_run(
        cls,
        cfg: TrainConfig,
        run_id: str,
        name: str,
        env_ids: tuple[int, ...],
        zenoh: Mapping[str, Any],
        run_key: bytes,
        actor_key: bytes | None = None,
    ) -> ActorSettings:
        info = probe_env(cfg.env_id)
        return cls(
            run_id=run_id,
            name=name,
            env_id=cfg.env_id,
            env_ids=tuple(env_ids),
            seed=cfg.seed,
            steps_per_env=cfg.steps_per_env,
            obs_dim=info.obs_dim,
            action_kind=info.action_kind,
            act_dim=info.act_dim,
            hidden=tuple(cfg.hidden),
            init_log_std=cfg.init_log_std,
            normalize_obs=cfg.normalize_obs,
            mode=cfg.mode,
            zenoh=dict(zenoh),
            clip_actions=cfg.clip_actions,
            run_key=run_key.hex(),
            actor_key="" if actor_key is None else actor_key.hex(),
            obs_shape=info.frame_shape,
        )


#: an actor's id is its name and the incarnation token ActorLoop appends: ".<6 hex>"
INCARNATION_SUFFIX_LEN = 7
_CONNECT = "transport (Zenoh; each flag also TRULYPPO_<FLAG>)"
_SECURITY = "transport security (Zenoh user/password and TLS; see docs/reliability.md)"


@dataclass(frozen=True)
class StandaloneOptions:
    """The settings of ``trulyppo actor``: one actor process that joins a running learner."""

    run_id: str = setting(MISSING, "run id of the learner to join")
    env_id: str = setting(
        MISSING,
        "environment id, the learner's --env (the weights do not name it)",
        flag="--env",
        dest="env_id",
    )
    actor_id: str | None = setting(None, "actor name (none: ext-<random>)")
    envs: int = setting(1, "environments stepped by this actor")
    env_index: int | None = setting(
        None, "first global env index (none: a random high index, own seeds)"
    )
    seed: int = setting(0, "base seed: env i is seeded seed + i")
    steps_per_env: int = setting(
        settings.spec_of(TrainConfig, "steps_per_env").default,
        "chunk length: give the learner's --steps-per-env (the weights do not carry it; the "
        "learner trains on chunks of any length)",
    )
    max_chunks: int = setting(0, "stop after this many chunks (0: run on)")
    join_timeout: float = setting(30.0, "seconds to wait for the learner's weights")
    idle_timeout: float = setting(300.0, "stop when no new weights came for this long (0: never)")
    zenoh_connect: tuple[str, ...] = setting(
        (), "Zenoh endpoint (router or learner) to connect to", aliases=("--connect",),
        group=_CONNECT,
    )  # fmt: skip
    zenoh_config: str | None = setting(
        None, "a full Zenoh JSON5 config file", metavar="FILE", group=_CONNECT
    )
    zenoh_username: str | None = setting(
        None, "Zenoh usrpwd user name to present", flag="--zenoh-user", group=_SECURITY
    )
    zenoh_password: str | None = setting(
        None, "file holding the Zenoh password (default: $TRULYPPO_ZENOH_PASSWORD; never put a "
        "password on the command line)", secret_file_flag="--zenoh-password-file",
        group=_SECURITY,
    )  # fmt: skip
    zenoh_tls_root_ca: str | None = setting(
        None, "CA certificate that signed the other side's certificate (tls/ endpoints)",
        flag="--zenoh-tls-ca", metavar="PEM", group=_SECURITY,
    )  # fmt: skip
    zenoh_tls_cert: str | None = setting(
        None, "this actor's TLS certificate (with --zenoh-mtls)", metavar="PEM", group=_SECURITY
    )
    zenoh_tls_key: str | None = setting(None, "its private key", metavar="PEM", group=_SECURITY)
    zenoh_mtls: bool = setting(
        False, "mutual TLS: both sides present certificates signed by --zenoh-tls-ca",
        group=_SECURITY,
    )  # fmt: skip
    run_key: bytes | None = setting(
        None, "the learner's run key (its RUN_DIR/run.key): weights that do not verify under "
        "it are refused (required)", secret_file_flag="--run-key-file", group=_SECURITY,
    )  # fmt: skip

    def __post_init__(self) -> None:
        settings.check_types(self)
        if not wire.is_valid_id(self.run_id):
            raise ConfigError(f"run id {self.run_id!r} must be {wire.ID_RULE}")
        # the id on the wire is the name plus the incarnation token: check that, not the name
        suffixed = f"{self.actor_id}.{'0' * (INCARNATION_SUFFIX_LEN - 1)}"
        if self.actor_id is not None and not wire.is_valid_id(suffixed):
            raise ConfigError(
                f"actor id {self.actor_id!r} must be {wire.ID_RULE}, and at most "
                f"{wire.MAX_ACTOR_ID_LEN - INCARNATION_SUFFIX_LEN} long (a token is appended)"
            )
        if not self.env_id:
            raise ConfigError("env_id must be a non-empty string")
        for name in ("envs", "steps_per_env", "join_timeout"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("seed", "max_chunks", "idle_timeout"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.env_index is not None and self.env_index < 0:
            raise ConfigError(f"env_index must be >= 0, got {self.env_index}")
        if not self.zenoh_connect and not self.zenoh_config:
            raise ConfigError("give --connect tcp/HOST:PORT or --zenoh-config FILE")

    @classmethod
    def from_args(
        cls, args: argparse.Namespace, environ: Mapping[str, str] | None = None, **secrets: Any
    ) -> StandaloneOptions:
        """Environment < flags (``trulyppo actor`` has no YAML), plus ``secrets`` read by the
        caller; ConfigError for a bad or missing value."""
        values = {**settings.from_env(cls, environ), **settings.from_namespace(cls, args)}
        settings.require(cls, values)
        return cls(**{**values, **secrets})

    @classmethod
    def resolve_args(cls, args: argparse.Namespace) -> None:
        """The parser's step: the environment under the flags, written into ``args``; validated
        when every required setting is there (else ``trulyppo actor`` refuses it at start)."""
        values = {**settings.from_env(cls), **settings.from_namespace(cls, args)}
        if all(s.name in values for s in settings.specs(cls) if s.required):
            settings.write_back(cls(**values), args)
        else:
            settings.write_values(cls, values, args)
