"""Binary encoding of messages (msgpack), with full validation both ways.

Wire format: a msgpack map ``{"v": PROTOCOL_VERSION, "k": KIND, "f": {name:
value}}``. Scalars are plain msgpack ints, floats, strings and booleans.
Numpy arrays are a msgpack ExtType of code :data:`EXT_NDARRAY` whose payload
is the msgpack array ``[dtype.str, shape, raw bytes]``, always little-endian
(``"<f8"``, ``"<i4"``, ``"|i1"`` ...) and C-ordered, so arrays cost their raw
size plus a few bytes.

:func:`decode` accepts arbitrary, possibly hostile bytes: it raises
:class:`~protocol.errors.ProtocolError` (naming the field where there is one)
and nothing else, never allocates more than the declared bounds allow, and
returns only messages that satisfy every field spec of
:mod:`protocol.messages` and the kind's ``validate`` hook. Decoded arrays
are read-only views of the received bytes with exactly the spec's dtype.

:func:`encode` validates the same way before packing, so nothing invalid
goes on the wire. It is slightly lenient on input types: numpy scalars are
accepted for scalar fields, ints for float fields, and array-likes or arrays
of another dtype are cast to the spec's dtype when that is safe (integers
that fit, integers or floats to float, any empty array); the decoded message
then carries the spec's dtypes.

The per-kind field validators are compiled once, at import time.
"""

from __future__ import annotations

import dataclasses
import math
import zlib
from typing import Any, Callable

import msgpack
import numpy as np

from protocol.errors import ProtocolError
from protocol.messages import (
    ALLOWED_DTYPES,
    MAX_STEP,
    MESSAGE_TYPES,
    SPEC_KEY,
    Arr,
    Bool,
    Float,
    Int,
    Message,
    MessageBase,
    Payload,
    Str,
)

#: Version carried in every message as ``"v"``; bump on incompatible changes. Version 8: RobotState,
#: LinkUpdate and Checkpoint carry the plug-ins' typed payloads (``payload``, :func:`pack_payloads`);
#: version 9: PartialNormaliser too, and a filter's totals may have several numbers a measurement.
PROTOCOL_VERSION = 9

#: msgpack ExtType code of a numpy array.
EXT_NDARRAY = 1

#: msgpack ExtType code of a packed integer array: ``[dtype.str, shape, zlib(shuffle(delta))]``, the
#: differences of consecutive values (wrapping, in the dtype's width) with their bytes grouped by
#: significance, then deflated. Sorted cell lists (a field of view, a map delta, a robot's cells) come
#: out a tenth of their size or less; the values are the same, bit for bit.
EXT_PACKED = 2

#: Integer arrays of at least this many bytes travel packed (when that is smaller).
PACK_MIN_BYTES = 256

#: Most elements one array may declare (checked before anything is allocated).
MAX_ARRAY_ELEMENTS = 4_000_000

#: Most dimensions an array may have on the wire.
MAX_NDIM = 8

#: Arrays up to this many elements have their values checked in plain Python (see ``small_ok``).
_SMALL_ARRAY = 16

#: Largest itemsize among ALLOWED_DTYPES, hence the largest array payload.
_MAX_ITEMSIZE = max(np.dtype(d).itemsize for d in ALLOWED_DTYPES)
MAX_ARRAY_BYTES = MAX_ARRAY_ELEMENTS * _MAX_ITEMSIZE

#: Largest encoded message, either way.
MAX_MESSAGE_BYTES = 64 * 1024 * 1024

# Bounds handed to msgpack for the outer map and for an array payload.
_OUTER_LIMITS = dict(
    max_str_len=64 * 1024,
    max_bin_len=1024,
    max_array_len=256,
    max_map_len=256,
    max_ext_len=MAX_ARRAY_BYTES + 64,
)
_ARRAY_LIMITS = dict(
    max_str_len=16,
    max_bin_len=MAX_ARRAY_BYTES,
    max_array_len=MAX_NDIM,
    max_map_len=16,
    max_ext_len=16,
)

_TOP_KEYS = ("v", "k", "f")
_MISSING = object()

Decoder = Callable[[Any], Any]
Encoder = Callable[[Any], Any]


def _ext(code: int, data: bytes) -> msgpack.ExtType:
    """``msgpack.ExtType(code, data)`` without its Python ``__new__``'s checks (the callers' values pass them)."""
    return tuple.__new__(msgpack.ExtType, (code, data))


class _Ext:
    """A msgpack ext value as :func:`decode` unpacks it (msgpack's own ExtType costs a Python ``__new__``)."""

    __slots__ = ("code", "data")

    def __init__(self, code: int, data: bytes) -> None:
        self.code, self.data = code, data


