"""Zenoh key expressions of a run, built and parsed in one place.

Every key starts with ``scout/<run>/`` where ``<run>`` matches
``[A-Za-z0-9_-]{1,64}``, so runs sharing a router never see each other.
Ids are canonical decimal integers (``0``, ``17``; no sign, no leading zeros).

=================================================  ===========================
key                                                what
=================================================  ===========================
``scout/<run>/nbr/<to>/<from>/<kind>``             robot ``from`` -> robot ``to``
``scout/<run>/world/sensor/<robot>``               sensor queryable of a robot
``scout/<run>/world/cmd/<robot>``                  motion commands of a robot
``scout/<run>/world/clock``                        ClockTick
``scout/<run>/world/truth``                        GroundTruth (evaluation only)
``scout/<run>/world/map``                          WorldMap (evaluation only)
``scout/<run>/est/<robot>``                        TargetEstimates of a robot
``scout/<run>/status/<robot>``                     RobotStatus of a robot (monitoring)
``scout/<run>/wait/<role>/<id>``                   WaitReport of a process that waits
``scout/<run>/alive/<role>/<id>``                  liveliness token of a process
=================================================  ===========================

The supervisor of a local run declares ``alive/exited/<robot>`` once the
process holding that robot has exited: the world learns so of a robot
process that died before it could declare its own token
(``alive/robot/<robot>``), which it would otherwise wait for.

``<kind>`` is a message ``KIND`` (see :data:`protocol.messages.MESSAGE_TYPES`)
and ``<role>`` one of :data:`ROLES`. Builders validate their inputs and
:func:`parse_key` rejects anything else, both with
:class:`~protocol.errors.ProtocolError`.
"""

from __future__ import annotations

import re
from typing import Any, NamedTuple

import numpy as np

from protocol.errors import ProtocolError
from protocol.messages import MAX_ROBOT_ID, MESSAGE_TYPES

#: First chunk of every key.
PREFIX = "scout"

#: Roles of liveliness tokens: a process declares its own (``exited`` is the supervisor's, for a robot
#: whose process has exited).
ROLES: tuple[str, ...] = ("world", "robot", "supervisor", "fleet", "monitor", "exited")

#: Families :func:`parse_key` reports.
FAMILIES: tuple[str, ...] = ("nbr", "sensor", "cmd", "clock", "truth", "map", "est", "status", "alive", "wait",
                             "faults")

#: Largest id in a key (robot ids also travel as int32).
MAX_ID = MAX_ROBOT_ID

_RUN_RE = re.compile(r"[A-Za-z0-9_-]{1,64}", re.ASCII)
_ID_RE = re.compile(r"0|[1-9][0-9]{0,9}", re.ASCII)


class ParsedKey(NamedTuple):
    """The parts of a key; fields that do not apply to its family are ``None``.

    - ``nbr``: ``to``, ``frm``, ``kind``
    - ``sensor``, ``cmd``, ``est``: ``robot``
    - ``clock``, ``truth``, ``map``: nothing else
    - ``alive``, ``wait``: ``role``, ``id`` (and ``robot = id`` when ``role == "robot"``)
    """

    run: str
    family: str
    to: int | None = None
    frm: int | None = None
    kind: str | None = None
    robot: int | None = None
    role: str | None = None
    id: int | None = None


# --------------------------------------------------------------------------
# Input checks
# --------------------------------------------------------------------------


def _check_run(run: Any) -> str:
    if not isinstance(run, str) or not _RUN_RE.fullmatch(run):
        raise ProtocolError(f"run id must match [A-Za-z0-9_-]{{1,64}}, got {run!r:.80}", "run")
    return run


def _check_id(value: Any, what: str) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ProtocolError(f"must be an integer, got {value!r:.80}", what)
    value = int(value)
    if not 0 <= value <= MAX_ID:
        raise ProtocolError(f"must be in [0, {MAX_ID}], got {value}", what)
    return value


def _check_kind(kind: Any) -> str:
    name = getattr(kind, "KIND", kind) if isinstance(kind, type) else kind
    if not isinstance(name, str) or name not in MESSAGE_TYPES:
        raise ProtocolError(f"unknown message kind {kind!r:.80}", "kind")
    return name


