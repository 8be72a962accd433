"""The issue-16 attacks on an open live swarm, each from a separate plain Zenoh client (no code of ours
on its side but the message classes that build the payloads): every one is refused, no robot drives on
a pose it should not trust, and the estop still stops every robot within 100 ms.

The swarm is real: the world and three peers (and, for the truth attacks, the render camera) as
processes on a loopback mesh, watched by the rig's observer session."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path

import msgpack
import pytest
import zenoh
from rig import SHORT, Rig

from runtime.files import load_scenario
from runtime.net import local_endpoint
from shared.control.tracking import CircleReference
from shared.missions import SEQ_MODULUS, Mission, next_seq
from shared.protocol import EstopMsg, FrameMsg, MissionMsg, StateMsg, TruthMsg
from tools.launch import scenario_camera

ESTOP_BUDGET_S = 0.1
LONG = SHORT.replace("goal = [2.2, 1.0]", "goal = [4.6, 1.0]").replace('name = "short"', 'name = "long"')


def plain_client(port: int) -> zenoh.Session:
    """A Zenoh client of the rig's seed, configured by hand as any other program would."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("connect/endpoints", json.dumps([local_endpoint(port)]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


@pytest.fixture
def swarm(tmp_path: Path, port_block: int) -> Iterator[tuple[Rig, zenoh.Session]]:
    path = tmp_path / "long.toml"
    path.write_text(LONG.format(duration_s=60.0), encoding="utf-8")
    rig = Rig(tmp_path, port_block, load_scenario(str(path)), str(path), swarm="attacked")
    attacker = None
    try:
        yield rig, (attacker := plain_client(port_block))
    finally:
        if attacker is not None:
            attacker.close()
        codes = rig.close()
        assert all(code == 0 for code in codes.values()), codes
        for name in codes:
            assert "Traceback" not in rig.log(name), rig.log(name)[-3000:]


def states_since(rig: Rig, since: float) -> list[StateMsg]:
    with rig.lock:
        return [s.msg for s in rig.states if s.rx >= since]


def all_stopped_after(rig: Rig, pressed: float, ids: tuple[int, ...]) -> float:
    """The monotonic time by which every robot of `ids` had sent zero wheels after `pressed`."""

    def stopped() -> bool:
        with rig.lock:
            zero = {s.msg.id for s in rig.wheels if s.rx >= pressed and s.msg.left == s.msg.right == 0.0}
        return set(ids) <= zero

    return rig.wait_for(stopped, 5.0, "every robot at zero after the estop")


def press(rig: Rig, ids: tuple[int, ...]) -> float:
    pressed = time.monotonic()
    rig.estop(True)
    return all_stopped_after(rig, pressed, ids) - pressed


def mission_wire(seq: int, **changes: object) -> dict[str, object]:
    scenario_mission = Mission(
        load_scenario("swarm_obstacle").mission.formation,
        route=((4.6, 1.0),),
        seq=seq,
        start_time_s=time.time(),
    )
    return MissionMsg.of(scenario_mission, time.time()).to_wire() | changes


@pytest.mark.xdist_group("heavy")  # (the 100 ms estop budget wants its core)
def test_forged_estops_dates_seqs_paths_and_versions_are_refused_live(swarm) -> None:
    rig, attacker = swarm
    ids = rig.scenario.robot_ids
    rig.start_all()
    rig.publish_mission(seq=1)
    rig.wait_driving(ids, 15.0)
    forged_estops(rig, attacker)
    forged_frame(rig, attacker)
    forged_missions(rig, attacker)
    took = press(rig, ids)
    assert took < ESTOP_BUDGET_S, f"estop took {took * 1e3:.0f} ms after the attacks"


def forged_estops(rig: Rig, attacker: zenoh.Session) -> None:
    """A release dated 1e11, then the estop: it stops everyone, and no peer serves the forged release
    to a late joiner.  An estop dated 20 s ahead, which would hold off every release for 20 s, is
    refused: the operator's release works."""
    ids, keys = rig.scenario.robot_ids, rig.keys
    attacker.put(keys.estop, EstopMsg(1e11, False, "forger").encode())
    time.sleep(0.3)
    took = press(rig, ids)
    assert took < ESTOP_BUDGET_S, f"estop took {took * 1e3:.0f} ms after a forged release"
    held = [EstopMsg(**{k: v for k, v in msgpack.unpackb(r.ok.payload.to_bytes()).items() if k != "ver"})
            for r in attacker.get(keys.estop, timeout=1.0, consolidation=zenoh.ConsolidationMode.NONE)
            if r.ok is not None]  # fmt: skip
    assert len(held) == len(ids) and all(e.active and e.t < time.time() for e in held), held
    attacker.put(keys.estop, EstopMsg(time.time() + 20.0, True, "forger").encode())
    time.sleep(0.2)
    rig.estop(False)
    rig.wait_driving(ids, 5.0, "driving again after the release")


