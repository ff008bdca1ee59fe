"""Encoders and decoders generated from the message table (:mod:`bus.messages`).

Each :class:`MessageDef` is compiled once into a flat tuple of per-signal constants (shift, mask,
scale, offset, raw limits), so one encode or decode is a single pass over a few integers: a few
microseconds per frame. Encoding never wraps or clips: a missing, unknown, non-numeric,
non-finite or out-of-range value raises :class:`EncodeError`. Decoding offers two forms:

- :meth:`Codec.try_decode` never raises for any frame; it returns a :class:`Decoded` or a
  :class:`DecodeFailure` with a typed ``reason``; both carry ``ok`` so the firmware counts
  unknown / malformed frames without try/except on its hot path;
- :meth:`Codec.decode` returns ``None`` for frames that are not ours (unknown id, remote or
  error frame) and raises :class:`DecodeError` for a known id with the wrong DLC.

Frames with a J1939 id also match when only the priority bits differ (J1939 receivers ignore
the priority).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from typing import Any, NamedTuple

import can

from bus.messages import DEFAULT_TABLE, MessageDef, MessageTable, Signal

__all__ = [
    "Codec", "Decoded", "DecodeFailure", "DecodeFailureReason", "EncodeError", "DecodeError",
    "MessageTable", "DEFAULT_CODEC", "encode", "decode", "try_decode", "frame_id",
]

_J1939_PRIORITY_FREE_MASK = 0x03FFFFFF


class EncodeError(ValueError):
    """A value cannot be sent as given; names the message and the signal."""

    def __init__(self, message_name: str, signal_name: str | None, problem: str):
        self.message_name = message_name
        self.signal_name = signal_name
        where = f"{message_name}.{signal_name}" if signal_name else message_name
        super().__init__(f"{where}: {problem}")


class DecodeError(ValueError):
    """A frame with a known id could not be decoded (wrong DLC); names message and DLC."""

    def __init__(self, message_name: str, dlc: int, expected_dlc: int):
        self.message_name = message_name
        self.dlc = dlc
        self.expected_dlc = expected_dlc
        super().__init__(f"{message_name}: DLC {dlc}, expected {expected_dlc}")


class DecodeFailureReason(enum.Enum):
    UNKNOWN_ID = "unknown id"
    WRONG_DLC = "wrong DLC"
    REMOTE_FRAME = "remote frame"
    ERROR_FRAME = "error frame"


class Decoded(NamedTuple):
    """A decoded frame: ``name`` is the message kind ("TPDO1"), ``node`` the drive node id
    (None for messages of no node), ``values`` signal -> physical value (SI; ints for integer
    signals; None for J1939 error / not available), ``timestamp`` the frame's receive time (s)."""

    name: str
    node: int | None
    values: dict[str, Any]
    timestamp: float
    message: MessageDef
    ok = True

    def __repr__(self) -> str:
        return (f"Decoded(name={self.name!r}, node={self.node!r}, values={self.values!r}, "
                f"timestamp={self.timestamp!r})")


class DecodeFailure(NamedTuple):
    """Why a frame was not decoded; ``message`` is the definition when the id is known."""

    reason: DecodeFailureReason
    arbitration_id: int
    is_extended: bool
    dlc: int
    message: MessageDef | None
    ok = False

    def __str__(self) -> str:
        ident = f"{self.arbitration_id:#x}{'x' if self.is_extended else ''}"
        if self.reason is DecodeFailureReason.WRONG_DLC and self.message is not None:
            return f"{self.message.name} ({ident}): DLC {self.dlc}, expected {self.message.dlc}"
        return f"{self.reason.value} {ident} (DLC {self.dlc})"


class _CompiledSignal(NamedTuple):
    name: str
    shift: int
    mask: int
    sign_bit: int  # 0 for unsigned
    scale: float
    offset: float
    is_integer: bool
    raw_min: int
    raw_max: int
    x_low: float  # open interval of (value - offset) / scale that rounds into the raw limits
    x_high: float
    invalid_low: int | None  # raw range that decodes to None
    invalid_high: int | None
    choice_raw: Mapping[str, int] | None


class _CompiledMessage(NamedTuple):
    message: MessageDef
    kind: str
    node: int | None
    frame_id: int
    is_extended: bool
    dlc: int
    fill: int  # bits set before the signals are OR-ed in
    signals: tuple[_CompiledSignal, ...]
    names: frozenset[str]
    decode_values: Any  # payload (int, little-endian) -> {signal: physical value}, generated


def _out_of_range(value: Any, x: float, sig: _CompiledSignal) -> str:
    if not math.isfinite(x):
        return f"{value!r} is not finite"
    return (f"{value!r} outside [{sig.raw_min * sig.scale + sig.offset!r}, "
            f"{sig.raw_max * sig.scale + sig.offset!r}]")


