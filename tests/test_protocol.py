"""Message kinds and the msgpack codec: round trips, fuzzing, error fields, compactness.

The wire format is rebuilt here independently of the codec (see
:func:`ext_array` and :func:`raw_payload`) so that the tests also pin it.
"""

from __future__ import annotations

import dataclasses
import math
import tracemalloc
import typing
import zlib

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from hypothesis.extra import numpy as hnp

from helpers import messages_equal
from protocol import codec
from protocol.codec import MAX_ARRAY_ELEMENTS, PROTOCOL_VERSION, decode, encode
from protocol.errors import ProtocolError
from protocol.messages import (
    MAX_ROBOT_ID,
    MAX_STEP,
    MESSAGE_TYPES,
    SPEC_KEY,
    Arr,
    Bool,
    ClockTick,
    ErrorReply,
    Float,
    GroundTruth,
    Int,
    Message,
    MessageBase,
    MotionCommand,
    PartialNormaliser,
    Checkpoint,
    LinkUpdate,
    RobotStatus,
    RobotState,
    SensorQuery,
    SensorReading,
    Str,
    TargetEstimates,
    TotalNormaliser,
    Unlink,
    Resend,
    WaitReport,
    FaultsDone,
    WorldMap,
    register,
)

FAST = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# --------------------------------------------------------------------------
# Strategies: valid instances of every kind
# --------------------------------------------------------------------------

MAX_N = 12  # array lengths drawn in [0, MAX_N]

robot_ids = st.integers(0, MAX_ROBOT_ID)
steps = st.integers(0, MAX_STEP)
lengths = st.integers(0, MAX_N)
metres = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)
nonneg = st.floats(0.0, 1e6, allow_nan=False, allow_infinity=False)
positive = st.floats(1e-6, 1e3, allow_nan=False, allow_infinity=False)
any_finite = st.floats(allow_nan=False, allow_infinity=False)


def f8(shape, elements=metres):
    return hnp.arrays(np.dtype("<f8"), shape, elements=elements)


def i4(n, lo=0, hi=2**31 - 1):
    return hnp.arrays(np.dtype("<i4"), n, elements=st.integers(lo, hi))


def i1(shape, lo=0, hi=1):
    return hnp.arrays(np.dtype("|i1"), shape, elements=st.integers(lo, hi))


pose = f8(2)


@st.composite
def sensor_readings(draw):
    n, m, k = draw(lengths), draw(lengths), draw(lengths)
    return SensorReading(
        step=draw(steps),
        robot=draw(robot_ids),
        pose_m=draw(pose),
        seen_cells=draw(i4(n)),
        seen_states=draw(i1(n)),
        detections_m=draw(f8((m, 2))),
        radio_neighbours=draw(i4(k)),
        sensor_range_m=draw(positive),
        retired=draw(i4(draw(lengths))),
        attempt=draw(st.integers(0, MAX_STEP)),
    )


@st.composite
def robot_states(draw):
    k = draw(lengths)
    n = draw(lengths)
    return RobotState(
        step=draw(steps),
        sender=draw(robot_ids),
        pose_m=draw(pose),
        nusc_U=draw(any_finite),
        beta_m=draw(st.one_of(nonneg, st.just(math.inf))),
        strategy=draw(st.integers(0, 3)),
        sensor_range_m=draw(positive),
        neighbour_ids=draw(i4(k)),
        neighbour_poses_m=draw(f8((k, 2))),
        neighbour_U=draw(f8(k, any_finite)),
        map_cells=draw(i4(n)),
        map_states=draw(i1(n)),
        fov_cells=draw(lengths.flatmap(i4)),
        measurements_m=draw(lengths.flatmap(lambda m: f8((m, 2)))),
        **draw(distance_fields()),
    )


@st.composite
def distance_fields(draw):
    """RobotState's field part: none, a node with a non-empty compact tree (checked by the graph), or a
    node with a field (inf allowed) that is 0 at the node."""
    form = draw(st.sampled_from(["none", "tree", "full"]))
    no_tree, no_field = np.zeros(0, np.uint8), np.zeros(0)
    if form == "none":
        return dict(map_digest=0, field_node=-1, field_tree=no_tree, field_m=no_field)
    digest = draw(st.integers(0, 2**63 - 1))
    if form == "tree":
        tree = np.frombuffer(draw(st.binary(min_size=1, max_size=64)), dtype=np.uint8)
        return dict(map_digest=digest, field_node=draw(st.integers(0, 2**31 - 1)), field_tree=tree, field_m=no_field)
    n = draw(st.integers(1, 40))
    field_m = draw(f8(n, st.one_of(nonneg, st.just(math.inf))))
    node = draw(st.integers(0, n - 1))
    field_m[node] = 0.0
    return dict(map_digest=digest, field_node=node, field_tree=no_tree, field_m=field_m)


@st.composite
def target_estimates(draw):
    k = draw(lengths)
    return TargetEstimates(
        step=draw(steps), sender=draw(robot_ids), positions_m=draw(f8((k, 2))), weights=draw(f8(k, nonneg))
    )


@st.composite
def ground_truths(draw):
    t, r = draw(lengths), draw(lengths)
    return GroundTruth(
        step=draw(steps),
        time_s=draw(nonneg),
        target_ids=draw(hnp.arrays(np.dtype("<i8"), t, elements=st.integers(0, 2**63 - 1))),
        target_positions_m=draw(f8((t, 2))),
        robot_ids=draw(i4(r)),
        robot_poses_m=draw(f8((r, 2))),
        explored_fraction=draw(st.floats(0.0, 1.0)),
    )


@st.composite
def world_maps(draw):
    shape = (draw(st.integers(1, 8)), draw(st.integers(1, 8)))
    return WorldMap(
        resolution_m=draw(positive),
        origin_m=draw(pose),
        cells=draw(i1(shape, -1, 1)),
        start_m=draw(st.one_of(pose, st.just(np.full(2, np.nan)))),
    )


@st.composite
def link_updates(draw):
    k = draw(lengths)
    n = draw(lengths)
    return LinkUpdate(
        step=draw(steps),
        sender=draw(robot_ids),
        neighbour_ids=draw(lengths.flatmap(i4)),
        introduce_ids=draw(i4(k)),
        introduce_poses_m=draw(f8((k, 2))),
        introduce_U=draw(f8(k, any_finite)),
        handoff_cells=draw(i4(n)),
        handoff_weights=draw(f8(n, nonneg)),
        kept_cells=draw(i4(k)),
        kept_weights_in_view=draw(f8(k, nonneg)),
    )


@st.composite
def checkpoints(draw):
    n = draw(lengths)
    return Checkpoint(step=draw(steps), sender=draw(robot_ids), link_ids=draw(lengths.flatmap(i4)),
                      cells=draw(i4(n)), weights=draw(f8(n, nonneg)))


