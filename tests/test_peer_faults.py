"""Faults inside a real peer (a real Zenoh session on loopback, in this process): an exception in the
control step stops the motors, is counted, and the peer carries on when the step works again."""

from __future__ import annotations

import threading
import time

from peers.motors import VirtualMotors
from peers.net import NetOptions, local_endpoint, open_session
from peers.peer import Peer, PeerOptions
from shared.config import robot_config_of
from shared.protocol import Keys, MissionMsg, PoseMsg, WheelsMsg, decode
from tools.scenarios import load_scenario


def test_an_exception_in_the_step_stops_the_motors_and_the_peer_recovers(
    port_block: int, monkeypatch
) -> None:
    scenario = load_scenario("track_single")
    keys = Keys("faults")
    session = open_session(NetOptions("peer", listen=(local_endpoint(port_block),)))
    wheels: list[WheelsMsg] = []
    sub = session.declare_subscriber(
        keys.wheels(1), lambda s: wheels.append(decode("wheels", s.payload.to_bytes()))
    )
    peer = Peer(session, PeerOptions(1, keys.swarm, robot_config_of(scenario)), VirtualMotors())
    stop = threading.Event()
    thread = threading.Thread(target=peer.run, args=(stop,), daemon=True)
    try:
        peer.start()
        thread.start()
        session.put(keys.mission, MissionMsg.of(scenario.mission, time.time()).encode())
        start = scenario.robots[0][1]

        def feed(seconds: float) -> None:
            end = time.monotonic() + seconds
            frame = 0
            while time.monotonic() < end:
                frame += 1
                session.put(
                    keys.pose(1), PoseMsg(1, time.time(), frame, start.x, start.y, start.theta).encode()
                )
                time.sleep(1 / 30)

        feed(1.0)
        assert wheels and abs(wheels[-1].left) + abs(wheels[-1].right) > 0.01, "not driving before the fault"

        import peers.peer as peer_module

        def broken(*_args, **_kwargs):
            raise ZeroDivisionError("injected")

        monkeypatch.setattr(peer_module, "agent_step", broken)
        feed(0.5)
        assert wheels[-1].left == wheels[-1].right == 0.0
        assert "ZeroDivisionError" in wheels[-1].reason
        assert peer.errors >= 5
        monkeypatch.undo()
        feed(0.5)
        assert abs(wheels[-1].left) + abs(wheels[-1].right) > 0.01, "did not resume after the fault"
        assert thread.is_alive()
    finally:
        stop.set()
        thread.join(2.0)
        peer.close()
        sub.undeclare()
        session.close()
    assert wheels[-1].reason == "shutdown" and wheels[-1].left == 0.0