def _compile_signal(sig: Signal) -> _CompiledSignal:
    raw_min, raw_max = sig.raw_limits
    low, high = sig.invalid_raw if sig.invalid_raw is not None else (None, None)
    choice_raw = {label: raw for raw, label in sig.choices.items()} if sig.choices else None
    return _CompiledSignal(
        name=sig.name, shift=sig.start_bit, mask=(1 << sig.length_bits) - 1,
        sign_bit=(1 << (sig.length_bits - 1)) if sig.signed else 0,
        scale=float(sig.scale), offset=float(sig.offset), is_integer=sig.is_integer,
        raw_min=raw_min, raw_max=raw_max, x_low=raw_min - 0.5, x_high=raw_max + 0.5,
        invalid_low=low, invalid_high=high, choice_raw=choice_raw)


def _compile_message(message: MessageDef) -> _CompiledMessage:
    used = 0
    for sig in message.signals:
        used |= ((1 << sig.length_bits) - 1) << sig.start_bit
    all_bits = (1 << (8 * message.dlc)) - 1
    fill = (all_bits & ~used) if message.unused_bits_ones else 0
    signals = tuple(_compile_signal(s) for s in message.signals)
    return _CompiledMessage(
        message=message, kind=message.kind, node=message.node, frame_id=message.frame_id,
        is_extended=message.is_extended, dlc=message.dlc, fill=fill, signals=signals,
        names=frozenset(s.name for s in message.signals),
        decode_values=_generate_decoder(message.name, signals))


def _generate_decoder(message_name: str, signals: tuple[_CompiledSignal, ...]):
    """A function payload -> values dict for one message, generated from its signal constants
    (one expression per signal, the constants inlined: about half the time of a loop over the
    signal tuples). Floats are written with repr (exact round trip)."""
    lines = [f"def decode_{_identifier(message_name)}(payload):"]
    items = []
    for k, sig in enumerate(signals):
        raw = f"((payload >> {sig.shift}) & {sig.mask})" if sig.shift else f"(payload & {sig.mask})"
        if sig.sign_bit:  # two's complement of the field: (x ^ sign) - sign
            raw = f"(({raw} ^ {sig.sign_bit}) - {sig.sign_bit})"
        lines.append(f"    r{k} = {raw}")
        value = f"r{k}" if sig.is_integer else f"r{k} * {sig.scale!r} + {sig.offset!r}"
        if sig.invalid_low is not None:
            value = f"None if {sig.invalid_low} <= r{k} <= {sig.invalid_high} else {value}"
        items.append(f"{sig.name!r}: {value}")
    lines.append("    return {" + ", ".join(items) + "}")
    namespace: dict[str, Any] = {}
    exec("\n".join(lines), namespace)  # noqa: S102 - source built from the table's numbers
    return namespace[f"decode_{_identifier(message_name)}"]


def _identifier(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name)


