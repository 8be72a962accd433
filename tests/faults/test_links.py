"""Link faults on real processes (issue 16, item 4): every peer is a client of the rig's router through
its own `tools.relay.Relay`, which the test drives: a cut and a restore, a stall during an estop, and a
whole mission on links with 20 ms +- 10 ms of delay and 2 % loss.  The world and the observer sit on
the router directly, as a wired camera host would.  The leader killed, frozen and restored, a follower
lost, the camera lost and back and a restarted robot are in test_runtime.py, test_launch.py and
test_sim_faults.py."""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from rig import Rig, short_scenario_file

from runtime.files import load_scenario
from shared.metrics import compute_metrics
from tools.recording import Recorder, SampleTap, record_from_recording, recording_metadata
from tools.relay import LinkFaults, Relay

RELAY_OFFSET = 20  # the relays' ports in the test's block (the router holds the first)


class Site:
    def __init__(self, tmp_path: Path, port: int, faults: LinkFaults, duration_s: float = 40.0) -> None:
        path = short_scenario_file(tmp_path, duration_s=duration_s)
        self.rig = Rig(tmp_path, port, load_scenario(path), str(path), swarm="links", router=True)
        self.ids = self.rig.scenario.robot_ids
        self.relays = {rid: Relay(port + RELAY_OFFSET + rid, port, faults, seed=rid) for rid in self.ids}
        self.recorder = Recorder(
            tmp_path / "links.mcap", recording_metadata(self.rig.scenario, "links", "test")
        )
        self.tap = SampleTap(self.recorder)
        self.sub = self.rig.session.declare_subscriber(self.rig.keys.everything, self.tap)

    def start(self) -> None:
        self.rig.start_world()
        for rid in self.ids:
            self.rig.start_peer(rid, via=self.relays[rid].port)
        self.rig.wait_for(lambda: set(self.ids) <= self.rig.live(), 30.0, "every relayed peer's token")
        self.rig.publish_mission(seq=1)
        self.rig.wait_driving(self.ids, 15.0)

    def close(self) -> dict[str, int | None]:
        self.sub.undeclare()
        self.tap.close()
        self.recorder.close()
        codes = self.rig.close()
        for relay in self.relays.values():
            relay.close()
        return codes


@pytest.fixture
def site(request: pytest.FixtureRequest, tmp_path: Path, port_block: int) -> Iterator[Site]:
    faults = getattr(request, "param", LinkFaults())
    made = Site(tmp_path, port_block, faults)
    try:
        yield made
    finally:
        codes = made.close()
        assert all(code == 0 for name, code in codes.items() if not name.startswith("dead ")), codes


def drove_since(rig: Rig, rid: int, since: float) -> bool:
    """Robot `rid` sent wheels that turn after monotonic `since` (its last ones before may be old)."""
    with rig.lock:
        return any(
            s.msg.id == rid and abs(s.msg.left) + abs(s.msg.right) > 0.01 for s in rig.wheels if s.rx > since
        )


def _truth_speed(rig: Rig, rid: int, since: float, until: float) -> float:
    """Largest speed of robot `rid` between two arrival times (monotonic), from consecutive truths."""
    with rig.lock:
        seen = [(s.msg.t, s.msg.x, s.msg.y) for s in rig.truth if s.msg.id == rid and since <= s.rx <= until]
    return max(
        (
            math.hypot(b[1] - a[1], b[2] - a[2]) / (b[0] - a[0])
            for a, b in itertools.pairwise(seen)
            if b[0] > a[0]
        ),
        default=0.0,
    )


def _stopped_by(rig: Rig, rid: int, start: float, budget_s: float) -> None:
    """Robot `rid` stands still (per its truth) from `start` + `budget_s` for the next half second."""
    time.sleep(max(0.0, start + budget_s + 0.5 - time.monotonic()))
    speed = _truth_speed(rig, rid, start + budget_s, start + budget_s + 0.5)
    assert speed < 0.005, f"robot {rid} still moved at {speed:.3f} m/s {budget_s} s after"