def _describe(value: Any) -> str:
    """A short description of a received value for error messages (never huge)."""
    if value is None or isinstance(value, (bool, int, float)):
        text = repr(value)
        return text if len(text) <= 40 else text[:37] + "..."
    if isinstance(value, str):
        return repr(value[:32]) + ("..." if len(value) > 32 else "")
    if isinstance(value, (msgpack.ExtType, _Ext)):
        return f"ExtType(code={value.code})"
    return type(value).__name__


def _field_name(key: Any) -> str:
    """A map key as a field name for an error (keys may be str or bytes)."""
    return key if isinstance(key, str) else repr(key)[:64]


# --------------------------------------------------------------------------
# Scalar validators
# --------------------------------------------------------------------------


def _int_codec(spec: Int, name: str) -> tuple[Decoder, Encoder]:
    lo, hi = spec.min, spec.max

    def check(v: int) -> int:
        if not lo <= v <= hi:
            raise ProtocolError(f"must be in [{lo}, {hi}], got {_describe(v)}", name)
        return v

    def dec(v: Any) -> int:
        if type(v) is not int:
            raise ProtocolError(f"must be an integer, got {_describe(v)}", name)
        return check(v)

    def enc(v: Any) -> int:
        if type(v) is not int:
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise ProtocolError(f"must be an integer, got {_describe(v)}", name)
            v = int(v)
        return check(v)

    return dec, enc


def _float_codec(spec: Float, name: str) -> tuple[Decoder, Encoder]:
    lo, hi, finite, excl = spec.min, spec.max, spec.finite, spec.exclusive_min
    if lo is None:
        bounds = ""
    else:
        bounds = f"> {lo}" if excl else f">= {lo}"
    if hi is not None:
        bounds = f"{bounds} and <= {hi}" if bounds else f"<= {hi}"

    def check(v: float) -> float:
        if v != v:
            raise ProtocolError("must not be NaN", name)
        if finite and not math.isfinite(v):
            raise ProtocolError(f"must be finite, got {v!r}", name)
        if lo is not None and not (v > lo if excl else v >= lo):
            raise ProtocolError(f"must be {bounds}, got {v!r}", name)
        if hi is not None and not v <= hi:
            raise ProtocolError(f"must be {bounds}, got {v!r}", name)
        return v

    def dec(v: Any) -> float:
        t = type(v)
        if t is int:
            v = float(v)  # msgpack ints fit in 64 bits, so this cannot overflow
        elif t is not float:
            raise ProtocolError(f"must be a number, got {_describe(v)}", name)
        return check(v)

    def enc(v: Any) -> float:
        if type(v) is not float:
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
                raise ProtocolError(f"must be a number, got {_describe(v)}", name)
            try:
                v = float(v)
            except (OverflowError, ValueError) as exc:
                raise ProtocolError(f"is not representable as a float ({exc})", name) from None
        return check(v)

    return dec, enc


def _str_codec(spec: Str, name: str) -> tuple[Decoder, Encoder]:
    lo, hi = spec.min_len, spec.max_len

    def check(v: str) -> str:
        if not lo <= len(v) <= hi:
            raise ProtocolError(f"must have {lo} to {hi} characters, got {len(v)}", name)
        return v

    def dec(v: Any) -> str:
        if type(v) is not str:
            raise ProtocolError(f"must be a string, got {_describe(v)}", name)
        return check(v)

    def enc(v: Any) -> str:
        if not isinstance(v, str):
            raise ProtocolError(f"must be a string, got {_describe(v)}", name)
        v = check(str(v))
        try:
            v.encode("utf-8")
        except UnicodeEncodeError:
            raise ProtocolError("is not valid unicode (lone surrogate?)", name) from None
        return v

    return dec, enc


def _bool_codec(spec: Bool, name: str) -> tuple[Decoder, Encoder]:
    def dec(v: Any) -> bool:
        if type(v) is not bool:
            raise ProtocolError(f"must be a boolean, got {_describe(v)}", name)
        return v

    def enc(v: Any) -> bool:
        if type(v) is not bool:
            if not isinstance(v, np.bool_):
                raise ProtocolError(f"must be a boolean, got {_describe(v)}", name)
            v = bool(v)
        return v

    return dec, enc


# --------------------------------------------------------------------------
# Array validator
# --------------------------------------------------------------------------


def _shape_text(shape: tuple[int | None, ...]) -> str:
    return "(" + ", ".join("*" if d is None else str(d) for d in shape) + ("," if len(shape) == 1 else "") + ")"


