"""Transport and cluster settings of the learner's distributed runtime (``trulyppo train``'s
runtime flags)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from trulyppo import transport
from trulyppo.errors import ConfigError

DEFAULT_LISTEN = transport.DEFAULT_ENDPOINT


@dataclass(frozen=True)
class RuntimeOptions:
    """Transport and cluster settings of the learner (flags of ``trulyppo train``)."""

    #: endpoints the learner listens on (peer mode) when it does not use a router
    zenoh_listen: tuple[str, ...] = (DEFAULT_LISTEN,)
    #: router endpoints; when set, the learner and the actors are clients of these routers
    zenoh_connect: tuple[str, ...] = ()
    #: a full Zenoh JSON5 config, used by the learner and handed to the actors
    zenoh_config: str | None = None
    #: Ray cluster to join (None: start a local runtime; "auto": the one we run in)
    ray_address: str | None = None
    #: seconds without chunks before the learner reports its actors silent
    actor_timeout: float = 60.0
    #: largest accepted message in bytes
    max_message_bytes: int = 16 << 20
    #: times Ray restarts a dead actor process (and the learner re-runs a failed slot)
    actor_max_restarts: int = 3
    #: first back-off before a crashed slot is run again; doubles per restart up to the max
    restart_backoff: float = 1.0
    restart_backoff_max: float = 30.0
    #: an actor silent (no heartbeat, no chunk) this long is hung and is restarted
    heartbeat_timeout: float = 10.0
    #: sync: how long a batch waits for actors that are down, after its first chunk arrived
    sync_wait: float = 10.0
    #: an actor whose process runs (it answers a ping) must report within this long, else it
    #: is restarted; the clock starts when the process runs, not when it was created
    startup_timeout: float = 120.0
    #: inbox capacity in messages, per lane (the learner's own actors, everyone else); async:
    #: drop-oldest beyond this
    inbox_capacity: int = 64
    #: CPUs each actor asks Ray for (None: 1, or less when there are more actors than CPUs)
    actor_num_cpus: float | None = None
    #: Zenoh user/password of the learner (optional)
    zenoh_username: str | None = None
    zenoh_password: str | None = field(default=None, repr=False)
    #: ... and of the Ray actors it starts (None: the learner's own; a separate user lets the
    #: router's access control tell actors from the learner, see deploy/zenoh/acl.json5)
    zenoh_actor_username: str | None = None
    zenoh_actor_password: str | None = field(default=None, repr=False)
    #: listening learner (peer mode): ``user:password`` lines it accepts
    zenoh_auth_dictionary: str | None = None
    #: TLS: CA of the other side; this side's certificate/key (listening, or mTLS clients)
    zenoh_tls_root_ca: str | None = None
    zenoh_tls_cert: str | None = None
    zenoh_tls_key: str | None = None
    zenoh_mtls: bool = False
    #: per actor slot (line i = slot i) its own Zenoh (user, password); empty: all share one
    zenoh_actor_credentials: tuple[tuple[str, str], ...] = field(default=(), repr=False)
    #: mTLS: a directory of actor-<i>.pem / actor-<i>.key, one certificate per actor slot
    zenoh_actor_tls_dir: str | None = None
    #: external actors (``trulyppo actor``) admitted at once; 0: none (their chunks are refused)
    external_actors: int = 0
    #: per batch at most this many external steps (None: one batch's worth, batch_size)
    external_max_steps: int | None = None
    #: magnitude limits on an external chunk's rewards and observations, checked before any
    #: statistic sees them (the learner's own actors are bounded by wire.DEFAULT_MAX_ABS)
    external_max_reward: float = 1e3
    external_max_obs: float = 1e4
    #: the run key that authenticates the weights (trulyppo.runkey; None: a new random one)
    run_key: bytes | None = field(default=None, repr=False)
    #: where the learner keeps the key for standalone actors and resumes (None: nowhere)
    run_key_file: Path | None = None

    def __post_init__(self) -> None:
        if self.actor_max_restarts < 0:
            raise ConfigError("actor_max_restarts must be >= 0")
        for name in ("restart_backoff", "heartbeat_timeout", "actor_timeout", "startup_timeout"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0")
        if not self.restart_backoff_max >= self.restart_backoff:
            raise ConfigError("restart_backoff_max must be >= restart_backoff")
        if not self.sync_wait >= 0:
            raise ConfigError("sync_wait must be >= 0")
        if self.external_actors < 0:
            raise ConfigError("external_actors must be >= 0")
        if self.external_max_steps is not None and self.external_max_steps < 0:
            raise ConfigError("external_max_steps must be >= 0")
        if not (self.external_max_reward > 0 and self.external_max_obs > 0):
            raise ConfigError("external_max_reward and external_max_obs must be > 0")


def runtime_options_from_args(args: Any) -> RuntimeOptions:
    listen = tuple(args.zenoh_listen or (DEFAULT_LISTEN,))
    connect = tuple(args.zenoh_connect or ())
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
    return RuntimeOptions(
        zenoh_listen=() if connect and not args.zenoh_listen else listen,
        zenoh_connect=connect,
        zenoh_config=args.zenoh_config,
        ray_address=args.ray_address,
        actor_timeout=float(args.actor_timeout),
        max_message_bytes=int(args.max_message_mb * (1 << 20)),
        actor_max_restarts=int(getattr(args, "actor_max_restarts", 3)),
        heartbeat_timeout=float(getattr(args, "heartbeat_timeout", 10.0)),
        sync_wait=float(getattr(args, "sync_wait", 10.0)),
        startup_timeout=float(getattr(args, "startup_timeout", 120.0)),
        zenoh_username=user,
        zenoh_password=password,
        zenoh_actor_username=actor_user,
        zenoh_actor_password=actor_password,
        zenoh_auth_dictionary=getattr(args, "zenoh_auth_dictionary", None),
        zenoh_tls_root_ca=getattr(args, "zenoh_tls_ca", None),
        zenoh_tls_cert=getattr(args, "zenoh_tls_cert", None),
        zenoh_tls_key=getattr(args, "zenoh_tls_key", None),
        zenoh_mtls=bool(getattr(args, "zenoh_mtls", False)),
        zenoh_actor_credentials=_actor_credentials(getattr(args, "zenoh_actor_credentials", None)),
        zenoh_actor_tls_dir=getattr(args, "zenoh_actor_tls_dir", None),
        external_actors=int(getattr(args, "external_actors", 0)),
        external_max_steps=getattr(args, "external_max_steps", None),
        external_max_reward=float(getattr(args, "external_max_reward", 1e3)),
        external_max_obs=float(getattr(args, "external_max_obs", 1e4)),
    )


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