STRATEGIES: dict[type, st.SearchStrategy] = {
    LinkUpdate: link_updates(),
    Checkpoint: checkpoints(),
    RobotStatus: st.builds(
        RobotStatus,
        step=steps,
        sender=robot_ids,
        pose_m=pose,
        goal_m=pose,
        strategy=st.integers(0, 3),
        beta_m=st.one_of(nonneg, st.just(math.inf)),
        nusc_U=any_finite,
        links=lengths.flatmap(i4),
        neighbours=lengths.flatmap(i4),
        next_links=lengths.flatmap(i4),
        messages_sent=st.integers(0, 2**40),
        bytes_sent=st.integers(0, 2**50),
        phd_mass=nonneg,
        phd_mass_adopted=nonneg,
    ),
    ClockTick: st.builds(ClockTick, step=steps, time_s=nonneg, final=st.booleans()),
    SensorQuery: st.builds(SensorQuery, robot=robot_ids, step=steps),
    SensorReading: sensor_readings(),
    ErrorReply: st.builds(ErrorReply, reason=st.text(max_size=50)),
    MotionCommand: st.builds(MotionCommand, step=steps, robot=robot_ids, waypoint_m=pose),
    RobotState: robot_states(),
    PartialNormaliser: st.builds(
        PartialNormaliser,
        step=steps,
        sender=robot_ids,
        sensor=robot_ids,
        eta_partial=lengths.flatmap(lambda m: f8(m, nonneg)),
        holds_fov_cells=st.booleans(),
    ),
    TotalNormaliser: st.builds(
        TotalNormaliser, step=steps, sender=robot_ids, eta=lengths.flatmap(lambda m: f8(m, nonneg))
    ),
    Unlink: st.builds(Unlink, step=steps, sender=robot_ids),
    Resend: st.builds(Resend, step=steps, sender=robot_ids),
    FaultsDone: st.builds(FaultsDone, step=steps),
    WaitReport: st.builds(WaitReport, step=steps, role=st.sampled_from(["world", "robot"]), id=robot_ids,
                          waiting_for=st.text(max_size=60)),
    TargetEstimates: target_estimates(),
    GroundTruth: ground_truths(),
    WorldMap: world_maps(),
}

KINDS = sorted(MESSAGE_TYPES.values(), key=lambda c: c.KIND)
any_message = st.sampled_from(KINDS).flatmap(lambda cls: STRATEGIES[cls])


def spec_of(cls: type, name: str):
    return next(f.metadata[SPEC_KEY] for f in dataclasses.fields(cls) if f.name == name)


# --------------------------------------------------------------------------
# Wire format helpers, independent of the codec
# --------------------------------------------------------------------------


def ext_array(arr: np.ndarray) -> msgpack.ExtType:
    """An array as the protocol puts it on the wire."""
    return msgpack.ExtType(1, msgpack.packb([arr.dtype.str, list(arr.shape), arr.tobytes()]))


def ext_raw(dtype, shape, data: bytes) -> msgpack.ExtType:
    return msgpack.ExtType(1, msgpack.packb([dtype, shape, data]))


#: Every other protocol version up to the next one (each refused by name).
OTHER_VERSIONS = tuple(v for v in range(PROTOCOL_VERSION + 2) if v != PROTOCOL_VERSION)


def raw_payload(kind: str, fields: dict, v=PROTOCOL_VERSION) -> bytes:
    """Pack a wire map by hand (arrays given as numpy arrays become ext arrays)."""
    wire_fields = {k: ext_array(x) if isinstance(x, np.ndarray) else x for k, x in fields.items()}
    return msgpack.packb({"v": v, "k": kind, "f": wire_fields})


def unpack(data: bytes) -> dict:
    return msgpack.unpackb(data, raw=False)


