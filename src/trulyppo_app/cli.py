"""``trulyppo`` command line: train, eval, actor, plot, compare, preflight.

The composition root (``trulyppo_app``, the top layer of docs/architecture.md): the only package
that knows both services (``trulyppo_learner`` and ``trulyppo_actor``); the services import the
shared library only, and the library imports neither.
Every TrainConfig field has a flag (``--field-name``, help = the field's doc); the surrogate
parameters have their own (``--epsilon --alpha --delta --beta --kl-target``).
Bad input exits non-zero with one line on stderr, never a traceback.
"""

from __future__ import annotations

import os

# One BLAS/OpenMP thread per process, before numpy/torch load: the matrices are tiny and the
# actors and the learner share 2 cores (oversubscription costs more than it gives).
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import logging  # noqa: E402
import re  # noqa: E402
import secrets  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Sequence  # noqa: E402
from dataclasses import fields  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any, NoReturn  # noqa: E402

from trulyppo.errors import UserError  # noqa: E402

PROG = "trulyppo"
#: what the command reports in one line: errors the user can fix (trulyppo.errors.UserError and
#: its subclasses) and files that are missing or unreadable. Anything else is a bug or a failure
#: of the machine: one line with its type, and the traceback at --log-level DEBUG.
USER_ERRORS: tuple[type[BaseException], ...] = (
    UserError,
    FileNotFoundError,
    PermissionError,
    IsADirectoryError,
    NotADirectoryError,
)
EXIT_USAGE = 2
EXIT_FAILURE = 1
SURROGATE_FLAGS = ("epsilon", "alpha", "delta", "beta", "kl_target")
#: flags whose name differs from the field name
FLAG_NAMES = {"env_id": "--env"}


class OneLineParser(argparse.ArgumentParser):
    """argparse, but a usage error is one line: ``trulyppo: error: ...``."""

    def error(self, message: str) -> NoReturn:
        sys.stderr.write(f"{PROG}: error: {message}\n")
        raise SystemExit(EXIT_USAGE)


def _add_config_flags(p: argparse.ArgumentParser) -> None:
    from trulyppo.config import TrainConfig

    g = p.add_argument_group(
        "training configuration (defaults: the paper's preset; every flag can also come from "
        "the environment as TRULYPPO_<FLAG>, e.g. TRULYPPO_ACTORS=4)"
    )
    for f in fields(TrainConfig):
        if f.name == "surrogate_params":
            continue
        flag = FLAG_NAMES.get(f.name, "--" + f.name.replace("_", "-"))
        doc = f.metadata.get("doc", "")
        kw: dict[str, Any] = {"dest": f.name, "default": None, "help": doc}
        if f.type == "bool":
            kw["action"] = argparse.BooleanOptionalAction
        elif f.type == "int":
            kw["type"] = int
        elif f.type == "float":
            kw["type"] = float
        elif f.name == "hidden":
            kw["type"] = _int_list
            kw["help"] = doc + " (comma-separated, e.g. 64,64)"
        else:
            kw["type"] = str
        g.add_argument(flag, **kw)
    s = p.add_argument_group("surrogate parameters (unset: the surrogate's preset value)")
    for name in SURROGATE_FLAGS:
        s.add_argument(
            "--" + name.replace("_", "-"),
            dest="sp_" + name,
            type=float,
            default=None,
            help=f"surrogate parameter {name}",
        )


