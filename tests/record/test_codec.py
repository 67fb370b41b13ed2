"""The exact JSON form of bus messages: every field comes back bit for bit."""

from __future__ import annotations

import json
import math
import typing
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
import pytest
import typing_extensions
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from robotd import messages as m
from robotd.frames import FrameTree, Pose2D
from robotd.record.codec import (
    CodecError,
    decode,
    decode_array,
    encode_array,
    expand_aliases,
    to_jsonable,
)

floats = st.floats(allow_nan=True, allow_infinity=True)
finite = st.floats(-1e6, 1e6)
poses = st.builds(Pose2D, finite, finite, st.floats(-math.pi, math.pi))


def roundtrip(msg: Any) -> Any:
    return decode(type(msg), json.loads(json.dumps(to_jsonable(msg), allow_nan=False)))


def same(a: Any, b: Any) -> bool:
    return json.dumps(to_jsonable(a)) == json.dumps(to_jsonable(b))


@st.composite
def scans(draw: st.DrawFn) -> m.Scan:
    n = draw(st.integers(0, 50))
    arr = hnp.arrays(np.float64, n, elements=floats)
    return m.Scan(
        stamp=draw(finite),
        angles=draw(arr),
        ranges=draw(arr),
        valid=draw(hnp.arrays(np.bool_, n)),
        quality=draw(hnp.arrays(np.uint8, n)),
        range_min=draw(floats),
        range_max=draw(floats),
        scan_time=draw(finite),
    )


@st.composite
def grids(draw: st.DrawFn) -> m.OccupancyGrid:
    shape = draw(st.tuples(st.integers(0, 8), st.integers(0, 8)))
    data = draw(hnp.arrays(np.int8, shape, elements=st.integers(-1, 100)))
    return m.OccupancyGrid(draw(finite), draw(st.floats(0.01, 1)), draw(poses), data, 3)


@given(scans())
def test_scan_round_trip_is_exact(scan: m.Scan) -> None:
    back = roundtrip(scan)
    for name in ("angles", "ranges", "valid", "quality"):
        a, b = getattr(scan, name), getattr(back, name)
        assert a.dtype == b.dtype
        assert a.tobytes() == b.tobytes()  # NaN payloads and -0.0 included
    assert same(scan, back)


@given(st.builds(m.Odometry, finite, poses, floats, floats))
def test_odometry_round_trip_is_exact(odom: m.Odometry) -> None:
    back = roundtrip(odom)
    assert same(back, odom)
    assert back.pose == odom.pose


@given(
    st.builds(
        m.PeerState,
        st.text(min_size=1, max_size=8),
        finite,
        st.integers(0, 2**31),
        st.none() | st.tuples(finite, finite),
        st.none() | poses,
        st.none() | poses,
        st.none() | grids(),
        st.booleans(),
    )
)
def test_peer_state_round_trip(state: m.PeerState) -> None:
    back = roundtrip(state)
    assert same(back, state)
    if state.map is not None:
        assert back.map.data.dtype == np.int8
        assert back.map.data.shape == state.map.data.shape


EXAMPLES = [
    m.PoseStamped(1.0, Pose2D(1.0, 2.0, 3.0)),
    m.MergeResult(1.0, True, {"nevers": 0.25}, {"nevers": 0.9}, "similarity", "a", 3.0),
    m.MergeResult(1.0, False, {}, {}, "hough", "a", 3.0, current={"x": 1.0}, depart_owner="x"),
    m.NavStatus(1.0, m.NavState.BLOCKED, reason="guard"),  # NaN d and θ
    m.Frames(2.0, FrameTree().with_edge("map", "center", Pose2D(1.0, 0.0, 0.5))),
    m.Bumper(1.0, m.BumperBits.LEFT | m.BumperBits.CENTRE, m.CliffBits.RIGHT),
    m.VelocityCommand(1.0, 0.1, -0.2, m.VelocitySource.TELEOP),
    m.SceneCenter(1.0, 2.0, 3.0),
    m.NavGoal(1.0, 1.5, -0.5, speed=None, direction=-1, goal_id=4),
    m.DeviceStatus(1.0, "lidar", False, "timeout"),
    m.SafetyEvent(1.0, "cliff", "right", active=False),
]


@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda x: type(x).__name__)
def test_every_message_type_round_trips(msg: Any) -> None:
    back = roundtrip(msg)
    assert type(back) is type(msg)
    assert same(back, msg)


