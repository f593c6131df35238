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
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable, Sequence  # noqa: E402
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


class OneLineParser(argparse.ArgumentParser):
    """argparse, but a usage error is one line: ``trulyppo: error: ...``; its ``resolvers``
    run on the parsed namespace (layering the environment and the YAML under the flags), and
    a bad value they find is a usage error too."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.resolvers: list[Callable[[argparse.Namespace], None]] = []

    def parse_known_args(  # type: ignore[override]
        self, args: Sequence[str] | None = None, namespace: argparse.Namespace | None = None
    ) -> tuple[argparse.Namespace, list[str]]:
        ns, rest = super().parse_known_args(args, namespace)
        for resolve in self.resolvers:
            try:
                resolve(ns)
            except UserError as e:  # one line, as main() reports them (a YAML error has more)
                self.error(str(e).splitlines()[0] if str(e) else type(e).__name__)
        return ns, rest

    def error(self, message: str) -> NoReturn:
        sys.stderr.write(f"{PROG}: error: {message}\n")
        raise SystemExit(EXIT_USAGE)


def _add_config_flags(p: argparse.ArgumentParser) -> None:
    from trulyppo import settings
    from trulyppo.config import TrainConfig

    title = (
        "training configuration (defaults: the paper's preset; every flag can also come from "
        "the environment as TRULYPPO_<FLAG>, e.g. TRULYPPO_ACTORS=4)"
    )
    g = p.add_argument_group(title)
    settings.add_flags(g, TrainConfig, show_defaults=False)  # type: ignore[arg-type]
    s = p.add_argument_group("surrogate parameters (unset: the surrogate's preset value)")
    for name in SURROGATE_FLAGS:
        s.add_argument(
            "--" + name.replace("_", "-"),
            dest="sp_" + name,
            type=float,
            default=None,
            help=f"surrogate parameter {name}",
        )


def _add_transport_flags(p: argparse.ArgumentParser, learner: bool) -> None:
    """The learner's runtime flags (RuntimeOptions), or the standalone actor's."""
    if not learner:
        _add_actor_flags(p)
        return
    from trulyppo import settings
    from trulyppo_learner.runtime_options import GROUPS, RuntimeOptions, resolve_args

    settings.add_flags(p, RuntimeOptions, groups=GROUPS)
    if isinstance(p, OneLineParser):
        p.resolvers += [_check_run_id, resolve_args]


def _check_run_id(ns: argparse.Namespace) -> None:
    """A ``--run-id`` the transport would refuse is refused at once, by the same rule."""
    from trulyppo.errors import ConfigError
    from trulyppo.wire import ID_RULE, is_valid_id

    run_id = getattr(ns, "run_id", None)
    if run_id is not None and not is_valid_id(run_id):
        raise ConfigError(f"run id {run_id!r} must be {ID_RULE}")


def _add_actor_flags(p: argparse.ArgumentParser) -> None:
    from trulyppo import settings
    from trulyppo.actor_settings import StandaloneOptions

    settings.add_flags(p, StandaloneOptions)
    if isinstance(p, OneLineParser):
        p.resolvers.append(StandaloneOptions.resolve_args)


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
    t.add_argument(
        "--tensorboard",
        type=Path,
        default=None,
        metavar="DIR",
        help="also write TensorBoard event files to DIR (scalars named after the updates.jsonl "
        "fields, step = env steps; needs pip install 'trulyppo[tensorboard]')",
    )
    _add_config_flags(t)
    _add_transport_flags(t, learner=True)

    e = sub.add_parser("eval", help="evaluate a trained policy (deterministic, mean action)")
    e.add_argument("--run-dir", type=Path, required=True, help="run directory with checkpoints")
    e.add_argument("--episodes", type=int, default=10, help="episodes to run")
    e.add_argument("--seed", type=int, default=10_000, help="seed of the evaluation env")
    e.add_argument(
        "--video",
        type=Path,
        default=None,
        metavar="DIR",
        help="record every episode as an MP4 in DIR (headless MuJoCo rendering, EGL by "
        "default; needs pip install 'trulyppo[video]')",
    )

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
    _add_actor_flags(a)
    return p


def _fail(msg: str, code: int = EXIT_USAGE) -> NoReturn:
    sys.stderr.write(f"{PROG}: error: {msg}\n")
    raise SystemExit(code)


def env_var_name(field_name: str) -> str:
    """``TRULYPPO_<FLAG>`` of a config field: env_id -> TRULYPPO_ENV, actors -> TRULYPPO_ACTORS."""
    from trulyppo import settings
    from trulyppo.config import TrainConfig

    return settings.spec_of(TrainConfig, field_name).env


def config_from_args(args: argparse.Namespace) -> Any:
    """preset < YAML (--config) < TRULYPPO_* environment variables < flags."""
    from trulyppo import settings
    from trulyppo.config import TrainConfig, build_config

    overrides = {
        **settings.from_env(TrainConfig),
        **settings.from_namespace(TrainConfig, args),
    }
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
    """``trulyppo train``: the flags -> :func:`trulyppo_app.api.train` (or ``resume``)."""
    from trulyppo import runkey
    from trulyppo_app import api
    from trulyppo_learner.run import StopRequested
    from trulyppo_learner.runtime_options import runtime_options_from_args

    if args.resume is not None and args.overwrite:
        _fail("--resume continues a run, --overwrite replaces one: give only one")
    key = runkey.read_key_file(args.run_key_file) if args.run_key_file else None
    common: dict[str, Any] = {
        "runtime": runtime_options_from_args(args),
        "progress": not args.no_progress,
        "metrics_port": args.metrics_port,
        "metrics_host": args.metrics_host,
        "run_key": key,
        # a resumed run keeps writing TensorBoard events where it is told to (a resume marker
        # there drops the points logged after the checkpoint)
        "tensorboard": args.tensorboard,
    }
    run_dir = args.resume
    try:
        if args.resume is not None:
            run = api.resume(args.resume, **common)
        else:
            cfg = config_from_args(args)
            run_id = args.run_id or api.default_run_id(cfg.env_id, cfg.surrogate)
            run_dir = args.run_dir or Path("runs") / run_id
            run = api.train(
                cfg,
                run_dir=run_dir,
                run_id=run_id,
                overwrite=args.overwrite,
                **common,
            )
    except StopRequested as e:
        sys.stderr.write(
            f"{PROG}: {e}; final checkpoint and logs written; continue with "
            f"trulyppo train --resume {run_dir}\n"
        )
        return 128 + e.signum
    assert run.summary is not None
    print(
        f"run {run.run_id}: {run.summary.updates} updates, {run.summary.env_steps} env steps, "
        f"last mean return {run.summary.recent_return:.1f}; outputs in {run_dir}"
    )
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    if args.episodes <= 0:
        _fail("--episodes must be > 0")
    if args.video is not None:
        from trulyppo_learner.video import use_headless_gl

        use_headless_gl()  # before anything loads MuJoCo's OpenGL
    from trulyppo_learner.evaluate import evaluate

    res = evaluate(args.run_dir, args.episodes, args.seed, video_dir=args.video)
    print(
        f"{res.env_id}: return {res.mean:.2f} +- {res.std:.2f} over {len(res.returns)} "
        f"episodes (policy version {res.policy_version}, deterministic)"
    )
    for path in res.videos:
        print(f"video: {path}")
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
    # PyOpenGL logs a line at INFO on import when MUJOCO_GL=egl/osmesa (headless servers): not
    # ours to show, and it would break the one-line error contract
    logging.getLogger("OpenGL").setLevel(max(logging.WARNING, logging.getLevelName(args.log_level)))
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