def _int_list(s: str) -> tuple[int, ...]:
    try:
        out = tuple(int(x) for x in s.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {s!r}") from None
    if not out:
        raise argparse.ArgumentTypeError("expected at least one layer size")
    return out


def _add_transport_flags(p: argparse.ArgumentParser, learner: bool) -> None:
    g = p.add_argument_group("transport (Zenoh) and cluster")
    if learner:
        g.add_argument(
            "--zenoh-listen",
            action="append",
            default=None,
            help="endpoint the learner listens on (default tcp/127.0.0.1:7447); repeatable",
        )
        g.add_argument(
            "--ray-address",
            default=None,
            help="join this Ray cluster (default: start a local Ray runtime)",
        )
        g.add_argument(
            "--metrics-port",
            type=int,
            default=9464,
            help="Prometheus /metrics port on the learner (0 disables)",
        )
        g.add_argument("--metrics-host", default="127.0.0.1", help="address /metrics binds to")
        g.add_argument(
            "--actor-timeout",
            type=float,
            default=60.0,
            help="seconds without chunks before the learner reports the actors silent",
        )
        g.add_argument(
            "--max-message-mb",
            type=float,
            default=16.0,
            help="largest accepted Zenoh message (MiB)",
        )
    g.add_argument(
        "--zenoh-connect",
        "--connect",
        action="append",
        default=None,
        help="Zenoh endpoint (router or learner) to connect to; repeatable",
    )
    g.add_argument("--zenoh-config", default=None, help="a full Zenoh JSON5 config file")
    sec = p.add_argument_group(
        "transport security (Zenoh user/password and TLS; see docs/reliability.md)"
    )
    sec.add_argument(
        "--zenoh-user",
        default=None,
        help="Zenoh usrpwd user name to present (default: $TRULYPPO_ZENOH_USER)",
    )
    sec.add_argument(
        "--zenoh-password-file",
        default=None,
        metavar="FILE",
        help="file holding the Zenoh password (default: $TRULYPPO_ZENOH_PASSWORD; never put a "
        "password on the command line)",
    )
    sec.add_argument(
        "--zenoh-tls-ca",
        default=None,
        metavar="PEM",
        help="CA certificate that signed the other side's certificate (tls/ endpoints)",
    )
    sec.add_argument(
        "--zenoh-tls-cert",
        default=None,
        metavar="PEM",
        help="this node's TLS certificate (a listening learner; with --zenoh-mtls, clients too)",
    )
    sec.add_argument("--zenoh-tls-key", default=None, metavar="PEM", help="its private key")
    sec.add_argument(
        "--zenoh-mtls",
        action="store_true",
        help="mutual TLS: both sides present certificates signed by --zenoh-tls-ca",
    )
    if learner:
        sec.add_argument(
            "--zenoh-actor-user",
            default=None,
            help="user the Ray actors present (default: --zenoh-user; $TRULYPPO_ZENOH_ACTOR_USER)",
        )
        sec.add_argument(
            "--zenoh-actor-password-file",
            default=None,
            metavar="FILE",
            help="their password file (default: the learner's; $TRULYPPO_ZENOH_ACTOR_PASSWORD)",
        )
        sec.add_argument(
            "--zenoh-actor-credentials",
            default=None,
            metavar="FILE",
            help="one user:password line per actor slot (line i: actor-<i>), so the router's "
            "ACL can hold each slot to its own keys (deploy/README.md)",
        )
        sec.add_argument(
            "--zenoh-actor-tls-dir",
            default=None,
            metavar="DIR",
            help="with --zenoh-mtls: actor-<i>.pem/.key, a certificate per actor slot "
            "(deploy/zenoh/make-certs.sh); default: the actors present the learner's",
        )
        sec.add_argument(
            "--zenoh-auth-dictionary",
            default=None,
            metavar="FILE",
            help="listening learner (no router): file of user:password lines it accepts",
        )
        x = p.add_argument_group(
            "external actors (`trulyppo actor` processes the learner did not start)"
        )
        x.add_argument(
            "--external-actors",
            type=int,
            default=0,
            help="external actors admitted at once (default 0: their chunks are refused); their "
            "steps train but do not count toward --total-steps",
        )
        x.add_argument(
            "--external-max-steps",
            type=int,
            default=None,
            help="external steps per batch at most (default: one batch, actors x envs x steps)",
        )
        x.add_argument(
            "--external-max-reward",
            type=float,
            default=1e3,
            help="largest |reward| accepted from an external actor (checked before any statistic)",
        )
        x.add_argument(
            "--external-max-obs",
            type=float,
            default=1e4,
            help="largest |observation| accepted from an external actor",
        )
        f = p.add_argument_group("fault tolerance")
        f.add_argument(
            "--actor-max-restarts",
            type=int,
            default=3,
            help="times a crashed or hung actor is restarted before the run goes on without it",
        )
        f.add_argument(
            "--heartbeat-timeout",
            type=float,
            default=10.0,
            help="seconds without a heartbeat before an actor is declared hung and restarted",
        )
        f.add_argument(
            "--startup-timeout",
            type=float,
            default=120.0,
            help="seconds an actor may take to report once its process runs (counted from when "
            "it answers Ray, not from its creation: a loaded node may take long to start it)",
        )
        f.add_argument(
            "--sync-wait",
            type=float,
            default=10.0,
            help="sync mode: seconds a batch waits for actors that are down (restarting, hung) "
            "after its first chunk arrived; then it trains on the live actors' chunks",
        )
    if learner:
        sec.add_argument(
            "--run-key-file",
            default=None,
            metavar="FILE",
            help="the run key (hex, >= 32 bytes) that authenticates the weights (default: a new "
            "random key, kept in RUN_DIR/run.key for standalone actors and resumes)",
        )
    else:
        sec.add_argument(
            "--run-key-file",
            default=None,
            metavar="FILE",
            help="the learner's run key (its RUN_DIR/run.key): weights that do not verify under "
            "it are refused (required)",
        )
        p.add_argument(
            "--idle-timeout",
            type=float,
            default=300.0,
            help="stop when no new weights came for this many seconds (0: never)",
        )


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(
        prog=PROG,
        description="Truly PPO and the surrogates it compares, "
        "as a distributed actor-learner service.",
    )
    from trulyppo import __version__

    p.add_argument("--version", action="version", version=f"trulyppo {__version__}")
    p.add_argument(
        "--log-level",
        default="INFO",
        choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        help="logging level",
    )
    sub = p.add_subparsers(dest="command", required=True, parser_class=OneLineParser)

    t = sub.add_parser("train", help="train a policy (learner + actors)")
    t.add_argument("--config", type=Path, default=None, help="YAML config file (flags override)")
    t.add_argument(
        "--run-dir", type=Path, default=None, help="output directory (default runs/RUN_ID)"
    )
    t.add_argument("--run-id", default=None, help="name of the run (default: generated)")
    t.add_argument(
        "--resume",
        type=Path,
        default=None,
        metavar="RUN_DIR",
        help="continue the killed run in RUN_DIR from its latest checkpoint",
    )
    t.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the run already in --run-dir (its logs and checkpoints); without it such a "
        "directory is refused",
    )
    t.add_argument("--no-progress", action="store_true", help="plain log lines, no progress bar")
    _add_config_flags(t)
    _add_transport_flags(t, learner=True)

    e = sub.add_parser("eval", help="evaluate a trained policy (deterministic, mean action)")
    e.add_argument("--run-dir", type=Path, required=True, help="run directory with checkpoints")
    e.add_argument("--episodes", type=int, default=10, help="episodes to run")
    e.add_argument("--seed", type=int, default=10_000, help="seed of the evaluation env")

    c = sub.add_parser(
        "compare",
        help="a resumable grid of runs (envs x surrogates x seeds) and the paper's tables",
        description="Runs every env x surrogate variant x seed (skipping finished runs, resuming "
        "interrupted ones), then writes OUT/results.md and the paper's figures per env. A "
        "variant is a surrogate with optional ':key=value' overrides, e.g. ppo:epsilon=0.6.",
    )
    c.add_argument(
        "--env",
        dest="envs",
        action="append",
        required=True,
        help="environment id(s), comma-separated or repeated",
    )
    c.add_argument(
        "--surrogates",
        required=True,
        help="comma-separated variants: name[:key=value...], e.g. ppo,ppo:epsilon=0.6,truly-ppo",
    )
    c.add_argument("--seeds", type=int, default=3, help="seeds 0..N-1 (default 3)")
    c.add_argument(
        "--seed-list", default=None, help="explicit comma-separated seeds (overrides --seeds)"
    )
    c.add_argument("--total-steps", type=int, default=1_000_000, help="env steps per run")
    c.add_argument("--out", type=Path, required=True, help="output directory of the grid")
    c.add_argument(
        "--jobs",
        type=int,
        default=None,
        help="runs at a time (default: the CPU count; each in-process run uses one core)",
    )
    c.add_argument(
        "--eval-every",
        type=int,
        default=1,
        help="updates between deterministic evaluations (default 1: the paper's protocol)",
    )
    c.add_argument(
        "--eval-episodes", type=int, default=1, help="episodes per evaluation (default 1)"
    )
    c.add_argument(
        "--runtime",
        choices=["inprocess", "ray"],
        default="inprocess",
        help="runtime of each run (default inprocess: same results as the sync distributed mode)",
    )
    c.add_argument(
        "--set",
        dest="sets",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a training setting or surrogate parameter for every run (repeatable)",
    )
    c.add_argument(
        "--report-only", action="store_true", help="only rewrite results.md and the figures"
    )

    pf = sub.add_parser(
        "preflight",
        help="refuse placeholder or short deployment secrets (run before a stack starts)",
    )
    pf.add_argument(
        "--secret",
        dest="secrets",
        action="append",
        default=None,
        metavar="ENV_VAR",
        help="an environment variable that must hold a real secret (repeatable; default: "
        "RAY_AUTH_TOKEN, TRULYPPO_ZENOH_PASSWORD, TRULYPPO_ZENOH_ACTOR_PASSWORD, "
        "GRAFANA_ADMIN_PASSWORD)",
    )

    pl = sub.add_parser("plot", help="the paper's figure set from run directories")
    pl.add_argument("run_dirs", nargs="+", type=Path, metavar="RUN_DIR")
    pl.add_argument("--out", type=Path, required=True, help="output PNG")

    a = sub.add_parser("actor", help="run one actor as a plain process that joins a learner")
    a.add_argument("--run-id", required=True, help="run id of the learner to join")
    a.add_argument("--actor-id", default=None, help="actor name (default: ext-<random>)")
    a.add_argument(
        "--env", dest="env_id", default=None, help="environment id (default: the learner's)"
    )
    a.add_argument("--envs", type=int, default=1, help="environments stepped by this actor")
    a.add_argument(
        "--env-index",
        type=int,
        default=None,
        help="first global env index (default: random high index, own seeds)",
    )
    a.add_argument("--seed", type=int, default=0, help="base seed")
    a.add_argument(
        "--steps-per-env", type=int, default=None, help="chunk length (default: learner's)"
    )
    a.add_argument(
        "--max-chunks", type=int, default=0, help="stop after this many chunks (0: run on)"
    )
    a.add_argument(
        "--join-timeout", type=float, default=30.0, help="seconds to wait for the learner"
    )
    _add_transport_flags(a, learner=False)
    return p