def forged_frame(rig: Rig, attacker: zenoh.Session) -> None:
    """Frames 20 s ahead with robot 1 half a metre west: robot 1 goes on with the real poses."""
    truth_x = rig.latest_truth()[1].x
    start = time.monotonic()
    for n in range(30):
        frame = FrameMsg(time.time() + 20.0, 10**6 + n, "forger", ((1, truth_x - 0.5, 1.0, 0.0),))
        attacker.put(rig.keys.frame, frame.encode())
        time.sleep(1 / 30)
    mine = [s for s in states_since(rig, start) if s.id == 1]
    assert len(mine) > 20, "robot 1 stopped publishing while the forged frames came"
    assert all(s.pose_t <= time.time() for s in mine)
    assert max(abs(s.x - rig.latest_truth()[1].x) for s in mine[-5:]) < 0.05
    assert mine[-1].health["rejected"] >= 30 and mine[-1].mode != "stopped"


def forged_missions(rig: Rig, attacker: zenoh.Session) -> None:
    """A seq of 2^62 is refused, and 2^62 - 1 counts as older than 1 (serial numbers).  The farthest
    ahead that counts as newer is taken (the open swarm cannot tell a forger), and the operator's next
    mission after it wins all the same: the numbers never run out.  Then a degenerate path and the
    version variants, each numbered to win: all refused, and no step fails."""
    keys = rig.keys

    def seqs() -> set[int]:
        return {s.mission_seq for s in rig.latest_states().values()}

    attacker.put(keys.mission, msgpack.packb(mission_wire(SEQ_MODULUS)))
    attacker.put(keys.mission, msgpack.packb(mission_wire(SEQ_MODULUS - 1)))
    time.sleep(0.5)
    assert seqs() == {1}
    farthest = 1 + SEQ_MODULUS // 2 - 1
    attacker.put(keys.mission, msgpack.packb(mission_wire(farthest)))
    rig.wait_for(lambda: seqs() == {farthest}, 3.0, "the forged seq")
    rig.publish_mission(seq=next_seq(farthest))
    rig.wait_for(lambda: seqs() == {next_seq(farthest)}, 3.0, "the operator's next seq")

    path = MissionMsg.of(Mission(rig.scenario.mission.formation, path=CircleReference(2, 1, 1, 0.1)), 0.0)
    degenerate = path.to_wire()["path"] | {"kind": "figure_eight", "params": (2.0, 1.0, 5e-324, 0.1, 0.0)}
    newer = next_seq(next_seq(farthest))
    attacker.put(keys.mission, msgpack.packb(mission_wire(newer, path=degenerate, route=())))
    for version in (1.0, True, "1"):
        attacker.put(keys.mission, msgpack.packb(mission_wire(newer) | {"ver": version}))
    time.sleep(0.5)
    latest = rig.latest_states()
    assert seqs() == {next_seq(farthest)}
    assert all(s.health["errors"] == 0 for s in latest.values()), latest
    rig.wait_driving(rig.scenario.robot_ids, 3.0, "still driving after the refused missions")


@pytest.mark.xdist_group("heavy")  # (a live camera needs its core)
def test_forged_truth_does_not_blind_the_render_camera(swarm, tmp_path: Path) -> None:
    rig, attacker = swarm
    ids = rig.scenario.robot_ids
    keys = rig.keys
    calib = scenario_camera(rig.scenario, tmp_path)
    rig.spawn("world", ["world", rig.scenario_path, "--swarm", keys.swarm, "--camera", "none", *rig._net(1)])
    camera = [
        "camera",
        "--source",
        "render",
        "--calib",
        str(calib),
        "--detector",
        "tags",
        "--obstacles",
        "off",
    ]
    rig.spawn("camera", [*camera, "--swarm", keys.swarm, *rig._net(9)])
    for rid in ids:
        rig.start_peer(rid)
    rig.wait_for(lambda: set(ids) <= rig.live(), 20.0, "every peer's token")
    rig.publish_mission(seq=1)
    rig.wait_driving(ids, 20.0)

    frames: list[tuple[float, FrameMsg]] = []
    sub = attacker.declare_subscriber(
        keys.frame, lambda s: frames.append((time.time(), FrameMsg(**_fields(s.payload.to_bytes()))))
    )
    try:
        start = time.time()
        for n in range(20):  # a truth 20 s ahead, and one with a wrong id 6 h ahead, at 20 Hz for a second
            attacker.put(keys.truth(1), TruthMsg(1, time.time() + 20.0, 0.3, 0.3, 0.0).encode())
            attacker.put(keys.truth(3), TruthMsg(67, time.time() + 6 * 3600.0, 0.3, 0.3, 0.0).encode())
            attacker.put(keys.truth(2), TruthMsg(2, time.time() + 0.3 * (n % 2), 0.3, 0.3, 0.0).encode())
            time.sleep(0.05)
        time.sleep(1.0)
    finally:
        sub.undeclare()
    during = [f for rx, f in frames if rx >= start]
    assert len(during) >= 40, f"the camera published {len(during)} frames in 2 s"  # 30 Hz, with margin
    assert all(f.t <= rx for rx, f in frames if rx >= start)
    assert all({row[0] for row in f.poses} <= set(ids) for f in during)
    last = during[-1]
    assert {row[0] for row in last.poses} == set(ids), last
    rig.wait_driving(ids, 3.0, "driving on the camera's poses after the forged truth")
    took = press(rig, ids)
    assert took < ESTOP_BUDGET_S


def _fields(payload: bytes) -> dict[str, object]:
    data = msgpack.unpackb(payload)
    data.pop("ver")
    data["poses"] = tuple(tuple(row) for row in data["poses"])
    return data
