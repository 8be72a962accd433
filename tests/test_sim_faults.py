"""The lockstep simulator meets faults the way a live swarm does, because every robot runs the same
`shared.loop.RobotLoop` there as a peer does: a blind camera trips the own-pose watchdog, a frozen
leader the followers' leader watchdog and then a failover, a killed leader a failover around its
body, and a robot without a program is an obstacle.  These are the behaviours tests/test_runtime.py
asserts on real processes."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from runtime.files import load_scenario
from shared.config import ConfigError, Scenario
from shared.metrics import compute_metrics
from tools.sim import Sim

SHORT = """
name = "short"
description = "three robots in a triangle drive 1.2 m to a goal on an empty floor"
[sim]
duration_s = {duration}
[[robots]]
id = 1
x = 1.0
y = 1.0
theta_deg = 0
[[robots]]
id = 2
[[robots]]
id = 3
[formation]
shape = "triangle"
spacing_m = 0.3
start_in_formation = true
[mission]
goal = [2.2, 1.0]
cruise_speed_mps = 0.1
"""


def _scenario(tmp_path: Path, faults: str, duration: float = 40.0) -> Scenario:
    path = tmp_path / "faulty.toml"
    path.write_text(SHORT.format(duration=duration) + faults, encoding="utf-8")
    return load_scenario(path)


def _run(sim: Sim, until_s: float, watch: dict[int, list[tuple[float, str, str, float]]]) -> None:
    """Tick until `until_s`, keeping each robot's published (t, mode, reason, v) and role changes."""
    k = len(watch.get(0, []))
    while (t := k * sim.period) <= until_s + 1e-9:
        sim.tick(k)
        for rid, out in sim.last.items():
            heard = sim.heard.get(rid)
            if heard is not None and heard.t == t:
                watch.setdefault(rid, []).append((t, out.mode, out.reason, out.v, out.role, out.leader))
        watch.setdefault(0, []).append((t,))
        k += 1


def test_a_blind_camera_stops_every_robot_on_its_own_pose_watchdog_and_they_resume(tmp_path: Path) -> None:
    scenario = _scenario(tmp_path, "[[sim.faults]]\nkind = 'blind'\nfrom_s = 5.0\nfor_s = 1.0\n")
    sim, seen = Sim(scenario), {}
    _run(sim, 8.0, seen)
    for rid in (1, 2, 3):
        stopped = [(t, reason) for t, _, reason, *_ in seen[rid] if reason.startswith("own pose stale")]
        assert stopped, f"robot {rid} never stopped for its stale pose"
        first_t, reason = stopped[0]
        age = float(reason.split("(")[1].split(" s")[0])
        assert 0.295 <= age <= 0.4, reason  # the last frame was captured just before 5.0 s
        assert 5.0 + 0.29 <= first_t <= 5.0 + 0.4, first_t
        # Between the last frame and the watchdog the robot published nothing (no frame, no state),
        # and its wheels halted at the motor driver's timeout; it drives again on the first frame.
        assert not [t for t, *_ in seen[rid] if 4.99 < t < first_t - 1e-9]
        resumed = [t for t, mode, reason, v, *_ in seen[rid] if t >= 6.0 and not reason and v > 0.01]
        assert resumed and resumed[0] <= 6.0 + 2 * sim.period, f"robot {rid} did not drive again"


def test_followers_stop_when_the_leader_freezes_then_follow_the_next_leader(tmp_path: Path) -> None:
    scenario = _scenario(tmp_path, "[[sim.faults]]\nkind = 'freeze'\nrobot = 1\nfrom_s = 4.0\n")
    sim, seen = Sim(scenario), {}
    _run(sim, 8.0, seen)
    for rid in (2, 3):
        stale = [t for t, _, reason, *_ in seen[rid] if reason == "leader 1 state stale"]
        assert stale and 4.5 <= stale[0] <= 4.6, f"robot {rid}: {stale[:1]}"
    # Once the lease drops robot 1's token, robot 2 leads the same mission and robot 3 follows it.
    lead = [t for t, mode, _, _, role, _ in seen[2] if role == "leader" and mode in ("goal", "avoid")]
    assert lead and 5.0 <= lead[0] <= 5.1, lead[:1]
    follows = [t for t, mode, _, _, _, leader in seen[3] if leader == 2 and mode == "formation"]
    assert follows and follows[0] <= lead[0] + 0.1
    assert 1 not in sim.last or sim.last[1].mode != "stopped"  # a frozen program publishes nothing


def test_a_killed_leader_is_an_obstacle_and_the_new_leader_reaches_the_goal(tmp_path: Path) -> None:
    scenario = _scenario(tmp_path, "[[sim.faults]]\nkind = 'kill'\nrobot = 1\nfrom_s = 3.0\n", 60.0)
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
    avoided = [m for m in record.mode[:, 0].tolist() if m == 5]  # MODES.index("avoid")
    assert avoided, "the leader never went around the stray"


@pytest.mark.parametrize(
    ("fault", "problem"),
    [
        ("kind = 'freeze'\nrobot = 7\n", "no robot 7"),
        ("kind = 'stray'\nid = 2\nx = 0\ny = 0\n", "one of the scenario's robots"),
        ("kind = 'blind'\nrobots = [1, 8]\n", "no robot 8"),
        ("kind = 'melt'\nrobot = 1\n", "unknown value 'melt'"),
        ("kind = 'kill'\nrobot = 1\nfor_s = -1\n", "must be > 0"),
    ],
)
def test_a_broken_fault_is_refused_with_its_key(tmp_path: Path, fault: str, problem: str) -> None:
    with pytest.raises(ConfigError, match=problem) as caught:
        _scenario(tmp_path, "[[sim.faults]]\n" + fault)
    assert "sim.faults[0]" in str(caught.value)
