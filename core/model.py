"""The paper's world model: every constant of docs/model.md lives here, once.

Coordinates are map pixels: origin at the arena's top-left corner, x to the right, y down.
"""

from __future__ import annotations

import enum
import math

import numpy as np

#: Action table in the paper's order (index 0..7). Diagonals are deliberately not normalised.
ACTIONS = np.array(
    [(0, 1), (0, -1), (1, 0), (1, 1), (1, -1), (-1, 0), (-1, 1), (-1, -1)], dtype=np.float64
)
N_ACTIONS = 8
#: Input matrix B = 30 I: pixels moved per action unit (eq. 1, A = I).
B_GAIN = 30.0
#: Process noise covariance P_w = 5 I (variance 5 px², std ≈ 2.24 px).
NOISE_VARIANCE = 5.0
NOISE_STD = math.sqrt(NOISE_VARIANCE)
#: Reach of one action: the longest step (a diagonal), 30·√2 px.
ACTION_REACH = B_GAIN * math.sqrt(2.0)

#: Range sensors: m = 8 at compass bearings 0°, 45°, …, 315°, clockwise from map "up" (−y, i.e. North
#: in LOCAL_NED). Sensor i points along (sin θ_i, −cos θ_i) in map px. This makes sensor i exactly
#: MAVLink's DISTANCE_SENSOR orientation MAV_SENSOR_ROTATION_YAW_{45·i} for a vehicle facing North.
N_SENSORS = 8
SENSOR_BEARINGS_DEG = np.arange(N_SENSORS) * 45.0
_theta = np.deg2rad(SENSOR_BEARINGS_DEG)
SENSOR_DIRECTIONS = np.stack([np.sin(_theta), -np.cos(_theta)], axis=1)
SENSOR_DIRECTIONS[np.abs(SENSOR_DIRECTIONS) < 1e-15] = 0.0
#: Maximum sensor range d_max in px (paper silent; 150 proposed).
D_MAX = 150.0

#: Dynamic ball obstacles (Q_obs1): fixed radius in px (paper silent; proposed 30).
BALL_RADIUS = 30.0
#: The paper allows k1 ≤ 6 balls, which is also the number of obstacle slots in the state.
MAX_BALLS = 6
#: The most balls a world (an evaluation, a sim scenario) may hold: more than the state's six slots, to
#: measure the nearest-six contract (the state keeps the six nearest). Training uses at most MAX_BALLS.
MAX_WORLD_BALLS = 16
#: The paper's experiments use six balls: the default of every world, scenario, evaluation and table.
DEFAULT_BALLS = 6
#: Where a ball slot that holds no ball this episode keeps its centre (a world with a per-episode ball
#: count, see ``WorldConfig.ball_count_weights``): so far outside the arena that no sensor (d_max) and no
#: step (≤ B·√2) can reach it; the state builder never sees it (it is masked as not valid).
PARKED_BALL = (-1.0e4, -1.0e4)
#: Ball speed κ (px per step) of the "moving obstacles" scenario; κ = 0 is the static environment.
KAPPA_MOVING = 5.0
#: Ball step directions (eq. 4): the 8 action directions normalised to unit length, so that κ is the
#: step length in px.
BALL_DIRECTIONS = ACTIONS / np.linalg.norm(ACTIONS, axis=1, keepdims=True)

#: Goal ball radius. Without noise the reachable points form a 30-px lattice anchored at the start, so
#: r_goal ≥ 15·√2 ≈ 21.2 px is needed for every goal to be reachable; 30 px leaves a margin.
GOAL_RADIUS = 30.0

#: Rewards (paper §3.1).
REWARD_GOAL = 10.0
REWARD_STEP = -0.01
REWARD_COLLISION = -10.0

#: Episode start (eqs. 18–20). Clearances in px.
#: Ball centres keep at least this much free gap to polygons, walls and other balls, so that balls
#: never close a passage (the paper's λ_min, read as a lower bound).
LAMBDA_MIN_GAP = 30.0
#: The start keeps this free gap to every ball (one diagonal step plus a margin).
START_BALL_GAP = 45.0
#: The start keeps this clearance to polygons and walls.
START_CLEARANCE = 5.0
#: The goal keeps this clearance to polygons and walls: more than 15·√2, so the lattice point nearest
#: to the goal (at most 15·√2 px away) is in free space and inside the goal ball.
GOAL_CLEARANCE = 22.0
#: The goal keeps this free gap to every ball (balls frozen at t = 0 never cover it).
GOAL_BALL_GAP = GOAL_RADIUS
#: A start must be further than this from its goal (it must not begin inside the goal ball).
MIN_START_GOAL = GOAL_RADIUS + 1.0
#: Default step limit (truncation).
MAX_STEPS = 150


class Outcome(enum.IntEnum):
    """Per-step result of a world step. Values are stable: they are logged and sent over MAVLink."""

    RUNNING = 0
    GOAL = 1
    BALL = 2
    POLYGON = 3
    WALL = 4
    TIMEOUT = 5
    #: Polygon collision in the training mode that continues the episode (robot blocked, −10).
    POLYGON_CONTINUE = 6

    @property
    def label(self) -> str:
        """The outcome as every record, summary and message spells it: lower case ("goal", "ball", …)."""
        return self.name.lower()

    @property
    def is_collision(self) -> bool:
        return self in (Outcome.BALL, Outcome.POLYGON, Outcome.WALL)