def _fail(msg: str, code: int = EXIT_USAGE) -> NoReturn:
    sys.stderr.write(f"{PROG}: error: {msg}\n")
    raise SystemExit(code)


def _default_run_id(env_id: str, surrogate: str) -> str:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    base = re.sub(r"[^A-Za-z0-9_.-]", "_", f"{env_id}-{surrogate}").lstrip("_.-")[:40]
    return f"{base or 'run'}-{stamp}-{secrets.token_hex(2)}"


def env_var_name(field_name: str) -> str:
    """``TRULYPPO_<FLAG>`` of a config field: env_id -> TRULYPPO_ENV, actors -> TRULYPPO_ACTORS."""
    flag = FLAG_NAMES.get(field_name, "--" + field_name.replace("_", "-"))
    return "TRULYPPO_" + flag.lstrip("-").replace("-", "_").upper()


def _from_env(f: Any, raw: str) -> Any:
    """Parse an env var the way its flag would be parsed; a bad value is a one-line error."""
    name = env_var_name(f.name)
    try:
        if f.type == "bool":
            low = raw.strip().lower()
            if low not in ("1", "true", "yes", "on", "0", "false", "no", "off"):
                raise ValueError(raw)
            return low in ("1", "true", "yes", "on")
        if f.type == "int":
            return int(raw)
        if f.type == "float":
            return float(raw)
        if f.name == "hidden":
            return _int_list(raw)
        return raw
    except (ValueError, argparse.ArgumentTypeError):
        _fail(f"environment variable {name}={raw!r} is not a valid {f.type}")