def _array_codec(spec: Arr, name: str) -> tuple[Decoder, Encoder, Callable[[np.ndarray], msgpack.ExtType]]:
    dt = spec.np_dtype
    dt_str = dt.str
    itemsize = dt.itemsize
    want_shape = spec.shape
    ndim = len(want_shape)
    shape_text = _shape_text(want_shape)
    finite, lo, hi, excl = spec.finite, spec.min, spec.max, spec.exclusive_min
    is_bool = dt.kind == "b"
    is_float = dt.kind == "f"
    needs_values = bool(finite or lo is not None or hi is not None)
    iinfo = np.iinfo(dt) if dt.kind in "iu" else None
    # The canonical wire form of this dtype, as to_wire writes it: [dtype, [dims...], bin].
    dt_prefix = msgpack.packb([dt_str], use_bin_type=True)
    dt_prefix = bytes([0x93]) + dt_prefix[1:]  # fixarray of 3, then the dtype string
    n_prefix = len(dt_prefix)
    # A zero-length array has one encoding per fixed shape: it decodes to one shared read-only array and
    # encodes to one shared ext value (most messages carry a few empty arrays).
    empty_wire, empty_arr, empty_shape, empty_ext = None, None, None, None
    if ndim and want_shape[0] is None and all(w is not None for w in want_shape[1:]):
        empty_shape = (0, *want_shape[1:])
        empty_wire = msgpack.packb([dt_str, list(empty_shape), b""], use_bin_type=True)
        empty_arr = np.frombuffer(b"", dtype=dt).reshape(empty_shape)
        empty_ext = _ext(EXT_NDARRAY, empty_wire)

    def parse_canonical(data: bytes) -> tuple[tuple[int, ...], bytes] | None:
        """``(shape, raw)`` if ``data`` is exactly [dtype, [dims < 128], bin] as to_wire writes it, else None.

        Byte for byte these are the values msgpack would unpack, so the
        checks that follow are the same; any other form (or anything
        suspicious) goes through the general msgpack path.
        """
        if not data.startswith(dt_prefix) or len(data) < n_prefix + 1 + ndim + 2:
            return None
        p = n_prefix
        if data[p] != 0x90 | ndim:
            return None
        dims = data[p + 1 : p + 1 + ndim]
        if ndim and max(dims) >= 0x80:
            return None
        p += 1 + ndim
        tag = data[p]
        if tag == 0xC4:
            n, p = data[p + 1], p + 2
        elif tag == 0xC5:
            n, p = int.from_bytes(data[p + 1 : p + 3], "big"), p + 3
        elif tag == 0xC6:
            n, p = int.from_bytes(data[p + 1 : p + 5], "big"), p + 5
        else:
            return None
        if len(data) - p != n:
            return None
        return tuple(dims), data[p:]

    fixed = [(i, w) for i, w in enumerate(want_shape) if w is not None]  # the dimensions the spec fixes

    def bad_shape(shape: tuple[int, ...]) -> ProtocolError:
        return ProtocolError(f"must have shape {shape_text}, got {tuple(shape)}", name)

    # The same test in each form (specialised: every array on the wire is checked, most are small).
    if not fixed:
        def check_shape(shape: tuple[int, ...]) -> None:
            if len(shape) != ndim:
                raise bad_shape(shape)
    elif len(fixed) == 1:
        (fixed_at, fixed_len), = fixed

        def check_shape(shape: tuple[int, ...]) -> None:
            if len(shape) != ndim or shape[fixed_at] != fixed_len:
                raise bad_shape(shape)
    else:
        def check_shape(shape: tuple[int, ...]) -> None:
            if len(shape) != ndim or any(shape[i] != w for i, w in fixed):
                raise bad_shape(shape)

    def check_values_numpy(arr: np.ndarray) -> np.ndarray:
        if finite and not np.isfinite(arr).all():
            raise ProtocolError("must contain only finite values", name)
        if lo is not None:
            m = arr.min()
            if not (m > lo if excl else m >= lo):
                raise ProtocolError(f"values must be {'>' if excl else '>='} {lo}, found {m!r}", name)
        if hi is not None:
            m = arr.max()
            if not m <= hi:
                raise ProtocolError(f"values must be <= {hi}, found {m!r}", name)
        return arr

    def small_ok(arr: np.ndarray) -> bool:
        """True if a small array certainly passes :func:`check_values_numpy` (Python floats/ints, no numpy calls).

        Most arrays on the wire have a handful of elements, where three numpy
        reductions cost more than the message's other checks together. Only
        a pass is decided here; anything doubtful (a non-finite sum, a value
        out of bounds) goes to the numpy checks, which also word the error.
        Inclusive bounds only: numpy compares a strict bound in the array's
        dtype, which can differ from Python's exact comparison.
        """
        vals = arr.ravel().tolist()
        if is_float:
            total = sum(vals)
            if total - total != 0.0:  # NaN or inf among the values (or an overflowing sum)
                return False
        if lo is not None:
            m = min(vals)
            if not (m > lo if excl else m >= lo):
                return False
        if hi is not None and not max(vals) <= hi:
            return False
        return True

    def check_values(arr: np.ndarray) -> np.ndarray:
        n = arr.size
        if n == 0 or not needs_values:
            return arr
        if n <= _SMALL_ARRAY and not excl and small_ok(arr):
            return arr
        return check_values_numpy(arr)

    packable = dt.kind in "iu" and itemsize >= 2
    unsigned = np.dtype(f"<u{itemsize}") if packable else None

    def pack(arr: np.ndarray) -> bytes:
        """zlib(shuffle(delta)) of an integer array (see :data:`EXT_PACKED`)."""
        u = np.ascontiguousarray(arr).reshape(-1).view(unsigned)
        d = np.empty_like(u)
        d[:1] = u[:1]
        np.subtract(u[1:], u[:-1], out=d[1:])  # wraps in the unsigned width: undone exactly by cumsum
        return zlib.compress(d.view(np.uint8).reshape(-1, itemsize).T.tobytes(), 1)

    def unpack(v: Any) -> np.ndarray:
        try:
            payload = msgpack.unpackb(v.data, raw=False, strict_map_key=True, use_list=True, **_ARRAY_LIMITS)
        except Exception as exc:
            raise ProtocolError(f"packed array payload is not valid msgpack ({type(exc).__name__})", name) from None
        if type(payload) is not list or len(payload) != 3 or payload[0] != dt_str or not packable:
            raise ProtocolError(f"packed array payload must be [{dt_str!r}, shape, bytes] of an integer dtype", name)
        _, shape, raw = payload
        if type(shape) is not list or any(type(d) is not int or not 0 <= d <= MAX_ARRAY_ELEMENTS for d in shape):
            raise ProtocolError(f"array shape must be a list of integers >= 0, got {_describe(shape)}", name)
        shape_t = tuple(shape)
        check_shape(shape_t)
        count = math.prod(shape_t)
        if count > MAX_ARRAY_ELEMENTS:
            raise ProtocolError(f"array of {count} elements exceeds {MAX_ARRAY_ELEMENTS}", name)
        if type(raw) is not bytes:
            raise ProtocolError(f"array data must be bytes, got {_describe(raw)}", name)
        want = count * itemsize
        try:
            inflate = zlib.decompressobj()
            flat = inflate.decompress(raw, want + 1)  # never more than the shape allows
        except zlib.error:
            raise ProtocolError("packed array data is not valid zlib", name) from None
        if len(flat) != want or not inflate.eof or inflate.unconsumed_tail or inflate.unused_data:
            raise ProtocolError(f"packed array data inflates to {len(flat)} bytes, shape {shape_t} needs {want}",
                                name)
        d = np.frombuffer(flat, dtype=np.uint8).reshape(itemsize, count).T.copy().view(unsigned).reshape(-1)
        arr = np.cumsum(d, dtype=unsigned).view(dt).reshape(shape_t)
        arr.flags.writeable = False
        return check_values(arr)

    def dec(v: Any) -> np.ndarray:
        t = type(v)
        if (t is _Ext or t is msgpack.ExtType) and v.code == EXT_PACKED:
            return unpack(v)
        if (t is not _Ext and t is not msgpack.ExtType) or v.code != EXT_NDARRAY:
            raise ProtocolError(f"must be an array (msgpack ext type {EXT_NDARRAY}), got {_describe(v)}", name)
        data = v.data
        if data == empty_wire:
            return empty_arr
        fast = parse_canonical(data)
        if fast is not None:
            shape_t, raw = fast
            check_shape(shape_t)
            count = math.prod(shape_t)
            if count > MAX_ARRAY_ELEMENTS:
                raise ProtocolError(f"array of {count} elements exceeds {MAX_ARRAY_ELEMENTS}", name)
            if len(raw) != count * itemsize:
                raise ProtocolError(f"array data has {len(raw)} bytes, shape {shape_t} needs {count * itemsize}", name)
            if is_bool and count and np.frombuffer(raw, dtype=np.uint8).max() > 1:
                raise ProtocolError("boolean array bytes must be 0 or 1", name)
            return check_values(np.frombuffer(raw, dtype=dt).reshape(shape_t))
        try:
            payload = msgpack.unpackb(v.data, raw=False, strict_map_key=True, use_list=True, **_ARRAY_LIMITS)
        except Exception as exc:
            raise ProtocolError(f"array payload is not valid msgpack ({type(exc).__name__})", name) from None
        if type(payload) is not list or len(payload) != 3:
            raise ProtocolError("array payload must be [dtype, shape, bytes]", name)
        got_dtype, shape, raw = payload
        if type(got_dtype) is not str or got_dtype not in ALLOWED_DTYPES:
            raise ProtocolError(f"array dtype {_describe(got_dtype)} is not allowed", name)
        if got_dtype != dt_str:
            raise ProtocolError(f"must have dtype {dt_str}, got {got_dtype}", name)
        if type(shape) is not list:
            raise ProtocolError(f"array shape must be a list, got {_describe(shape)}", name)
        count = 1
        for d in shape:
            if type(d) is not int or d < 0:
                raise ProtocolError(f"array shape entries must be integers >= 0, got {_describe(d)}", name)
            if d > MAX_ARRAY_ELEMENTS:
                raise ProtocolError(f"array dimension {d} exceeds {MAX_ARRAY_ELEMENTS}", name)
            count *= d
        shape_t = tuple(shape)
        check_shape(shape_t)
        if count > MAX_ARRAY_ELEMENTS:
            raise ProtocolError(f"array of {count} elements exceeds {MAX_ARRAY_ELEMENTS}", name)
        if type(raw) is not bytes:
            raise ProtocolError(f"array data must be bytes, got {_describe(raw)}", name)
        if len(raw) != count * itemsize:
            raise ProtocolError(f"array data has {len(raw)} bytes, shape {shape_t} needs {count * itemsize}", name)
        if is_bool and count and np.frombuffer(raw, dtype=np.uint8).max() > 1:
            raise ProtocolError("boolean array bytes must be 0 or 1", name)
        arr = np.frombuffer(raw, dtype=dt).reshape(shape_t)  # read-only view of `raw`
        return check_values(arr)

    def cast(arr: np.ndarray) -> np.ndarray:
        kind = arr.dtype.kind
        if arr.size == 0 and kind in "biuf":
            return arr.astype(dt)
        if iinfo is not None and kind in "iu":
            if arr.min() < iinfo.min or arr.max() > iinfo.max:
                raise ProtocolError(f"values do not fit in {dt_str}", name)
            return arr.astype(dt)
        if dt.kind == "f" and kind in "iuf":
            return arr.astype(dt)
        if is_bool and kind == "b":
            return arr.astype(dt)
        raise ProtocolError(f"must have dtype {dt_str}, got {arr.dtype.str}", name)

    def enc(v: Any) -> np.ndarray:
        if isinstance(v, np.ndarray):
            arr = v
        else:
            if isinstance(v, (str, bytes, dict)) or v is None:
                raise ProtocolError(f"must be an array, got {_describe(v)}", name)
            try:
                arr = np.asarray(v)
            except Exception as exc:
                raise ProtocolError(f"is not convertible to an array ({type(exc).__name__})", name) from None
        if arr.dtype != dt:
            arr = cast(arr)
        check_shape(arr.shape)
        if arr.size > MAX_ARRAY_ELEMENTS:
            raise ProtocolError(f"array of {arr.size} elements exceeds {MAX_ARRAY_ELEMENTS}", name)
        return check_values(arr)

    def to_wire(arr: np.ndarray) -> msgpack.ExtType:
        if arr.shape == empty_shape:
            return empty_ext
        if packable and arr.nbytes >= PACK_MIN_BYTES:
            packed = pack(arr)
            if len(packed) < arr.nbytes:
                return msgpack.ExtType(EXT_PACKED, msgpack.packb([dt_str, list(arr.shape), packed],
                                                                 use_bin_type=True))
        raw = arr.tobytes(order="C")
        shape = arr.shape
        if max(shape, default=0) < 0x80:  # msgpack's own bytes of [dtype, shape, raw] (the form parse_canonical reads)
            n = len(raw)
            bin_head = (b"\xc4" + n.to_bytes(1, "big") if n < 0x100 else
                        b"\xc5" + n.to_bytes(2, "big") if n < 0x10000 else b"\xc6" + n.to_bytes(4, "big"))
            payload = b"".join((dt_prefix, bytes((0x90 | ndim, *shape)), bin_head, raw))
        else:
            payload = msgpack.packb([dt_str, list(shape), raw], use_bin_type=True)
        return _ext(EXT_NDARRAY, payload)

    return dec, enc, to_wire


