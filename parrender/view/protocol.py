"""The view protocol: what the page may send (typed, validated) and the frames the server sends.

Client -> server: WebSocket text messages, each one JSON object with a ``type``:

* ``{"type": "pointer", "action": "down"|"move"|"up", "x": px, "y": px, "buttons": int, "seq": int}``
  (``buttons`` is the DOM bit mask: 1 left, 2 right, 4 middle)
* ``{"type": "wheel", "dy": float, "seq": int}``
* ``{"type": "key", "key": one character, "seq": int}``
* ``{"type": "config", "name": str}``: a shipped config by name (never a path: the name must be one
  the server offered in its ``hello``)
* ``{"type": "ack", "frame": int, "latency_ms": float | null}``: the frame is on screen; the next
  may come (pacing). ``latency_ms`` is the page's event-to-display time for that frame.

Anything else (not JSON, not an object, unknown type or key, wrong type, out of range, too long) is
a ``ProtocolError`` naming what is wrong; the server logs it and drops the message.

Server -> client: text JSON messages (``hello``, ``status``, ``error``, ``help``) and binary frames:
a little-endian uint32 header length, the UTF-8 JSON header (``FrameHeader``), the image bytes.
"""

from __future__ import annotations

import dataclasses
import json
import math
import struct
from dataclasses import dataclass

from parrender.view.keys import KEY_TABLE

MAX_MESSAGE_BYTES = 4096
"""Longest client message the server reads; longer ones are dropped (the page's largest is ~120 bytes)."""
MAX_FRAME_BYTES = 64 * 1024
"""The WebSocket's own limit: a message beyond it closes that connection (aiohttp's ``max_msg_size``)."""
MAX_COORDINATE = 100_000.0
"""Largest pointer coordinate or wheel delta accepted, in CSS pixels."""
MAX_SEQ = 2**53 - 1
"""Sequence numbers are JavaScript's safe integers."""
MAX_NAME = 64
"""Longest config name."""
POINTER_ACTIONS = ("down", "move", "up")


class ProtocolError(ValueError):
    """A client message that is not part of the protocol (the message says why)."""


@dataclass(frozen=True)
class Pointer:
    """A pointer event in CSS pixels of the image."""

    action: str
    x: float
    y: float
    buttons: int
    seq: int


@dataclass(frozen=True)
class Wheel:
    """A wheel event (``dy`` > 0 scrolls down: zoom out)."""

    dy: float
    seq: int


@dataclass(frozen=True)
class Key:
    """A key press."""

    key: str
    seq: int


@dataclass(frozen=True)
class SelectConfig:
    """Switch to the shipped config ``name``."""

    name: str


@dataclass(frozen=True)
class Ack:
    """Frame ``frame`` is displayed; ``latency_ms`` from the oldest event it answers to its display."""

    frame: int
    latency_ms: float | None


Message = Pointer | Wheel | Key | SelectConfig | Ack

_FIELDS: dict[str, dict[str, tuple[type, ...]]] = {
    "pointer": {"action": (str,), "x": (int, float), "y": (int, float), "buttons": (int,), "seq": (int,)},
    "wheel": {"dy": (int, float), "seq": (int,)},
    "key": {"key": (str,), "seq": (int,)},
    "config": {"name": (str,)},
    "ack": {"frame": (int,), "latency_ms": (int, float, type(None))},
}


def _number(value, name: str, limit: float) -> float:
    """``value`` (a JSON int or float) as a float within +-``limit``, or ``ProtocolError``.

    JSON integers have no size limit: one beyond float range must not reach ``float()`` (an
    ``OverflowError``), so an int is bounded as an int first."""
    if isinstance(value, int) and not -limit <= value <= limit:
        raise ProtocolError(f"{name}: must be a finite number within +-{limit:g}")
    try:
        value = float(value)
    except (OverflowError, ValueError):
        raise ProtocolError(f"{name}: must be a finite number within +-{limit:g}") from None
    if not math.isfinite(value) or abs(value) > limit:
        raise ProtocolError(f"{name}: must be a finite number within +-{limit:g}")
    return value


def _count(value, name: str) -> int:
    if not isinstance(value, int) or not 0 <= value <= MAX_SEQ:
        raise ProtocolError(f"{name}: must be an integer in [0, 2**53)")
    return int(value)


