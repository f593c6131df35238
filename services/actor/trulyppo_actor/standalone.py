"""``trulyppo actor``: one actor as a plain process that joins a running learner.

For another machine or a robot: no Ray. The actor asks the learner (over Zenoh) for the current
weights, infers the network shapes from them, and then runs the same ``ActorLoop`` as the Ray
actors. In sync mode the learner counts its chunks when they carry the current policy version;
in async mode within ``--max-policy-lag``.
"""

from __future__ import annotations

import argparse
import logging
import secrets
import signal
import sys
from typing import Any

from trulyppo import runkey, transport, wire
from trulyppo.actor_settings import ActorSettings, StandaloneOptions
from trulyppo.config import field_defaults
from trulyppo.envs import probe_env
from trulyppo_actor.actor import ActorLoop

log = logging.getLogger("trulyppo.actor")

#: default first env index of a standalone actor: far above any Ray actor slot's envs, so its
#: seeds and reward-scaler streams never collide with theirs
EXTERNAL_ENV_BASE = 1_000_000


#: the policy's hidden sizes when the weights have no MLP (TrainConfig's default)
DEFAULT_HIDDEN: tuple[int, ...] = tuple(field_defaults()["hidden"])


def hidden_from_state(state: dict[str, Any]) -> tuple[int, ...]:
    """Hidden layer sizes from the policy's weight shapes (pi.<i>.weight is (out, in)); the
    CNN policy (one ``pi.weight`` head) has none, and takes the MLP default."""
    parts = [k.split(".") for k in state]
    idx = sorted(int(p[1]) for p in parts if len(p) == 3 and p[0] == "pi" and p[2] == "weight")
    if not idx:
        return DEFAULT_HIDDEN
    return tuple(int(state[f"pi.{i}.weight"].shape[0]) for i in idx[:-1])


def run_standalone(args: argparse.Namespace) -> int:
    """``trulyppo actor``: join the learner of ``--run-id`` and collect until stopped."""
    StandaloneOptions.from_args(args)  # a missing or bad setting is refused before anything
    if not getattr(args, "run_key_file", None):
        sys.stderr.write(
            "trulyppo: error: --run-key-file is required: the learner keeps its run key in "
            f"RUN_DIR/{runkey.KEY_FILE} (or was given one with --run-key-file)\n"
        )
        return 2
    key = runkey.read_key_file(args.run_key_file)
    user, password = transport.credentials(
        getattr(args, "zenoh_user", None), getattr(args, "zenoh_password_file", None)
    )
    o = StandaloneOptions.from_args(args, run_key=key, zenoh_username=user, zenoh_password=password)
    zs = transport.ZenohSettings(
        mode="client",
        listen=(),
        connect=o.zenoh_connect,
        config_file=o.zenoh_config,
        connect_timeout_s=min(10.0, max(1.0, o.join_timeout)),
        username=o.zenoh_username,
        password=o.zenoh_password,
        tls_root_ca=o.zenoh_tls_root_ca,
        tls_cert=o.zenoh_tls_cert,
        tls_key=o.zenoh_tls_key,
        tls_enable_mtls=o.zenoh_mtls,
    )
    data = _join(zs, o.run_id, key, o.join_timeout)
    if data is None:
        sys.stderr.write(
            f"trulyppo: error: no learner answered for run {o.run_id!r} at "
            f"{', '.join(o.zenoh_connect) or o.zenoh_config} within {o.join_timeout:.0f} s "
            "with weights that verify under the run key\n"
        )
        return 1
    msg = wire.decode_weights(data, run_id=o.run_id, max_bytes=zs.max_message_bytes, key=key)
    info = probe_env(o.env_id)
    first = (
        o.env_index
        if o.env_index is not None
        else (EXTERNAL_ENV_BASE + secrets.randbelow(1_000_000) * 64)
    )
    settings = ActorSettings(
        run_id=o.run_id,
        name=o.actor_id or f"ext-{secrets.token_hex(3)}",
        env_id=o.env_id,
        env_ids=tuple(range(first, first + o.envs)),
        seed=o.seed,
        steps_per_env=o.steps_per_env,
        obs_dim=info.obs_dim,
        action_kind=info.action_kind,
        act_dim=info.act_dim,
        hidden=hidden_from_state(dict(msg.state)),
        init_log_std=0.0,
        normalize_obs=bool(msg.obs_norm),
        mode=msg.mode,
        zenoh=zs.to_dict(),
        run_key=key.hex(),
        obs_shape=info.frame_shape,
    )
    loop = ActorLoop(settings, idle_timeout=o.idle_timeout if o.idle_timeout > 0 else None)

    def _stop(signum: int, _frame: Any) -> None:
        log.info("signal %d: stopping after this chunk", signum)
        loop.stop()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    try:
        result = loop.run(o.max_chunks)
    finally:
        loop.close()
    errors = ", ".join(f"{k} {v}" for k, v in sorted(result["env_errors"].items())) or "none"
    print(
        f"actor {result['actor_id']}: sent {result['chunks']} chunks, "
        f"last policy version {result['version']}; env errors: {errors}"
    )
    return 0


def _join(zs: transport.ZenohSettings, run_id: str, key: bytes, timeout: float) -> bytes | None:
    """The learner's latest weights that verify under the run key (None: none within timeout)."""
    session = transport.open_session(zs)
    try:
        for _ in range(max(1, int(timeout))):
            data = transport.fetch_latest(
                session, transport.weights_key(run_id), 1.0,
                accept=lambda d: wire.weights_mac_ok(d, key),
            )  # fmt: skip
            if data is not None:
                return data
    finally:
        session.close()
    return None