# --------------------------------------------------------------------------
# Per-kind compiled codecs
# --------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _KindCodec:
    cls: type
    kind: str
    names: tuple[str, ...]
    name_set: frozenset[str]
    decoders: tuple[tuple[str, Decoder], ...]
    encoders: tuple[tuple[str, Encoder, Callable[[Any], Any] | None], ...]
    has_hook: bool


def _compile(cls: type) -> _KindCodec:
    decoders = []
    encoders = []
    for f in dataclasses.fields(cls):
        spec = f.metadata[SPEC_KEY]
        to_wire = None
        if isinstance(spec, Int):
            dec, enc = _int_codec(spec, f.name)
        elif isinstance(spec, Float):
            dec, enc = _float_codec(spec, f.name)
        elif isinstance(spec, Str):
            dec, enc = _str_codec(spec, f.name)
        elif isinstance(spec, Bool):
            dec, enc = _bool_codec(spec, f.name)
        elif isinstance(spec, Arr):
            dec, enc, to_wire = _array_codec(spec, f.name)
        else:  # pragma: no cover - register() rejects this
            raise TypeError(f"{cls.__name__}.{f.name}: unknown spec {spec!r}")
        decoders.append((f.name, dec))
        encoders.append((f.name, enc, to_wire))
    names = tuple(n for n, _ in decoders)
    return _KindCodec(
        cls=cls,
        kind=cls.KIND,
        names=names,
        name_set=frozenset(names),
        decoders=tuple(decoders),
        encoders=tuple(encoders),
        has_hook=cls.validate is not MessageBase.validate,
    )


