"""Every message survives encode/decode, and every malformed payload is rejected with its kind."""

from __future__ import annotations

import math
from typing import Any

import msgspec
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common import keys
from common.messages import (
    DECODE_ERROR_KINDS,
    MESSAGE_TYPES,
    Command,
    Commands,
    DecodeError,
    Estimate,
    Frame,
    Health,
    Message,
    Plan,
    PowerCommand,
    Truth,
    VehicleStatus,
    decode,
    encode,
)


def samples() -> list[Message]:
    """One valid instance of every message type."""
    return [
        Frame(
            stamp=1.0,
            k=3,
            seq=7,
            camera_stamp=0.99,
            wake_id=2,
            width=4,
            height=2,
            encoding="gray8",
            data=bytes(range(8)),
        ),
        Estimate(
            stamp=1.1,
            k=3,
            ok=True,
            wake_id=2,
            frame_stamp=0.99,
            state=[-1.2, 0.45, 0.1, 0.401],
            covariance=[1e-4, 1e-4, 1e-4, 1e-3],
            reproj_px=0.4,
            n_corners=4,
            range_m=1.29,
            timing_ms={"decode": 0.7, "detect": 3.1, "pose": 1.0},
        ),
        Estimate(stamp=1.1, k=3, ok=False, frame_stamp=0.99, reason="no tag detected"),
        Plan(
            stamp=1.2,
            k=3,
            plan_id=1,
            k_start=4,
            dt=0.15,
            controls=[[0.2, -0.1, 0.05], [0.1, 0.0, 0.0]],
            states=[[-1.2, 0.45, 0.1, 0.4], [-1.17, 0.45, 0.09, 0.41], [-1.15, 0.45, 0.09, 0.41]],
            d_i=2,
            solve_ms=3.1,
            status="optimal",
            J=1.5,
        ),
        PowerCommand(stamp=1.3, k=3, target="vision", state="awake", wake_id=2, until_k=5),
        VehicleStatus(
            stamp=1.4,
            k=3,
            armed=True,
            mode="GUIDED",
            attitude=[0.0, 0.01, 1.5],
            depth=2.0,
            link_ok=True,
            engaged=True,
        ),
        Health(stamp=1.5, k=-1, service="vision", state="asleep", counters={"frames": 3}),
        Command(stamp=1.6, k=4, u=0.2, w=-0.1, r=0.05, mode="guided", neutral=False, plan_id=1),
        Command(
            stamp=1.6, k=9, u=0.0, w=0.0, r=0.0, mode="guided", neutral=True, reason="underrun"
        ),
        Truth(stamp=1.7, k=4, state=[-1.19, 0.45, 0.1, 0.4], sway=0.002, current=[-0.03, 0, 0]),
        Commands(
            stamp=1.8,
            k=9,
            commands=[
                Command(stamp=1.6, k=k, u=0.1, w=0.0, r=0.0, mode="guided", neutral=False)
                for k in (5, 6, 7, 8, 9)
            ],
        ),
    ]


def payload(message: Message, /, **changes: Any) -> bytes:
    """The msgpack map of ``message`` with fields changed (a value of ... deletes the field)."""
    table = msgspec.to_builtins(message)
    for key, value in changes.items():
        if value is ...:
            del table[key]
        else:
            table[key] = value
    return msgspec.msgpack.encode(table)


def kind_of(data: bytes, cls: type[Message]) -> str:
    with pytest.raises(DecodeError) as info:
        decode(data, cls)
    assert info.value.kind in DECODE_ERROR_KINDS
    return info.value.kind


@pytest.mark.parametrize("msg", samples(), ids=lambda m: type(m).__name__)
def test_every_message_round_trips(msg: Message) -> None:
    assert decode(encode(msg), type(msg)) == msg


def test_every_message_type_has_a_sample_and_a_key() -> None:
    assert {type(m) for m in samples()} == set(MESSAGE_TYPES)
    carried = {keys.message_type_of(keys.health_key("rov1", "vision"))}
    for fn in (keys.frame_key, keys.truth_key, keys.estimate_key, keys.camera_key):
        carried.add(keys.message_type_of(fn("rov1")))
    for fn in (keys.plan_key, keys.power_key, keys.command_key, keys.status_key):
        carried.add(keys.message_type_of(fn("rov1")))
    assert carried == set(MESSAGE_TYPES) - {Command}  # a Command travels inside Commands