def parse_message(data: str | bytes) -> Message:
    """The typed message in ``data`` (one WebSocket text message), or ``ProtocolError``."""
    if isinstance(data, bytes):
        raise ProtocolError("binary message: the protocol is JSON text")
    if len(data) > MAX_MESSAGE_BYTES:
        raise ProtocolError(f"message of {len(data)} characters: longer than {MAX_MESSAGE_BYTES}")
    try:
        doc = json.loads(data, parse_constant=lambda name: math.nan)  # NaN / Infinity then fail as non-finite
    except (
        ValueError,
        RecursionError,
    ) as exc:  # JSONDecodeError, and int literals beyond Python's digit limit
        raise ProtocolError(f"not JSON ({str(exc)[:80]})") from None
    if not isinstance(doc, dict):
        raise ProtocolError(f"expected a JSON object, got {type(doc).__name__}")
    kind = doc.get("type")
    if not isinstance(kind, str) or kind not in _FIELDS:
        raise ProtocolError(f"type: must be one of {', '.join(_FIELDS)}")
    fields = _FIELDS[kind]
    extra = sorted(set(doc) - set(fields) - {"type"})
    if extra:
        raise ProtocolError(f"{kind}: unknown key {extra[0][:MAX_NAME]!r}")
    for name, types in fields.items():
        if name not in doc:
            raise ProtocolError(f"{kind}: missing key {name!r}")
        value = doc[name]
        # bool is an int in Python, never a valid number or count here
        if isinstance(value, bool) or not isinstance(value, types):
            raise ProtocolError(f"{kind}.{name}: wrong type {type(value).__name__}")
    if kind == "pointer":
        if doc["action"] not in POINTER_ACTIONS:
            raise ProtocolError(f"pointer.action: must be one of {', '.join(POINTER_ACTIONS)}")
        if not 0 <= doc["buttons"] <= 31:
            raise ProtocolError("pointer.buttons: must be a DOM button mask in [0, 31]")
        return Pointer(
            doc["action"],
            _number(doc["x"], "pointer.x", MAX_COORDINATE),
            _number(doc["y"], "pointer.y", MAX_COORDINATE),
            int(doc["buttons"]),
            _count(doc["seq"], "pointer.seq"),
        )
    if kind == "wheel":
        return Wheel(_number(doc["dy"], "wheel.dy", MAX_COORDINATE), _count(doc["seq"], "wheel.seq"))
    if kind == "key":
        if doc["key"] not in KEY_TABLE:
            raise ProtocolError("key.key: not a key of the view (h lists them)")
        return Key(doc["key"], _count(doc["seq"], "key.seq"))
    if kind == "config":
        name = doc["name"]
        if not 0 < len(name) <= MAX_NAME:
            raise ProtocolError(f"config.name: must be 1 to {MAX_NAME} characters")
        return SelectConfig(name)
    latency = doc["latency_ms"]
    return Ack(
        _count(doc["frame"], "ack.frame"),
        None if latency is None else _number(latency, "ack.latency_ms", 3_600_000.0),
    )


@dataclass(frozen=True)
class WorkerBar:
    """One worker's part of the overlay's timeline, in milliseconds from the worker's draw start."""

    draw: float
    readback: float
    composite: float
    busy: float


@dataclass(frozen=True)
class FrameHeader:
    """What travels before each frame's image bytes."""

    frame: int  # the session's frame counter (what the page acks)
    seq: int  # the newest input event this frame shows (the page's latency reference)
    format: str  # "jpeg" or "png"
    width: int
    height: int
    quality: int | None  # JPEG quality; None for PNG
    config: str
    shading: str
    frame_ms: float  # the engine's frame time
    encode_ms: float
    fps: float  # frames this session displayed per second, over the last second
    workers: tuple[WorkerBar, ...]


_LENGTH = struct.Struct("<I")


def pack_frame(header: FrameHeader, image: bytes) -> bytes:
    """One binary WebSocket message: header length, JSON header, image bytes."""
    text = json.dumps(dataclasses.asdict(header), separators=(",", ":")).encode()
    return _LENGTH.pack(len(text)) + text + image


def unpack_frame(data: bytes) -> tuple[dict, bytes]:
    """The header (as plain data) and the image bytes of one frame message (tests and ``measure``)."""
    (length,) = _LENGTH.unpack_from(data)
    return json.loads(data[4 : 4 + length]), data[4 + length :]
