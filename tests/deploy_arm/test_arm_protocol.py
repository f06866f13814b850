"""The wire protocol: exact framing, round trips, and every malformed input named."""

from __future__ import annotations

import json
import socket
import struct
import threading
import time

import pytest
from arm_testlib import trickle
from hypothesis import given, settings, strategies as st

from mjxlab_deploy.arm import protocol as P
from mjxlab_deploy.arm.protocol import Limits, Observation, ProtocolError, Reply

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
jpeg_like = st.binary(max_size=2000).map(lambda b: P.SOI + b + P.EOI)
observations = st.builds(
    Observation,
    state=st.tuples(finite, finite, finite, finite, finite),
    jpeg=jpeg_like,
    timestamp=finite,
    frame_id=st.integers(0, 2**63 - 1),
)
action = st.tuples(finite, finite, finite, finite, finite)


def test_wire_format_is_the_seeds():
    """4-byte big-endian length, JSON header with jpeg_size, then the raw JPEG bytes."""
    jpeg = P.SOI + b"pixels" + P.EOI
    data = P.encode_observation(Observation((1.0, 2.0, 3.0, 4.0, 5.0), jpeg, 12.5, 7))
    (n,) = struct.unpack(">I", data[:4])
    header = json.loads(data[4 : 4 + n])
    assert header == {"state": [1.0, 2.0, 3.0, 4.0, 5.0], "jpeg_size": len(jpeg), "timestamp": 12.5, "frame_id": 7}
    assert data[4 + n :] == jpeg  # raw, not base64


@settings(max_examples=60, deadline=None)
@given(observations)
def test_observation_round_trip(obs):
    data = P.encode_observation(obs)
    decoded, consumed = P.decode_observation(data + b"next message")
    assert decoded == obs
    assert consumed == len(data)


@settings(max_examples=60, deadline=None)
@given(
    st.integers(0, 2**31),
    action,
    st.lists(action, min_size=1, max_size=10),
    st.dictionaries(st.sampled_from(["decode_ms", "inference_ms", "server_ms"]), finite),
)
def test_reply_round_trip(frame_id, act, chunk, timing):
    reply = Reply(frame_id, act, tuple(chunk), timing)
    decoded, consumed = P.decode_reply(P.encode_reply(reply))
    assert decoded == reply and decoded.ok


def test_error_reply_round_trip_is_not_ok():
    decoded, _ = P.decode_reply(P.encode_reply(Reply(3, None, error="JPEG could not be decoded")))
    assert decoded.error == "JPEG could not be decoded" and not decoded.ok and decoded.action is None


@settings(max_examples=150, deadline=None)
@given(st.binary(max_size=300))
def test_arbitrary_bytes_raise_only_protocol_error(data):
    """Whatever arrives, the decoder either decodes or names the problem; nothing else."""
    for decode in (P.decode_observation, P.decode_reply):
        try:
            decode(data)
        except ProtocolError as e:
            assert e.kind in {P.TRUNCATED, P.TOO_LARGE, P.INVALID_JSON, P.MISSING_FIELD, P.BAD_FIELD, P.JPEG_SIZE_MISMATCH}
            assert str(e)


def _header(**fields) -> dict:
    h = {"state": [90.0] * 5, "jpeg_size": 6, "timestamp": 1.0, "frame_id": 0}
    h.update(fields)
    return {k: v for k, v in h.items() if v is not None}


JPEG6 = P.SOI + b"ab" + P.EOI