def test_truncated_payload_is_rejected_as_truncated() -> None:
    for msg in samples():
        data = encode(msg)
        assert kind_of(data[: len(data) // 2], type(msg)) == "truncated"


def test_garbage_and_trailing_bytes_are_malformed() -> None:
    plan = samples()[3]
    assert kind_of(b"\xc1", Plan) == "malformed"
    assert kind_of(encode(plan) + b"\x00", Plan) == "malformed"


def test_a_message_of_another_type_is_rejected_as_message() -> None:
    est = samples()[1]
    assert kind_of(encode(est), Plan) == "message"
    assert kind_of(msgspec.msgpack.encode([1, 2, 3]), Plan) == "message"
    assert kind_of(payload(est, msg=...), Estimate) == "message"


def test_wrong_or_missing_schema_is_rejected_as_schema() -> None:
    est = samples()[1]
    assert kind_of(payload(est, schema=2), Estimate) == "schema"
    assert kind_of(payload(est, schema=...), Estimate) == "schema"
    assert kind_of(payload(est, schema="1"), Estimate) == "schema"
    assert kind_of(payload(est, schema=True), Estimate) == "schema"


def test_wrong_types_missing_and_unknown_fields_are_rejected() -> None:
    plan = samples()[3]
    assert kind_of(payload(plan, dt="0.15"), Plan) == "type"
    assert kind_of(payload(plan, controls=[[0.1, "x", 0.0]]), Plan) == "type"
    assert kind_of(payload(plan, k_start=...), Plan) == "field"
    assert kind_of(payload(plan, k_strat=4), Plan) == "field"
    assert kind_of(payload(plan, status="great"), Plan) == "range"


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_nan_and_infinity_are_rejected_as_nonfinite(bad: float) -> None:
    msgs = samples()
    est, plan, truth, cmd = msgs[1], msgs[3], msgs[9], msgs[7]
    assert kind_of(payload(est, state=[-1.2, bad, 0.1, 0.4]), Estimate) == "nonfinite"
    assert kind_of(payload(plan, controls=[[0.1, 0.0, bad], [0, 0, 0]]), Plan) == "nonfinite"
    assert kind_of(payload(plan, J=bad), Plan) == "nonfinite"
    assert kind_of(payload(est, timing_ms={"detect": bad}), Estimate) == "nonfinite"
    assert kind_of(payload(truth, stamp=bad), Truth) == "nonfinite"
    assert kind_of(payload(cmd, u=bad), Command) == "nonfinite"


def test_wrong_vector_lengths_are_rejected_as_shape() -> None:
    msgs = samples()
    est, plan, frame = msgs[1], msgs[3], msgs[0]
    assert kind_of(payload(est, state=[0.0, 0.0, 0.0]), Estimate) == "shape"
    assert kind_of(payload(est, covariance=[1e-3] * 9), Estimate) == "shape"
    assert kind_of(payload(plan, controls=[[0.1, 0.0]]), Plan) == "shape"
    assert kind_of(payload(plan, controls=[]), Plan) == "shape"
    assert kind_of(payload(plan, states=[[0.0, 0.0, 0.0, 0.0]]), Plan) == "shape"
    assert kind_of(payload(frame, data=b"\x00" * 7), Frame) == "shape"


def test_out_of_range_values_are_rejected_as_range() -> None:
    msgs = samples()
    est, plan, power, cmd = msgs[1], msgs[3], msgs[4], msgs[8]
    assert kind_of(payload(est, state=[-1.2, 0.4, 0.1, 7.0]), Estimate) == "range"
    assert kind_of(payload(est, covariance=[1e-3, -1.0, 1e-3, 1e-3]), Estimate) == "range"
    assert kind_of(payload(plan, d_i=3), Plan) == "range"
    assert kind_of(payload(plan, dt=0.0), Plan) == "range"
    assert kind_of(payload(plan, controls=[[50.0, 0.0, 0.0], [0, 0, 0]]), Plan) == "range"
    assert kind_of(payload(plan, certificate_promise=1.5), Plan) == "range"
    assert kind_of(payload(plan, certificate_promise=-0.1), Plan) == "range"
    assert kind_of(payload(power, wake_id=0), PowerCommand) == "range"
    assert kind_of(payload(power, state="dozing"), PowerCommand) == "range"
    assert kind_of(payload(cmd, u=0.1), Command) == "range"  # "neutral" but not zero
    assert kind_of(payload(msgs[2], reason=""), Estimate) == "range"
    assert kind_of(payload(est, timing_ms={"decode": -0.5}), Estimate) == "range"
    assert kind_of(payload(est, timing_ms={"": 1.0}), Estimate) == "range"


def test_oversized_payloads_are_rejected_as_size_before_parsing() -> None:
    health = samples()[6]
    assert kind_of(b"\x00" * (64 * 1024 + 1), Health) == "size"
    big = payload(health, alarms=["x" * 200] * 400)
    assert kind_of(big, Health) == "size"
    frame = Frame(
        stamp=0.0,
        k=0,
        seq=0,
        camera_stamp=0.0,
        width=1024,
        height=1024,
        encoding="bgr8",
        data=b"\x00" * (3 * 1024 * 1024),
    )
    with pytest.raises(DecodeError, match="size"):
        encode(frame)


def test_a_full_size_camera_frame_fits() -> None:
    frame = Frame(
        stamp=0.0,
        k=0,
        seq=0,
        camera_stamp=0.0,
        width=640,
        height=480,
        encoding="bgr8",
        data=b"\x01" * (640 * 480 * 3),
    )
    assert decode(encode(frame), Frame) == frame


def test_a_message_that_peers_would_reject_cannot_be_built() -> None:
    with pytest.raises(ValueError, match="nonfinite"):
        Truth(stamp=0.0, k=0, state=[0.0, math.nan, 0.0, 0.0])
    with pytest.raises(ValueError, match="shape"):
        Plan(
            stamp=0,
            k=0,
            plan_id=0,
            k_start=0,
            dt=0.15,
            controls=[],
            d_i=1,
            solve_ms=0,
            status="optimal",
            J=0,
        )


def test_plan_within_box_checks_every_control() -> None:
    plan = samples()[3]
    assert plan.within_box(0.2, 0.3, 0.3)
    assert not plan.within_box(0.15, 0.3, 0.3)


_msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**63), max_value=2**64 - 1)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=20)
    | st.binary(max_size=20),
    lambda children: (
        st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=10), children, max_size=5)
    ),
    max_leaves=20,
)