@pytest.mark.xdist_group("heavy")  # (the 0.3 s budgets want their core)
def test_a_cut_robot_stops_within_0_3_s_and_rejoins(site: Site) -> None:
    site.start()
    rig, cut = site.rig, 3
    time.sleep(1.0)
    site.relays[cut].cut_link()
    start = time.monotonic()
    _stopped_by(rig, cut, start, 0.3)
    assert rig.driving((1, 2))  # the others fly on
    time.sleep(max(0.0, start + 2.0 - time.monotonic()))
    site.relays[cut].restore()
    restored = time.monotonic()
    back = rig.wait_for(lambda: drove_since(rig, cut, restored), 10.0, "the cut robot driving again")
    print(f"robot {cut} drove again {back - restored:.2f} s after the link came back")
    goal = rig.scenario.mission.goal
    assert goal is not None
    rig.wait_for(lambda: all(s.mode in ("arrived", "formation") for s in rig.latest_states().values())
                 and rig.latest_states()[1].mode == "arrived", 40.0, "the swarm at the goal")  # fmt: skip


@pytest.mark.xdist_group("heavy")
def test_an_estop_during_a_stall_stops_the_reachable_at_once_and_the_stalled_on_its_watchdog(
    site: Site,
) -> None:
    site.start()
    rig, stalled = site.rig, 2
    time.sleep(1.0)
    site.relays[stalled].stall()
    lost = time.monotonic()  # (its poses stop reaching it now)
    time.sleep(0.05)
    pressed = time.monotonic()
    rig.estop(True)

    def stopped(ids: tuple[int, ...]) -> bool:
        with rig.lock:
            zero = {s.msg.id for s in rig.wheels if s.rx >= pressed and s.msg.left == s.msg.right == 0.0}
        return set(ids) <= zero

    reachable = tuple(r for r in site.ids if r != stalled)
    took = rig.wait_for(lambda: stopped(reachable), 2.0, "the reachable robots at zero") - pressed
    print(f"the reachable robots stopped {took * 1e3:.0f} ms after the estop")
    assert took < 0.1, f"the reachable robots stopped {took * 1e3:.0f} ms after the estop"
    _stopped_by(rig, stalled, lost, 0.3)
    site.relays[stalled].resume()

    def on_the_estop() -> bool:
        state = rig.latest_states().get(stalled)
        return state is not None and "estop" in state.reason

    rig.wait_for(on_the_estop, 5.0, "the stalled robot on the estop")


@pytest.mark.xdist_group("heavy")
@pytest.mark.parametrize("site", [LinkFaults(0.02, 0.01, 0.02)], indirect=True, ids=["20ms+-10ms,2%"])
def test_a_mission_on_jittery_lossy_links_reaches_the_goal_in_formation(site: Site) -> None:
    site.start()
    rig = site.rig
    rig.wait_for(
        lambda: (s := rig.latest_states().get(1)) is not None and s.mode == "arrived", 40.0, "arrival"
    )
    time.sleep(1.0)
    site.tap.close()
    site.recorder.flush()
    metrics, _ = compute_metrics(record_from_recording(site.recorder.path))
    print(
        {
            k: metrics[k]
            for k in ("goal_error_m", "formation_rms_error_m", "formation_max_error_m", "collisions")
        }
    )
    assert metrics["reached_goal"] and metrics["collisions"] == 0
    assert metrics["formation_rms_error_m"] <= 0.010


@pytest.mark.xdist_group("heavy")
def test_a_robot_restarted_mid_mission_has_the_mission_in_its_first_state(site: Site) -> None:
    site.start()
    rig = site.rig
    time.sleep(1.0)
    rig.procs["peer 2"].kill()
    rig.procs["peer 2"].wait()
    rig.forget("peer 2")
    restarted = time.monotonic()
    rig.start_peer(2, via=site.relays[2].port)
    rig.wait_for(lambda: bool(states_of(rig, 2, restarted)), 20.0, "the restarted peer's first state")
    first = states_of(rig, 2, restarted)[0]
    assert first.mission_seq == 1, first
    rig.wait_for(lambda: drove_since(rig, 2, restarted), 10.0, "the restarted robot driving")


def states_of(rig: Rig, rid: int, since: float) -> list:
    with rig.lock:
        return [s.msg for s in rig.states if s.msg.id == rid and s.rx > since]
