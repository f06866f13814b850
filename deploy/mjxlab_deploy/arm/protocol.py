"""Wire protocol between the Pi client and the inference server (seed 001).

Every message is a 4-byte big-endian unsigned length followed by that many bytes of UTF-8 JSON.
An observation is one framed JSON header::

    {"state": [5 joint angles, deg], "jpeg_size": int, "timestamp": float, "frame_id": int}

followed, outside the framing, by exactly ``jpeg_size`` raw JPEG bytes (no base64, so a 40 KB
frame costs 40 KB on the wire). A reply is one framed JSON object::

    {"frame_id": int, "action": [5 floats], "chunk": [[5 floats] x chunk], "timing": {...},
     "error": null, "control_hz": float}

(``control_hz`` is optional: the rate the model was trained at, so that the client can warn
when its loop runs at another), or, when the server could not use a frame,
``{"frame_id": ..., "action": null, "error": "..."}``.

Everything a peer sends is bounded before it is allocated (``Limits``), every read runs
under a deadline, and every failure is a ``ProtocolError`` whose ``kind`` is machine-readable
and whose message names the problem, so a server can log the reason and drop one client
without hurting the others.
"""

from __future__ import annotations

import json
import math
import socket
import struct
import time
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

PREFIX = struct.Struct(">I")
NUM_JOINTS = 5
SOI = b"\xff\xd8"  # JPEG start-of-image marker
EOI = b"\xff\xd9"  # JPEG end-of-image marker

# ProtocolError kinds (stable strings: logs and tests match on them).
TRUNCATED = "truncated"
TOO_LARGE = "too_large"
INVALID_JSON = "invalid_json"
MISSING_FIELD = "missing_field"
BAD_FIELD = "bad_field"
JPEG_SIZE_MISMATCH = "jpeg_size_mismatch"
TIMEOUT = "timeout"
CONNECTION = "connection"
CLOSED = "closed"


@dataclass(frozen=True)
class Limits:
    """Upper bounds on what a peer may make us allocate (bytes)."""

    max_header_bytes: int = 64 * 1024
    max_jpeg_bytes: int = 4 * 1024 * 1024
    max_reply_bytes: int = 1024 * 1024


class ProtocolError(Exception):
    """A peer broke the protocol; ``kind`` is one of the module's kind constants."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


class ConnectionClosed(ProtocolError):
    """The peer closed cleanly between two messages: the normal end of a session."""

    def __init__(self, message: str = "connection closed by peer") -> None:
        super().__init__(CLOSED, message)


@dataclass(frozen=True)
class Observation:
    """One camera frame and the joint state it was taken at."""

    state: tuple[float, ...]
    jpeg: bytes
    timestamp: float
    frame_id: int


@dataclass(frozen=True)
class Reply:
    """The server's answer to one observation; ``action is None`` iff ``error`` is set."""

    frame_id: int | None
    action: tuple[float, ...] | None
    chunk: tuple[tuple[float, ...], ...] | None = None
    timing: Mapping[str, float] = field(default_factory=dict)
    error: str | None = None
    control_hz: float | None = None  # the rate the model's demonstrations were recorded at

    @property
    def ok(self) -> bool:
        return self.error is None and self.action is not None


# ----------------------------------------------------------------------------- pure encoding


def frame(body: bytes) -> bytes:
    """Length-prefix one message body."""
    if len(body) > 0xFFFFFFFF:
        raise ProtocolError(TOO_LARGE, f"message of {len(body)} bytes does not fit a 4-byte length")
    return PREFIX.pack(len(body)) + body


def encode_json(obj: Mapping[str, Any]) -> bytes:
    """Compact, strict JSON (NaN and Infinity are not JSON, so they are refused)."""
    try:
        return json.dumps(obj, allow_nan=False, separators=(",", ":")).encode("utf-8")
    except ValueError as e:
        raise ProtocolError(BAD_FIELD, f"cannot encode message as strict JSON: {e}") from None


def parse_length(prefix: bytes, max_bytes: int, what: str) -> int:
    """Decode a length prefix, refusing absurd lengths before anything is allocated."""
    if len(prefix) != PREFIX.size:
        raise ProtocolError(
            TRUNCATED, f"truncated length prefix: got {len(prefix)} of {PREFIX.size} bytes"
        )
    (n,) = PREFIX.unpack(prefix)
    if n > max_bytes:
        raise ProtocolError(TOO_LARGE, f"absurd {what} length {n} bytes (max {max_bytes})")
    return n


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not valid JSON")