def _check_role(role: Any) -> str:
    if not isinstance(role, str) or role not in ROLES:
        raise ProtocolError(f"role must be one of {', '.join(ROLES)}, got {role!r:.80}", "role")
    return role


def _parse_id(chunk: str, what: str) -> int:
    if not _ID_RE.fullmatch(chunk):
        raise ProtocolError(f"must be a decimal integer >= 0 without leading zeros, got {chunk!r:.80}", what)
    return _check_id(int(chunk), what)


# --------------------------------------------------------------------------
# Builders
# --------------------------------------------------------------------------


def run_prefix(run: str) -> str:
    """``scout/<run>``."""
    return f"{PREFIX}/{_check_run(run)}"


def run_all(run: str) -> str:
    """``scout/<run>/**``: every key of a run (recorders, monitors)."""
    return f"{run_prefix(run)}/**"


def nbr_key(run: str, to: int, frm: int, kind: str | type) -> str:
    """``scout/<run>/nbr/<to>/<from>/<kind>``: a message from robot ``frm`` to robot ``to``.

    ``kind`` is a ``KIND`` string or a message class.
    """
    return f"{run_prefix(run)}/nbr/{_check_id(to, 'to')}/{_check_id(frm, 'frm')}/{_check_kind(kind)}"


def nbr_inbox(run: str, to: int) -> str:
    """``scout/<run>/nbr/<to>/**``: what robot ``to`` subscribes to (only keys addressed to it)."""
    return f"{run_prefix(run)}/nbr/{_check_id(to, 'to')}/**"


def nbr_all(run: str) -> str:
    """``scout/<run>/nbr/**``: every neighbour message of the run (monitors)."""
    return f"{run_prefix(run)}/nbr/**"


def sensor_key(run: str, robot: int) -> str:
    """``scout/<run>/world/sensor/<robot>``: the world's sensor queryable for ``robot``."""
    return f"{run_prefix(run)}/world/sensor/{_check_id(robot, 'robot')}"


def sensor_all(run: str) -> str:
    """``scout/<run>/world/sensor/*``: the sensor queryables of every robot (what the world declares)."""
    return f"{run_prefix(run)}/world/sensor/*"


def cmd_key(run: str, robot: int) -> str:
    """``scout/<run>/world/cmd/<robot>``: where ``robot`` publishes its MotionCommands."""
    return f"{run_prefix(run)}/world/cmd/{_check_id(robot, 'robot')}"


def cmd_all(run: str) -> str:
    """``scout/<run>/world/cmd/*``: motion commands of every robot (what the world subscribes to)."""
    return f"{run_prefix(run)}/world/cmd/*"


def clock_key(run: str) -> str:
    """``scout/<run>/world/clock``: ClockTicks."""
    return f"{run_prefix(run)}/world/clock"


def truth_key(run: str) -> str:
    """``scout/<run>/world/truth``: GroundTruth, for evaluation and monitors only."""
    return f"{run_prefix(run)}/world/truth"


def map_key(run: str) -> str:
    """``scout/<run>/world/map``: the WorldMap, for evaluation and monitors only."""
    return f"{run_prefix(run)}/world/map"


def est_key(run: str, robot: int) -> str:
    """``scout/<run>/est/<robot>``: TargetEstimates of ``robot`` for evaluation."""
    return f"{run_prefix(run)}/est/{_check_id(robot, 'robot')}"


def est_all(run: str) -> str:
    """``scout/<run>/est/*``: target estimates of every robot."""
    return f"{run_prefix(run)}/est/*"


def status_key(run: str, robot: int) -> str:
    """``scout/<run>/status/<robot>``: a robot's RobotStatus (strategy, goal, links) for monitors."""
    return f"{run_prefix(run)}/status/{_check_id(robot, 'robot')}"


def status_all(run: str) -> str:
    """``scout/<run>/status/*``: the status of every robot."""
    return f"{run_prefix(run)}/status/*"


def alive_key(run: str, role: str, id: int) -> str:
    """``scout/<run>/alive/<role>/<id>``: the liveliness token of a process."""
    return f"{run_prefix(run)}/alive/{_check_role(role)}/{_check_id(id, 'id')}"


