"""Who a robot talks to: its links ``L_i``, kept symmetric so each robot knows whose messages to wait for.

- At step 0, the robots within radio range (the world's list; symmetric).
- A link ``(i, j)`` is kept for the next step when either robot's power cell
  shares an edge with the other's in its own diagram (``N_i``, Sec. III-A.1),
  which both learn from the LinkUpdates of the step, or when the two are
  within ``link_range_m`` (twice the sensor range: their fields of view can
  reach each other's cells, and Dames 2020 sends the measurements to every
  robot whose cell meets the footprint). Both know both poses of the step,
  so both decide alike.
- A robot ``j`` introduces two of its links ``a`` and ``b`` to each other when
  their cells share an edge in ``j``'s diagram or they are within
  ``link_range_m`` (neighbours of neighbours); it tells both, so the new link
  is symmetric too.
- A link is also kept for ``link_hold_steps`` steps after the last step that
  justified it, so a link that flickers does not come and go.
- A link whose robot the world retires is dropped at the start of the next
  step, never within one, and a robot outside the team is never linked.

Links never disagree (both members of an introduction hear it in the same
step, and a step whose introducer dies before it commands it is tried
again); the safeguard should they ever do (``Unlink``) is in
``docs/design.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, NamedTuple

import numpy as np

from protocol.messages import LinkUpdate


class Peer(NamedTuple):
    """What a robot last heard of another: its RobotState, or the pose and NUSC of an introduction."""

    pose_m: np.ndarray  # its position [m]
    nusc_U: float  # its normalised unused sensing capacity U (Eqs. 5-7)
    beta_m: float  # its frontier distance beta [m] (inf: not known, an introduced robot)
    strategy: int  # its strategy (1, 2, 3; 0: not known)
    planner_payload: object = None  # its planner's payload of the last step (agents.plugins; None: none)


@dataclass
class Links:
    """A robot's links, its cell neighbours, the robots that died, and what each link last said."""

    links: set[int] = field(default_factory=set)
    neighbours: set[int] = field(default_factory=set)  # N_i of the last diagram (a subset of the links)
    justified: dict[int, int] = field(default_factory=dict)  # link -> the last step that justified it
    dead: set[int] = field(default_factory=set)  # robots the world retired: never linked again
    peers: dict[int, Peer] = field(default_factory=dict)  # what each link and introduced robot last said

    def copy(self) -> Links:
        # Peers are replaced, never changed in place: a copy of the dict keeps them as they are.
        return Links(set(self.links), set(self.neighbours), dict(self.justified), set(self.dead), dict(self.peers))

    def drop(self, j: int) -> None:
        """``j`` is no link any more (it died, or it said it is not linked)."""
        self.links.discard(j)
        self.neighbours.discard(j)
        self.peers.pop(j, None)


def introductions(me: int, links: list[int], poses_m: np.ndarray, pairs: set, neighbours: set[int],
                  link_range_m: float) -> dict[int, list[int]]:
    """Per link, the other links to introduce to it: cells that share an edge, or within link range.

    ``pairs``: the robots ``(a, b)`` whose cells share an edge in this
    robot's diagram (it is extended in place); ``poses_m``: row 0 this
    robot, then ``links`` in order.
    """
    nbr_list = sorted(neighbours)
    for a in nbr_list:  # two cell neighbours of one robot are often neighbours (a Delaunay triangle)
        for b in nbr_list:
            if a != b:
                pairs.add((a, b))
    if len(links) > 1:
        lp = poses_m[1:]
        close = np.sum((lp[:, None] - lp[None]) ** 2, axis=-1) <= link_range_m**2
        for a, b in zip(*np.nonzero(close)):
            if a != b:
                pairs.add((links[a], links[b]))
    linked = set(links)
    introduce: dict[int, list[int]] = {j: [] for j in links}  # one pass over the pairs, not one per link
    for a, b in pairs:
        if a in introduce and b in linked and b != me:
            introduce[a].append(b)
    return {j: sorted(bs) for j, bs in introduce.items()}


def update_links(lk: Links, me: int, step: int, pose_m: np.ndarray, updates: dict[int, LinkUpdate],
                 link_range_m: float, hold_steps: int, of_team: Callable[[object], bool],
                 refuse: Callable[[str], None]) -> None:
    """The links of the next step (module docstring): keep those still justified or held, add introductions.

    ``updates``: every link's LinkUpdate of this step; ``refuse(text)``
    records an introduction of robots outside the team (which nobody runs:
    linked, this robot would wait for their messages for ever).
    """
    keep = set()
    introduced = set()
    for j in sorted(lk.links):
        lu = updates[j]
        close = np.linalg.norm(lk.peers[j].pose_m - pose_m) <= link_range_m
        if close or j in lk.neighbours or me in set(lu.neighbour_ids.tolist()):
            lk.justified[j] = step
        if step - lk.justified.get(j, -math.inf) <= hold_steps:
            keep.add(j)
        introduce_ids = lu.introduce_ids.tolist()
        strangers = [m for m in introduce_ids if not of_team(m)]
        if strangers:
            refuse(f"robot {me}: ignored robot {j}'s introduction of {len(strangers)} robots not of the team: "
                   f"{strangers[:5]}")
        for m, pose, u in zip(introduce_ids, lu.introduce_poses_m, lu.introduce_U):
            if strangers and not of_team(m):
                continue
            # An introduction also keeps an existing link (no link that is dropped and re-introduced
            # every other step, during which the two diagrams would disagree).
            if m != me and m not in lk.dead:
                introduced.add(m)
                lk.justified[m] = step
                if m not in lk.links:
                    lk.peers[m] = Peer(np.array(pose), float(u), math.inf, 0)
    lk.links = (keep | introduced) - lk.dead
    for j in [j for j in lk.justified if j not in lk.links]:
        del lk.justified[j]
    for j in list(lk.peers):
        if j not in lk.links:
            lk.peers.pop(j)