def decode_json(body: bytes, what: str) -> dict[str, Any]:
    """Parse one JSON object; any failure, including deep nesting, is ``invalid_json``."""
    try:
        obj = json.loads(body.decode("utf-8"), parse_constant=_reject_constant)
    except (UnicodeDecodeError, ValueError, RecursionError) as e:
        raise ProtocolError(INVALID_JSON, f"invalid JSON in {what}: {str(e)[:200]}") from None
    if not isinstance(obj, dict):
        raise ProtocolError(
            INVALID_JSON, f"invalid JSON in {what}: expected an object, got {type(obj).__name__}"
        )
    return obj


def _field(obj: Mapping[str, Any], key: str, what: str) -> Any:
    if key not in obj:
        raise ProtocolError(MISSING_FIELD, f"missing field {key!r} in {what}")
    return obj[key]


def _finite(x: Any, key: str, what: str) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
        raise ProtocolError(BAD_FIELD, f"field {key!r} in {what} must be a finite number, got {x!r}")
    return float(x)


def _count(x: Any, key: str, what: str, lo: int, hi: int) -> int:
    if isinstance(x, bool) or not isinstance(x, int) or not lo <= x <= hi:
        raise ProtocolError(BAD_FIELD, f"field {key!r} in {what} must be an int in [{lo}, {hi}], got {x!r}")
    return x


def _vector(x: Any, key: str, what: str, n: int = NUM_JOINTS) -> tuple[float, ...]:
    if not isinstance(x, list) or len(x) != n:
        raise ProtocolError(BAD_FIELD, f"field {key!r} in {what} must be a list of {n} numbers, got {x!r:.80}")
    return tuple(_finite(v, key, what) for v in x)


def observation_header(obs: Observation) -> dict[str, Any]:
    return {
        "state": [float(v) for v in obs.state],
        "jpeg_size": len(obs.jpeg),
        "timestamp": float(obs.timestamp),
        "frame_id": int(obs.frame_id),
    }


def parse_observation_header(obj: Mapping[str, Any], limits: Limits) -> tuple[tuple[float, ...], int, float, int]:
    """Validate a decoded header: ``(state, jpeg_size, timestamp, frame_id)``."""
    what = "observation header"
    state = _vector(_field(obj, "state", what), "state", what)
    jpeg_size = _field(obj, "jpeg_size", what)
    if isinstance(jpeg_size, int) and not isinstance(jpeg_size, bool) and jpeg_size > limits.max_jpeg_bytes:
        raise ProtocolError(TOO_LARGE, f"absurd jpeg_size {jpeg_size} bytes (max {limits.max_jpeg_bytes})")
    jpeg_size = _count(jpeg_size, "jpeg_size", what, 4, limits.max_jpeg_bytes)
    timestamp = _finite(_field(obj, "timestamp", what), "timestamp", what)
    frame_id = _count(_field(obj, "frame_id", what), "frame_id", what, 0, 2**63 - 1)
    return state, jpeg_size, timestamp, frame_id


def check_jpeg(jpeg: bytes, declared: int) -> None:
    """The payload must be exactly one JPEG: SOI first, EOI last. Anything else means the
    header's ``jpeg_size`` does not match what was sent, and the stream is out of step."""
    if len(jpeg) != declared:
        raise ProtocolError(
            JPEG_SIZE_MISMATCH,
            f"JPEG size mismatch: header declared jpeg_size={declared} but got {len(jpeg)} bytes",
        )
    if jpeg[:2] != SOI:
        raise ProtocolError(
            JPEG_SIZE_MISMATCH,
            f"JPEG size mismatch: the {declared} bytes after the header do not start with the SOI marker",
        )
    if jpeg[-2:] != EOI:
        raise ProtocolError(
            JPEG_SIZE_MISMATCH,
            f"JPEG size mismatch: jpeg_size={declared} does not end on the EOI marker",
        )


def encode_observation(obs: Observation, limits: Limits = Limits()) -> bytes:
    """Framed header + raw JPEG, validated so that a client can never send what a server
    would refuse."""
    header = observation_header(obs)
    parse_observation_header(header, limits)
    check_jpeg(obs.jpeg, len(obs.jpeg))
    body = encode_json(header)
    if len(body) > limits.max_header_bytes:
        raise ProtocolError(TOO_LARGE, f"header of {len(body)} bytes exceeds {limits.max_header_bytes}")
    return frame(body) + obs.jpeg


