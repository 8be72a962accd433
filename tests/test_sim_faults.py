"""The lockstep simulator meets faults the way a live swarm does, because every robot runs the same
`shared.loop.RobotLoop` there as a peer does: a blind camera trips the own-pose watchdog, a frozen
leader the followers' leader watchdog and then a failover, a killed leader a failover around its
body, and a robot without a program is an obstacle.  These are the behaviours tests/test_runtime.py
asserts on real processes.  (Kills and freezes are operator events; tests/test_events.py has the
rest of a session.)"""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from rig import short_scenario_file

from runtime.files import load_scenario
from shared.config import ConfigError, Scenario
from shared.metrics import compute_metrics
from tools.sim import Sim


def _scenario(tmp_path: Path, faults: str, duration: float = 40.0) -> Scenario:
    return load_scenario(short_scenario_file(tmp_path, faults, duration))


class Trace:
    """A simulation ticked by hand, keeping what each robot published (as its state on Zenoh would
    say it) and the true poses at every tick."""

    def __init__(self, scenario: Scenario) -> None:
        self.sim = Sim(scenario)
        self.ticks = 0
        self.published: dict[int, list[tuple[float, str, str, float, str, int | None]]] = {}
        self.truth: list[tuple[float, dict[int, tuple[float, float, float]]]] = []

    def run(self, until_s: float) -> Trace:
        sim = self.sim
        while (t := self.ticks * sim.period) <= until_s + 1e-9:
            self.truth.append((t, dict(zip(sim.ids, sim.truth, strict=True))))
            sim.tick(self.ticks)
            for rid, out in sim.last.items():
                heard = sim.heard.get(rid)
                if heard is not None and heard.t == t:  # (t, mode, reason, v, role, leader)
                    self.published.setdefault(rid, []).append(
                        (t, out.mode, out.reason, out.v, out.role, out.leader)
                    )
            self.ticks += 1
        return self


def test_a_blind_camera_stops_every_robot_on_its_own_pose_watchdog_and_they_resume(tmp_path: Path) -> None:
    scenario = _scenario(tmp_path, "[[sim.faults]]\nkind = 'blind'\nfrom_s = 5.0\nfor_s = 1.0\n")
    trace = Trace(scenario).run(8.0)
    for rid in (1, 2, 3):
        seen = trace.published[rid]
        stopped = [(t, reason) for t, _, reason, *_ in seen if reason.startswith("own pose stale")]
        assert stopped, f"robot {rid} never stopped for its stale pose"
        first_t, reason = stopped[0]
        age = float(reason.split("(")[1].split(" s")[0])
        assert 0.295 <= age <= 0.4, reason  # the last frame was captured just before 5.0 s
        assert 5.0 + 0.29 <= first_t <= 5.0 + 0.4, first_t
        # Between the last frame and the watchdog the robot published nothing (no frame, no state),
        # and its wheels halted at the motor driver's timeout, before the watchdog fired.
        assert not [t for t, *_ in seen if 4.99 < t < first_t - 1e-9]
        halted = [pose[rid] for t, pose in trace.truth if 5.0 + 0.25 < t <= first_t]
        assert len(halted) >= 2 and all(p == halted[0] for p in halted), f"robot {rid} moved after 0.25 s"
        resumed = [t for t, mode, reason, v, *_ in seen if t >= 6.0 and not reason and v > 0.01]
        assert resumed and resumed[0] <= 6.0 + 2 * trace.sim.period, f"robot {rid} did not drive again"


