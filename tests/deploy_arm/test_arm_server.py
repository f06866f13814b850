"""The inference server: correct replies, per-client ensembling, and survival of every kind
of malformed or hostile client while a well-behaved one keeps being served."""

from __future__ import annotations

import json
import socket
import struct
import threading
import time
import tracemalloc

import numpy as np
import pytest
from arm_testlib import CHUNK, connect, make_jpeg, round_trip, trickle, wait_until
from hypothesis import HealthCheck, given, settings, strategies as st

from mjxlab_deploy.arm import protocol as P
from mjxlab_deploy.arm.protocol import Observation


class GoodClient(threading.Thread):
    """A well-behaved arm sending frames back to back on one connection."""

    def __init__(self, address, jpeg: bytes) -> None:
        super().__init__(daemon=True)
        self.address, self.jpeg = address, jpeg
        self.ok = 0
        self.errors: list[str] = []
        self.worst_s = 0.0
        self.stop_event = threading.Event()

    def run(self) -> None:
        try:
            with connect(self.address) as sock:
                fid = 0
                while not self.stop_event.is_set():
                    t0 = time.monotonic()
                    reply = round_trip(sock, self.jpeg, fid)
                    self.worst_s = max(self.worst_s, time.monotonic() - t0)
                    if reply.ok and reply.frame_id == fid:
                        self.ok += 1
                    else:
                        self.errors.append(str(reply.error))
                    fid += 1
                    time.sleep(0.005)
        except Exception as e:  # any failure of the good client fails the test
            self.errors.append(repr(e))

    def wait_served(self, more_than: int, timeout: float = 3.0) -> int:
        """Block until this client has had more than ``more_than`` good replies."""
        assert wait_until(lambda: self.ok > more_than or bool(self.errors), timeout), "good client starved"
        return self.ok

    def finish(self) -> "GoodClient":
        self.stop_event.set()
        self.join(3.0)
        return self


def test_reply_carries_ensembled_action_chunk_and_timing(server_factory, jpeg):
    server, _ = server_factory()
    with connect(server.address) as sock:
        r0 = round_trip(sock, jpeg, 0, state=(90.0,) * 5)
        r1 = round_trip(sock, jpeg, 1, state=(91.0,) * 5)
    assert r0.ok and r0.frame_id == 0
    assert r0.action[0] == pytest.approx(91.0, abs=1e-3)  # first chunk's step 0: state + 1
    assert len(r0.chunk) == CHUNK
    # step 1: chunk 0 at index 1 (92, oldest, w 1) and chunk 1 at index 0 (92, w 0.99) -> 92
    assert r1.action[0] == pytest.approx(92.0, abs=1e-3)
    assert r1.action[1] == pytest.approx((90.0 + 91.0 * np.exp(-0.01)) / (1 + np.exp(-0.01)), abs=1e-3)
    for key in ("decode_ms", "inference_ms", "ensemble_ms", "transfer_ms", "server_ms"):
        assert r1.timing[key] >= 0.0


def test_each_client_has_its_own_ensembler(server_factory, jpeg):
    server, _ = server_factory()
    with connect(server.address) as a, connect(server.address) as b:
        for fid in range(3):
            round_trip(a, jpeg, fid, state=(10.0,) * 5)
        first_b = round_trip(b, jpeg, 0, state=(90.0,) * 5)
    assert first_b.action[1] == pytest.approx(90.0, abs=1e-3)  # no trace of client a's 10s


def test_reconnect_starts_a_fresh_session(server_factory, jpeg):
    server, _ = server_factory()
    with connect(server.address) as a:
        for fid in range(3):
            round_trip(a, jpeg, fid, state=(10.0,) * 5)
    with connect(server.address) as a:
        assert round_trip(a, jpeg, 0, state=(90.0,) * 5).action[1] == pytest.approx(90.0, abs=1e-3)


def test_actions_are_clamped_to_the_models_joint_limits(server_factory, jpeg):
    server, _ = server_factory()
    with connect(server.address) as sock:
        reply = round_trip(sock, jpeg, 0, state=(179.9, 0.0, 0.0, 0.0, 0.0))
    assert reply.action[0] == 180.0  # 179.9 + 1 clamped to the metadata limit


def _header(**fields) -> bytes:
    h = {"state": [90.0] * 5, "jpeg_size": 6, "timestamp": 1.0, "frame_id": 0}
    h.update(fields)
    return P.frame(json.dumps({k: v for k, v in h.items() if v is not None}).encode())


JPEG6 = P.SOI + b"ab" + P.EOI
MALFORMED = [
    ("truncated prefix", b"\x00\x00", "truncated length prefix"),
    ("absurd length", b"\xff\xff\xff\xff", "absurd header length"),
    ("invalid JSON", P.frame(b"{oops"), "invalid JSON"),
    ("missing field", _header(jpeg_size=None) + JPEG6, "missing field 'jpeg_size'"),
    ("JPEG shorter than declared", _header(jpeg_size=5000) + JPEG6, "JPEG size mismatch"),
    ("JPEG longer than declared", _header(jpeg_size=5) + JPEG6 + b"\x00" * 20, "JPEG size mismatch"),
    ("absurd jpeg_size", _header(jpeg_size=2**40), "absurd jpeg_size"),
]


@pytest.mark.parametrize("payload,reason", [m[1:] for m in MALFORMED], ids=[m[0] for m in MALFORMED])
def test_malformed_input_is_logged_and_only_costs_its_own_session(server_factory, jpeg, payload, reason):
    server, records = server_factory()
    good = GoodClient(server.address, jpeg)
    good.start()
    before = good.wait_served(0)
    with connect(server.address) as bad:
        bad.sendall(payload)
        bad.shutdown(socket.SHUT_WR)  # the peer goes away mid-message
        logged = records.wait_for(lambda m: reason in m)
        answer = bad.recv(4096)
    assert "dropped" in logged
    if answer:  # the server says why before closing
        err, _ = P.decode_reply(answer)
        assert reason in err.error and not err.ok
    good.wait_served(before)  # still served after the bad session
    good.finish()
    assert good.errors == []
    assert server.alive
    assert wait_until(lambda: server.active_sessions == 0)