MALFORMED = [
    ("truncated prefix", b"\x00\x00", P.TRUNCATED, "truncated length prefix"),
    ("absurd length", b"\xff\xff\xff\xff" + b"{}", P.TOO_LARGE, "absurd header length 4294967295"),
    ("invalid JSON", P.frame(b'{"state": [1,2'), P.INVALID_JSON, "invalid JSON"),
    ("not UTF-8", P.frame(b"\xff\xfe{}"), P.INVALID_JSON, "invalid JSON"),
    ("JSON array", P.frame(b"[1,2,3]"), P.INVALID_JSON, "expected an object"),
    ("deep nesting", P.frame(b"[" * 50000), P.INVALID_JSON, "invalid JSON"),
    ("NaN literal", P.frame(b'{"state":[NaN,1,2,3,4],"jpeg_size":6,"timestamp":1,"frame_id":0}') + JPEG6, P.INVALID_JSON, "NaN"),
    ("missing jpeg_size", P.frame(json.dumps(_header(jpeg_size=None)).encode()) + JPEG6, P.MISSING_FIELD, "missing field 'jpeg_size'"),
    ("missing state", P.frame(json.dumps(_header(state=None)).encode()) + JPEG6, P.MISSING_FIELD, "missing field 'state'"),
    ("four joints", P.frame(json.dumps(_header(state=[1, 2, 3, 4])).encode()) + JPEG6, P.BAD_FIELD, "list of 5 numbers"),
    ("bool frame id", P.frame(json.dumps(_header(frame_id=True)).encode()) + JPEG6, P.BAD_FIELD, "'frame_id'"),
    ("absurd jpeg_size", P.frame(json.dumps(_header(jpeg_size=10**12)).encode()), P.TOO_LARGE, "absurd jpeg_size"),
    ("jpeg shorter than declared", P.frame(json.dumps(_header(jpeg_size=100)).encode()) + JPEG6, P.JPEG_SIZE_MISMATCH, "only 6 bytes follow"),
    ("jpeg longer than declared", P.frame(json.dumps(_header(jpeg_size=5)).encode()) + JPEG6, P.JPEG_SIZE_MISMATCH, "EOI"),
    ("payload not a JPEG", P.frame(json.dumps(_header()).encode()) + b"abcdef", P.JPEG_SIZE_MISMATCH, "SOI"),
]


@pytest.mark.parametrize("data,kind,phrase", [m[1:] for m in MALFORMED], ids=[m[0] for m in MALFORMED])
def test_malformed_observation_is_named(data, kind, phrase):
    with pytest.raises(ProtocolError) as e:
        P.decode_observation(data)
    assert e.value.kind == kind
    assert phrase in str(e.value)


def test_limits_are_configurable():
    obs = Observation((0.0,) * 5, P.SOI + b"x" * 100 + P.EOI, 0.0, 0)
    with pytest.raises(ProtocolError, match="absurd jpeg_size 104"):
        P.decode_observation(P.encode_observation(obs), Limits(max_jpeg_bytes=50))
    with pytest.raises(ProtocolError, match="absurd header length"):
        P.decode_observation(P.encode_observation(obs), Limits(max_header_bytes=20))


def test_client_cannot_encode_what_a_server_would_refuse():
    with pytest.raises(ProtocolError, match="finite"):
        P.encode_observation(Observation((float("nan"),) + (0.0,) * 4, JPEG6, 0.0, 0))
    with pytest.raises(ProtocolError, match="SOI"):
        P.encode_observation(Observation((0.0,) * 5, b"not a jpeg", 0.0, 0))


# ----------------------------------------------------------------------------- sockets


def test_socket_round_trip_reports_arrival_times():
    a, b = socket.socketpair()
    with a, b:
        obs = Observation((1.0, 2.0, 3.0, 4.0, 5.0), JPEG6, 3.0, 42)
        P.send_observation(a, obs, 1.0)
        got = P.recv_observation(b, Limits(), 1.0)
        assert got.observation == obs and got.finished >= got.started
        P.send_reply(b, Reply(42, (1.0,) * 5), 1.0)
        assert P.recv_reply(a, Limits(), 1.0).frame_id == 42


def test_clean_close_between_messages_is_not_an_error():
    a, b = socket.socketpair()
    with b:
        a.close()
        with pytest.raises(P.ConnectionClosed):
            P.recv_observation(b, Limits(), 1.0)