def config_from_args(args: argparse.Namespace) -> Any:
    """preset < YAML (--config) < TRULYPPO_* environment variables < flags."""
    from trulyppo.config import TrainConfig, build_config

    overrides: dict[str, Any] = {}
    for f in fields(TrainConfig):
        if f.name == "surrogate_params":
            continue
        v = getattr(args, f.name, None)
        if v is None and (raw := os.environ.get(env_var_name(f.name))) not in (None, ""):
            v = _from_env(f, raw)
        if v is not None:
            overrides[f.name] = v
    sp: dict[str, float] = {}
    for n in SURROGATE_FLAGS:
        v = getattr(args, "sp_" + n)
        raw = os.environ.get("TRULYPPO_" + n.upper())
        if v is None and raw:
            try:
                v = float(raw)
            except ValueError:
                _fail(f"environment variable TRULYPPO_{n.upper()}={raw!r} is not a number")
        if v is not None:
            sp[n] = v
    if sp:
        overrides["surrogate_params"] = sp
    return build_config(overrides, args.config)


def cmd_train(args: argparse.Namespace) -> int:
    from trulyppo.config import TrainConfig
    from trulyppo.wire import ID_RULE, is_valid_id
    from trulyppo_learner.checkpoint import load_latest
    from trulyppo_learner.run import InProcessRuntime, StopRequested, read_run_uuid, train

    if args.resume is not None:
        if args.overwrite:
            _fail("--resume continues a run, --overwrite replaces one: give only one")
        run_dir = args.resume
        _, st = load_latest(run_dir, read_run_uuid(run_dir))
        cfg = TrainConfig.from_mapping({**st["config"], "hidden": tuple(st["config"]["hidden"])})
        run_id = str(st["run_id"])
    else:
        cfg = config_from_args(args)
        run_id = args.run_id or _default_run_id(cfg.env_id, cfg.surrogate)
        run_dir = args.run_dir or Path("runs") / run_id
    if not is_valid_id(run_id):
        _fail(f"run id {run_id!r} must be {ID_RULE}")
    metrics = None
    if args.metrics_port:
        from trulyppo_learner.metrics import LearnerMetrics

        metrics = LearnerMetrics(run_id, cfg.surrogate, cfg.env_id)
        try:
            port = metrics.serve(args.metrics_host, args.metrics_port)
        except OSError as e:
            _fail(str(e), EXIT_FAILURE)
        logging.getLogger("trulyppo").info(
            "metrics on http://%s:%d/metrics", args.metrics_host, port
        )
    try:
        if cfg.runtime == "inprocess":
            if cfg.mode != "sync":
                _fail("--mode async needs --runtime ray (in-process collection is sequential)")
            runtime: Any = InProcessRuntime(cfg, run_id, metrics)
        else:
            from dataclasses import replace

            from trulyppo import runkey
            from trulyppo_actor.actor import RolloutActor
            from trulyppo_learner.distributed import DistributedRuntime
            from trulyppo_learner.runtime_options import runtime_options_from_args

            key_file = run_dir / runkey.KEY_FILE
            if args.run_key_file:
                key = runkey.read_key_file(args.run_key_file)
            elif args.resume is not None and key_file.exists():
                key = runkey.read_key_file(key_file)  # standalone actors keep working
            else:
                key = runkey.new_key()
            opts = replace(runtime_options_from_args(args), run_key=key, run_key_file=key_file)
            runtime = DistributedRuntime(cfg, run_id, RolloutActor, opts, metrics)
        try:
            learner = train(
                cfg,
                run_dir,
                run_id,
                runtime,
                resume=args.resume is not None,
                overwrite=args.overwrite,
                progress=not args.no_progress,
                metrics=metrics,
            )
        except StopRequested as e:
            sys.stderr.write(
                f"{PROG}: {e}; final checkpoint and logs written; continue with "
                f"trulyppo train --resume {run_dir}\n"
            )
            return 128 + e.signum
    finally:
        if metrics is not None:
            metrics.close()
    print(
        f"run {run_id}: {learner.updates} updates, {learner.env_steps} env steps, "
        f"last mean return {learner.recent_mean():.1f}; outputs in {run_dir}"
    )
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from trulyppo_learner.evaluate import evaluate

    if args.episodes <= 0:
        _fail("--episodes must be > 0")
    res = evaluate(args.run_dir, args.episodes, args.seed)
    print(
        f"{res.env_id}: return {res.mean:.2f} +- {res.std:.2f} over {len(res.returns)} "
        f"episodes (policy version {res.policy_version}, deterministic)"
    )
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from trulyppo_learner.plot import plot_runs

    info = plot_runs(args.run_dirs, args.out)
    print(
        f"wrote {args.out} ({info.size_px[0]}x{info.size_px[1]}, {len(info.panel_titles)} panels, "
        f"surrogates: {', '.join(info.surrogates)})"
    )
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    from trulyppo_app import compare as C

    try:
        envs = [e for raw in args.envs for e in C.parse_list(raw)]
        variants = C.parse_variants(args.surrogates)
        if args.seed_list is not None:
            try:
                seeds = [int(x) for x in C.parse_list(args.seed_list)]
            except ValueError:
                raise C.GridError(f"--seed-list must be integers, got {args.seed_list!r}") from None
        else:
            if args.seeds < 1:
                raise C.GridError(f"--seeds must be >= 1, got {args.seeds}")
            seeds = list(range(args.seeds))
        if any(x < 0 for x in seeds):
            raise C.GridError("seeds must be >= 0")
        common: dict[str, Any] = dict(C.parse_assignment(a) for a in args.sets)
        common.setdefault("eval_every", args.eval_every)
        common.setdefault("eval_episodes", args.eval_episodes)
        common.setdefault("runtime", args.runtime)
        plans = C.plan_grid(args.out, envs, variants, seeds, args.total_steps, common)
    except C.GridError as e:
        _fail(str(e))
    command = "trulyppo " + " ".join(sys.argv[1:])
    failed = 0
    if not args.report_only:
        jobs = args.jobs if args.jobs is not None else (os.cpu_count() or 1)
        if args.runtime == "ray" and args.jobs is None:
            jobs = 1  # a Ray run already uses every core (its actors and the learner)
        try:
            outcome = C.run_grid(plans, jobs)
        except C.GridError as e:
            _fail(str(e))
        if outcome.interrupted:
            return 130
        failed = len(outcome.failed)
    md, pngs = C.write_report(args.out, command)
    print(f"wrote {md} and {len(pngs)} figure(s)")
    if failed:
        sys.stderr.write(f"{PROG}: error: {failed} run(s) failed; rerun to retry them\n")
        return EXIT_FAILURE
    return 0