_BY_KIND: dict[str, _KindCodec] = {}
_BY_TYPE: dict[type, _KindCodec] = {}


def _codec_for_type(cls: type) -> _KindCodec | None:
    codec = _BY_TYPE.get(cls)
    if codec is None and MESSAGE_TYPES.get(getattr(cls, "KIND", None)) is cls:
        # A kind registered after this module was imported.
        codec = _compile(cls)
        _BY_TYPE[cls] = _BY_KIND[codec.kind] = codec
    return codec


def _codec_for_kind(kind: str) -> _KindCodec | None:
    codec = _BY_KIND.get(kind)
    if codec is None and kind in MESSAGE_TYPES:
        codec = _codec_for_type(MESSAGE_TYPES[kind])
    return codec


for _cls in MESSAGE_TYPES.values():
    _codec_for_type(_cls)


# --------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------


def _normalise(msg: Any, memo: dict | None = None) -> tuple[_KindCodec, dict[str, Any], dict[str, Any]]:
    """Validate ``msg`` the way decode would; return its codec, normalised field values and the wire form of
    the array fields found in ``memo`` (see :func:`encode`)."""
    codec = _codec_for_type(type(msg))
    if codec is None:
        raise ProtocolError(f"not a registered message kind: {type(msg).__name__}")
    return _normalise_with(codec, msg, memo)