_field_names = st.sampled_from(
    ["msg", "schema", "stamp", "k", "state", "controls", "dt", "ok", "data", "width", "target"]
)


@st.composite
def _header_like_maps(draw: st.DrawFn) -> bytes:
    """Maps that mostly pass the header check, so the field checks get exercised too."""
    cls = draw(st.sampled_from(MESSAGE_TYPES))
    base = msgspec.to_builtins(next(m for m in samples() if type(m) is cls))
    extra = draw(st.dictionaries(_field_names, _msgpack_values, max_size=4))
    base.update(extra)
    return msgspec.msgpack.encode(base)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.binary(max_size=300), cls=st.sampled_from(MESSAGE_TYPES))
def test_random_bytes_never_raise_anything_but_decode_error(data: bytes, cls: type) -> None:
    try:
        decode(data, cls)
    except DecodeError as exc:
        assert exc.kind in DECODE_ERROR_KINDS


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=_header_like_maps() | _msgpack_values.map(msgspec.msgpack.encode))
def test_random_msgpack_never_raises_anything_but_decode_error(data: bytes) -> None:
    for cls in MESSAGE_TYPES:
        try:
            msg = decode(data, cls)
        except DecodeError as exc:
            assert exc.kind in DECODE_ERROR_KINDS
        else:  # what is accepted re-encodes to an accepted payload
            assert decode(encode(msg), cls) == msg


