"""The agent step's goal reference keeps to the clock, whatever ticks the camera delivers."""

from __future__ import annotations

import math
import random

from shared.agent import REFERENCE_CATCHUP_S, AgentConfig, AgentMemory, AgentView, agent_step
from shared.control.limit_cycle import Obstacle
from shared.formations import builtin
from shared.geometry import Pose
from shared.missions import Mission

CONFIG = AgentConfig()
PERIOD = CONFIG.control_period_s
MISSION = Mission(builtin("line", 1), route=((4.0, 1.0),), cruise_speed_mps=0.1)
OBSTACLES = (Obstacle(2.0, 1.05, 0.3, 0.4, 0.1),)  # on the way: the reference flows round a limit cycle


def references(times: list[float], frames: list[float] | None = None) -> dict[float, tuple[float, float]]:
    """The leader's reference point at each tick (at `times`, acting on frames captured at `frames`), for
    a robot kept on its start pose."""
    memory, out = AgentMemory(), {}
    me = {1: Pose(0.0, 1.0, 0.0)}
    for k, t in enumerate(times):
        frame_t = None if frames is None else frames[k]
        view = AgentView(1, t, me, {}, OBSTACLES, MISSION, frozenset({1}), None, frame_t)
        step = agent_step(memory, view, CONFIG)
        memory = step.memory
        assert step.reference is not None, step
        out[t] = (step.reference.x, step.reference.y)
    return out


def assert_on_frames(
    refs: dict[float, tuple[float, float]], times: list[float], frames: list[float], every: dict
) -> None:
    """The tick at times[k] took the reference of the tick at frames[k] of the regular run `every`."""
    for t, frame in zip(times, frames, strict=True):
        assert math.dist(refs[t], every[frame]) < 1e-12, (frame, t, refs[t], every[frame])


def test_the_goal_reference_keeps_to_the_clock_when_frames_are_dropped_or_late() -> None:
    ticks = [k * PERIOD for k in range(600)]
    every = references(ticks)
    # 20 s of ticks, the reference well into its limit cycle.
    assert every[ticks[-1]][0] > 1.5 and abs(every[ticks[-1]][1] - 1.0) > 0.1, every[ticks[-1]]
    # Two frames in three dropped (gaps of 0.1 s): the same reference on the frames that came.
    kept = ticks[::3]
    assert_on_frames(references(kept), kept, kept, every)
    # Frames delivered up to 0.45 of a period late or early: each tick takes the reference of its frame.
    rng = random.Random(4)
    jittered = [0.0] + [t + rng.uniform(-0.45, 0.45) * PERIOD for t in ticks[1:]]
    assert_on_frames(references(jittered), jittered, ticks, every)
    # A peer steps on a frame up to 1.5 periods after its capture (load): the frame times keep the clock.
    delivered = [t + rng.uniform(0.0, 1.5) * PERIOD for t in ticks]
    assert_on_frames(references(delivered, ticks), delivered, ticks, every)


def test_after_a_stall_the_goal_reference_waits_instead_of_jumping() -> None:
    stall = REFERENCE_CATCHUP_S + 0.5
    before = [k * PERIOD for k in range(30)]
    after = [before[-1] + stall + k * PERIOD for k in range(1, 4)]
    regular = references([k * PERIOD for k in range(40)])
    # The reference goes on from where it stood, a period per tick, as though the stall had not been.
    assert_on_frames(references(before + after), after, [(30 + k) * PERIOD for k in range(3)], regular)