def cmd_preflight(args: argparse.Namespace) -> int:
    from trulyppo_app.preflight import DEFAULT_SECRETS, problems

    names = args.secrets or list(DEFAULT_SECRETS)
    bad = problems(names)
    for line in bad:
        sys.stderr.write(f"{PROG}: error: {line}\n")
    if bad:
        return EXIT_FAILURE
    print(f"preflight: {len(names)} secrets set, none a placeholder or shorter than 32 bytes")
    return 0


def cmd_actor(args: argparse.Namespace) -> int:
    from trulyppo_actor.standalone import run_standalone

    return run_standalone(args)


COMMANDS = {
    "train": cmd_train,
    "eval": cmd_eval,
    "plot": cmd_plot,
    "actor": cmd_actor,
    "compare": cmd_compare,
    "preflight": cmd_preflight,
}


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    code = EXIT_FAILURE
    try:
        code = COMMANDS[args.command](args)
    except USER_ERRORS as e:
        sys.stderr.write(
            f"{PROG}: error: {str(e).splitlines()[0] if str(e) else type(e).__name__}\n"
        )
        code = EXIT_USAGE
    except KeyboardInterrupt:
        sys.stderr.write(f"{PROG}: interrupted\n")
        code = 130
    except SystemExit as e:  # _fail(): keep its status for the exit guard, then leave with it
        code = e.code if isinstance(e.code, int) else EXIT_FAILURE
        raise
    except Exception as e:  # a fatal error anywhere (a Ray or Zenoh failure): one line
        logging.getLogger("trulyppo").debug("fatal error", exc_info=True)
        sys.stderr.write(
            f"{PROG}: error: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}\n"
        )
        code = EXIT_FAILURE
    finally:
        _exit_if_threads_linger(code)
    return code


#: seconds non-daemon threads (a library's) get to finish after the command returned
EXIT_GRACE_S = 5.0


def _exit_if_threads_linger(code: int) -> None:
    """Every exit path exits: if a non-daemon thread some library left behind would keep the
    interpreter alive after the command is done, give it EXIT_GRACE_S and then leave anyway."""
    import threading

    deadline = time.monotonic() + EXIT_GRACE_S
    while True:
        others = [
            t
            for t in threading.enumerate()
            if t is not threading.current_thread() and not t.daemon and t.is_alive()
        ]
        if not others:
            return
        if time.monotonic() >= deadline:
            logging.getLogger("trulyppo").warning(
                "exiting although threads are still running: %s",
                ", ".join(t.name for t in others),
            )
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(code)
        time.sleep(0.1)


if __name__ == "__main__":
    raise SystemExit(main())