def wait_key(run: str, role: str, id: int) -> str:
    """``scout/<run>/wait/<role>/<id>``: WaitReports of a process whose step makes no progress."""
    return f"{run_prefix(run)}/wait/{_check_role(role)}/{_check_id(id, 'id')}"


def faults_key(run: str) -> str:
    """``scout/<run>/faults``: the supervisor's FaultsDone (its process faults of a step carried out)."""
    return f"{run_prefix(run)}/faults"


def wait_all(run: str) -> str:
    """``scout/<run>/wait/**``: the WaitReports of every process (the supervisor's watchdog)."""
    return f"{run_prefix(run)}/wait/**"


def alive_all(run: str, role: str | None = None) -> str:
    """Liveliness tokens of a run: ``scout/<run>/alive/**``, or ``.../alive/<role>/*`` for one role."""
    if role is None:
        return f"{run_prefix(run)}/alive/**"
    return f"{run_prefix(run)}/alive/{_check_role(role)}/*"


# --------------------------------------------------------------------------
# Parser
# --------------------------------------------------------------------------

_WORLD_LEAVES = {"clock": "clock", "truth": "truth", "map": "map"}
_WORLD_ROBOT = {"sensor": "sensor", "cmd": "cmd"}


def _expect_len(chunks: list[str], n: int, key: str) -> None:
    if len(chunks) != n:
        raise ProtocolError(f"expected {n} segments, got {len(chunks)} in {key!r:.120}", "key")


def parse_key(key: str) -> ParsedKey:
    """The parts of a concrete key built by this module; ProtocolError on anything else.

    Wildcards (``*``, ``**``) are not concrete keys and are rejected.
    """
    if not isinstance(key, str):
        raise ProtocolError(f"key must be a string, got {type(key).__name__}", "key")
    if len(key) > 512:
        raise ProtocolError(f"key of {len(key)} characters is too long", "key")
    chunks = key.split("/")
    if len(chunks) < 3 or chunks[0] != PREFIX:
        raise ProtocolError(f"key must start with {PREFIX}/<run>/, got {key!r:.120}", "key")
    run = _check_run(chunks[1])
    family = chunks[2]
    if family == "nbr":
        _expect_len(chunks, 6, key)
        return ParsedKey(
            run,
            "nbr",
            to=_parse_id(chunks[3], "to"),
            frm=_parse_id(chunks[4], "frm"),
            kind=_check_kind(chunks[5]),
        )
    if family == "world":
        if len(chunks) < 4:
            raise ProtocolError(f"world key needs a leaf, got {key!r:.120}", "key")
        leaf = chunks[3]
        if leaf in _WORLD_LEAVES:
            _expect_len(chunks, 4, key)
            return ParsedKey(run, _WORLD_LEAVES[leaf])
        if leaf in _WORLD_ROBOT:
            _expect_len(chunks, 5, key)
            return ParsedKey(run, _WORLD_ROBOT[leaf], robot=_parse_id(chunks[4], "robot"))
        raise ProtocolError(f"unknown world key {leaf!r:.80}", "family")
    if family in ("est", "status"):
        _expect_len(chunks, 4, key)
        return ParsedKey(run, family, robot=_parse_id(chunks[3], "robot"))
    if family == "faults":
        _expect_len(chunks, 3, key)
        return ParsedKey(run, family)
    if family in ("alive", "wait"):
        _expect_len(chunks, 5, key)
        role = _check_role(chunks[3])
        ident = _parse_id(chunks[4], "id")
        return ParsedKey(run, family, role=role, id=ident, robot=ident if role == "robot" else None)
    raise ProtocolError(f"unknown key family {family!r:.80}", "family")


__all__ = [
    "FAMILIES",
    "MAX_ID",
    "PREFIX",
    "ROLES",
    "ParsedKey",
    "alive_all",
    "alive_key",
    "clock_key",
    "cmd_all",
    "cmd_key",
    "est_all",
    "est_key",
    "faults_key",
    "map_key",
    "nbr_all",
    "nbr_inbox",
    "nbr_key",
    "parse_key",
    "run_all",
    "run_prefix",
    "sensor_all",
    "sensor_key",
    "status_all",
    "status_key",
    "truth_key",
    "wait_all",
    "wait_key",
]
