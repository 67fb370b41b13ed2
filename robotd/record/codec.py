"""Exact JSON form of bus messages, for the ``/robotd/<topic>`` channels of a recording.

Foxglove's schemas are for looking at a run; replay needs robotd's own fields back bit for
bit (a scan's per-sample angles and valid mask, odometry velocities, a peer's map). So every
recorded message is also written as plain JSON: dataclass fields by name, numpy arrays as
``{"dtype", "shape", "b64"}`` (little-endian bytes), enums by value, non-finite floats as the
strings ``"nan"``, ``"inf"``, ``"-inf"`` (JSON has no literal for them). Decoding is driven by
the dataclass's type hints, so the JSON stays readable in Foxglove's raw message panel.

Type hints are taken for what they mean, not for how one Python and numpy spell them: a
``type X[T] = ...`` alias (PEP 695; numpy ≥ 2.5 defines ``NDArray`` so on Python ≥ 3.12) is
expanded to what it stands for before it is looked at, and an array comes back only with the
dtype its hint names.
"""

from __future__ import annotations

import base64
import dataclasses
import enum
import math
import types
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

import numpy as np

from robotd.frames import FrameTree, Pose2D

T = TypeVar("T")

_NON_FINITE = {"nan": math.nan, "inf": math.inf, "-inf": -math.inf}


class CodecError(ValueError):
    """A JSON document that does not decode into the requested message type."""


def encode_array(a: np.ndarray[Any, Any]) -> dict[str, Any]:
    arr = np.ascontiguousarray(a)
    dtype = arr.dtype.newbyteorder("<") if arr.dtype.byteorder == ">" else arr.dtype
    return {
        "dtype": dtype.str,
        "shape": list(arr.shape),
        "b64": base64.b64encode(arr.astype(dtype, copy=False).tobytes()).decode("ascii"),
    }


def decode_array(doc: Any) -> np.ndarray[Any, Any]:
    if not isinstance(doc, dict) or set(doc) != {"dtype", "shape", "b64"}:
        raise CodecError(f"not an encoded array: {str(doc)[:80]}")
    try:
        dtype = np.dtype(doc["dtype"])
        shape = tuple(int(n) for n in doc["shape"])
        raw = base64.b64decode(doc["b64"], validate=True)
    except (TypeError, ValueError) as exc:
        raise CodecError(f"bad encoded array: {exc}") from None
    if dtype.kind not in "biuf" or dtype.hasobject:
        raise CodecError(f"unsupported array dtype {dtype}")
    count = math.prod(shape)
    if count * dtype.itemsize != len(raw):
        raise CodecError(f"array of shape {shape} {dtype} does not hold {len(raw)} bytes")
    return np.frombuffer(raw, dtype=dtype).reshape(shape).astype(dtype.newbyteorder("="))


def to_jsonable(value: Any) -> Any:
    """A JSON-serialisable form of a message (or any value inside one)."""
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, bool | int | str) or value is None:
        return value
    if isinstance(value, float | np.floating):
        f = float(value)
        if math.isfinite(f):
            return f
        return "nan" if math.isnan(f) else ("inf" if f > 0 else "-inf")
    if isinstance(value, np.integer | np.bool_):
        return value.item()
    if isinstance(value, np.ndarray):
        return encode_array(value)
    if isinstance(value, FrameTree):
        return {
            "root": value.root,
            "edges": {c: [p, to_jsonable(pose)] for c, (p, pose) in value.edges.items()},
        }
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_jsonable(v) for v in value]
    raise CodecError(f"cannot encode {type(value).__name__}")


_HINTS: dict[type[Any], dict[str, Any]] = {}


def _hints(cls: type[Any]) -> dict[str, Any]:
    hints = _HINTS.get(cls)
    if hints is None:
        hints = _HINTS[cls] = typing.get_type_hints(cls)
    return hints


_MAX_ALIAS_DEPTH = 16


def _is_type_alias(tp: Any) -> bool:
    """A ``type X[T] = ...`` alias itself (``typing.TypeAliasType``, or typing_extensions' on
    older Pythons). A subscripted alias is not one: it is a generic alias whose origin is."""
    return (
        not isinstance(tp, type)
        and typing.get_origin(tp) is None
        and hasattr(tp, "__value__")
        and hasattr(tp, "__type_params__")
    )


def _substitute(value: Any, bound: dict[Any, Any]) -> Any:
    params = getattr(value, "__parameters__", ())
    if not params:
        return value
    try:
        return value[tuple(bound[p] for p in params)]
    except (KeyError, TypeError) as exc:
        raise CodecError(f"cannot expand type alias {value!r}: {exc!r}") from None


def expand_aliases(tp: Any) -> Any:
    """``tp`` with any type alias at its top expanded (``NDArray[np.float64]`` spelled as a
    PEP 695 alias becomes ``np.ndarray[Any, np.dtype[np.float64]]``); the arguments inside
    are expanded when the decoder reaches them."""
    for _ in range(_MAX_ALIAS_DEPTH):
        origin = typing.get_origin(tp)
        if _is_type_alias(tp):
            tp = tp.__value__
        elif origin is not None and _is_type_alias(origin):
            params = origin.__type_params__
            args = typing.get_args(tp)
            if len(params) != len(args):
                raise CodecError(f"type alias {tp!r}: {len(args)} arguments for {len(params)}")
            tp = _substitute(origin.__value__, dict(zip(params, args, strict=True)))
        else:
            return tp
    raise CodecError(f"type alias {tp!r} nested deeper than {_MAX_ALIAS_DEPTH}")