def _normalise_with(codec: _KindCodec, msg: Any, memo: dict | None) -> tuple[_KindCodec, dict, dict]:
    values: dict[str, Any] = {}
    wired: dict[str, Any] = {}
    changed = False
    for name, enc, to_wire in codec.encoders:
        raw = getattr(msg, name, _MISSING)
        if raw is _MISSING:
            raise ProtocolError("missing field", name)
        hit = memo.get((id(raw), to_wire)) if memo is not None and to_wire is not None else None
        if hit is not None and hit[0] is raw:  # this very array, encoded for this field's spec before
            value, wired[name] = hit[1], hit[2]
        else:
            value = enc(raw)
        changed = changed or value is not raw
        values[name] = value
    if codec.has_hook:
        (codec.cls(**values) if changed else msg).validate()
    return codec, values, wired


def peek_step_attempt(data: bytes) -> tuple[int | None, int]:
    """``(step, attempt)`` of an encoded message without validating the rest, in one unpack.

    For monitors that only need to know which step and try a message
    belongs to (the message itself is never used). ``step`` is None if there
    is none (or it is not an int in ``[0, MAX_STEP]``, the bounds
    :func:`decode` enforces), ``attempt`` 0 if there is none (or it is not
    one either). Never raises.
    """
    try:
        f = msgpack.unpackb(data, raw=False, strict_map_key=True, use_list=True, ext_hook=_Ext, **_OUTER_LIMITS)["f"]
        step, attempt = f.get("step"), f.get("attempt", 0)
    except Exception:
        return None, 0
    return (step if type(step) is int and 0 <= step <= MAX_STEP else None,
            attempt if type(attempt) is int and 0 <= attempt <= MAX_STEP else 0)


def peek_step(data: bytes) -> int | None:
    """The ``step`` of :func:`peek_step_attempt`."""
    return peek_step_attempt(data)[0]


def seal(data: bytes) -> bytes:
    """``data`` with its CRC-32 appended: how neighbour messages travel, so corruption is detected."""
    return data + zlib.crc32(data).to_bytes(4, "little")


def unseal(frame: bytes) -> bytes:
    """The message bytes of a sealed frame; ProtocolError if the checksum does not match."""
    if len(frame) < 5:
        raise ProtocolError(f"a sealed frame of {len(frame)} bytes is too short", "checksum")
    data = frame[:-4]
    if zlib.crc32(data).to_bytes(4, "little") != frame[-4:]:
        raise ProtocolError("checksum mismatch (corrupted in transit)", "checksum")
    return data


def encode(msg: Message, memo: dict | None = None) -> bytes:
    """The wire bytes of ``msg``; raises ProtocolError if ``msg`` is invalid.

    ``memo`` (a dict the caller keeps for a batch of messages it sends at
    once, and drops after): an array object found in several messages of the
    batch (a robot's kept cells in the LinkUpdate to each link, its field of
    view in each RobotState) is checked and packed once. The bytes are the
    same as without it; the caller must not change an array in place while
    it keeps the memo (the memo holds each array, so its id stays its own).
    """
    codec, values, wired = _normalise(msg, memo)
    fields = {}
    for name, _, to_wire in codec.encoders:
        value = values[name]
        if to_wire is None:
            fields[name] = value
        elif name in wired:
            fields[name] = wired[name]
        else:
            fields[name] = wire = to_wire(value)
            if memo is not None:
                raw = getattr(msg, name)
                memo[(id(raw), to_wire)] = (raw, value, wire)
    try:
        data = msgpack.packb({"v": PROTOCOL_VERSION, "k": codec.kind, "f": fields}, use_bin_type=True)
    except Exception as exc:  # pragma: no cover - every value was validated
        raise ProtocolError(f"cannot pack message ({type(exc).__name__}: {exc})") from None
    if len(data) > MAX_MESSAGE_BYTES:
        raise ProtocolError(f"encoded message of {len(data)} bytes exceeds {MAX_MESSAGE_BYTES}")
    return data


