"""The actor supervisor's state machine, without Ray: a scripted backend and an injected clock.

The real Ray path (RayBackend) is covered by tests/reliability/test_actor_faults.py and
test_startup_load.py; here every rule of the supervisor's docstring is driven step by step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import pytest

from trulyppo_learner import supervisor as S
from trulyppo_learner.runtime_options import RuntimeOptions


@dataclass
class Ref:
    kind: str  # "run" or "ping"
    handle: str
    done: bool = False
    outcome: Any = None


@dataclass
class ScriptedBackend:
    """Records every call; a test decides when a reference is done and how it ended."""

    refs: list[Ref] = field(default_factory=list)
    kills: list[str] = field(default_factory=list)

    def run(self, handle: Any) -> Ref:
        self.refs.append(Ref("run", handle))
        return self.refs[-1]

    def ping(self, handle: Any) -> Ref:
        self.refs.append(Ref("ping", handle, outcome=(S.PING_OK, "")))
        return self.refs[-1]

    def done(self, refs: Any) -> list[bool]:
        return [r.done for r in refs]

    def run_outcome(self, ref: Ref) -> S.RunOutcome:
        assert ref.kind == "run"
        assert ref.done
        return ref.outcome

    def ping_outcome(self, ref: Ref) -> tuple[str, str]:
        assert ref.kind == "ping"
        assert ref.done
        return ref.outcome

    def kill(self, handle: Any) -> None:
        self.kills.append(handle)

    def pings(self, handle: str) -> list[Ref]:
        return [r for r in self.refs if r.kind == "ping" and r.handle == handle]


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def make(n: int = 1, **opts: Any) -> tuple[S.Supervisor, ScriptedBackend, Clock, list[str]]:
    backend, clock, forgotten = ScriptedBackend(), Clock(), []
    kw = {"heartbeat_timeout": 3.0, "startup_timeout": 5.0, "actor_timeout": 10.0, **opts}
    sup = S.Supervisor(backend, RuntimeOptions(**kw), forget=forgotten.append, clock=clock)
    for i in range(n):
        sup.add(i, (i,), f"h{i}")
    return sup, backend, clock, forgotten


def crash(slot: S.Slot, kind: str = S.DIED) -> None:
    slot.run_ref.done = True
    slot.run_ref.outcome = S.RunOutcome(kind, "boom")


def bring_up(sup: S.Supervisor, slot: S.Slot, clock: Clock, token: str) -> None:
    sup.alive(slot, f"actor-{slot.index}.{token}", clock.t)
    assert slot.state == S.UP


def restart(sup: S.Supervisor, backend: ScriptedBackend, slot: S.Slot, clock: Clock) -> None:
    """Let the back-off end, answer the probe ping, and see run() issued again."""
    clock.t = slot.restart_at
    sup.check(clock.t)
    probe = backend.pings(slot.handle)[-1]
    assert slot.probe_ref is probe
    assert slot.state == S.RESTARTING
    probe.done = True
    sup.check(clock.t)
    assert slot.state == S.STARTING
    assert slot.run_ref is backend.refs[-1]


def test_backoff_doubles_is_capped_and_the_slot_is_given_up_after_max_restarts() -> None:
    sup, backend, clock, _ = make(
        restart_backoff=1.0, restart_backoff_max=5.0, actor_max_restarts=5
    )
    slot = sup.slots[0]
    delays = []
    for n in range(5):
        bring_up(sup, slot, clock, f"i{n}")
        crash(slot)
        sup.check(clock.t)
        assert slot.state == S.RESTARTING
        assert slot.run_ref is None
        delays.append(slot.restart_at - clock.t)
        # nothing is probed before the back-off ends
        pings = len(backend.pings(slot.handle))
        clock.t = slot.restart_at - 0.01
        sup.check(clock.t)
        assert len(backend.pings(slot.handle)) == pings
        restart(sup, backend, slot, clock)
    assert delays == [1.0, 2.0, 4.0, 5.0, 5.0]
    assert sup.restarts == slot.restarts == 5
    bring_up(sup, slot, clock, "last")
    crash(slot)
    sup.check(clock.t)
    assert slot.state == S.DEAD
    assert slot.dead
    assert sup.restarts == 5
    clock.t += 100
    sup.check(clock.t)  # a dead slot is never probed or run again
    assert slot.state == S.DEAD
    assert backend.refs[-1].kind == "run"
    assert backend.refs[-1].done


def test_hang_is_killed_restarted_and_the_old_incarnation_ignored() -> None:
    sup, backend, clock, forgotten = make(restart_backoff=2.0)
    slot = sup.slots[0]
    bring_up(sup, slot, clock, "old")
    clock.t += 3.0  # exactly the timeout: not hung yet
    sup.check(clock.t)
    assert slot.state == S.UP
    assert backend.kills == []
    clock.t += 0.1
    sup.check(clock.t)
    assert slot.state == S.HUNG
    assert backend.kills == ["h0"]
    assert "actor-0.old" in slot.lost
    assert forgotten == ["actor-0.old"]
    assert slot.down_since == clock.t
    # the killed process's run() ends; no second kill, a restart is scheduled
    crash(slot, S.DIED)
    sup.check(clock.t)
    assert slot.state == S.RESTARTING
    assert slot.restart_at == clock.t + 2.0
    assert backend.kills == ["h0"]
    restart(sup, backend, slot, clock)
    sup.alive(slot, "actor-0.old", clock.t)  # a zombie's heartbeat
    assert slot.state == S.STARTING
    assert slot.incarnation is None
    sup.alive(slot, "actor-0.new", clock.t)
    assert slot.state == S.UP
    assert slot.incarnation == "actor-0.new"
    assert slot.down_since is None


@pytest.mark.parametrize(
    ("kind", "killed", "state"),
    [
        (S.RETURNED, True, S.RESTARTING),  # a live process is replaced by a fresh one
        (S.FAILED, True, S.RESTARTING),
        (S.DIED, False, S.RESTARTING),  # Ray restarts a dead one by itself
        (S.ERROR, False, S.RESTARTING),
        (S.GONE, False, S.DEAD),  # Ray will not restart it: no restart is counted
    ],
)
def test_how_run_ended_decides_kill_and_restart(kind: str, killed: bool, state: str) -> None:
    sup, backend, clock, _ = make()
    slot = sup.slots[0]
    bring_up(sup, slot, clock, "a")
    crash(slot, kind)
    sup.check(clock.t)
    assert slot.state == state
    assert backend.kills == (["h0"] if killed else [])
    assert sup.restarts == (0 if state == S.DEAD else 1)
    assert "actor-0.a" in slot.lost


def test_probe_retries_while_ray_restarts_and_gives_up_when_gone() -> None:
    sup, backend, clock, _ = make(restart_backoff=1.0)
    slot = sup.slots[0]
    bring_up(sup, slot, clock, "a")
    crash(slot)
    sup.check(clock.t)
    clock.t = slot.restart_at
    sup.check(clock.t)
    probe = slot.probe_ref
    probe.done, probe.outcome = True, (S.PING_RETRY, "")
    sup.check(clock.t)
    assert slot.state == S.RESTARTING
    assert slot.restart_at == clock.t + S.PROBE_RETRY_S
    assert slot.run_ref is None
    clock.t = slot.restart_at
    sup.check(clock.t)
    probe = slot.probe_ref
    assert probe is backend.pings("h0")[-1]
    probe.done, probe.outcome = True, (S.PING_GONE, "gone")
    sup.check(clock.t)
    assert slot.state == S.DEAD
    assert slot.run_ref is None


def test_startup_timeout_counts_from_when_the_process_runs() -> None:
    sup, backend, clock, _ = make(startup_timeout=5.0)
    slot = sup.slots[0]
    ready = slot.ready_ref
    clock.t += 300.0  # Ray still placing it, far beyond the start-up timeout: never restarted
    sup.check(clock.t)
    assert slot.state == S.STARTING
    assert backend.kills == []
    ready.done = True
    sup.check(clock.t)
    assert slot.process_up_at == clock.t
    assert slot.ready_ref is None
    clock.t += 5.0
    sup.check(clock.t)
    assert slot.state == S.STARTING
    clock.t += 0.1
    sup.check(clock.t)
    assert slot.state == S.HUNG
    assert backend.kills == ["h0"]


def test_hang_checks_pause_while_the_link_is_down_and_one_timeout_after() -> None:
    sup, backend, clock, _ = make()
    slot = sup.slots[0]
    bring_up(sup, slot, clock, "a")
    clock.t += 20.0
    sup.check(clock.t, link_ok=False)
    assert slot.state == S.UP
    sup.check(clock.t, link_ok=True, link_up_at=clock.t - 2.9)  # back 2.9 s ago (< 3 s)
    assert slot.state == S.UP
    sup.check(clock.t, link_ok=True, link_up_at=clock.t - 3.0)
    assert slot.state == S.HUNG
    assert backend.kills == ["h0"]


def test_all_live_actors_silent_pauses_hang_checks_for_actor_timeout_only() -> None:
    sup, _backend, clock, _ = make(2, heartbeat_timeout=3.0, actor_timeout=10.0)
    for s in sup.slots:
        bring_up(sup, s, clock, "a")
    start = clock.t
    clock.t = start + 9.0  # both silent past the heartbeat timeout: a transport fault
    sup.check(clock.t)
    assert [s.state for s in sup.slots] == [S.UP, S.UP]
    # one of them speaks: the other one's silence is a hang
    sup.alive(sup.slots[0], "actor-0.a", clock.t)
    sup.check(clock.t)
    assert [s.state for s in sup.slots] == [S.UP, S.HUNG]
    # and with both silent the pause ends after --actor-timeout
    sup2, backend2, clock2, _ = make(2, heartbeat_timeout=3.0, actor_timeout=10.0)
    for s in sup2.slots:
        bring_up(sup2, s, clock2, "a")
    clock2.t += 10.1
    sup2.check(clock2.t)
    assert [s.state for s in sup2.slots] == [S.HUNG, S.HUNG]
    assert backend2.kills == ["h0", "h1"]


def test_a_new_incarnation_seen_without_its_death_replaces_the_old_one() -> None:
    sup, _, clock, forgotten = make()
    slot = sup.slots[0]
    bring_up(sup, slot, clock, "a")
    sup.alive(slot, "actor-0.b", clock.t)
    assert slot.incarnation == "actor-0.b"
    assert forgotten == ["actor-0.a"]
    assert sup.alive_count() == 1
    assert sup.slot_by_id("actor-0.zz") is slot
    assert sup.slot_by_id("actor-1.a") is None
    assert sup.slot_by_id("robot-1") is None


class Metrics:
    def __init__(self) -> None:
        self.alive: list[int] = []
        self.restarted = 0

    def set_actors_alive(self, n: int) -> None:
        self.alive.append(n)

    def set_last_chunk_times(self, oldest: float, now: float) -> None:
        self.oldest = oldest

    def actor_restarted(self) -> None:
        self.restarted += 1


def test_health_metrics_count_only_slots_that_are_not_down() -> None:
    m = Metrics()
    backend, clock = ScriptedBackend(), Clock()
    sup = S.Supervisor(backend, RuntimeOptions(), metrics=m, clock=clock)
    for i in range(3):
        sup.add(i, (i,), f"h{i}")
    sup.publish_health()
    assert m.alive == [3]
    assert math.isnan(m.oldest)
    bring_up(sup, sup.slots[0], clock, "a")
    bring_up(sup, sup.slots[1], clock, "a")
    crash(sup.slots[1])
    sup.check(clock.t)
    sup.publish_health()
    assert m.alive[-1] == 2
    assert m.restarted == 1