class Codec:
    """Encoder / decoder for one :class:`MessageTable`."""

    def __init__(self, table: MessageTable = DEFAULT_TABLE):
        self.table = table
        self._by_name: dict[str, _CompiledMessage] = {}
        self._by_frame: dict[tuple[int, bool], _CompiledMessage] = {}
        self._by_j1939_pgn_sa: dict[int, _CompiledMessage] = {}
        for message in table:
            compiled = _compile_message(message)
            self._by_name[message.name] = compiled
            self._by_frame[(message.frame_id, message.is_extended)] = compiled
            if message.is_extended:
                self._by_j1939_pgn_sa[message.frame_id & _J1939_PRIORITY_FREE_MASK] = compiled
        self._by_def = {id(c.message): c for c in self._by_name.values()}
        # (full name, None) and (kind, node) -> compiled: the fast path of encode()
        self._by_key: dict[tuple[str, int | None], _CompiledMessage] = {}
        for compiled in self._by_name.values():
            self._by_key[(compiled.message.name, None)] = compiled
            if compiled.node is not None:
                self._by_key[(compiled.kind, compiled.node)] = compiled

    # ---- look-up -----------------------------------------------------------------------------

    def frame_id(self, name: str, node: int | None = None) -> int:
        """Arbitration id of message ``name`` (of drive ``node`` for per-node kinds)."""
        return self.table.frame_id(name, node)

    def _resolve(self, name_or_def: str | MessageDef, node: int | None) -> _CompiledMessage:
        if isinstance(name_or_def, MessageDef):
            compiled = self._by_def.get(id(name_or_def))
            if compiled is None:
                compiled = self._by_name.get(name_or_def.name)
                if compiled is None or compiled.message != name_or_def:
                    compiled = _compile_message(name_or_def)  # a definition from elsewhere
            if node is not None and node != compiled.node:
                raise EncodeError(compiled.message.name, None,
                                  f"node={node} given for a message of node {compiled.node}")
            return compiled
        compiled = self._by_key.get((name_or_def, node))
        if compiled is not None:
            return compiled
        try:
            return self._by_name[self.table.get(name_or_def, node).name]
        except KeyError as exc:
            raise EncodeError(str(name_or_def), None, exc.args[0]) from None

    # ---- encode ------------------------------------------------------------------------------

    def encode(self, name_or_def: str | MessageDef, values: Mapping[str, Any], *,
               node: int | None = None) -> can.Message:
        """A data frame of message ``name_or_def`` carrying ``values`` (physical, SI units).

        Every signal must be given, as a finite number inside [minimum, maximum] (give or take
        half an LSB); integer signals take exact integers or their choice names; signals with
        a J1939 "not available" code also take None. Anything else raises EncodeError.
        """
        compiled = self._resolve(name_or_def, node)
        payload = compiled.fill
        sig = None
        try:
            if len(values) != len(compiled.signals):
                raise KeyError(None)
            for sig in compiled.signals:
                value = values[sig.name]
                if value is None:
                    if sig.invalid_high is None:
                        raise EncodeError(compiled.message.name, sig.name,
                                          "None given but the signal has no 'not available' code")
                    raw = sig.invalid_high
                elif sig.is_integer:
                    if value.__class__ is str:
                        if sig.choice_raw is None or value not in sig.choice_raw:
                            raise EncodeError(compiled.message.name, sig.name,
                                              f"{value!r} is not one of its choices "
                                              f"{sorted(sig.choice_raw or ())}")
                        raw = sig.choice_raw[value]
                    else:
                        raw = int(value)
                        if raw != value:
                            raise EncodeError(compiled.message.name, sig.name,
                                              f"{value!r} is not an integer")
                        if raw < sig.raw_min or raw > sig.raw_max:
                            raise EncodeError(compiled.message.name, sig.name,
                                              f"{value!r} outside [{sig.raw_min}, {sig.raw_max}]")
                else:
                    x = (value - sig.offset) / sig.scale
                    if not sig.x_low < x < sig.x_high:  # also rejects NaN and infinities
                        raise EncodeError(compiled.message.name, sig.name,
                                          _out_of_range(value, x, sig))
                    raw = round(x)
                payload |= (raw & sig.mask) << sig.shift
        except KeyError:
            missing = sorted(compiled.names.difference(values))
            unknown = sorted(set(values).difference(compiled.names))
            problems = ([f"missing {', '.join(missing)}"] if missing else []) + \
                ([f"unknown {', '.join(map(str, unknown))}"] if unknown else [])
            raise EncodeError(compiled.message.name, None, "; ".join(problems)) from None
        except (TypeError, ValueError, OverflowError) as exc:
            if isinstance(exc, EncodeError):
                raise
            raise EncodeError(compiled.message.name, sig.name if sig else None,
                              f"bad value {values.get(sig.name) if sig else ''!r}: {exc}") from None
        # positional (timestamp, arbitration_id, is_extended_id): cheaper than keywords per frame
        return can.Message(0.0, compiled.frame_id, compiled.is_extended,
                           dlc=compiled.dlc, data=payload.to_bytes(compiled.dlc, "little"))

    # ---- decode ------------------------------------------------------------------------------

    def try_decode(self, msg: can.Message) -> Decoded | DecodeFailure:
        """Decode ``msg``; never raises: returns :class:`Decoded` or :class:`DecodeFailure`."""
        data = msg.data
        dlc = len(data) if data is not None else 0
        compiled = self._by_frame.get((msg.arbitration_id, msg.is_extended_id))
        if compiled is None and msg.is_extended_id:
            compiled = self._by_j1939_pgn_sa.get(msg.arbitration_id & _J1939_PRIORITY_FREE_MASK)
        if compiled is None or msg.is_error_frame or msg.is_remote_frame:
            reason = (DecodeFailureReason.ERROR_FRAME if msg.is_error_frame else
                      DecodeFailureReason.REMOTE_FRAME if msg.is_remote_frame and compiled else
                      DecodeFailureReason.UNKNOWN_ID)
            return DecodeFailure(reason, msg.arbitration_id, msg.is_extended_id, dlc,
                                 compiled.message if compiled else None)
        if dlc != compiled.dlc:
            return DecodeFailure(DecodeFailureReason.WRONG_DLC, msg.arbitration_id,
                                 msg.is_extended_id, dlc, compiled.message)
        values = compiled.decode_values(int.from_bytes(data, "little"))
        return Decoded(compiled.kind, compiled.node, values, msg.timestamp, compiled.message)

    def decode(self, msg: can.Message) -> Decoded | None:
        """Decode ``msg``: None for unknown ids, remote and error frames; DecodeError for a
        known id with the wrong DLC."""
        result = self.try_decode(msg)
        if result.ok:
            return result
        if result.reason is DecodeFailureReason.WRONG_DLC:
            raise DecodeError(result.message.name, result.dlc, result.message.dlc)
        return None


DEFAULT_CODEC = Codec(DEFAULT_TABLE)
"""Codec of :data:`bus.messages.DEFAULT_TABLE` (drives 1..6, IMU source address 0x80)."""

encode = DEFAULT_CODEC.encode
decode = DEFAULT_CODEC.decode
try_decode = DEFAULT_CODEC.try_decode
frame_id = DEFAULT_CODEC.frame_id