def decode(data: bytes, expected: type | tuple[type, ...] | None = None, memo: dict | None = None) -> Message:
    """The message in ``data``, fully validated.

    ``memo`` (a dict kept for a batch of messages decoded together, e.g.
    one sender's messages to several addressees in one process): an array
    whose wire bytes are those of an array decoded before for the same field
    spec is that array (arrays decode read-only, so they can be shared).

    ``expected`` restricts the accepted kinds (a message class or a tuple of
    them). Raises :class:`ProtocolError` and nothing else, whatever ``data``
    holds (a bad ``expected`` argument is a programming error: TypeError).
    ``field`` is ``"v"`` for a version problem, ``"k"`` for an
    unknown or unexpected kind, ``"f"`` for a missing field map, the field's
    name for a field problem and ``""`` for bytes that are not a msgpack map.
    """
    if expected is not None and not (
        isinstance(expected, type) or (isinstance(expected, tuple) and all(isinstance(t, type) for t in expected))
    ):
        raise TypeError(f"expected must be a message class or a tuple of them, got {expected!r}")
    if isinstance(data, (bytearray, memoryview)):
        data = bytes(data)
    elif not isinstance(data, bytes):
        raise ProtocolError(f"payload must be bytes, got {type(data).__name__}")
    if len(data) > MAX_MESSAGE_BYTES:
        raise ProtocolError(f"payload of {len(data)} bytes exceeds {MAX_MESSAGE_BYTES}")
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True, use_list=True, ext_hook=_Ext, **_OUTER_LIMITS)
    except Exception as exc:
        raise ProtocolError(f"not a valid msgpack payload ({type(exc).__name__})") from None
    try:
        return _decode_obj(obj, expected, memo)
    except ProtocolError:
        raise
    except Exception as exc:  # a validator bug must not leak other exception types
        raise ProtocolError(f"internal error while validating ({type(exc).__name__}: {exc})") from exc


def _decode_obj(obj: Any, expected: type | tuple[type, ...] | None, memo: dict | None = None) -> Any:
    if type(obj) is not dict:
        raise ProtocolError(f"payload must be a msgpack map, got {_describe(obj)}")
    version = obj.get("v", _MISSING)
    if version is _MISSING:
        raise ProtocolError("missing protocol version", "v")
    if type(version) is not int or version != PROTOCOL_VERSION:
        raise ProtocolError(f"unsupported protocol version {_describe(version)}, expected {PROTOCOL_VERSION}", "v")
    kind = obj.get("k", _MISSING)
    if type(kind) is not str:
        raise ProtocolError("missing message kind" if kind is _MISSING else f"kind must be a string, got {_describe(kind)}", "k")
    codec = _codec_for_kind(kind)
    if codec is None:
        raise ProtocolError(f"unknown message kind {_describe(kind)}", "k")
    if expected is not None and not issubclass(codec.cls, expected):
        names = expected if isinstance(expected, tuple) else (expected,)
        wanted = ", ".join(getattr(t, "KIND", getattr(t, "__name__", "?")) for t in names)
        raise ProtocolError(f"expected {wanted}, got {kind}", "k")
    if len(obj) != len(_TOP_KEYS):
        for key in obj:
            if key not in _TOP_KEYS:
                raise ProtocolError("unexpected top-level key", _field_name(key))
    fields = obj.get("f", _MISSING)
    if type(fields) is not dict:
        raise ProtocolError("missing field map" if fields is _MISSING else f"field map must be a map, got {_describe(fields)}", "f")
    return _decode_fields(codec, fields, memo)


def _decode_fields(codec: _KindCodec, fields: dict, memo: dict | None) -> Any:
    """The object of ``codec``'s class from its field map, every field and the cross-field hook checked."""
    for name in codec.names:
        if name not in fields:
            raise ProtocolError("missing field", name)
    if len(fields) != len(codec.names):
        for key in fields:
            if key not in codec.name_set:
                raise ProtocolError(f"unexpected field for {codec.kind}", _field_name(key))
    if memo is None:
        values = {name: dec(fields[name]) for name, dec in codec.decoders}
    else:
        values = {}
        for name, dec in codec.decoders:
            v = fields[name]
            t = type(v)
            if t is _Ext or t is msgpack.ExtType:
                key = (dec, v.code, v.data)
                arr = memo.get(key)
                if arr is None:
                    arr = memo[key] = dec(v)
                values[name] = arr
            else:
                values[name] = dec(v)
    msg = codec.cls(**values)
    if codec.has_hook:
        msg.validate()
    return msg