def test_close_inside_a_message_is_truncation():
    a, b = socket.socketpair()
    with b:
        a.sendall(b"\x00\x00")
        a.close()
        with pytest.raises(ProtocolError) as e:
            P.recv_observation(b, Limits(), 1.0)
        assert e.value.kind == P.TRUNCATED
        # said once, counting the bytes of the prefix that arrived
        assert str(e.value) == "truncated length prefix: stream ended after 2 of 4 bytes"


def test_slow_length_prefix_names_what_arrived():
    a, b = socket.socketpair()
    with a, b:
        a.sendall(b"\x00")
        with pytest.raises(ProtocolError) as e:
            P.recv_observation(b, Limits(), timeout=0.1)
        assert e.value.kind == P.TIMEOUT
        assert str(e.value) == "timeout reading length prefix: got 1 of 4 bytes"


def test_deadline_caps_the_wait_and_the_message():
    """``deadline`` (a new connection's first-message deadline) ends the wait for a message to
    start and the message itself, whatever the longer timeouts allow."""
    a, b = socket.socketpair()
    with a, b:
        t0 = time.monotonic()
        with pytest.raises(ProtocolError, match="idle") as e:
            P.recv_observation(b, Limits(), timeout=5.0, idle_timeout=5.0, deadline=t0 + 0.1)
        assert e.value.kind == P.TIMEOUT and time.monotonic() - t0 < 0.5
        a.sendall(b"\x00\x00\x00\x10{")  # a message starts, and stalls
        t0 = time.monotonic()
        with pytest.raises(ProtocolError, match="timeout reading header") as e:
            P.recv_observation(b, Limits(), timeout=5.0, idle_timeout=5.0, deadline=t0 + 0.1)
        assert time.monotonic() - t0 < 0.5


def test_reply_carries_the_models_control_rate():
    reply = Reply(1, (90.0,) * 5, control_hz=6.0)
    decoded, _ = P.decode_reply(P.encode_reply(reply))
    assert decoded.control_hz == 6.0
    assert P.decode_reply(P.encode_reply(Reply(1, (90.0,) * 5)))[0].control_hz is None  # optional


def test_close_inside_the_jpeg_is_a_size_mismatch():
    a, b = socket.socketpair()
    with b:
        a.sendall(P.frame(json.dumps(_header(jpeg_size=1000)).encode()) + JPEG6)
        a.close()
        with pytest.raises(ProtocolError, match=r"jpeg_size=1000.*after 6 of 1000") as e:
            P.recv_observation(b, Limits(), 1.0)
        assert e.value.kind == P.JPEG_SIZE_MISMATCH


def test_trickling_peer_hits_the_message_deadline():
    """A slow-loris peer that sends a byte every 50 ms still runs out of time: the deadline
    covers the whole message, not each read."""
    a, b = socket.socketpair()
    stop = threading.Event()
    data = P.encode_observation(Observation((0.0,) * 5, JPEG6, 0.0, 0))
    t = threading.Thread(target=trickle, args=(a, data, 0.05, stop), daemon=True)
    t.start()
    t0 = time.monotonic()
    with pytest.raises(ProtocolError) as e:
        P.recv_observation(b, Limits(), timeout=0.3, idle_timeout=1.0)
    elapsed = time.monotonic() - t0
    stop.set()
    t.join()
    a.close(), b.close()
    assert e.value.kind == P.TIMEOUT and "timeout reading" in str(e.value)
    assert elapsed < 0.3 + 0.05 + 0.3  # idle wait for the first byte + the message deadline


def test_idle_peer_times_out_with_reason():
    a, b = socket.socketpair()
    with a, b:
        with pytest.raises(ProtocolError, match="idle") as e:
            P.recv_observation(b, Limits(), timeout=1.0, idle_timeout=0.05)
        assert e.value.kind == P.TIMEOUT
