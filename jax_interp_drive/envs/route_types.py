"""Route types of a planned route: straight, left, right, roundabout or several.

From the planned route's lanes: each junction the route passes is
entered by a lane that starts at an arriving arm's end (``J..:in{m}``). At an intersection that
lane crosses it; its heading change, end minus start wrapped to (−180°, 180°], is a right turn
above +45° (headings grow clockwise on screen, y down), a left turn below −45°, straight
otherwise. Entering a roundabout (``J..:in{m}`` → ``J..:re{m}``) is a ``roundabout`` whatever the
exit. A route with no turn and no roundabout is ``straight``; with exactly one, that one's type;
with more, ``several``. ``UrbanEnv`` puts its route's type into every info (``route_type``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from highway_env.road.road import LaneIndex

from jax_interp_drive.envs import town as town_lib

ROUTE_TYPES = ("straight", "left", "right", "roundabout", "several")
TURN_DEG = 45.0  # a heading change beyond this is a turn


def junction_moves(lanes: Sequence[LaneIndex], town: town_lib.Town) -> list[str]:
    """What the route does at each junction it passes, in order: "straight", "left", "right" or
    "roundabout" (see the module docstring)."""
    roundabouts = {j.name for j in town.junctions if j.roundabout}
    moves = []
    for lane_index in lanes:
        start, end = lane_index[0].split(":"), lane_index[1].split(":")
        if not start[-1].startswith("in"):
            continue
        if start[0] in roundabouts:
            if not end[-1].startswith("re"):
                raise ValueError(f"lane {lane_index} enters roundabout {start[0]} but not its ring")
            moves.append("roundabout")
            continue
        lane = town.network.get_lane(lane_index)
        change = np.degrees(np.angle(np.exp(1j * (lane.heading_at(lane.length) - lane.heading_at(0.0)))))
        moves.append("right" if change > TURN_DEG else "left" if change < -TURN_DEG else "straight")
    return moves


def route_type(lanes: Sequence[LaneIndex], town: town_lib.Town) -> str:
    """The route type of a planned route (lane indices of ``town.network``), one of ``ROUTE_TYPES``."""
    events = [move for move in junction_moves(lanes, town) if move != "straight"]
    return "straight" if not events else events[0] if len(events) == 1 else "several"
