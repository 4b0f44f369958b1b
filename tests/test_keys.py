"""Key expressions: builders round trip through parse_key, bad keys are rejected, wildcards match."""

from __future__ import annotations

import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings, strategies as st

from protocol import keys
from protocol.errors import ProtocolError
from protocol.keys import ParsedKey, parse_key
from protocol.messages import MESSAGE_TYPES, RobotState

SETTINGS = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])

runs = st.text(alphabet="abcXYZ019_-", min_size=1, max_size=64)
ids = st.integers(0, keys.MAX_ID)
kinds = st.sampled_from(sorted(MESSAGE_TYPES))
roles = st.sampled_from(keys.ROLES)


def intersects(a: str, b: str) -> bool:
    return zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b))


# --------------------------------------------------------------------------
# Round trips
# --------------------------------------------------------------------------


@SETTINGS
@given(runs, ids, ids, kinds)
def test_nbr_key_round_trip(run, to, frm, kind):
    key = keys.nbr_key(run, to, frm, kind)
    assert key == f"scout/{run}/nbr/{to}/{frm}/{kind}"
    assert parse_key(key) == ParsedKey(run, "nbr", to=to, frm=frm, kind=kind)
    zenoh.KeyExpr(key)  # a valid zenoh key expression
    assert intersects(keys.nbr_inbox(run, to), key)
    assert intersects(keys.nbr_all(run), key)
    assert intersects(keys.run_all(run), key)


@SETTINGS
@given(runs, ids)
def test_robot_keys_round_trip(run, robot):
    for build, family, wildcard in (
        (keys.sensor_key, "sensor", keys.sensor_all),
        (keys.cmd_key, "cmd", keys.cmd_all),
        (keys.est_key, "est", keys.est_all),
    ):
        key = build(run, robot)
        assert parse_key(key) == ParsedKey(run, family, robot=robot)
        assert intersects(wildcard(run), key)
    assert keys.sensor_key(run, robot) == f"scout/{run}/world/sensor/{robot}"
    assert keys.cmd_key(run, robot) == f"scout/{run}/world/cmd/{robot}"
    assert keys.est_key(run, robot) == f"scout/{run}/est/{robot}"


@SETTINGS
@given(runs, roles, ids)
def test_alive_key_round_trip(run, role, ident):
    key = keys.alive_key(run, role, ident)
    assert key == f"scout/{run}/alive/{role}/{ident}"
    parsed = parse_key(key)
    assert parsed == ParsedKey(run, "alive", role=role, id=ident, robot=ident if role == "robot" else None)
    assert intersects(keys.alive_all(run), key)
    assert intersects(keys.alive_all(run, role), key)
    for other in keys.ROLES:
        if other != role:
            assert not intersects(keys.alive_all(run, other), key)


@pytest.mark.parametrize(
    ("build", "family", "leaf"),
    [(keys.clock_key, "clock", "clock"), (keys.truth_key, "truth", "truth"), (keys.map_key, "map", "map")],
)
def test_world_keys_round_trip(build, family, leaf):
    key = build("run-1")
    assert key == f"scout/run-1/world/{leaf}"
    assert parse_key(key) == ParsedKey("run-1", family)


def test_kind_may_be_a_message_class():
    assert keys.nbr_key("r", 1, 2, RobotState) == "scout/r/nbr/1/2/robot_state"


def test_families_are_all_reachable():
    built = [
        keys.nbr_key("r", 0, 1, "robot_state"),
        keys.sensor_key("r", 0),
        keys.cmd_key("r", 0),
        keys.clock_key("r"),
        keys.truth_key("r"),
        keys.map_key("r"),
        keys.est_key("r", 0),
        keys.status_key("r", 0),
        keys.alive_key("r", "world", 0),
        keys.wait_key("r", "robot", 3),
        keys.faults_key("r"),
    ]
    assert sorted(parse_key(k).family for k in built) == sorted(keys.FAMILIES)


# --------------------------------------------------------------------------
# Wildcards address exactly the intended keys
# --------------------------------------------------------------------------


def test_inbox_matches_only_keys_addressed_to_the_robot():
    inbox = keys.nbr_inbox("r", 3)
    assert inbox == "scout/r/nbr/3/**"
    for kind in MESSAGE_TYPES:
        assert intersects(inbox, keys.nbr_key("r", 3, 0, kind))
        assert intersects(inbox, keys.nbr_key("r", 3, 13, kind))
    for to in (13, 31, 0, 30, 33):
        assert not intersects(inbox, keys.nbr_key("r", to, 3, "robot_state"))
    assert not intersects(inbox, keys.nbr_key("r2", 3, 1, "robot_state"))
    assert not intersects(inbox, keys.sensor_key("r", 3))


def test_world_wildcards_do_not_cross_families():
    assert not intersects(keys.sensor_all("r"), keys.cmd_key("r", 1))
    assert not intersects(keys.cmd_all("r"), keys.sensor_key("r", 1))
    assert not intersects(keys.est_all("r"), keys.sensor_key("r", 1))
    assert not intersects(keys.nbr_all("r"), keys.clock_key("r"))
    assert not intersects(keys.alive_all("r"), keys.est_key("r", 1))
    assert not intersects(keys.run_all("a"), keys.clock_key("b"))


# --------------------------------------------------------------------------
# Rejection
# --------------------------------------------------------------------------

