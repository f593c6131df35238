"""Per-sample trace of Truly PPO's KL mechanism during a real training run.

Why Truly PPO's max KL (``kl_max``, over the whole batch after the update) grows far past its
delta: this trains ``--surrogate`` on ``--env`` in-process and, every ``--every`` updates, runs
that update one epoch at a time (the same arithmetic and minibatch order as one E-epoch update:
the minibatch generator draws one permutation per epoch) and records, after every epoch, each
sample's KL and whether the surrogate's mechanism acts on it. For the sample with the largest
final KL it records which branch it is in: *triggered* (``kl >= delta`` and improved: the
``-alpha*kl`` term pulls it back), *not improved* (``kl >= delta`` but ``r*A < A``: no KL term,
only ``r*A``), or below delta; its ``|A|``, its action's distance from the old mean in old
standard deviations, and the share of its KL from the mean shift vs the std change.

    python scripts/kl_trace.py --env Hopper-v5 --steps 600000 --every 20 --out DIR

writes DIR/kl_trace.jsonl (one record per traced update), DIR/kl_trace.md (the summary) and
DIR/kl_trace.png (max KL after each epoch of the traced updates).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from trulyppo.config import build_config
from trulyppo.update import Batch, UpdateStats
from trulyppo_learner.core import Learner
from trulyppo_learner.run import InProcessRuntime, train


def _categorise(
    batch: Batch, ratio: np.ndarray, kl: np.ndarray, delta: float, act_dim: int
) -> dict[str, Any]:
    adv = batch.adv
    improved = ratio * adv >= adv
    above = kl >= delta
    trig = above & improved
    i = int(np.argmax(kl))
    mu_old = batch.dist_old[i, :act_dim]
    ls_old = batch.dist_old[i, act_dim:]
    z = (batch.actions[i] - mu_old) / np.exp(ls_old)
    return {
        "kl_max": float(kl[i]),
        "argmax": i,
        "argmax_branch": "triggered" if trig[i] else ("not_improved" if above[i] else "below"),
        "argmax_abs_adv": float(abs(adv[i])),
        "argmax_abs_adv_percentile": float((np.abs(adv) < abs(adv[i])).mean() * 100),
        "argmax_action_z": float(np.linalg.norm(z)),
        "above_delta_fraction": float(above.mean()),
        "triggered_fraction": float(trig.mean()),
        "not_improved_above_fraction": float((above & ~improved).mean()),
        "kl_max_triggered": float(kl[trig].max()) if trig.any() else 0.0,
        "kl_max_not_improved": float(kl[above & ~improved].max())
        if (above & ~improved).any()
        else 0.0,
    }


class Tracer:
    """Replaces ``learner.updater.update``; every ``every``-th update runs epoch by epoch."""

    def __init__(self, learner: Learner, every: int, out: Path):
        self.learner = learner
        self.inner = learner.updater.update
        self.every = every
        self.count = learner.updates
        self.file = open(out, "w")  # noqa: SIM115
        learner.updater.update = self.update  # type: ignore[method-assign]

    def update(self, batch: Batch, surrogate: Any, rng: np.random.Generator) -> UpdateStats:
        self.count += 1
        if self.count % self.every:
            return self.inner(batch, surrogate, rng)
        up = self.learner.updater
        settings = up.settings
        spec = self.learner.spec
        up.settings = replace(settings, epochs=1)
        epochs: list[dict[str, Any]] = []
        try:
            for _ in range(settings.epochs):
                st = self.inner(batch, surrogate, rng)
                epochs.append(
                    _categorise(batch, st.ratio, st.kl, surrogate.diagnostic_delta, spec.act_dim)
                )
        finally:
            up.settings = settings
        # the final sample's KL split into the mean-shift and the std-change parts
        d = spec.act_dim
        dist_new, _ = up.forward(batch.obs.astype(up.flat.dtype))
        i = epochs[-1]["argmax"]
        mu_o = batch.dist_old[i, :d]
        mu_n, ls_n = dist_new[i, :d].astype(float), dist_new[i, d:].astype(float)
        mean_part = float(np.sum((mu_o - mu_n) ** 2 / (2 * np.exp(2 * ls_n))))
        # where r*A - alpha*kl stops moving a state's mean if it were free: d(rA)/dmu =
        # r A (a - mu)/std^2 balances alpha (mu - mu_old)/std^2, i.e. the mean-shift KL
        # (r |A| |z| / alpha)^2 / 2 with z = (a - mu)/std: set by |A z| and alpha, not by delta
        alpha = getattr(surrogate, "_values", {}).get("alpha")
        eq: dict[str, Any] = {}
        if alpha:
            mu_all = dist_new[:, :d].astype(float)
            std_all = np.exp(dist_new[:, d:].astype(float))
            zn = np.linalg.norm((batch.actions - mu_all) / std_all, axis=1)
            kl_eq = (st.ratio * np.abs(batch.adv) * zn / alpha) ** 2 / 2
            trig = (st.kl >= surrogate.diagnostic_delta) & (st.ratio * batch.adv >= batch.adv)
            eq = {
                "argmax_kl_equilibrium": float(kl_eq[i]),
                "triggered_kl_over_equilibrium_median": float(
                    np.median(st.kl[trig] / np.maximum(kl_eq[trig], 1e-12))
                )
                if trig.any()
                else None,
                "triggered_kl_equilibrium_max": float(kl_eq[trig].max()) if trig.any() else None,
            }
        first_above = next(
            (k + 1 for k, e in enumerate(epochs) if e["kl_max"] >= surrogate.diagnostic_delta),
            None,
        )
        rec = {
            "update": self.count,
            "env_steps": self.learner.env_steps + len(batch),
            "std_mean": float(np.exp(ls_n).mean()),
            "delta": surrogate.diagnostic_delta,
            "epochs": epochs,
            "final": epochs[-1],
            "argmax_kl_mean_shift_share": mean_part / max(epochs[-1]["kl_max"], 1e-12),
            "first_epoch_with_kl_above_delta": first_above,
            **eq,
        }
        self.file.write(json.dumps(rec) + "\n")
        self.file.flush()
        return st


def _f(v: float | None) -> str:
    return "—" if v is None else f"{v:.3f}"


def summarise(records: list[dict[str, Any]], out_md: Path, out_png: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(records)
    branch = [r["final"]["argmax_branch"] for r in records]
    share = {b: branch.count(b) / n for b in ("triggered", "not_improved", "below")}
    lines = [
        f"# KL mechanism trace: {title}",
        "",
        f"{n} traced updates. For each, the sample with the largest KL after the update:",
        "",
        "| update | steps | mean std | max KL | branch of the argmax | its abs(A) (pct) "
        "| action z | mean-shift share | share above delta | triggered | not improved & above "
        "| max KL triggered / not improved | first epoch above delta "
        "| argmax: equilibrium KL | triggered: median KL / equilibrium |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in records:
        f = r["final"]
        lines.append(
            f"| {r['update']} | {r['env_steps']:,} | {r['std_mean']:.3f} | {f['kl_max']:.3f} "
            f"| {f['argmax_branch']} | {f['argmax_abs_adv']:.2f} "
            f"({f['argmax_abs_adv_percentile']:.0f}) | {f['argmax_action_z']:.2f} "
            f"| {r['argmax_kl_mean_shift_share']:.2f} | {f['above_delta_fraction']:.3f} "
            f"| {f['triggered_fraction']:.3f} | {f['not_improved_above_fraction']:.3f} "
            f"| {f['kl_max_triggered']:.3f} / {f['kl_max_not_improved']:.3f} "
            f"| {r['first_epoch_with_kl_above_delta']} "
            f"| {_f(r.get('argmax_kl_equilibrium'))} "
            f"| {_f(r.get('triggered_kl_over_equilibrium_median'))} |"
        )
    lines += [
        "",
        "Branch of the max-KL sample over the traced updates: "
        + ", ".join(f"{k} {v:.0%}" for k, v in share.items()),
        "",
        f"![max KL per epoch]({out_png.name})",
        "",
    ]
    out_md.write_text("\n".join(lines) + "\n")
    fig, ax = plt.subplots(1, 2, figsize=(13, 4.5), dpi=100)
    cmap = plt.get_cmap("viridis")
    for k, r in enumerate(records):
        ys = [e["kl_max"] for e in r["epochs"]]
        ax[0].plot(range(1, len(ys) + 1), ys, color=cmap(k / max(n - 1, 1)), linewidth=1)
    ax[0].axhline(records[0]["delta"], color="red", linestyle="--", label="delta")
    ax[0].set_yscale("log")
    ax[0].set_xlabel("epoch of the update")
    ax[0].set_ylabel("max KL over the batch after the epoch")
    ax[0].set_title("max KL within an update (colour: early -> late in training)")
    ax[0].legend()
    steps = [r["env_steps"] for r in records]
    ax[1].plot(steps, [r["final"]["kl_max_triggered"] for r in records], label="max KL, triggered")
    ax[1].plot(
        steps, [r["final"]["kl_max_not_improved"] for r in records], label="max KL, not improved"
    )
    ax[1].axhline(records[0]["delta"], color="red", linestyle="--", label="delta")
    ax[1].set_yscale("log")
    ax[1].set_xlabel("timesteps")
    ax[1].set_title("final max KL by branch")
    ax[1].legend()
    fig.tight_layout()
    fig.savefig(out_png)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--surrogate", default="truly-ppo")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=600_000)
    p.add_argument("--every", type=int, default=20, help="trace every N-th update")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args(argv)
    from trulyppo.surrogates import PARAM_KEYWORDS
    from trulyppo_app.compare import parse_assignment

    over: dict[str, Any] = {
        "env_id": a.env,
        "surrogate": a.surrogate,
        "seed": a.seed,
        "total_steps": a.steps,
        "runtime": "inprocess",
        "checkpoint_every": 0,
    }
    sp: dict[str, Any] = {}
    for s in a.sets:
        k, v = parse_assignment(s)
        (sp if k in PARAM_KEYWORDS else over)[k] = v
    if sp:
        over["surrogate_params"] = sp
    cfg = build_config(over)
    a.out.mkdir(parents=True, exist_ok=True)
    trace = a.out / "kl_trace.jsonl"
    tracer: list[Tracer] = []

    def hook(learner: Learner, _rec: dict[str, Any]) -> None:
        if not tracer:
            tracer.append(Tracer(learner, a.every, trace))

    run_dir = a.out / "run"
    train(cfg, run_dir, "kl-trace", InProcessRuntime(cfg, "kl-trace"), progress=False,
          on_update=hook)  # fmt: skip
    if tracer:
        tracer[0].file.close()
    recs = [json.loads(x) for x in trace.read_text().splitlines()]
    if not recs:
        print("no update was traced (--steps too small for --every)", file=sys.stderr)
        return 1
    params = ", ".join(f"{k}={v:g}" for k, v in cfg.resolved_surrogate_params.items())
    summarise(recs, a.out / "kl_trace.md", a.out / "kl_trace.png",
              f"{cfg.surrogate} ({params}) on {cfg.env_id}, seed {cfg.seed}")  # fmt: skip
    print(f"wrote {a.out / 'kl_trace.md'} ({len(recs)} traced updates)")
    return 0 if not math.isnan(recs[-1]["final"]["kl_max"]) else 1


if __name__ == "__main__":
    raise SystemExit(main())