def test_enums_come_back_as_enums() -> None:
    back = roundtrip(m.NavStatus(1.0, m.NavState.MOVING))
    assert back.state is m.NavState.MOVING
    assert math.isnan(back.d)
    bumper = roundtrip(m.Bumper(1.0, m.BumperBits.LEFT))
    assert isinstance(bumper.bumper, m.BumperBits)
    assert bumper.pressed


@pytest.mark.parametrize(
    "doc",
    [
        {"stamp": 1.0, "pose": {"x": 0, "y": 0, "theta": 0}, "v": 0.0},  # missing omega
        {"stamp": 1.0, "pose": {"x": 0, "y": 0}, "v": 0, "omega": 0, "extra": 1},
        {"stamp": "soon", "pose": {"x": 0, "y": 0, "theta": 0}, "v": 0, "omega": 0},
        {"stamp": True, "pose": {"x": 0, "y": 0, "theta": 0}, "v": 0, "omega": 0},
        [1, 2, 3],
    ],
)
def test_bad_documents_raise_codec_error(doc: Any) -> None:
    with pytest.raises(CodecError):
        decode(m.Odometry, doc)


def test_bad_arrays_raise_codec_error() -> None:
    good = encode_array(np.arange(4, dtype=np.float64))
    with pytest.raises(CodecError):
        decode_array({**good, "shape": [5]})
    with pytest.raises(CodecError):
        decode_array({**good, "dtype": "|O"})
    with pytest.raises(CodecError):
        decode_array({**good, "b64": "not base64!"})
    assert decode_array(good).tolist() == [0.0, 1.0, 2.0, 3.0]


# The hints of robotd's messages as numpy >= 2.5 spells them on Python >= 3.12: NDArray is a
# PEP 695 alias there (``type NDArray[S] = ndarray[..., dtype[S]]``). Built with
# typing_extensions' TypeAliasType, so every Python checks what 3.12 and 3.13 see.
_S = TypeVar("_S", bound=np.generic)
AliasArray = typing_extensions.TypeAliasType(
    "AliasArray", np.ndarray[tuple[Any, ...], np.dtype[_S]], type_params=(_S,)
)
AliasFloats = typing_extensions.TypeAliasType("AliasFloats", AliasArray[np.float64])
ALIAS_MAKERS = [typing_extensions.TypeAliasType]
if hasattr(typing, "TypeAliasType"):
    ALIAS_MAKERS.append(typing.TypeAliasType)


@dataclass(frozen=True)
class AliasedArrays:
    floats: AliasArray[np.float64]
    nested: AliasFloats
    maybe: AliasArray[np.int8] | None
    listed: list[AliasArray[np.uint8]]


def test_arrays_behind_type_aliases_decode() -> None:
    msg = AliasedArrays(
        np.array([0.5, -0.0, np.nan]), np.arange(3.0), np.arange(4, dtype=np.int8), []
    )
    back = roundtrip(msg)
    assert same(back, msg)
    assert back.maybe.dtype == np.int8
    assert (
        roundtrip(AliasedArrays(msg.floats, msg.nested, None, [np.zeros(2, np.uint8)])).maybe
        is None
    )


@pytest.mark.parametrize("make_alias", ALIAS_MAKERS, ids=lambda f: f.__module__)
def test_alias_expansion_matches_the_plain_hint(make_alias: Any) -> None:
    alias = make_alias("Arr", np.ndarray[tuple[Any, ...], np.dtype[_S]], type_params=(_S,))
    assert expand_aliases(alias[np.float64]) == np.ndarray[tuple[Any, ...], np.dtype[np.float64]]
    assert expand_aliases(int) is int


def test_an_array_of_the_wrong_dtype_is_rejected() -> None:
    doc = to_jsonable(
        m.Scan(0.0, *(np.zeros(3),) * 2, np.ones(3, bool), np.zeros(3, np.uint8), 0, 1, 0)
    )
    doc["angles"] = encode_array(np.zeros(3, np.float32))
    with pytest.raises(
        CodecError, match=r"Scan\.angles: expected an array of float64, got float32"
    ):
        decode(m.Scan, doc)
    doc["angles"] = encode_array(np.zeros(3))
    doc["valid"] = encode_array(np.ones(3, np.uint8))
    with pytest.raises(CodecError, match=r"Scan\.valid: expected an array of bool"):
        decode(m.Scan, doc)