# --------------------------------------------------------------------------
# Plug-in payloads
# --------------------------------------------------------------------------

#: Most payloads one message carries, and the longest role name.
MAX_PAYLOADS = 8
_ROLE_MAX_LEN = 32

_PAYLOAD_CODECS: dict[type, _KindCodec] = {}


def _payload_codec(cls: type) -> _KindCodec:
    codec = _PAYLOAD_CODECS.get(cls)
    if codec is None:
        if not (isinstance(cls, type) and dataclasses.is_dataclass(cls) and issubclass(cls, Payload)):
            raise TypeError(f"{cls!r} is not a dataclass deriving from protocol.messages.Payload")
        for f in dataclasses.fields(cls):
            if not isinstance(f.metadata.get(SPEC_KEY), (Int, Float, Str, Bool, Arr)):
                raise TypeError(f"{cls.__name__}.{f.name} has no wire spec (use wire(...))")
        codec = _PAYLOAD_CODECS[cls] = _compile(cls)
    return codec


def payload_kind(cls: type) -> str:
    """The ``KIND`` of a payload class the codec can pack; TypeError naming what is wrong otherwise."""
    kind = _payload_codec(cls).kind
    if not isinstance(kind, str) or not kind:
        raise TypeError(f"{cls.__name__} needs a KIND (a snake_case name)")
    return kind


def pack_payloads(payloads: dict[str, Payload]) -> np.ndarray:
    """The ``payload`` field of a message carrying ``payloads`` (role name -> typed payload), validated.

    Each payload is checked as :func:`encode` checks a message; the field
    is the msgpack map ``{role: [kind, {field: value}]}`` as bytes (empty
    for no payload, so the built-ins add nothing to the wire).
    """
    if not payloads:
        return np.zeros(0, dtype=np.uint8)
    if len(payloads) > MAX_PAYLOADS:
        raise ProtocolError(f"{len(payloads)} payloads exceed {MAX_PAYLOADS}", "payload")
    packed = {}
    for role in sorted(payloads):
        obj = payloads[role]
        codec = _payload_codec(type(obj))
        where = f"payload.{role}"
        try:
            _, values, _ = _normalise_with(codec, obj, None)
        except ProtocolError as exc:
            raise ProtocolError(exc.reason, f"{where}.{exc.field}" if exc.field else where) from None
        packed[role] = [codec.kind, {name: to_wire(values[name]) if to_wire else values[name]
                                     for name, _, to_wire in codec.encoders}]
    return np.frombuffer(msgpack.packb(packed, use_bin_type=True), dtype=np.uint8)


def unpack_payload(field: np.ndarray, role: str, cls: type) -> Payload | None:
    """The payload of ``role`` in a message's ``payload`` field, as a ``cls``, fully validated.

    None when the message carries none for ``role``. Raises
    :class:`ProtocolError` (field ``payload.<role>[.<field>]``) for bytes
    that are no payload map, a payload of another kind, or a field that its
    wire spec refuses; nothing else, whatever the bytes hold.
    """
    codec = _payload_codec(cls)
    data = np.asarray(field, dtype=np.uint8).tobytes()
    if not data:
        return None
    where = f"payload.{role}"
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True, use_list=True, ext_hook=_Ext, **_OUTER_LIMITS)
    except Exception as exc:
        raise ProtocolError(f"not a valid msgpack payload map ({type(exc).__name__})", "payload") from None
    if type(obj) is not dict or len(obj) > MAX_PAYLOADS or any(
            type(k) is not str or not 0 < len(k) <= _ROLE_MAX_LEN for k in obj):
        raise ProtocolError(f"must be a map of at most {MAX_PAYLOADS} role names to payloads", "payload")
    item = obj.get(role)
    if item is None:
        return None
    if type(item) is not list or len(item) != 2 or type(item[1]) is not dict:
        raise ProtocolError("must be [kind, {field: value}]", where)
    if item[0] != codec.kind:
        raise ProtocolError(f"expected payload kind {codec.kind}, got {_describe(item[0])}", where)
    try:
        return _decode_fields(codec, item[1], None)
    except ProtocolError as exc:
        raise ProtocolError(exc.reason, f"{where}.{exc.field}" if exc.field else where) from None
    except Exception as exc:  # a validator bug must not leak other exception types
        raise ProtocolError(f"internal error while validating ({type(exc).__name__}: {exc})", where) from exc


__all__ = [
    "EXT_NDARRAY",
    "EXT_PACKED",
    "MAX_ARRAY_BYTES",
    "MAX_ARRAY_ELEMENTS",
    "MAX_MESSAGE_BYTES",
    "MAX_NDIM",
    "PROTOCOL_VERSION",
    "decode",
    "encode",
    "pack_payloads",
    "payload_kind",
    "unpack_payload",
    "peek_step",
    "peek_step_attempt",
    "seal",
    "unseal",
]