def test_deeply_nested_payload_is_rejected_not_crashing() -> None:
    deep = b"\x91" * 100_000 + b"\x00"
    assert kind_of(deep, Plan) in {"message", "malformed", "type", "size"}


def test_a_commands_message_holds_1_to_64_commands_in_step_order_ending_at_k() -> None:
    batch = samples()[-1]
    assert isinstance(batch, Commands)
    table = msgspec.to_builtins(batch)
    cmds = table["commands"]
    assert kind_of(payload(batch, commands=cmds[::-1]), Commands) == "range"  # steps decrease
    assert kind_of(payload(batch, k=8), Commands) == "range"  # not the last command's step
    assert kind_of(payload(batch, commands=[]), Commands) == "shape"
    assert kind_of(payload(batch, commands=[cmds[0]] * 65, k=5), Commands) == "shape"
    assert decode(payload(batch, commands=[cmds[0]] * 64, k=5), Commands).k == 5
    bad = [dict(c) for c in cmds]
    bad[2]["u"] = math.nan  # a command inside is checked as a Command is
    assert kind_of(payload(batch, commands=bad), Commands) == "nonfinite"
    bad[2]["u"], bad[2]["neutral"] = 0.1, True
    assert kind_of(payload(batch, commands=bad), Commands) == "range"
    assert kind_of(msgspec.msgpack.encode(cmds[0]), Commands) == "message"  # one bare Command


@st.composite
def _mutated(draw: st.DrawFn) -> tuple[bytes, type[Message], set[str]]:
    """A valid message's payload with one of the faults of issue 8, and the kinds it may get:
    truncated anywhere, a wrong schema version, NaN or infinity in any float field or any
    entry of a float vector, a payload past the type's size limit."""
    msg = draw(st.sampled_from(samples()))
    cls, enc, table = type(msg), encode(msg), msgspec.to_builtins(msg, builtin_types=(bytes,))
    floats = [f for f, v in table.items() if isinstance(v, float)]
    vectors = [
        (f, i, j)
        for f, v in table.items()
        if isinstance(v, list)
        for i, row in enumerate(v)
        for j, x in enumerate(row if isinstance(row, list) else [row])
        if isinstance(x, float)
    ]
    fault = draw(st.sampled_from(["truncated", "schema", "nonfinite", "vector", "size"]))
    bad = draw(st.sampled_from([math.nan, math.inf, -math.inf]))
    if fault == "truncated":
        return enc[: draw(st.integers(1, len(enc) - 1))], cls, {"truncated"}
    if fault == "schema":
        version = next(f.default for f in msgspec.structs.fields(cls) if f.name == "schema")
        table["schema"] = draw(st.integers(-(2**63), 2**64 - 1).filter(lambda s: s != version))
        return msgspec.msgpack.encode(table), cls, {"schema"}
    if fault == "vector" and vectors:
        f, i, j = draw(st.sampled_from(vectors))
        if isinstance(table[f][i], list):
            table[f][i][j] = bad
        else:
            table[f][i] = bad
        return msgspec.msgpack.encode(table), cls, {"nonfinite"}
    if fault == "size":
        table["pad"] = b"\x00" * (cls.MAX_SIZE + draw(st.integers(0, 1000)))
        return msgspec.msgpack.encode(table), cls, {"size"}
    table[draw(st.sampled_from(floats))] = bad
    return msgspec.msgpack.encode(table), cls, {"nonfinite"}


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case=_mutated())
def test_every_fault_of_a_valid_payload_is_rejected_with_its_kind(
    case: tuple[bytes, type[Message], set[str]],
) -> None:
    data, cls, expected = case
    assert kind_of(data, cls) in expected


def test_a_version_1_vehicle_status_without_engaged_is_refused_as_schema() -> None:
    """An actuator of before ``engaged`` (schema 1) cannot say whether the vehicle is
    engaged: its status is refused by kind "schema", not read as "not engaged"."""
    status = next(m for m in samples() if isinstance(m, VehicleStatus))
    assert kind_of(payload(status, engaged=..., schema=1), VehicleStatus) == "schema"
