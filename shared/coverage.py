"""Coverage checked before driving: where a scenario's missions would take the formation off the arena,
which is the floor the camera sees (its calibration's view, or the synthetic camera fitted to it).

`coverage_warnings` walks the mission and every operator event that changes it, in order, and for
each says what the leader's check and plan will do that the operator should know before the run:
a goal moved or refused (`check_mission`), a route that cannot be planned inside the arena (the
leader then goes round on its limit cycles), and a limit cycle whose way round reaches past the
arena's edges with the formation on it.  `swarm sim` and `swarm launch` print them before they run.
"""

from __future__ import annotations

from shared.config import Scenario
from shared.control.limit_cycle import Obstacle, build_cycles
from shared.events import Operator
from shared.geometry import point_segment_distance
from shared.missions import Mission, check_mission, formation_extent_m, plan_route

EDGES = ("west", "south", "east", "north")


def _beyond(x: float, y: float, reach: float, floor: tuple[float, float, float, float]) -> tuple[float, str]:
    """How far a disc of radius `reach` about (x, y) pokes out of the floor, and past which edge."""
    xmin, ymin, xmax, ymax = floor
    out = [xmin - (x - reach), ymin - (y - reach), (x + reach) - xmax, (y + reach) - ymax]
    worst = max(range(4), key=lambda k: out[k])
    return out[worst], EDGES[worst]


def _phases(scenario: Scenario) -> list[tuple[float, Operator]]:
    """The operator's state at the start and after each event that changes the mission or the floor."""
    operator = Operator.start(scenario.mission, scenario.obstacles)
    phases = [(0.0, operator)]
    for event in scenario.events:
        operator = operator.apply(event)
        if event.kind in ("formation", "goal", "route") or event.kind.startswith("obstacle"):
            phases.append((event.t_s, operator))
    return phases


def coverage_warnings(scenario: Scenario) -> list[str]:
    """One line per problem (see the module docstring); empty when every mission fits the arena."""
    floor, robot = scenario.arena.bounds, scenario.agent.robot
    robots = len(scenario.robot_ids)
    leader = dict(scenario.robots)[min(scenario.robot_ids)]
    here = (leader.x, leader.y)
    out: list[str] = []
    for t, operator in _phases(scenario):
        mission, obstacles = operator.mission, operator.obstacles
        if not mission.route:
            continue
        when = f"t {t:.0f} s: " if t > 0.0 else ""
        checked = check_mission(mission, obstacles, floor, robots, robot)
        out += [when + note for note in checked.notes]
        if checked.refused:
            out.append(f"{when}mission refused: {checked.refused}")
            continue
        flown = checked.mission
        if scenario.agent.avoidance == "route" and (
            plan_route(flown, here, obstacles, floor, robots, robot) is not None
        ):
            here = flown.route[-1]
            continue
        if scenario.agent.avoidance == "route":
            out.append(f"{when}no route for the formation inside the arena: the leader goes round its cycles")
        out += _cycle_warnings(when, scenario, flown.route, here, obstacles, floor, robots)
        here = flown.route[-1]
    return out


def _cycle_warnings(
    when: str,
    scenario: Scenario,
    route: tuple[tuple[float, float], ...],
    start: tuple[float, float],
    obstacles: tuple[Obstacle, ...],
    floor: tuple[float, float, float, float],
    robots: int,
) -> list[str]:
    """The limit cycles the leader's legs cross whose way round, with the formation, leaves the floor."""
    agent = scenario.agent
    extent = formation_extent_m(Mission(scenario.mission.formation, route=route), robots)
    radius = extent if agent.inflate_cycles else 0.0
    cycles = build_cycles(obstacles, radius, tuple(route))
    out, legs = [], list(zip((start, *route[:-1]), route, strict=True))
    for c in cycles:
        if not any(point_segment_distance(c.x, c.y, *a, *b)[0] < c.radius_m for a, b in legs):
            continue
        beyond, edge = _beyond(c.x, c.y, c.radius_m + extent + agent.robot.body_radius_m, floor)
        if beyond > 0.0:
            out.append(
                f"{when}the limit cycle about ({c.x:.2f}, {c.y:.2f}) (R {c.radius_m:.2f} m) takes the "
                f"formation {beyond:.2f} m past the arena's {edge} edge, out of the camera's view"
            )
    return out