def _array_scalar(tp: Any) -> type[np.generic] | None:
    """The scalar type ``np.ndarray[shape, np.dtype[S]]`` names, if it names a concrete one."""
    args = typing.get_args(tp)
    if len(args) != 2:
        return None
    dtype_args = typing.get_args(expand_aliases(args[1]))
    scalar = dtype_args[0] if len(dtype_args) == 1 else None
    if isinstance(scalar, type) and issubclass(scalar, np.generic):
        return scalar
    return None


def _decode_typed_array(tp: Any, doc: Any) -> np.ndarray[Any, Any]:
    arr = decode_array(doc)
    scalar = _array_scalar(tp)
    if scalar is not None and not np.issubdtype(arr.dtype, scalar):
        raise CodecError(f"expected an array of {scalar.__name__}, got {arr.dtype}")
    return arr


def _decode_float(doc: Any) -> float:
    if isinstance(doc, str) and doc in _NON_FINITE:
        return _NON_FINITE[doc]
    if isinstance(doc, int | float) and not isinstance(doc, bool):
        return float(doc)
    raise CodecError(f"expected a number, got {doc!r}")


def from_jsonable(tp: Any, doc: Any) -> Any:
    """Rebuild a value of type ``tp`` from :func:`to_jsonable`'s output."""
    tp = expand_aliases(tp)
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return doc
    if origin in (typing.Union, types.UnionType):
        if doc is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return from_jsonable(arg, doc)
            except CodecError as exc:
                errors.append(str(exc))
        raise CodecError("; ".join(errors) or f"no type of {tp} fits {doc!r}")
    if tp is float:
        return _decode_float(doc)
    if tp is bool:
        if not isinstance(doc, bool):
            raise CodecError(f"expected a bool, got {doc!r}")
        return doc
    if tp is int:
        if not isinstance(doc, int) or isinstance(doc, bool):
            raise CodecError(f"expected an int, got {doc!r}")
        return doc
    if tp is str:
        if not isinstance(doc, str):
            raise CodecError(f"expected a string, got {doc!r}")
        return doc
    if origin is np.ndarray or tp is np.ndarray:
        return _decode_typed_array(tp, doc)
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        try:
            return tp(doc)
        except ValueError as exc:
            raise CodecError(str(exc)) from None
    if tp is FrameTree:
        return _decode_tree(doc)
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return _decode_dataclass(tp, doc)
    if origin in (dict, Mapping) or tp is dict:
        if not isinstance(doc, dict):
            raise CodecError(f"expected a mapping, got {str(doc)[:80]}")
        key_t, val_t = args or (str, Any)
        return {from_jsonable(key_t, k): from_jsonable(val_t, v) for k, v in doc.items()}
    if origin is tuple:
        if not isinstance(doc, list):
            raise CodecError(f"expected a list, got {str(doc)[:80]}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(from_jsonable(args[0], v) for v in doc)
        if len(args) != len(doc):
            raise CodecError(f"expected {len(args)} items, got {len(doc)}")
        return tuple(from_jsonable(a, v) for a, v in zip(args, doc, strict=True))
    if origin is list:
        if not isinstance(doc, list):
            raise CodecError(f"expected a list, got {str(doc)[:80]}")
        return [from_jsonable(args[0] if args else Any, v) for v in doc]
    raise CodecError(f"cannot decode type {tp!r}")


def _decode_tree(doc: Any) -> FrameTree:
    if not isinstance(doc, dict) or not isinstance(doc.get("edges"), dict):
        raise CodecError("expected a frame tree")
    edges: dict[str, tuple[str, Pose2D]] = {}
    for child, edge in doc["edges"].items():
        parent, pose = from_jsonable(tuple[str, Pose2D], edge)
        edges[child] = (parent, pose)
    return FrameTree(edges, from_jsonable(str, doc.get("root")))


def _decode_dataclass(cls: type[T], doc: Any) -> T:
    if not isinstance(doc, dict):
        raise CodecError(f"expected an object for {cls.__name__}, got {str(doc)[:80]}")
    hints = _hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = set(doc) - set(fields)
    if unknown:
        raise CodecError(f"{cls.__name__}: unknown fields {sorted(unknown)}")
    kwargs = {}
    for name, f in fields.items():
        if name not in doc:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise CodecError(f"{cls.__name__}: missing field {name!r}")
            continue
        try:
            kwargs[name] = from_jsonable(hints[name], doc[name])
        except CodecError as exc:
            raise CodecError(f"{cls.__name__}.{name}: {exc}") from None
    return cls(**kwargs)


def decode(cls: type[T], doc: Any) -> T:
    """Decode a message of dataclass type ``cls``; raises :class:`CodecError` on bad input."""
    result: T = _decode_dataclass(cls, doc)
    return result
