"""A greedy planner: the nearest unclaimed frontier of its own cell, told to its neighbours.

An example of a planner plug-in (:class:`agents.plugins.Planner`), written
as a researcher would: ``robot.planner = "plugins.greedy:GreedyPlanner"``
with ``tests/`` on ``PYTHONPATH``. Each step the robot heads for

1. the frontier cell of its power cell nearest to it (geodesic), leaving out
   cells within ``CLAIM_RADIUS_M`` of a goal that a cell neighbour claimed in
   its last step (strategy 1, explore); else
2. the cell of its power cell where it holds the most PHD mass, when that is
   at least ``TRACK_MIN_MASS`` (strategy 3, track); else
3. its cell's geodesic centre, Eq. (11) (strategy 2, cover).

Its claim travels to its links as a typed payload (:class:`GreedyClaim`) in
the next RobotState, so it needs no wire kind of its own. Its beta is the
paper's (Eq. 12's line 13), so links that run the paper's planner would
still get a meaningful frontier distance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from agents import planner as paper
from agents.plugins import Plan, PlanInput
from protocol.messages import STRATEGY_COVER, STRATEGY_EXPLORE, STRATEGY_TRACK, Arr, Payload, wire


@dataclass(frozen=True, eq=False)
class GreedyClaim(Payload):
    """The goal a robot heads for [m], which its cell neighbours leave to it."""

    KIND: ClassVar[str] = "greedy_claim"
    goal_m: np.ndarray = wire(Arr("<f8", (2,), finite=True))


class GreedyPlanner:
    """The nearest unclaimed frontier, else the heaviest PHD cell, else the cell's centre (module docstring)."""

    payload_type = GreedyClaim
    CLAIM_RADIUS_M = 6.0  # a neighbour's claim keeps this robot's goal this far away [m]
    TRACK_MIN_MASS = 0.2  # PHD mass of one cell that makes it worth tracking [targets]

    def __init__(self, config) -> None:
        self.config = config

    def plan(self, view: PlanInput) -> Plan:
        g, cell = view.geometry, view.cell
        frontier = paper.frontier_mask(view.states) & cell
        if frontier.any():
            beta_m = paper.frontier_distance(view.distance_m, frontier)
        else:
            betas = np.array([n.beta_m for n in view.neighbours])
            dists = np.array([paper.field_at(view.distance_m, g, n.pose_m) for n in view.neighbours])
            beta_m = paper.relayed_frontier_distance(betas, dists)
        goal = self._frontier_goal(view, frontier)
        strategy = STRATEGY_EXPLORE
        if goal is None:
            phd = np.where(cell, view.phd(), 0.0)
            if phd.max(initial=0.0) >= self.TRACK_MIN_MASS:
                iy, ix = np.unravel_index(int(np.argmax(phd)), phd.shape)
                goal, strategy = g.cell_to_world(np.array([ix, iy])), STRATEGY_TRACK
            else:
                goal, strategy = paper.geodesic_centre(view.graph, cell, view.pose_m), STRATEGY_COVER
        goal_m = np.asarray(goal, dtype=float).reshape(2)
        return Plan(goal_m=goal_m, strategy=strategy, beta_m=beta_m, payload=GreedyClaim(goal_m=goal_m))

    def _frontier_goal(self, view: PlanInput, frontier: np.ndarray) -> np.ndarray | None:
        """The centre [m] of the nearest frontier cell that no neighbour's claim covers (None: none left)."""
        g = view.geometry
        d = np.where(frontier, view.distance_m, math.inf)
        claims = [n.payload.goal_m for n in view.neighbours if n.payload is not None]
        if claims:
            iy, ix = np.nonzero(frontier)
            centres = g.cell_to_world(np.stack([ix, iy], axis=1))
            for c in claims:
                near = np.sum((centres - c) ** 2, axis=1) <= self.CLAIM_RADIUS_M**2
                d[iy[near], ix[near]] = math.inf
        if not np.isfinite(d).any():
            return None
        iy, ix = np.unravel_index(int(np.argmin(d)), d.shape)
        return g.cell_to_world(np.array([ix, iy]))