def test_undecodable_jpeg_gets_an_error_reply_and_the_session_goes_on(server_factory, jpeg):
    server, records = server_factory()
    with connect(server.address) as sock:
        broken = P.SOI + b"\x00garbage-not-entropy-coded" + P.EOI
        reply = round_trip(sock, broken, 0)
        assert not reply.ok and "JPEG could not be decoded" in reply.error and reply.frame_id == 0
        assert round_trip(sock, jpeg, 1).ok  # same connection, next frame fine
    records.wait_for(lambda m: "JPEG could not be decoded" in m)


@pytest.fixture(scope="module")
def shared_server(request):
    """One server for the property test (hypothesis reuses it across examples)."""
    from arm_testlib import Records

    from mjxlab_deploy.arm.policy_runner import ArmPolicy
    from mjxlab_deploy.arm.server import ArmServer, ServerConfig

    import logging

    model = request.getfixturevalue("tiny_model")
    server = ArmServer(ArmPolicy(str(model), threads=1), ServerConfig(port=0, message_timeout_s=0.5, idle_timeout_s=0.5))
    records = Records()
    logger = logging.getLogger("mjxlab_deploy.arm.server")
    logger.setLevel(logging.DEBUG)
    logger.addHandler(records)
    server.start()
    yield server, records
    server.stop()
    logger.removeHandler(records)


JPEG = make_jpeg()
garbage = st.one_of(
    st.binary(max_size=200),
    st.binary(min_size=1, max_size=3),  # truncated prefix
    st.integers(2**20, 2**32 - 1).map(lambda n: struct.pack(">I", n)),  # absurd length
    st.binary(max_size=100).map(P.frame),  # framed junk (invalid JSON)
    st.integers(7, 10_000).map(lambda n: _header(jpeg_size=n) + JPEG6),  # size mismatch
)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(payload=garbage)
def test_garbage_never_crashes_and_is_always_explained(shared_server, payload):
    server, records = shared_server
    good = GoodClient(server.address, JPEG)
    good.start()
    before = good.wait_served(0)
    with connect(server.address) as bad:
        port = bad.getsockname()[1]
        bad.sendall(payload)
        bad.shutdown(socket.SHUT_WR)
        bad.settimeout(3.0)
        try:
            while bad.recv(4096):  # the server ends the session
                pass
        except ConnectionResetError:
            pass  # also a way to end it
    records.wait_for(lambda m: f":{port} " in m and ("dropped" in m or "closed" in m))
    good.wait_served(before)
    good.finish()
    assert good.errors == []
    assert server.alive


def test_slow_client_does_not_block_another(server_factory, jpeg):
    server, records = server_factory(message_timeout_s=1.0)
    slow = connect(server.address)
    slow.sendall(_header()[:10])  # half a header, then nothing
    with connect(server.address) as fast:
        t0 = time.monotonic()
        replies = [round_trip(fast, jpeg, i) for i in range(10)]
        elapsed = time.monotonic() - t0
    assert all(r.ok for r in replies)
    assert elapsed < 0.8  # done while the slow client still holds its session
    assert server.active_sessions >= 1
    records.wait_for(lambda m: "timeout reading header" in m, timeout=3.0)
    slow.close()
    assert wait_until(lambda: server.active_sessions == 0)


def test_trickling_client_is_cut_off_at_the_message_deadline(server_factory):
    """Slow-loris: a byte every 50 ms keeps a naive per-read timeout happy forever."""
    server, records = server_factory(message_timeout_s=0.4)
    data = P.encode_observation(Observation((90.0,) * 5, make_jpeg(), 0.0, 0))
    t0 = time.monotonic()
    with connect(server.address) as sock:
        trickle(sock, data[:100], 0.05)  # until the server hangs up on us
        records.wait_for(lambda m: "timeout reading" in m, timeout=3.0)
    assert time.monotonic() - t0 < 3.0


def test_idle_and_vanished_clients_are_dropped(server_factory):
    server, records = server_factory(first_message_timeout_s=0.3, message_timeout_s=0.3)
    idle = connect(server.address)  # connects and never speaks
    vanished = connect(server.address)
    vanished.sendall(_header()[:8])
    vanished.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    vanished.close()  # RST, as when a Pi loses power mid-frame
    records.wait_for(lambda m: "idle" in m)
    records.wait_for(lambda m: "connection lost" in m or "truncated" in m or "timeout" in m)
    assert wait_until(lambda: server.active_sessions == 0)
    idle.close()
    assert server.alive


def test_absurd_length_is_never_allocated(server_factory):
    server, records = server_factory()
    tracemalloc.start()
    try:
        with connect(server.address) as bad:
            bad.sendall(b"\xff\xff\xff\xf0" + b"{" * 100)
            records.wait_for(lambda m: "absurd header length" in m)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 8 * 2**20  # a 4 GB buffer would show here (or kill the process)


def test_server_threads_do_not_leak(server_factory, jpeg):
    server, _ = server_factory(message_timeout_s=0.3)
    before = threading.active_count()
    for i in range(30):
        with connect(server.address) as s:
            s.sendall(b"\x00\x00\x00\x10{bad" if i % 2 else b"")
    assert wait_until(lambda: server.active_sessions == 0)
    assert wait_until(lambda: threading.active_count() <= before)
    with connect(server.address) as s:
        assert round_trip(s, jpeg, 0).ok