def decode_observation(data: bytes, limits: Limits = Limits()) -> tuple[Observation, int]:
    """Decode one observation from the front of ``data``: ``(observation, bytes consumed)``."""
    n = parse_length(data[: PREFIX.size], limits.max_header_bytes, "header")
    end = PREFIX.size + n
    if len(data) < end:
        raise ProtocolError(TRUNCATED, f"truncated header: got {len(data) - PREFIX.size} of {n} bytes")
    state, size, ts, fid = parse_observation_header(decode_json(data[PREFIX.size : end], "observation header"), limits)
    jpeg = data[end : end + size]
    if len(jpeg) < size:
        raise ProtocolError(
            JPEG_SIZE_MISMATCH,
            f"JPEG size mismatch: header declared jpeg_size={size} but only {len(jpeg)} bytes follow",
        )
    check_jpeg(jpeg, size)
    return Observation(state, bytes(jpeg), ts, fid), end + size


def reply_body(reply: Reply) -> dict[str, Any]:
    body = {
        "frame_id": reply.frame_id,
        "action": None if reply.action is None else [float(v) for v in reply.action],
        "chunk": None if reply.chunk is None else [[float(v) for v in row] for row in reply.chunk],
        "timing": {k: float(v) for k, v in reply.timing.items()},
        "error": reply.error,
    }
    if reply.control_hz is not None:
        body["control_hz"] = float(reply.control_hz)
    return body


def encode_reply(reply: Reply) -> bytes:
    return frame(encode_json(reply_body(reply)))


def parse_reply(obj: Mapping[str, Any]) -> Reply:
    """Validate a decoded reply; an error reply needs only ``error``."""
    what = "reply"
    fid = obj.get("frame_id")
    if fid is not None:
        fid = _count(fid, "frame_id", what, 0, 2**63 - 1)
    error = obj.get("error")
    if error is not None:
        return Reply(fid, None, error=str(error)[:500])
    action = _vector(_field(obj, "action", what), "action", what)
    chunk_raw = obj.get("chunk")
    chunk = None
    if chunk_raw is not None:
        if not isinstance(chunk_raw, list) or not chunk_raw:
            raise ProtocolError(BAD_FIELD, "field 'chunk' in reply must be a non-empty list of actions")
        chunk = tuple(_vector(row, "chunk", what) for row in chunk_raw)
    timing_raw = obj.get("timing") or {}
    if not isinstance(timing_raw, dict):
        raise ProtocolError(BAD_FIELD, "field 'timing' in reply must be an object")
    timing = {str(k): _finite(v, f"timing.{k}", what) for k, v in timing_raw.items()}
    control_hz = obj.get("control_hz")
    if control_hz is not None:
        control_hz = _finite(control_hz, "control_hz", what)
    return Reply(fid, action, chunk, timing, None, control_hz)


def decode_reply(data: bytes, limits: Limits = Limits()) -> tuple[Reply, int]:
    n = parse_length(data[: PREFIX.size], limits.max_reply_bytes, "reply")
    end = PREFIX.size + n
    if len(data) < end:
        raise ProtocolError(TRUNCATED, f"truncated reply: got {len(data) - PREFIX.size} of {n} bytes")
    return parse_reply(decode_json(data[PREFIX.size : end], "reply")), end


# ----------------------------------------------------------------------------- sockets


def recv_exact(sock: socket.socket, n: int, deadline: float, what: str) -> bytes:
    """Read exactly ``n`` bytes before ``deadline`` (``time.monotonic``). The buffer is
    allocated once, and only after ``n`` was checked against the limits."""
    buf = bytearray(n)
    _recv_into(sock, buf, 0, deadline, what)
    return bytes(buf)


def _recv_into(sock: socket.socket, buf: bytearray, got: int, deadline: float, what: str) -> None:
    """Fill ``buf`` from offset ``got`` before ``deadline``; errors count bytes of the whole
    ``buf``, so a message names how much of *it* arrived."""
    n = len(buf)
    view = memoryview(buf)
    while got < n:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise ProtocolError(TIMEOUT, f"timeout reading {what}: got {got} of {n} bytes")
        sock.settimeout(remaining)
        try:
            k = sock.recv_into(view[got:], n - got)
        except (socket.timeout, TimeoutError):
            raise ProtocolError(TIMEOUT, f"timeout reading {what}: got {got} of {n} bytes") from None
        except OSError as e:
            raise ProtocolError(CONNECTION, f"connection lost reading {what}: {e}") from None
        if k == 0:
            raise ProtocolError(TRUNCATED, f"truncated {what}: stream ended after {got} of {n} bytes")
        got += k