def test_followers_stop_when_the_leader_freezes_then_follow_the_next_leader(tmp_path: Path) -> None:
    scenario = _scenario(tmp_path, "[[events]]\nkind = 'freeze'\nrobot = 1\nt_s = 4.0\n")
    trace = Trace(scenario).run(8.0)
    seen, sim = trace.published, trace.sim
    for rid in (2, 3):
        stale = [t for t, _, reason, *_ in seen[rid] if reason == "leader 1 state stale"]
        assert stale and 4.5 <= stale[0] <= 4.6, f"robot {rid}: {stale[:1]}"
    # Once the lease drops robot 1's token, robot 2 leads the same mission and robot 3 follows it.
    # (It may lead `blocked` at first: the frozen robot 1 stands in its way, a stray it must go round.)
    lead = [
        t for t, mode, _, _, role, _ in seen[2] if role == "leader" and mode in ("goal", "avoid", "blocked")
    ]
    assert lead and 5.0 <= lead[0] <= 5.1, lead[:1]
    follows = [t for t, mode, _, _, _, leader in seen[3] if leader == 2 and mode in ("formation", "forming")]
    assert follows and follows[0] <= lead[0] + 0.1
    assert not [t for t, *_ in seen[1] if t >= 4.0], "a frozen program published"
    still = [pose[1] for t, pose in trace.truth if t > 4.0 + 0.25]  # its driver's timeout halted it
    assert still and all(p == still[0] for p in still)
    assert trace.truth[round(4.0 / sim.period)][1][1] != still[0], "it was not driving when it froze"


def test_a_killed_leader_is_an_obstacle_and_the_new_leader_reaches_the_goal(tmp_path: Path) -> None:
    scenario = _scenario(tmp_path, "[[events]]\nkind = 'kill'\nrobot = 1\nt_s = 3.0\n", 60.0)
    sim = Sim(scenario)
    record = sim.run()
    assert sim.last[2].role == "leader" and sim.last[2].mode == "arrived"
    assert sim.last[3].leader == 2 and sim.last[3].role == "follower"
    lead = sim.truth[sim.ids.index(2)]
    assert math.hypot(lead[0] - 2.2, lead[1] - 1.0) < 0.01
    metrics, _ = compute_metrics(record)
    body = scenario.agent.robot.body_radius_m
    print(f"closest robots {metrics['min_inter_robot_distance_m'] * 1000:.0f} mm apart")
    assert metrics["min_inter_robot_distance_m"] >= 2 * body  # they went around the dead robot


def test_a_robot_without_a_program_is_an_obstacle_the_swarm_goes_around(tmp_path: Path) -> None:
    stray = "[[sim.faults]]\nkind = 'stray'\nid = 9\nx = 1.6\ny = 1.0\n"
    scenario = _scenario(tmp_path, stray, 60.0)
    sim = Sim(scenario)
    record = sim.run()
    assert sim.last[1].mode == "arrived"
    closest = min(math.hypot(x - 1.6, y - 1.0) for x, y in record.fine_pose[:, :, :2].reshape(-1, 2).tolist())
    body = scenario.agent.robot.body_radius_m
    print(f"closest approach to the stray {closest * 1000:.0f} mm (centres)")
    assert closest >= 2 * body, f"a robot came {closest:.3f} m from the stray's centre"
    leader = record.fine_pose[:, record.robot_ids.index(1)]
    assert float(abs(leader[:, 1] - 1.0).max()) > 0.1, "the leader never went around the stray"


@pytest.mark.parametrize(
    ("fault", "problem"),
    [
        ("kind = 'stray'\nid = 2\nx = 0\ny = 0\n", "one of the scenario's robots"),
        ("kind = 'blind'\nrobots = [1, 8]\n", "no robot 8"),
        ("kind = 'melt'\nrobot = 1\n", "unknown value 'melt'"),
        ("kind = 'blind'\nfor_s = -1\n", "must be > 0"),
        ("kind = 'kill'\nrobot = 1\n", "'kill' is an operator event now"),
    ],
)
def test_a_broken_fault_is_refused_with_its_key(tmp_path: Path, fault: str, problem: str) -> None:
    with pytest.raises(ConfigError, match=problem) as caught:
        _scenario(tmp_path, "[[sim.faults]]\n" + fault)
    assert "sim.faults[0]" in str(caught.value)