BAD_KEYS = [
    "",
    "scout",
    "scout/",
    "scout/r",
    "other/r/world/clock",
    "Scout/r/world/clock",
    "/scout/r/world/clock",
    "scout/r/world/clock/",
    "scout//world/clock",
    "scout/bad run/world/clock",
    "scout/r!/world/clock",
    "scout/" + "a" * 65 + "/world/clock",
    "scout/r/world",
    "scout/r/world/clock/extra",
    "scout/r/world/weather",
    "scout/r/world/sensor",
    "scout/r/world/sensor/-1",
    "scout/r/world/sensor/1.0",
    "scout/r/world/sensor/01",
    "scout/r/world/sensor/+1",
    "scout/r/world/sensor/ 1",
    "scout/r/world/sensor/1_000",
    "scout/r/world/sensor/\u0663",
    "scout/r/world/sensor/2147483648",
    "scout/r/world/sensor/99999999999999999999",
    "scout/r/world/sensor/*",
    "scout/r/world/cmd/1/2",
    "scout/r/nbr/1/2",
    "scout/r/nbr/1/2/robot_state/x",
    "scout/r/nbr/1/2/no_such_kind",
    "scout/r/nbr/1/2/RobotState",
    "scout/r/nbr/x/2/robot_state",
    "scout/r/nbr/1/-2/robot_state",
    "scout/r/nbr/3/**",
    "scout/r/est",
    "scout/r/est/1/2",
    "scout/r/alive/robot",
    "scout/r/alive/pilot/1",
    "scout/r/alive/robot/one",
    "scout/r/alive/robot/1/2",
    "scout/r/unknown/1",
]


@pytest.mark.parametrize("key", BAD_KEYS)
def test_malformed_keys_are_rejected(key):
    with pytest.raises(ProtocolError):
        parse_key(key)


@pytest.mark.parametrize("key", [None, 3, b"scout/r/world/clock", ["scout"]])
def test_non_string_keys_are_rejected(key):
    with pytest.raises(ProtocolError):
        parse_key(key)


@SETTINGS
@given(st.text(max_size=80))
def test_random_strings_raise_only_protocol_error(key):
    try:
        parsed = parse_key(key)
    except ProtocolError:
        return
    assert parsed.family in keys.FAMILIES


chunks = st.one_of(
    st.sampled_from(["scout", "r", "nbr", "world", "sensor", "cmd", "clock", "truth", "map", "est", "alive"]),
    st.sampled_from(["robot", "world", "monitor", "robot_state", "map_delta", "0", "7", "-1", "01", "*", "**", ""]),
    st.text(max_size=6),
)


@SETTINGS
@given(st.lists(chunks, min_size=1, max_size=7))
def test_random_plausible_keys_raise_only_protocol_error(parts):
    key = "/".join(parts)
    try:
        parsed = parse_key(key)
    except ProtocolError:
        return
    # Whatever parses is a valid zenoh key and rebuilds to itself.
    zenoh.KeyExpr(key)
    assert _rebuild(parsed) == key


def _rebuild(p: ParsedKey) -> str:
    if p.family == "nbr":
        return keys.nbr_key(p.run, p.to, p.frm, p.kind)
    if p.family in ("sensor", "cmd", "est"):
        return {"sensor": keys.sensor_key, "cmd": keys.cmd_key, "est": keys.est_key}[p.family](p.run, p.robot)
    if p.family == "alive":
        return keys.alive_key(p.run, p.role, p.id)
    return {"clock": keys.clock_key, "truth": keys.truth_key, "map": keys.map_key}[p.family](p.run)


@pytest.mark.parametrize(
    ("call", "field"),
    [
        (lambda: keys.nbr_key("r", -1, 0, "robot_state"), "to"),
        (lambda: keys.nbr_key("r", 0, True, "robot_state"), "frm"),
        (lambda: keys.nbr_key("r", 0, 1, "nope"), "kind"),
        (lambda: keys.nbr_key("r", 0, 1, int), "kind"),
        (lambda: keys.nbr_key("r/x", 0, 1, "robot_state"), "run"),
        (lambda: keys.nbr_inbox("r", 1.0), "to"),
        (lambda: keys.nbr_all(""), "run"),
        (lambda: keys.sensor_key("r", "1"), "robot"),
        (lambda: keys.sensor_all("*"), "run"),
        (lambda: keys.cmd_key("r", 2**31), "robot"),
        (lambda: keys.est_key("r", None), "robot"),
        (lambda: keys.clock_key(None), "run"),
        (lambda: keys.alive_key("r", "pilot", 0), "role"),
        (lambda: keys.alive_key("r", "robot", -3), "id"),
        (lambda: keys.alive_all("r", "nobody"), "role"),
    ],
)
def test_builders_validate_inputs(call, field):
    with pytest.raises(ProtocolError) as info:
        call()
    assert info.value.field == field


def test_numpy_ints_are_accepted_by_builders():
    assert keys.sensor_key("r", np.int32(4)) == "scout/r/world/sensor/4"


def test_status_keys_round_trip():
    k = keys.status_key("r1", 7)
    assert k == "scout/r1/status/7"
    p = keys.parse_key(k)
    assert p.family == "status" and p.robot == 7 and p.run == "r1"
    assert zenoh.KeyExpr(keys.status_all("r1")).intersects(zenoh.KeyExpr(k))