def _recv_prefix(
    sock: socket.socket, timeout: float, idle_timeout: float | None, deadline: float | None = None
) -> tuple[bytes, float, float]:
    """Wait up to ``idle_timeout`` for a message to start, then give the whole message
    ``timeout``: a client that trickles one byte a second cannot hold a session forever.
    ``deadline`` (``time.monotonic``), when given, caps both: the message must be complete by
    then. Returns ``(prefix, message deadline, start time)``."""
    wait = timeout if idle_timeout is None else idle_timeout
    if deadline is not None:
        wait = min(wait, deadline - time.monotonic())
    if wait <= 0:
        raise ProtocolError(TIMEOUT, "timeout: no message started before the deadline")
    sock.settimeout(wait)
    try:
        first = sock.recv(PREFIX.size)
    except (socket.timeout, TimeoutError):
        raise ProtocolError(TIMEOUT, f"timeout: no message started within {wait:.3g} s (idle peer)") from None
    except OSError as e:
        raise ProtocolError(CONNECTION, f"connection lost waiting for a message: {e}") from None
    if not first:
        raise ConnectionClosed()
    start = time.monotonic()
    message_deadline = start + timeout if deadline is None else min(start + timeout, deadline)
    prefix = bytearray(PREFIX.size)
    prefix[: len(first)] = first
    _recv_into(sock, prefix, len(first), message_deadline, "length prefix")
    return bytes(prefix), message_deadline, start


def send_all(sock: socket.socket, data: bytes, timeout: float) -> None:
    """``sendall`` under one total timeout, with failures as ``ProtocolError``."""
    sock.settimeout(timeout)
    try:
        sock.sendall(data)
    except (socket.timeout, TimeoutError):
        raise ProtocolError(TIMEOUT, f"timeout sending {len(data)} bytes after {timeout:g} s") from None
    except OSError as e:
        raise ProtocolError(CONNECTION, f"connection lost while sending: {e}") from None


@dataclass(frozen=True)
class Received:
    """An observation plus when its first and last bytes arrived (``time.monotonic``)."""

    observation: Observation
    started: float
    finished: float


def recv_observation(
    sock: socket.socket,
    limits: Limits,
    timeout: float,
    idle_timeout: float | None = None,
    deadline: float | None = None,
) -> Received:
    """One observation: it may start within ``idle_timeout`` and must then be complete within
    ``timeout``; with ``deadline`` (``time.monotonic``) it must also be complete by then."""
    prefix, deadline, started = _recv_prefix(sock, timeout, idle_timeout, deadline)
    n = parse_length(prefix, limits.max_header_bytes, "header")
    header = decode_json(recv_exact(sock, n, deadline, "header"), "observation header")
    state, size, ts, fid = parse_observation_header(header, limits)
    try:
        jpeg = recv_exact(sock, size, deadline, "JPEG")
    except ProtocolError as e:
        if e.kind != TRUNCATED:
            raise
        raise ProtocolError(
            JPEG_SIZE_MISMATCH, f"JPEG size mismatch: header declared jpeg_size={size}, {e}"
        ) from None
    check_jpeg(jpeg, size)
    return Received(Observation(state, jpeg, ts, fid), started, time.monotonic())


def send_observation(sock: socket.socket, obs: Observation, timeout: float, limits: Limits = Limits()) -> None:
    send_all(sock, encode_observation(obs, limits), timeout)


def send_reply(sock: socket.socket, reply: Reply, timeout: float) -> None:
    send_all(sock, encode_reply(reply), timeout)


def recv_reply(sock: socket.socket, limits: Limits, timeout: float) -> Reply:
    prefix, deadline, _ = _recv_prefix(sock, timeout, None)
    n = parse_length(prefix, limits.max_reply_bytes, "reply")
    return parse_reply(decode_json(recv_exact(sock, n, deadline, "reply"), "reply"))


def rounded(values: Sequence[float], digits: int = 4) -> tuple[float, ...]:
    """Round for the wire: 1e-4 deg is far below servo resolution and halves JSON size."""
    return tuple(round(float(v), digits) for v in values)