def repack(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def error_field(data, **kw) -> str:
    """Decode ``data``, which must fail; return the ProtocolError's field."""
    with pytest.raises(ProtocolError) as info:
        decode(data, **kw)
    return info.value.field


def decode_or_reject(data):
    """Decode must return a valid message or raise ProtocolError, nothing else."""
    try:
        msg = decode(data)
    except ProtocolError as exc:
        assert "internal error" not in str(exc), exc
        return exc
    assert type(msg) in MESSAGE_TYPES.values()
    assert messages_equal(decode(encode(msg)), msg)
    return msg


def good_robot_state(k: int = 3) -> RobotState:
    return RobotState(
        step=7,
        sender=2,
        pose_m=np.array([1.0, 2.0]),
        nusc_U=-0.25,
        beta_m=math.inf,
        strategy=1,
        sensor_range_m=5.0,
        neighbour_ids=np.arange(k, dtype=np.int32),
        neighbour_poses_m=np.zeros((k, 2)),
        neighbour_U=np.ones(k),
        map_cells=np.arange(5, dtype=np.int32),
        map_states=np.array([0, 1, 0, 0, 1], dtype=np.int8),
        fov_cells=np.arange(3, dtype=np.int32),
        measurements_m=np.zeros((1, 2)),
        map_digest=12345,
        field_node=1,
        field_tree=np.frombuffer(zlib.compress(bytes([4, 8, 3])), dtype=np.uint8),
        field_m=np.zeros(0),
    )


def good_sensor_reading(n: int = 4) -> SensorReading:
    return SensorReading(
        step=1,
        robot=0,
        pose_m=np.array([0.5, 0.5]),
        seen_cells=np.arange(n, dtype=np.int32),
        seen_states=np.zeros(n, dtype=np.int8),
        detections_m=np.zeros((2, 2)),
        radio_neighbours=np.array([1, 2], dtype=np.int32),
        sensor_range_m=3.0,
        retired=np.array([3], dtype=np.int32),
    )


# --------------------------------------------------------------------------
# Registry
# --------------------------------------------------------------------------


def test_every_kind_has_a_strategy_and_is_in_the_union():
    assert set(STRATEGIES) == set(MESSAGE_TYPES.values())
    assert set(typing.get_args(Message)) == set(MESSAGE_TYPES.values())
    for kind, cls in MESSAGE_TYPES.items():
        assert cls.KIND == kind
        assert cls.__doc__ and len(cls.__doc__) > 20
        assert dataclasses.is_dataclass(cls) and cls.__dataclass_params__.frozen


def test_register_rejects_duplicates_and_missing_specs():
    @dataclasses.dataclass(frozen=True, eq=False)
    class Dup(MessageBase):
        KIND: typing.ClassVar[str] = "clock_tick"
        step: int = dataclasses.field(metadata={SPEC_KEY: Int(min=0)})

    @dataclasses.dataclass(frozen=True, eq=False)
    class NoSpec(MessageBase):
        KIND: typing.ClassVar[str] = "no_spec_test_kind"
        step: int

    before = dict(MESSAGE_TYPES)
    with pytest.raises(TypeError):
        register(Dup)
    with pytest.raises(TypeError):
        register(NoSpec)
    assert MESSAGE_TYPES == before


def test_clock_tick_final_defaults_to_false():
    assert ClockTick(step=1, time_s=0.5).final is False
    assert decode(encode(ClockTick(step=1, time_s=0.5, final=True))).final is True


def test_messages_are_frozen():
    msg = ClockTick(step=1, time_s=0.5)
    with pytest.raises(dataclasses.FrozenInstanceError):
        msg.step = 2  # type: ignore[misc]


# --------------------------------------------------------------------------
# Round trips
# --------------------------------------------------------------------------


@pytest.mark.parametrize("cls", KINDS, ids=lambda c: c.KIND)
@FAST
@given(data=st.data())
def test_round_trip(cls, data):
    msg = data.draw(STRATEGIES[cls])
    wire = encode(msg)
    back = decode(wire)
    assert type(back) is cls
    assert messages_equal(back, msg)
    assert decode(wire, expected=cls) is not None
    assert encode(back) == wire  # canonical bytes
    for f in dataclasses.fields(cls):
        value = getattr(back, f.name)
        if isinstance(value, np.ndarray):
            assert value.dtype.str == f.metadata[SPEC_KEY].dtype
            assert not value.flags.writeable


@pytest.mark.parametrize("cls", KINDS, ids=lambda c: c.KIND)
@FAST
@given(data=st.data())
def test_a_batch_memo_changes_no_byte_and_no_value(cls, data):
    """Messages encoded and decoded with the batch memos give the bytes and the values they give alone,
    also when one array object is in several messages of the batch, or in two fields of one spec."""
    msgs = [data.draw(STRATEGIES[cls]) for _ in range(3)]
    arrays = [f.name for f in dataclasses.fields(cls) if isinstance(getattr(msgs[0], f.name), np.ndarray)]
    if arrays:  # the first message's array in the same field of the others (one object in several messages)
        name = data.draw(st.sampled_from(arrays))
        shared = getattr(msgs[0], name)
        msgs += [m for m in (dataclasses.replace(m, **{name: shared}) for m in msgs[1:]) if _encodes(m)]
    enc_memo, dec_memo = {}, {}
    for m in msgs:
        wire = encode(m)
        assert encode(m, enc_memo) == wire
        back = decode(wire, memo=dec_memo)
        assert messages_equal(back, decode(wire)) and messages_equal(back, m)
        for f in dataclasses.fields(cls):
            value = getattr(back, f.name)
            if isinstance(value, np.ndarray):
                assert not value.flags.writeable


def _encodes(msg) -> bool:
    """Does ``msg`` pass encode's checks (a shared array can break another message's cross-field check)?"""
    try:
        encode(msg)
    except ProtocolError:
        return False
    return True


def test_the_decode_memo_shares_an_array_between_messages_only_for_the_same_field_spec():
    cells = np.arange(300, dtype=np.int32) * 7
    a = LinkUpdate(step=1, sender=0, neighbour_ids=np.zeros(0, np.int32), introduce_ids=np.zeros(0, np.int32),
                   introduce_poses_m=np.zeros((0, 2)), introduce_U=np.zeros(0), handoff_cells=cells,
                   handoff_weights=np.ones(300), kept_cells=cells, kept_weights_in_view=np.zeros(0))
    b = dataclasses.replace(a, handoff_cells=np.zeros(0, np.int32), handoff_weights=np.zeros(0))
    enc_memo, dec_memo = {}, {}
    da, db = decode(encode(a, enc_memo), memo=dec_memo), decode(encode(b, enc_memo), memo=dec_memo)
    assert db.kept_cells is da.kept_cells  # the same wire bytes, the same field: decoded once
    assert da.handoff_cells is not da.kept_cells  # same bytes, another field: its own checks ran
    assert np.array_equal(da.handoff_cells, cells) and np.array_equal(db.kept_cells, cells)
    with pytest.raises(ProtocolError, match="kept_cells"):  # a bad array is still refused with a memo
        bad = msgpack.unpackb(encode(b), raw=False)
        bad["f"]["kept_cells"] = msgpack.ExtType(codec.EXT_NDARRAY, msgpack.packb(["<i4", [2], b"\xff" * 8]))
        decode(msgpack.packb(bad, use_bin_type=True), memo=dec_memo)


@pytest.mark.parametrize("cls", KINDS, ids=lambda c: c.KIND)
@FAST
@given(data=st.data())
def test_peek_step_attempt_reads_the_step_and_try(cls, data):
    msg = data.draw(STRATEGIES[cls])
    step, attempt = codec.peek_step_attempt(encode(msg))
    assert step == getattr(msg, "step", None)
    assert attempt == getattr(msg, "attempt", 0)
    assert codec.peek_step(encode(msg)) == step


@pytest.mark.parametrize("cls", [c for c in KINDS if "step" in {f.name for f in dataclasses.fields(c)}],
                         ids=lambda c: c.KIND)
@settings(max_examples=3, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_a_step_or_try_past_max_step_is_refused_by_name_both_ways(cls, data):
    # A step of 2**63 - 1 fits msgpack and int64 but no mission: code that keeps steps ahead must never see it.
    msg = data.draw(STRATEGIES[cls])
    for name in ("step", "attempt"):
        if not hasattr(msg, name):
            continue
        for huge in (MAX_STEP + 1, 2**63 - 1):
            with pytest.raises(ProtocolError) as e:
                encode(dataclasses.replace(msg, **{name: huge}))
            assert e.value.field == name
            wire = msgpack.unpackb(encode(msg), raw=False)
            wire["f"][name] = huge
            with pytest.raises(ProtocolError) as e:
                decode(msgpack.packb(wire, use_bin_type=True))
            assert e.value.field == name
            assert codec.peek_step_attempt(msgpack.packb(wire, use_bin_type=True))[name == "attempt"] == \
                (None if name == "step" else 0)
        assert getattr(decode(encode(dataclasses.replace(msg, **{name: MAX_STEP}))), name) == MAX_STEP


def test_peek_step_attempt_never_raises():
    assert codec.peek_step_attempt(b"\xc1garbage") == (None, 0)
    assert codec.peek_step_attempt(msgpack.packb([1, 2])) == (None, 0)
    for f, want in (({"step": -1, "attempt": 2}, (None, 2)), ({"step": 3, "attempt": "x"}, (3, 0)),
                    ({"step": 1.5}, (None, 0)), ({}, (None, 0))):
        assert codec.peek_step_attempt(msgpack.packb({"v": PROTOCOL_VERSION, "k": "x", "f": f})) == want


def test_wire_format_is_as_documented():
    msg = good_robot_state(2)
    obj = unpack(encode(msg))
    assert set(obj) == {"v", "k", "f"}
    assert obj["v"] == PROTOCOL_VERSION == 9
    assert obj["k"] == "robot_state"
    assert set(obj["f"]) == {f.name for f in dataclasses.fields(RobotState)}
    ext = obj["f"]["neighbour_poses_m"]
    assert isinstance(ext, msgpack.ExtType) and ext.code == 1
    dtype, shape, raw = msgpack.unpackb(ext.data, raw=False)
    assert (dtype, shape) == ("<f8", [2, 2])
    assert raw == np.zeros((2, 2), "<f8").tobytes()
    # And a hand-built payload decodes.
    assert messages_equal(decode(repack(obj)), msg)


def test_arrays_are_compact():
    base = good_robot_state()  # one measurement
    msg = dataclasses.replace(base, measurements_m=np.random.default_rng(0).normal(size=(1000, 2)))
    assert len(encode(msg)) - len(encode(base)) <= 999 * 16 + 8  # the raw bytes, and a longer length prefix


def test_encode_normalises_layout_and_byte_order():
    pts = np.asfortranarray(np.arange(8.0).reshape(4, 2))
    msg = TargetEstimates(step=0, sender=1, positions_m=pts.astype(">f8"), weights=np.ones(4)[::-1])
    back = decode(encode(msg))
    assert back.positions_m.dtype.str == "<f8"
    np.testing.assert_array_equal(back.positions_m, pts)


def test_encode_casts_safely_and_only_safely():
    def state(cells, states):
        return dataclasses.replace(good_robot_state(), map_cells=cells, map_states=states)

    back = decode(encode(state([3, 4, 5], np.array([0, 1, 0], dtype=np.int64))))
    assert back.map_cells.dtype.str == "<i4" and back.map_states.dtype.str == "|i1"
    assert back.map_cells.tolist() == [3, 4, 5]
    empty = decode(encode(state([], [])))
    assert empty.map_cells.shape == (0,) and empty.map_cells.dtype.str == "<i4"
    with pytest.raises(ProtocolError) as info:
        encode(state(np.array([2**40]), np.array([0])))
    assert info.value.field == "map_cells"
    with pytest.raises(ProtocolError) as info:
        encode(state(np.array([1.0]), np.array([0])))
    assert info.value.field == "map_cells"
    with pytest.raises(ProtocolError) as info:
        encode(state(["a"], np.array([0])))
    assert info.value.field == "map_cells"
    # numpy scalars are fine for scalar fields
    tick = decode(encode(ClockTick(step=np.int64(3), time_s=np.float32(0.5))))
    assert tick.step == 3 and type(tick.step) is int and tick.time_s == 0.5


def test_ints_are_accepted_for_float_fields():
    back = decode(raw_payload("clock_tick", {"step": 1, "time_s": 3, "final": True, "attempt": 0}))
    assert back.time_s == 3.0 and type(back.time_s) is float


def test_beta_may_be_infinite_but_not_nan():
    assert decode(encode(good_robot_state())).beta_m == math.inf
    for bad in (math.nan, -math.inf, -1.0):
        with pytest.raises(ProtocolError) as info:
            encode(dataclasses.replace(good_robot_state(), beta_m=bad))
        assert info.value.field == "beta_m"


def test_messages_equal():
    a = good_robot_state()
    assert messages_equal(a, decode(encode(a)))
    assert not messages_equal(a, dataclasses.replace(a, step=8))
    assert not messages_equal(a, dataclasses.replace(a, neighbour_U=np.ones(3, np.float32)))
    assert not messages_equal(a, dataclasses.replace(a, neighbour_U=np.ones(4)))
    assert not messages_equal(ClockTick(1, 0.0), SensorQuery(1, 1))
    assert not messages_equal(a, "robot_state")


# --------------------------------------------------------------------------
# Decode errors name the field
# --------------------------------------------------------------------------


def test_not_bytes_or_not_msgpack():
    for bad in (None, "text", 3, [b"x"], {}):
        assert error_field(bad) == ""
    assert error_field(b"") == ""
    assert error_field(b"\xc1") == ""  # never-used msgpack byte
    assert error_field(msgpack.packb([1, 2, 3])) == ""
    assert error_field(encode(ClockTick(1, 1.0)) + b"\x00") == ""  # trailing bytes
    # bytearray and memoryview are accepted
    wire = encode(ClockTick(1, 1.0))
    assert decode(bytearray(wire)).step == 1
    assert decode(memoryview(wire)).step == 1


def test_version_errors():
    obj = unpack(encode(ClockTick(1, 1.0)))
    for bad in (*OTHER_VERSIONS, -1, str(PROTOCOL_VERSION), float(PROTOCOL_VERSION), True, None):
        assert error_field(repack({**obj, "v": bad})) == "v"
    del obj["v"]
    assert error_field(repack(obj)) == "v"


def test_kind_and_top_level_errors():
    obj = unpack(encode(ClockTick(1, 1.0)))
    assert error_field(repack({**obj, "k": "no_such_kind"})) == "k"
    assert error_field(repack({**obj, "k": 3})) == "k"
    assert error_field(repack({"v": PROTOCOL_VERSION, "f": obj["f"]})) == "k"
    assert error_field(repack({"v": PROTOCOL_VERSION, "k": "clock_tick"})) == "f"
    assert error_field(repack({**obj, "f": [1, 2]})) == "f"
    assert error_field(repack({**obj, "extra": 1})) == "extra"


def test_expected_rejects_other_kinds():
    wire = encode(ClockTick(1, 1.0))
    assert error_field(wire, expected=SensorQuery) == "k"
    assert error_field(wire, expected=(SensorQuery, MotionCommand)) == "k"
    assert decode(wire, expected=ClockTick).step == 1
    assert decode(wire, expected=(SensorQuery, ClockTick)).step == 1
    assert decode(wire, expected=MessageBase).step == 1
    with pytest.raises(TypeError):
        decode(wire, expected="clock_tick")


def test_missing_and_extra_fields_are_named():
    obj = unpack(encode(good_sensor_reading()))
    f = dict(obj["f"])
    del f["detections_m"]
    assert error_field(repack({**obj, "f": f})) == "detections_m"
    assert error_field(repack({**obj, "f": {**obj["f"], "colour": "red"}})) == "colour"


def test_scalar_errors_are_named():
    base = {"step": 1, "time_s": 1.0, "final": False, "attempt": 0}
    assert error_field(raw_payload("clock_tick", {**base, "step": True})) == "step"
    assert error_field(raw_payload("clock_tick", {**base, "step": 1.0})) == "step"
    assert error_field(raw_payload("clock_tick", {**base, "step": -1})) == "step"
    assert error_field(raw_payload("clock_tick", {**base, "time_s": math.nan})) == "time_s"
    assert error_field(raw_payload("clock_tick", {**base, "time_s": math.inf})) == "time_s"
    assert error_field(raw_payload("clock_tick", {**base, "time_s": "1"})) == "time_s"
    assert error_field(raw_payload("clock_tick", {**base, "final": 1})) == "final"
    assert error_field(raw_payload("clock_tick", {"step": 1, "time_s": 1.0})) == "final"  # always on the wire
    assert error_field(raw_payload("sensor_query", {"robot": 2**31, "step": 0})) == "robot"
    assert error_field(raw_payload("error_reply", {"reason": b"bytes"})) == "reason"
    assert error_field(raw_payload("error_reply", {"reason": "x" * 5000})) == "reason"


def test_array_errors_are_named():
    good = {f.name: getattr(good_sensor_reading(), f.name) for f in dataclasses.fields(SensorReading)}

    def field_for(**changes) -> str:
        return error_field(raw_payload("sensor_reading", {**good, **changes}))

    assert field_for(pose_m=[0.5, 0.5]) == "pose_m"  # a list is not an array
    assert field_for(pose_m=np.zeros(2, np.float32)) == "pose_m"  # wrong dtype
    assert field_for(pose_m=np.zeros(2, np.int64)) == "pose_m"  # wrong dtype, same itemsize
    assert field_for(seen_cells=np.zeros(4, np.float32)) == "seen_cells"
    assert field_for(seen_states=np.zeros(4, np.uint8)) == "seen_states"
    assert field_for(pose_m=np.zeros(3)) == "pose_m"  # wrong shape
    assert field_for(pose_m=np.array([0.0, math.nan])) == "pose_m"
    assert field_for(detections_m=np.zeros((2, 3))) == "detections_m"
    assert field_for(detections_m=np.zeros(4)) == "detections_m"
    assert field_for(seen_cells=np.array([0, -1, 2, 3], np.int32)) == "seen_cells"
    assert field_for(seen_states=np.array([0, 1, 2, 0], np.int8)) == "seen_states"
    assert field_for(seen_states=np.array([0, 1, 0], np.int8)) == "seen_states"  # cross-field length
    assert field_for(seen_states=np.zeros(4, np.dtype(">i4"))) == "seen_states"
    assert field_for(radio_neighbours=msgpack.ExtType(2, b"x")) == "radio_neighbours"
    assert field_for(radio_neighbours=ext_raw("<i4", [-1], b"")) == "radio_neighbours"
    assert field_for(radio_neighbours=ext_raw("<i4", [1.5], b"")) == "radio_neighbours"
    assert field_for(radio_neighbours=ext_raw("<i4", ["3"], b"")) == "radio_neighbours"
    assert field_for(radio_neighbours=ext_raw("<i4", [True], b"")) == "radio_neighbours"
    assert field_for(radio_neighbours=ext_raw("<i4", [2], b"\x00" * 7)) == "radio_neighbours"
    assert field_for(radio_neighbours=ext_raw("O", [1], b"\x00" * 8)) == "radio_neighbours"
    assert field_for(radio_neighbours=ext_raw("<U4", [1], b"\x00" * 16)) == "radio_neighbours"
    assert field_for(radio_neighbours=ext_raw("not a dtype", [1], b"")) == "radio_neighbours"
    assert field_for(radio_neighbours=ext_raw(4, [1], b"")) == "radio_neighbours"
    assert field_for(radio_neighbours=msgpack.ExtType(1, b"\xc1")) == "radio_neighbours"
    assert field_for(radio_neighbours=msgpack.ExtType(1, msgpack.packb({"a": 1}))) == "radio_neighbours"


def test_huge_declared_shapes_are_rejected_before_allocation():
    good = {f.name: getattr(good_sensor_reading(), f.name) for f in dataclasses.fields(SensorReading)}
    tracemalloc.start()  # numpy reports its buffers to tracemalloc
    try:
        for shape in ([10**12, 2], [2**64 - 1, 2], [3_000_000, 2], [MAX_ARRAY_ELEMENTS + 1, 2], [0, 10**9]):
            wire = raw_payload("sensor_reading", {**good, "detections_m": ext_raw("<f8", shape, b"")})
            assert error_field(wire) == "detections_m"
        _, peak_bytes = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak_bytes < 4 * 1024 * 1024  # nothing near the declared sizes was allocated


def test_cross_field_checks_are_named():
    rs = {f.name: getattr(good_robot_state(), f.name) for f in dataclasses.fields(RobotState)}
    assert error_field(raw_payload("robot_state", {**rs, "neighbour_U": np.ones(2)})) == "neighbour_U"
    assert error_field(raw_payload("robot_state", {**rs, "neighbour_poses_m": np.ones((4, 2))})) == "neighbour_poses_m"
    lu = {f.name: getattr(LinkUpdate(step=1, sender=0, neighbour_ids=np.zeros(0, np.int32),
                                     introduce_ids=np.zeros(0, np.int32), introduce_poses_m=np.zeros((0, 2)),
                                     introduce_U=np.zeros(0), handoff_cells=np.zeros(0, np.int32),
                                     handoff_weights=np.zeros(0), kept_cells=np.arange(2, dtype=np.int32),
                                     kept_weights_in_view=np.ones(1)), f.name) for f in dataclasses.fields(LinkUpdate)}
    assert decode(raw_payload("link_update", lu)).kept_weights_in_view.size == 1  # fewer in view than kept
    assert error_field(raw_payload("link_update", {**lu, "kept_weights_in_view": np.ones(3)})) == "kept_weights_in_view"
    # A tree or a field comes with its node, and a node with its tree or its field (one of them).
    for bad in ({"field_node": -1}, {"field_tree": np.zeros(0, np.uint8)},
                {"field_m": np.array([1.5, 0.0, math.inf])}):
        assert error_field(raw_payload("robot_state", {**rs, **bad})) == "field_tree", bad
    full = {**rs, "field_tree": np.zeros(0, np.uint8), "field_m": np.array([1.5, 0.0, math.inf])}
    assert decode(raw_payload("robot_state", full)).field_m[1] == 0.0
    assert error_field(raw_payload("robot_state", {**full, "field_node": -1})) == "field_m"
    # A distance field is 0 at its node, never NaN or negative.
    for bad in ({"field_node": 0}, {"field_node": 3}, {"field_m": np.array([1.0, 0.0, np.nan])},
                {"field_m": np.array([-1.0, 0.0, 1.0])}):
        assert error_field(raw_payload("robot_state", {**full, **bad})) == "field_m", bad
    assert error_field(raw_payload("robot_state", {**rs, "field_node": -2})) == "field_node"
    gt = GroundTruth(
        step=0,
        time_s=0.0,
        target_ids=np.arange(2),
        target_positions_m=np.zeros((2, 2)),
        robot_ids=np.arange(1, dtype=np.int32),
        robot_poses_m=np.zeros((1, 2)),
        explored_fraction=0.5,
    )
    fields = {f.name: getattr(gt, f.name) for f in dataclasses.fields(GroundTruth)}
    assert error_field(raw_payload("ground_truth", {**fields, "robot_poses_m": np.zeros((3, 2))})) == "robot_poses_m"
    assert error_field(raw_payload("ground_truth", {**fields, "explored_fraction": 1.5})) == "explored_fraction"
    wm = {"resolution_m": 0.1, "origin_m": np.zeros(2), "cells": np.zeros((0, 3), np.int8), "start_m": np.zeros(2)}
    assert error_field(raw_payload("world_map", wm)) == "cells"
    assert error_field(raw_payload("world_map", {**wm, "cells": np.full((2, 2), 2, np.int8)})) == "cells"
    assert error_field(raw_payload("world_map", {**wm, "cells": np.zeros((2, 2), np.int8), "resolution_m": 0})) == "resolution_m"


# --------------------------------------------------------------------------
# Encode validates
# --------------------------------------------------------------------------

INVALID_MESSAGES = [
    ("step", ClockTick(step=-1, time_s=0.0)),
    ("step", ClockTick(step=True, time_s=0.0)),
    ("step", ClockTick(step=2**64, time_s=0.0)),
    ("time_s", ClockTick(step=0, time_s=math.nan)),
    ("time_s", ClockTick(step=0, time_s="0")),
    ("reason", ErrorReply(reason=None)),
    ("reason", ErrorReply(reason="\ud800")),
    ("waypoint_m", MotionCommand(step=0, robot=0, waypoint_m=np.array([0.0, math.inf]))),
    ("waypoint_m", MotionCommand(step=0, robot=0, waypoint_m=np.zeros(3))),
    ("waypoint_m", MotionCommand(step=0, robot=0, waypoint_m=None)),
    ("robot", MotionCommand(step=0, robot=-2, waypoint_m=np.zeros(2))),
    ("seen_states", dataclasses.replace(good_sensor_reading(), seen_states=np.zeros(3, np.int8))),
    ("seen_states", dataclasses.replace(good_sensor_reading(), seen_states=np.full(4, -1, np.int8))),
    ("sensor_range_m", dataclasses.replace(good_sensor_reading(), sensor_range_m=0.0)),
    ("neighbour_U", dataclasses.replace(good_robot_state(), neighbour_U=np.ones(5))),
    ("strategy", dataclasses.replace(good_robot_state(), strategy=4)),
    ("nusc_U", dataclasses.replace(good_robot_state(), nusc_U=math.inf)),
    ("handoff_weights", LinkUpdate(step=0, sender=0, neighbour_ids=np.zeros(0, np.int32),
                                 introduce_ids=np.zeros(0, np.int32), introduce_poses_m=np.zeros((0, 2)),
                                 introduce_U=np.zeros(0), handoff_cells=np.zeros(2, np.int32),
                                 handoff_weights=np.ones(1),
                                 kept_cells=np.zeros(0, np.int32), kept_weights_in_view=np.zeros(0))),
    ("weights", Checkpoint(step=1, sender=0, link_ids=np.zeros(1, np.int32), cells=np.zeros(1, np.int32),
                           weights=np.array([-0.5]))),
    ("map_states", dataclasses.replace(good_robot_state(), map_states=np.zeros(4, np.int8))),
    ("eta", TotalNormaliser(step=0, sender=0, eta=np.array([math.nan]))),
    ("cells", WorldMap(resolution_m=1.0, origin_m=np.zeros(2), cells=np.zeros(4, np.int8), start_m=np.zeros(2))),
]


@pytest.mark.parametrize(("field", "msg"), INVALID_MESSAGES, ids=lambda x: x if isinstance(x, str) else None)
def test_encode_rejects_invalid_messages(field, msg):
    with pytest.raises(ProtocolError) as info:
        encode(msg)
    assert info.value.field == field


def test_encode_rejects_non_messages():
    for bad in (None, {"k": "clock_tick"}, 3, ClockTick):
        with pytest.raises(ProtocolError):
            encode(bad)


def test_bool_specs():
    """Bool scalars (PartialNormaliser.holds_fov_cells) and |b1 arrays are checked like the rest."""
    dec, enc = codec._bool_codec(Bool(), "flag")
    assert dec(True) is True and enc(np.bool_(False)) is False
    for bad in (1, 0, None):
        with pytest.raises(ProtocolError):
            dec(bad)
    dec, enc, to_wire = codec._array_codec(Arr("|b1", (None,)), "mask")
    mask = np.array([True, False, True])
    np.testing.assert_array_equal(dec(to_wire(enc(mask))), mask)
    with pytest.raises(ProtocolError):
        dec(ext_raw("|b1", [2], b"\x01\x02"))
    with pytest.raises(ProtocolError):
        enc(np.array([1, 0]))
    with pytest.raises(ValueError):
        Arr("<c16", (None,))
    with pytest.raises(ValueError):
        Arr("<i4", (None,), finite=True)
    assert Arr("<i1", (2,)).dtype == "|i1"
    assert isinstance(spec_of(RobotState, "beta_m"), Float)
    assert isinstance(spec_of(ErrorReply, "reason"), Str)


def _noncanonical_ext(dtype: str, shape: list[int], data: bytes) -> msgpack.ExtType:
    """The same [dtype, shape, bytes] with every dimension as a uint16 and the bytes as bin32.

    msgpack reads it as the same values, but the codec's fast path for its
    own canonical form does not recognise it, so it takes the general path.
    """
    head = b"\x93" + msgpack.packb(dtype) + bytes([0x90 | len(shape)])
    dims = b"".join(b"\xcd" + int(d).to_bytes(2, "big") for d in shape)
    return msgpack.ExtType(1, head + dims + b"\xc6" + len(data).to_bytes(4, "big") + data)


def _outcome(dec, ext):
    try:
        arr = dec(ext)
    except ProtocolError as e:
        return ("error", str(e))
    return ("ok", arr.dtype.str, arr.shape, arr.tobytes(), arr.flags.writeable)


def _general_outcome(dec, dtype: str, shape: list[int], raw: bytes):
    """The decoder's result with both shortcuts off: non-canonical bytes, numpy value checks only."""
    small = codec._SMALL_ARRAY
    codec._SMALL_ARRAY = 0
    try:
        return _outcome(dec, _noncanonical_ext(dtype, shape, raw))
    finally:
        codec._SMALL_ARRAY = small


_ARRAY_SPECS = sorted({(s.dtype, s.shape, s.finite, s.min, s.max, s.exclusive_min): s
                       for cls in MESSAGE_TYPES.values() for f in dataclasses.fields(cls)
                       for s in [f.metadata[SPEC_KEY]] if isinstance(s, Arr)}.items(), key=repr)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_array_fast_path_decodes_like_the_general_path(data):
    """The canonical-form and small-array shortcuts of the array decoder change speed, never the result.

    Every array spec of every message kind; values include NaN, infinities,
    out-of-bounds and extreme numbers; sizes on both sides of the
    small-array limit; wrong shapes too. The same array in canonical and
    non-canonical form must give the same array or the same error.
    """
    _, spec = data.draw(st.sampled_from(_ARRAY_SPECS))
    dec, _, _ = codec._array_codec(spec, "x")
    dt = np.dtype(spec.dtype)
    n = data.draw(st.integers(0, 3 * codec._SMALL_ARRAY))
    shape = [n if w is None else w for w in spec.shape]
    fixed = [i for i, w in enumerate(spec.shape) if w is not None]
    if fixed and data.draw(st.booleans()):
        shape[data.draw(st.sampled_from(fixed))] = data.draw(st.sampled_from([0, 1, 3]))  # maybe a wrong size
    count = math.prod(shape)
    if dt.kind == "f":
        elems = st.floats(allow_nan=True, allow_infinity=True, width=64)
        picks = st.one_of(elems, st.sampled_from([0.0, -0.0, -1e-300, 1e308, -1e308, spec.min or 0.0]))
    elif dt.kind in "iu":
        info = np.iinfo(dt)
        picks = st.integers(int(info.min), int(info.max))
    else:
        picks = st.booleans()
    values = data.draw(st.lists(picks, min_size=count, max_size=count))
    raw = np.array(values, dtype=dt).reshape(shape).tobytes()
    fast = _outcome(dec, ext_raw(spec.dtype, shape, raw))
    assert fast == _general_outcome(dec, spec.dtype, shape, raw)
    if fast[0] == "ok":
        assert not fast[4]  # read-only, as the general path gives


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_an_array_is_written_as_msgpack_writes_it_and_its_shape_is_checked_as_the_spec_says(data):
    """The array encoder writes ``[dtype, shape, raw]`` by hand: byte for byte msgpack's own packing (bin8,
    bin16 and bin32 lengths, dimensions up to and past 127), and a shape is refused exactly when a
    dimension count or a fixed dimension differs from the spec."""
    _, spec = data.draw(st.sampled_from(_ARRAY_SPECS))
    _, enc, to_wire = codec._array_codec(spec, "x")
    dt = np.dtype(spec.dtype)
    n = data.draw(st.sampled_from([0, 1, 2, 31, 32, 127, 128, 129, 255, 256, 8191, 8192, 9000]))
    shape = [(n if i == 0 else 3) if w is None else w for i, w in enumerate(spec.shape)]
    arr = np.zeros(shape, dtype=dt)
    if arr.size:
        arr.reshape(-1)[data.draw(st.integers(0, arr.size - 1))] = 1
    wire = to_wire(enc(arr))
    if wire.code == codec.EXT_NDARRAY:
        assert wire.data == msgpack.packb([dt.str, list(arr.shape), arr.tobytes()], use_bin_type=True)
    else:  # a packed integer array: msgpack packs it
        assert wire.code == codec.EXT_PACKED and arr.nbytes >= codec.PACK_MIN_BYTES
    assert type(wire) is msgpack.ExtType and msgpack.unpackb(msgpack.packb(wire)) == wire
    bad = list(shape) + [1] if data.draw(st.booleans()) else [d + 1 if i == 0 or w is not None else d
                                                             for i, (d, w) in enumerate(zip(shape, spec.shape))]
    wrong = any(w is not None and b != w for b, w in zip(bad, spec.shape)) or len(bad) != len(spec.shape)
    if wrong:
        with pytest.raises(ProtocolError, match="must have shape"):
            enc(np.zeros(bad, dtype=dt))
    else:
        enc(np.zeros(bad, dtype=dt))


def test_array_fast_path_rejects_what_the_general_path_rejects():
    dec, _, _ = codec._array_codec(Arr("<f8", (None, 2), finite=True), "p")
    cases = [
        ext_raw("<f8", [1, 2], b"\0" * 15),  # one byte short
        ext_raw("<f8", [1, 2], b"\0" * 17),
        ext_raw("<f8", [2], b"\0" * 16),  # wrong number of dimensions
        ext_raw("<f4", [1, 2], b"\0" * 8),  # wrong dtype
        ext_raw("<f8", [1, 2], np.array([1.0, np.nan]).tobytes()),
        ext_raw("<f8", [1, 2], np.array([1.0, np.inf]).tobytes()),
        ext_raw("<f8", [1, 2], np.array([1e308, 1e308]).tobytes()),  # finite, but the sum overflows
    ]
    for i, ext in enumerate(cases):
        shape = msgpack.unpackb(ext.data)[1]
        raw = msgpack.unpackb(ext.data)[2]
        assert _outcome(dec, ext) == _general_outcome(dec, msgpack.unpackb(ext.data)[0], shape, raw), i
    assert _outcome(dec, cases[-1])[0] == "ok"
    assert [_outcome(dec, c)[0] for c in cases[:-1]] == ["error"] * (len(cases) - 1)
    empty = dec(ext_raw("<f8", [0, 2], b""))
    assert empty.shape == (0, 2) and empty.dtype == np.dtype("<f8") and not empty.flags.writeable
    # A fixed-size field (a position) must not take the shared empty array.
    pos, _, _ = codec._array_codec(Arr("<f8", (2,), finite=True), "pose_m")
    with pytest.raises(ProtocolError, match=r"pose_m.*shape \(2,\)"):
        pos(ext_raw("<f8", [0], b""))


# --------------------------------------------------------------------------
# Fuzzing: decode raises ProtocolError or returns a valid message
# --------------------------------------------------------------------------


@FUZZ
@given(st.binary(max_size=400))
def test_fuzz_random_bytes(data):
    decode_or_reject(data)


@FUZZ
@given(st.sampled_from([b"\x83", b"\x83\xa1v\x01", b"\x83\xa1v\x01\xa1k\xaaclock_tick\xa1f"]), st.binary(max_size=200))
def test_fuzz_random_bytes_after_a_plausible_prefix(prefix, tail):
    decode_or_reject(prefix + tail)


@st.composite
def byte_mutations(draw):
    data = bytearray(encode(draw(any_message)))
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "set", "insert", "delete", "truncate"]))
        i = draw(st.integers(0, max(len(data) - 1, 0)))
        if op == "flip" and data:
            data[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "set" and data:
            data[i] = draw(st.integers(0, 255))
        elif op == "insert":
            data[i:i] = draw(st.binary(min_size=1, max_size=8))
        elif op == "delete" and data:
            del data[i : i + draw(st.integers(1, 8))]
        elif op == "truncate":
            del data[i:]
    return bytes(data)


@FUZZ
@given(byte_mutations())
def test_fuzz_mutated_bytes(data):
    decode_or_reject(data)


NOT_ANY_VALUE = [None, {}, {"a": 1}, msgpack.ExtType(7, b"x"), [1, 2], b"bytes"]


@st.composite
def structured_mutations(draw):
    """A valid message's wire map with one mutation, and the field the error must name."""
    msg = draw(any_message)
    cls = type(msg)
    obj = unpack(encode(msg))
    fields = obj["f"]
    names = [f.name for f in dataclasses.fields(cls)]
    arrays = [n for n in names if isinstance(spec_of(cls, n), Arr)]
    floats = [n for n in names if isinstance(spec_of(cls, n), Float)]
    finite_arrays = [n for n in arrays if spec_of(cls, n).finite]
    ops = ["version", "drop", "add", "swap_type"]
    ops += ["array_dtype", "array_ndim", "array_huge", "array_bytes"] if arrays else []
    ops += ["float_nan"] if floats else []
    ops += ["array_nan"] if finite_arrays else []
    op = draw(st.sampled_from(ops))
    if op == "version":
        obj["v"] = draw(st.sampled_from([*OTHER_VERSIONS, 255, -1, str(PROTOCOL_VERSION), PROTOCOL_VERSION + 0.5,
                                         True, None]))
        return repack(obj), "v"
    if op == "drop":
        name = draw(st.sampled_from(names))
        del fields[name]
        return repack(obj), name
    if op == "add":
        name = draw(st.text(min_size=1, max_size=10).filter(lambda s: s not in names))
        fields[name] = draw(st.sampled_from([0, "x", None, 1.5]))
        return repack(obj), name
    if op == "swap_type":
        name = draw(st.sampled_from(names))
        fields[name] = draw(st.sampled_from(NOT_ANY_VALUE))
        return repack(obj), name
    if op == "float_nan":
        name = draw(st.sampled_from(floats))
        fields[name] = math.nan
        return repack(obj), name
    name = draw(st.sampled_from(finite_arrays if op == "array_nan" else arrays))
    spec = spec_of(cls, name)
    shape = [1 if d is None else d for d in spec.shape]
    if op == "array_nan":
        arr = np.zeros(shape, spec.dtype)
        arr.flat[draw(st.integers(0, arr.size - 1))] = draw(st.sampled_from([math.nan, math.inf, -math.inf]))
        fields[name] = ext_array(arr)
    elif op == "array_dtype":
        other = draw(st.sampled_from(sorted({"<f8", "<f4", "<i8", "<i4", "<i2", "|i1", "|u1", ">f8", "<U1"} - {spec.dtype})))
        fields[name] = ext_array(np.zeros(shape, other))
    elif op == "array_ndim":
        extra = draw(st.sampled_from([[], [1], [1, 1]]))
        bad_shape = shape[:-1] if not extra else shape + extra
        fields[name] = ext_array(np.zeros(bad_shape, spec.dtype))
    elif op == "array_huge":
        huge = draw(st.sampled_from([10**9, 2**31, 2**63, MAX_ARRAY_ELEMENTS + 1]))
        fields[name] = ext_raw(spec.dtype, [huge] + shape[1:], b"")
    else:  # array_bytes
        arr = np.zeros(shape, spec.dtype)
        delta = draw(st.sampled_from([-1, 1, 8]))
        fields[name] = ext_raw(spec.dtype, shape, arr.tobytes()[: max(arr.nbytes + delta, 0)] + b"\x00" * max(delta, 0))
    return repack(obj), name


@FUZZ
@given(structured_mutations())
def test_fuzz_structured_mutations_name_the_field(case):
    data, field = case
    exc = decode_or_reject(data)
    assert isinstance(exc, ProtocolError), "mutation was accepted"
    assert exc.field == field, str(exc)


@FAST
@given(any_message, st.binary(min_size=1, max_size=4))
def test_appended_bytes_are_rejected(msg, tail):
    assert error_field(encode(msg) + tail) == ""


def test_hot_path_message_is_compact():
    """A RobotState with 10 neighbours costs its raw arrays plus a small envelope (speed: ``scout bench``)."""
    msg = good_robot_state(10)
    wire = encode(msg)
    assert messages_equal(decode(wire), msg)
    raw = sum(getattr(msg, f.name).nbytes for f in dataclasses.fields(msg) if isinstance(getattr(msg, f.name), np.ndarray))
    assert len(wire) - raw < 24 * len(dataclasses.fields(msg))  # name, type tag and length per field


# ---------------------------------------------------------------- packed integer arrays


def _packed_ext(dtype: str, shape, data: bytes) -> msgpack.ExtType:
    return msgpack.ExtType(codec.EXT_PACKED, msgpack.packb([dtype, shape, data], use_bin_type=True))


@FAST
@given(values=hnp.arrays(np.int32, st.integers(0, 3000), elements=st.integers(-2**31, 2**31 - 1)),
       sort=st.booleans())
def test_integer_arrays_travel_packed_and_decode_to_the_same_values(values, sort):
    cells = np.sort(values) if sort else values
    msg = LinkUpdate(step=1, sender=0, neighbour_ids=np.zeros(0, np.int32), introduce_ids=np.zeros(0, np.int32),
                     introduce_poses_m=np.zeros((0, 2)), introduce_U=np.zeros(0),
                     handoff_cells=np.abs(cells.astype(np.int64)).clip(0, 2**31 - 1).astype(np.int32),
                     handoff_weights=np.ones(cells.size), kept_cells=np.zeros(0, np.int32),
                     kept_weights_in_view=np.zeros(0), attempt=0)
    got = decode(encode(msg))
    np.testing.assert_array_equal(got.handoff_cells, msg.handoff_cells)
    assert got.handoff_cells.dtype == np.int32 and not got.handoff_cells.flags.writeable


def test_a_sorted_cell_list_travels_in_a_tenth_of_its_bytes():
    fov = np.flatnonzero(np.hypot(*np.mgrid[-50:50, -50:50]).reshape(-1) <= 12).astype(np.int32)  # a 12 m disc
    msg = dataclasses.replace(good_robot_state(), fov_cells=fov)
    ext = unpack(encode(msg))["f"]["fov_cells"]
    assert ext.code == codec.EXT_PACKED and len(ext.data) < fov.nbytes / 10, len(ext.data)
    np.testing.assert_array_equal(decode(encode(msg)).fov_cells, fov)


def test_hostile_packed_arrays_are_rejected_by_name_before_anything_large_is_allocated():
    rs = {f.name: getattr(good_robot_state(), f.name) for f in dataclasses.fields(RobotState)}
    good = np.arange(100, dtype="<i4")
    bomb = zlib.compress(bytes(400_000_000))  # 400 MB of zeros in about 400 KB
    cases = {
        "not zlib": _packed_ext("<i4", [100], b"not zlib at all"),
        "inflates beyond its shape": _packed_ext("<i4", [100], bomb),
        "inflates short of its shape": _packed_ext("<i4", [100], zlib.compress(bytes(399))),
        "trailing bytes": _packed_ext("<i4", [100], zlib.compress(bytes(400)) + b"xx"),
        "another dtype": _packed_ext("<i8", [100], zlib.compress(bytes(800))),
        "a float array": _packed_ext("<f8", [100], zlib.compress(bytes(800))),
        "a bad shape": _packed_ext("<i4", [-1], zlib.compress(bytes(400))),
        "a shape of the wrong rank": _packed_ext("<i4", [10, 10], zlib.compress(bytes(400))),
        "not a list": msgpack.ExtType(codec.EXT_PACKED, msgpack.packb({"a": 1})),
        "not msgpack": msgpack.ExtType(codec.EXT_PACKED, b"\xc1\xc1"),
    }
    tracemalloc.start()
    try:
        for reason, ext in cases.items():
            data = msgpack.packb({"v": PROTOCOL_VERSION, "k": "robot_state",
                                  "f": {**{k: ext_array(v) if isinstance(v, np.ndarray) else v for k, v in rs.items()},
                                        "map_cells": ext, "map_states": ext_array(np.zeros(100, np.int8))}})
            assert error_field(data) == "map_cells", reason
        assert tracemalloc.get_traced_memory()[1] < 50_000_000
    finally:
        tracemalloc.stop()
    ok = {**{k: ext_array(v) if isinstance(v, np.ndarray) else v for k, v in rs.items()},
          "map_cells": _packed_ext("<i4", [100], zlib.compress(np.diff(good, prepend=0).astype("<i4").view(np.uint8)
                                                             .reshape(-1, 4).T.tobytes())),
          "map_states": ext_array(np.zeros(100, np.int8))}
    np.testing.assert_array_equal(decode(msgpack.packb({"v": PROTOCOL_VERSION, "k": "robot_state", "f": ok}))
                                  .map_cells, good)
