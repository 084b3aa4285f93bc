"""The multimodal obstacle push (paper, Sec. 4.3): push the puck around a wall, left or right.

Built on Meta-World's push-wall-v3 with its wall moved to the middle of the
table (x = 0), squarely between the puck (y 0.60-0.65) and the goal (y
0.85-0.90), so the two ways around it are mirror images and equally good. Two
scripted experts, identical but for the side, grip the puck as Meta-World's
push-wall expert does and carry it sideways past the wall's end, forwards past
the wall, then to the goal. Half the demonstrations take each side; averaging
the two (what an L2-regressed policy tends to do) pushes the puck into the wall.
The wall is fixed, so success is Meta-World's: the puck within 7 cm of the goal.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from lmls.sources.carry_expert import CarryExpert

__all__ = ["WALL_CLEARANCE_X", "ObstacleExpert", "centre_the_wall"]

WALL_HALF_LENGTH = 0.08
"""Half the wall's extent along x (Meta-World's is 0.12; shorter keeps both lanes in the arm's reach)."""
WALL_Y = 0.75
"""The wall's y, between the puck's and the goal's."""
WALL_HEIGHT = 0.06
"""The wall's height, metres (Meta-World's is 0.12)."""
WALL_CLEARANCE_X = 0.15
"""|x| at which the puck passes the wall's end (half-length + puck + fingers)."""
PAST_WALL_Y = 0.82
"""y the puck reaches on the side before turning to the goal."""


def centre_the_wall(env: Any) -> None:
    """Moves push-wall-v3's wall to x = 0, between puck and goal; shortens it and lowers it to WALL_HEIGHT.

    A lower wall still blocks the puck (about 4 cm tall) but not the arm's wrist, which
    otherwise catches on a 12 cm wall when the hand passes its end.
    """
    import mujoco

    model = env.model
    body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "wall")
    model.body_pos[body] = [0.0, WALL_Y, WALL_HEIGHT / 2]
    for geom in range(model.ngeom):
        if model.geom_bodyid[geom] == body:
            model.geom_size[geom][0] = WALL_HALF_LENGTH
            model.geom_size[geom][2] = WALL_HEIGHT / 2


class ObstacleExpert(CarryExpert):
    """Grips the puck, then carries it around the wall on one side (`side` -1: -x, +1: +x)."""

    def __init__(self, side: int) -> None:
        if side not in (-1, 1):
            raise ValueError(f"side must be -1 or +1, got {side}")
        self.side = side

    def waypoint(self, obj: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Where the puck should head next: the side lane, up the lane past the wall, then the goal."""
        lane_x = self.side * WALL_CLEARANCE_X
        on_lane = self.side * obj[0] >= WALL_CLEARANCE_X - 0.02
        if obj[1] < PAST_WALL_Y - 0.02:
            if not on_lane:
                return np.array([lane_x, obj[1], obj[2]])
            return np.array([lane_x, PAST_WALL_Y, obj[2]])
        return goal
