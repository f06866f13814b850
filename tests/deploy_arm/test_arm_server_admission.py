"""Who gets a session: silent and slow connections cannot lock the arm out, a full server says
why, and in single-controller mode only the newest client drives the arm."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
from arm_testlib import (
    SilentSockets,
    connect,
    fuzzed_frames,
    make_jpeg,
    process_rss_mib,
    read_to_end,
    round_trip,
    send_fuzzed,
    server_error,
    trickle,
    wait_until,
)

import mjxlab_deploy
from mjxlab_deploy.arm import protocol as P
from mjxlab_deploy.arm.client import ClientConfig, RemoteBrain, run_loop
from mjxlab_deploy.arm.hal import EchoArmHAL
from mjxlab_deploy.arm.protocol import Observation
from mjxlab_deploy.arm.server import ServerConfig
from mjxlab_deploy.arm.telemetry import TelemetryWriter, achieved_rate_hz, read_rows

PERIOD_S = 0.2  # the seed's 5 Hz


def test_a_silent_connection_is_dropped_at_the_first_message_deadline(server_factory):
    server, records = server_factory(first_message_timeout_s=0.3, idle_timeout_s=30.0)
    t0 = time.monotonic()
    with connect(server.address) as silent:
        said = server_error(read_to_end(silent))
    elapsed = time.monotonic() - t0
    assert 0.25 < elapsed < 1.0  # the 0.3 s deadline, not the 30 s idle timeout
    assert said and said.startswith("timeout")
    records.wait_for(lambda m: "before completing a first message" in m)


def test_the_first_message_deadline_also_bounds_a_slow_first_message(server_factory):
    """A trickling newcomer is cut off at connect + first_message_timeout, not at first byte +
    message_timeout."""
    server, records = server_factory(first_message_timeout_s=0.5, message_timeout_s=5.0)
    data = P.encode_observation(Observation((90.0,) * 5, make_jpeg(), 0.0, 0))
    t0 = time.monotonic()
    with connect(server.address) as slow:
        trickle(slow, data[:200], 0.02)
        records.wait_for(lambda m: "timeout reading" in m and "before completing a first message" in m)
    assert time.monotonic() - t0 < 2.0


def test_a_session_that_has_spoken_keeps_the_longer_idle_timeout(server_factory, jpeg):
    server, records = server_factory(first_message_timeout_s=0.3, idle_timeout_s=0.8)
    with connect(server.address) as sock:
        assert round_trip(sock, jpeg, 0).ok
        time.sleep(0.5)  # past the first-message deadline: no longer applies
        assert round_trip(sock, jpeg, 1).ok
        t0 = time.monotonic()
        said = server_error(read_to_end(sock))
    assert 0.7 < time.monotonic() - t0 < 1.6
    assert said and "idle" in said


def test_silent_and_slow_connections_cannot_lock_out_a_valid_client(server_factory, jpeg):
    """Issue #16: max_clients silent connections plus a slow sender, then the arm: it is
    answered within the first-message deadline plus one control period, and keeps being served."""
    cfg = ServerConfig()  # the production timeouts: 2 s for a first message, 30 s idle, 8 clients
    server, records = server_factory()
    silent = SilentSockets(server.address, cfg.max_clients, reopen_dropped=False)
    silent.start()
    assert silent.ready.wait(3.0) and wait_until(lambda: server.active_sessions == cfg.max_clients)
    slow = connect(server.address)
    slow_stop = threading.Event()

    data = P.encode_observation(Observation((90.0,) * 5, jpeg, 0.0, 0))
    trickler = threading.Thread(target=trickle, args=(slow, data, 0.1, slow_stop), daemon=True)
    trickler.start()
    try:
        t0 = time.monotonic()
        with connect(server.address) as arm:
            first = round_trip(arm, jpeg, 0)
            answered_s = time.monotonic() - t0
            later = [round_trip(arm, jpeg, i) for i in range(1, 6)]
        assert first.ok and first.frame_id == 0
        assert answered_s < cfg.first_message_timeout_s + PERIOD_S
        assert all(r.ok for r in later)
        assert server.stats["evicted"] >= 2  # the slow sender's and the arm's places
        messages = records.messages()
        assert any("evicted: server full (8 sessions)" in m and "had completed no message" in m for m in messages)
    finally:
        slow_stop.set()
        trickler.join(2.0)
        slow.close()
        silent.finish()
    assert server.alive


def test_evicted_connection_is_told_why(server_factory, jpeg):
    server, _ = server_factory(max_clients=1)
    with connect(server.address) as squatter:
        assert wait_until(lambda: server.active_sessions == 1)
        with connect(server.address) as arm:
            assert round_trip(arm, jpeg, 0).ok
            said = server_error(read_to_end(squatter))
    assert said and said.startswith("evicted: server full (1 sessions)")


def test_a_server_full_of_serving_sessions_tells_the_newcomer_and_the_client_logs_it(server_factory, jpeg, caplog):
    server, records = server_factory(max_clients=2)
    a, b = connect(server.address), connect(server.address)
    try:
        assert round_trip(a, jpeg, 0).ok and round_trip(b, jpeg, 0).ok  # both serving: not evictable
        brain = RemoteBrain(*server.address)
        with caplog.at_level(logging.WARNING, logger="mjxlab_deploy.arm.client"):
            result = brain.request(Observation((90.0,) * 5, jpeg, time.time(), 0), timeout=2.0)
        brain.close()
        assert result.reply is not None and not result.reply.ok
        assert result.reply.error.startswith("server full: 2 sessions")
        assert "server full: 2 sessions" in caplog.text
        records.wait_for(lambda m: "rejected: server full: 2 sessions" in m)
        assert round_trip(a, jpeg, 1).ok and round_trip(b, jpeg, 1).ok
    finally:
        a.close(), b.close()


def test_reconnecting_silent_sockets_never_cost_the_valid_client_its_rate(server_factory, tmp_path):
    """Issue #16's exploit for 30 s: max_clients silent sockets, each reopened just inside the
    first-message deadline and as soon as the server drops it, against the arm at 5 Hz."""
    cfg = ServerConfig()
    server, _ = server_factory()
    silent = SilentSockets(server.address, cfg.max_clients, reconnect_s=cfg.first_message_timeout_s - 0.1)
    silent.start()
    assert silent.ready.wait(3.0)
    frames = 150  # 30 s at 5 Hz
    csv = tmp_path / "arm.csv"
    try:
        with TelemetryWriter(csv) as tel:
            result = run_loop(EchoArmHAL(image_size=(48, 64)), RemoteBrain(*server.address),
                              ClientConfig(rate_hz=1 / PERIOD_S, frames=frames), tel)
    finally:
        silent.finish()
    rows = read_rows(csv)
    totals = np.array([float(r["total_ms"]) for r in rows])
    print(f"\n{silent.connections} silent connections, {server.stats['evicted']} evicted; the arm: {result.statuses}, "
          f"{achieved_rate_hz(rows):.4f} Hz, worst frame {totals.max():.1f} ms")
    assert result.statuses == {"ok": frames}
    # 5 Hz to within the timer's wake-up jitter: the loop sleeps to absolute deadlines
    assert achieved_rate_hz(rows) >= 4.995
    assert totals.max() < PERIOD_S * 1e3  # no frame's work spilled into the next period
    assert silent.connections > 8 + 30 / cfg.first_message_timeout_s  # the attack ran all along
    assert server.stats["evicted"] > 0 and server.alive


# ----------------------------------------------------------------------------- single controller


def test_single_controller_the_newest_client_drives_the_arm(server_factory, jpeg):
    server, records = server_factory(single_controller=True)
    with connect(server.address) as a:
        for fid in range(3):
            assert round_trip(a, jpeg, fid, state=(10.0,) * 5).ok
        assert server.controller is not None
        with connect(server.address) as b:
            assert round_trip(b, jpeg, 0).ok  # the newest client takes the arm
            refused = round_trip(a, jpeg, 3, state=(10.0,) * 5)
            assert not refused.ok and refused.frame_id == 3
            assert "single-controller mode" in refused.error and "took the arm" in refused.error
            assert round_trip(b, jpeg, 1).ok
            records.wait_for(lambda m: "takes the arm from" in m)
        assert wait_until(lambda: server.controller is None)  # b left: nobody drives the arm
        regained = round_trip(a, jpeg, 4, state=(90.0,) * 5)
    assert regained.ok
    assert regained.action[1] == pytest.approx(90.0, abs=1e-3)  # a fresh ensembler: no trace of the 10s


def test_without_single_controller_every_client_is_served(server_factory, jpeg):
    server, _ = server_factory()
    with connect(server.address) as a, connect(server.address) as b:
        assert all(round_trip(s, jpeg, i).ok for i in range(3) for s in (a, b))
    assert server.controller is None


def test_single_controller_lets_a_full_server_evict_a_client_that_lost_the_arm(server_factory, jpeg):
    server, _ = server_factory(single_controller=True, max_clients=2)
    with connect(server.address) as old, connect(server.address) as new:
        assert round_trip(old, jpeg, 0).ok and round_trip(new, jpeg, 0).ok  # new took the arm
        with connect(server.address) as newest:
            assert round_trip(newest, jpeg, 0).ok  # old's place
            said = server_error(read_to_end(old))
    assert said and "no longer drives the arm" in said


@pytest.mark.parametrize("field,value", [("first_message_timeout_s", 0.0), ("idle_timeout_s", -1.0), ("max_clients", 0)])
def test_bad_server_config_is_named(field, value):
    with pytest.raises(ValueError, match=field):
        ServerConfig(**{field: value})


# ----------------------------------------------------------------------------- memory under fuzzing


def _env() -> dict[str, str]:
    src = str(Path(mjxlab_deploy.__file__).resolve().parents[1])
    return {**os.environ, "PYTHONPATH": src + os.pathsep + os.environ.get("PYTHONPATH", "")}


def test_server_memory_stays_flat_over_10000_fuzzed_frames(tiny_model, jpeg):
    proc = subprocess.Popen(
        [sys.executable, "-m", "mjxlab_deploy.arm.server", str(tiny_model), "--port", "0", "--threads", "1",
         "--log-level", "ERROR"],
        env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        line = proc.stdout.readline()
        assert line.startswith("listening on 127.0.0.1:"), line
        address = ("127.0.0.1", int(line.strip().rsplit(":", 1)[1]))
        with ThreadPoolExecutor(4) as pool:
            list(pool.map(lambda f: send_fuzzed(address, f[1]), fuzzed_frames(jpeg, 1000, seed=1)))  # warm-up
            before = process_rss_mib(proc.pid)
            list(pool.map(lambda f: send_fuzzed(address, f[1]), fuzzed_frames(jpeg, 10_000, seed=2)))
        after = process_rss_mib(proc.pid)
        print(f"\nserver RSS over 10,000 fuzzed frames: {before:.1f} MiB before, {after:.1f} MiB after")
        with connect(address) as sock:
            assert round_trip(sock, jpeg, 0).ok  # and it still serves
        assert proc.poll() is None
        assert after - before < 4.0, f"RSS grew from {before:.1f} to {after:.1f} MiB"
    finally:
        proc.terminate()
        proc.communicate(timeout=10)
