"""The multimodal obstacle push (paper, Sec. 4.3): push the puck around a wall, left or right.

Built on Meta-World's push-wall-v3 with its wall moved to the middle of the
table (x = 0), squarely between the puck (y 0.60-0.65) and the goal (y
0.85-0.90), so the two ways around it are mirror images and equally good. Two
scripted experts, identical but for the side, grip the puck as Meta-World's
push-wall expert does and carry it sideways past the wall's end, forwards past
the wall, then to the goal. There both put the puck down and rise to the same
pose above the goal, so the last frame (the goal image) does not say which way
the puck went: left and right demonstrations of a start end in the same view.
(Before revision 1 the experts stopped once the puck was within 7 cm of the goal,
so the puck sat 2-3 cm off the goal on the side it came from, and BC read the
side off the goal image.) Half the demonstrations take each side; averaging the
two (what an L2-regressed policy tends to do) pushes the puck into the wall.
The wall is fixed, so success is Meta-World's: the puck within 7 cm of the goal.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from lmls.envs.carry_expert import CarryExpert, command_towards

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
PLACE_XY = 0.01
"""Puck-to-goal distance in the plane, metres, at which the expert lets go of the puck."""
RELEASED_OPENING = 0.95
"""Finger opening (Meta-World's obs[3], 1 = open) at which the puck counts as let go."""
RETREAT_Z = 0.12
"""Hand height, metres, the expert rises to above the goal once it has let go (the goal image's view)."""
RETREAT_TOLERANCE = 0.005
"""Distance, metres, from the pose above the goal at which the expert is finished."""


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
    """Grips the puck, carries it around the wall on one side (`side` -1: -x, +1: +x), puts it
    down on the goal and rises to RETREAT_Z above the goal."""

    def __init__(self, side: int) -> None:
        if side not in (-1, 1):
            raise ValueError(f"side must be -1 or +1, got {side}")
        self.side = side
        self.placed = self.retreated = False

    def reset(self, seed: int) -> None:
        """Starts over (the route depends only on `side`, not on the seed)."""
        self.placed = self.retreated = False

    def finished(self) -> bool:
        """Whether the puck is down on the goal and the hand above it (the episode may end)."""
        return self.retreated

    def get_action(self, obs: np.ndarray) -> np.ndarray:
        """Meta-World action [dx, dy, dz, grab]: carry round the wall, let go on the goal, rise, centre above it."""
        hand, obj, goal = obs[:3], obs[4:7], obs[-3:]
        past_wall = obj[1] >= PAST_WALL_Y - 0.02
        if past_wall and np.linalg.norm(obj[:2] - goal[:2]) <= PLACE_XY:
            self.placed = True
        if not self.placed:
            return super().get_action(obs)
        above_goal = np.array([goal[0], goal[1], RETREAT_Z])
        if obs[3] < RELEASED_OPENING:
            target = hand  # hold still while the fingers open (moving would drag the puck)
        elif hand[2] < RETREAT_Z - RETREAT_TOLERANCE:
            target = np.array([hand[0], hand[1], RETREAT_Z])  # straight up, clear of the puck
        else:
            target = above_goal
        self.retreated = bool(np.linalg.norm(above_goal - hand) <= RETREAT_TOLERANCE)
        return command_towards(target, hand, -1.0)

    def waypoint(self, obj: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Where the puck should head next: the side lane, up the lane past the wall, then the goal."""
        lane_x = self.side * WALL_CLEARANCE_X
        on_lane = self.side * obj[0] >= WALL_CLEARANCE_X - 0.02
        if obj[1] < PAST_WALL_Y - 0.02:
            if not on_lane:
                return np.array([lane_x, obj[1], obj[2]])
            return np.array([lane_x, PAST_WALL_Y, obj[2]])
        return goal
