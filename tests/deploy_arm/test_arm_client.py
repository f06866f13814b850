"""The Pi client: watchdog, clamping, clean shutdown, telemetry, and the closed loop on
loopback with the kinematic echo arm (remote and --local)."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from arm_testlib import ScriptedServer, connect, round_trip

import mjxlab_deploy
from mjxlab_deploy.arm.client import HOLD, HOME, OK, ClientConfig, RemoteBrain, Watchdog, main, run_loop
from mjxlab_deploy.arm.hal import EchoArmHAL
from mjxlab_deploy.arm.protocol import Reply
from mjxlab_deploy.arm.telemetry import COLUMNS, read_rows, summarize

HOME_DEG = np.array([90.0, 90.0, 90.0, 90.0, 90.0])


def test_watchdog_by_hand():
    """home_after 3 s, last good reply at t=10: t=11 hold, t=12.9 hold, t=13 home; a good
    reply at t=14 re-arms it, so t=15 holds again."""
    wd = Watchdog(home_after_s=3.0, now=0.0)
    assert wd.update(True, 10.0) == OK
    assert [wd.update(False, t) for t in (11.0, 12.9, 13.0)] == [HOLD, HOLD, HOME]
    assert wd.update(True, 14.0) == OK and wd.update(False, 15.0) == HOLD


def test_watchdog_holds_then_goes_home_when_the_server_goes_silent(tmp_path):
    good = (100.0, 80.0, 70.0, 60.0, 50.0)
    server = ScriptedServer(lambda obs, n: Reply(obs.frame_id, good) if n < 3 else None)
    arm = EchoArmHAL(image_size=(24, 32))
    cfg = ClientConfig(rate_hz=20, reply_timeout_s=0.1, home_timeout_s=0.35)
    from mjxlab_deploy.arm.telemetry import TelemetryWriter

    try:
        with TelemetryWriter(tmp_path / "t.csv") as tel:
            t0 = time.monotonic()
            result = run_loop(arm, RemoteBrain(*server.address), cfg, tel)
            elapsed = time.monotonic() - t0
    finally:
        server.close()
    statuses = [r["status"] for r in read_rows(tmp_path / "t.csv")]
    assert statuses[:3] == ["ok"] * 3
    assert statuses[-1] == "home" and result.reason == "watchdog_home"
    holds = statuses[3:-1]
    assert holds and set(holds) == {"hold"}
    # during the holds the arm kept the last good pose, then went home (and stayed there)
    cmds = [c.tolist() for c in arm.commands]
    assert cmds[3 : 3 + len(holds)] == [list(good)] * len(holds)
    assert cmds[-2] == HOME_DEG.tolist() and cmds[-1] == HOME_DEG.tolist()
    assert elapsed < 2.0


def test_error_replies_hold_like_silence(tmp_path):
    server = ScriptedServer(lambda obs, n: Reply(obs.frame_id, (95.0,) * 5) if n == 0 else Reply(obs.frame_id, None, error="JPEG could not be decoded"))
    arm = EchoArmHAL(image_size=(24, 32))
    try:
        result = run_loop(arm, RemoteBrain(*server.address), ClientConfig(rate_hz=50, frames=4, home_timeout_s=5.0))
    finally:
        server.close()
    assert result.statuses == {"ok": 1, "error": 3}
    assert [c.tolist() for c in arm.commands[1:4]] == [[95.0] * 5] * 3


def test_actions_are_clamped_to_the_client_servo_limits():
    server = ScriptedServer(lambda obs, n: Reply(obs.frame_id, (500.0, -20.0, 90.0, 90.0, 90.0)))
    arm = EchoArmHAL(limits_deg=[[0, 180]] * 5, image_size=(24, 32))
    cfg = ClientConfig(rate_hz=50, frames=2, limits_deg=np.array([[10.0, 170.0]] * 5))
    try:
        run_loop(arm, RemoteBrain(*server.address), cfg)
    finally:
        server.close()
    assert arm.commands[0].tolist() == [170.0, 10.0, 90.0, 90.0, 90.0]


def test_closed_loop_on_loopback_writes_telemetry(server_factory, tmp_path):
    server, _ = server_factory()
    arm = EchoArmHAL(image_size=(48, 64))
    from mjxlab_deploy.arm.telemetry import TelemetryWriter

    n = 15
    with TelemetryWriter(tmp_path / "loop.csv") as tel:
        result = run_loop(arm, RemoteBrain(*server.address), ClientConfig(rate_hz=50, frames=n), tel)
    rows = read_rows(tmp_path / "loop.csv")
    assert result.frames == n and result.reason == "frames" and result.statuses == {"ok": n}
    assert len(rows) == n and list(rows[0]) == list(COLUMNS)
    # the tiny policy drifts joint 0 upward: the closed loop must climb every frame
    j0 = [float(r["cmd_0"]) for r in rows]
    assert all(b > a for a, b in zip(j0, j0[1:])) and j0[-1] <= 180.0
    stats = summarize(rows)
    for stage in ("capture_ms", "encode_ms", "send_ms", "transfer_ms", "decode_ms", "inference_ms", "reply_ms", "actuation_ms", "total_ms"):
        assert stage in stats and stats[stage]["p50"] >= 0.0
    assert stats["total_ms"]["p50"] >= stats["inference_ms"]["p50"]
    assert arm.commands[-1].tolist() == HOME_DEG.tolist()  # shutdown: safe pose


def test_stop_event_ends_the_loop_at_the_safe_pose(server_factory):
    server, _ = server_factory()
    arm = EchoArmHAL(image_size=(24, 32))
    stop = threading.Event()
    out: dict[str, object] = {}
    t = threading.Thread(target=lambda: out.setdefault("r", run_loop(arm, RemoteBrain(*server.address), ClientConfig(rate_hz=50), stop=stop)))
    t.start()
    time.sleep(0.2)
    stop.set()
    t.join(3.0)
    assert out["r"].reason == "stopped" and out["r"].frames > 0
    assert arm.commands[-1].tolist() == HOME_DEG.tolist()


def test_cli_local_mode_runs_without_a_server(tiny_model, tmp_path):
    csv = tmp_path / "local.csv"
    rc = main(["--local", str(tiny_model), "--hal", "sim", "--image-size", "48x64", "--frames", "5", "--rate", "50", "--telemetry", str(csv)])
    rows = read_rows(csv)
    assert rc == 0 and [r["status"] for r in rows] == ["ok"] * 5
    assert all(float(r["send_ms"]) == 0.0 for r in rows) and all(float(r["inference_ms"]) > 0 for r in rows)


def test_cli_remote_mode(server_factory, tmp_path):
    server, _ = server_factory()
    host, port = server.address
    csv = tmp_path / "remote.csv"
    rc = main(["--server", f"{host}:{port}", "--image-size", "48x64", "--frames", "4", "--rate", "50", "--telemetry", str(csv)])
    assert rc == 0 and len(read_rows(csv)) == 4


def test_cli_exits_3_when_no_server_ever_answers(tmp_path):
    with connect_refused_port() as port:
        rc = main(["--server", f"127.0.0.1:{port}", "--image-size", "24x32", "--rate", "20",
                   "--reply-timeout", "0.05", "--home-timeout", "0.2", "--telemetry", str(tmp_path / "x.csv")])
    rows = read_rows(tmp_path / "x.csv")
    assert rc == 3 and rows[-1]["status"] == "home" and {r["status"] for r in rows[:-1]} <= {"hold"}


class connect_refused_port:
    """A loopback port with nothing listening (bound, then released)."""

    def __enter__(self) -> int:
        import socket

        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        self.port = s.getsockname()[1]
        s.close()
        return self.port

    def __exit__(self, *exc: object) -> None:
        pass


def _env() -> dict[str, str]:
    env = dict(os.environ)
    src = str(Path(mjxlab_deploy.__file__).resolve().parents[1])
    env["PYTHONPATH"] = src + os.pathsep + env.get("PYTHONPATH", "")
    return env


def test_sigterm_moves_servos_to_safe_pose_and_exits_cleanly(tiny_model, tmp_path):
    csv = tmp_path / "sig.csv"
    proc = subprocess.Popen(
        [sys.executable, "-m", "mjxlab_deploy.arm.client", "--local", str(tiny_model), "--image-size", "24x32",
         "--rate", "20", "--telemetry", str(csv)],
        env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and (not csv.exists() or len(read_rows(csv)) < 3):
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=10)
    finally:
        proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, err  # stopped by a signal, cleanly
    assert "shutdown: servos to safe pose [90.0, 90.0, 90.0, 90.0, 90.0]" in err
    assert "Traceback" not in err


def test_server_cli_serves_and_stops_on_sigterm(tiny_model, jpeg):
    proc = subprocess.Popen(
        [sys.executable, "-m", "mjxlab_deploy.arm.server", str(tiny_model), "--port", "0", "--threads", "1"],
        env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        line = proc.stdout.readline()
        assert line.startswith("listening on 127.0.0.1:"), line
        port = int(line.strip().rsplit(":", 1)[1])
        with connect(("127.0.0.1", port)) as sock:
            assert round_trip(sock, jpeg, 0).ok
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=10)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert "shutting down" in err


def test_server_cli_refuses_a_bad_model_by_name(tmp_path):
    from arm_testlib import make_tiny_act, tiny_act_props

    from mjxlab_deploy.arm.server import main as server_main

    bad = make_tiny_act(tmp_path / "bad.onnx", props=tiny_act_props(control_hz=None))
    assert server_main([str(bad), "--port", "0"]) == 2


def _arm_from(argv: list[str]):
    from mjxlab_deploy.arm.client import build_parser, make_arm

    return make_arm(build_parser().parse_args(argv), np.array([[0.0, 180.0]] * 5), HOME_DEG)


def test_sim_factory_gets_its_sim_options_as_json_or_text():
    """What `--sim-factory mjxlab.tasks.arm.sim_hal:make --sim-option height=48` relies on."""
    from mjxlab_deploy.sim_options import parse_sim_options

    arm = _arm_from(["--sim-factory", "arm_testlib:echo_arm_factory", "--sim-option", "height=20",
                     "--sim-option", "width=30", "--sim-option", "start_deg=[80, 81, 82, 83, 84]"])
    assert (arm.height, arm.width) == (20, 30) and arm.joint_state().tolist() == [80, 81, 82, 83, 84]
    assert parse_sim_options(["a=1.5", "b=true", "c=/tmp/x.npz", "d="]) == {"a": 1.5, "b": True, "c": "/tmp/x.npz", "d": ""}


def test_bad_sim_factory_or_option_is_named(caplog):
    cases = {
        "package.module:function": ["--sim-factory", "arm_testlib"],
        "cannot import 'no_such_module_xyz'": ["--sim-factory", "no_such_module_xyz:make"],
        "no callable 'nothing_here'": ["--sim-factory", "arm_testlib:nothing_here"],
        "KEY=VALUE": ["--sim-factory", "arm_testlib:echo_arm_factory", "--sim-option", "height"],
        "needs --sim-factory": ["--sim-option", "height=3"],
    }
    for message, argv in cases.items():
        with pytest.raises(ValueError, match=message):
            _arm_from(argv)
    # the CLI turns them (and a factory refusing its options) into a usage error that names them
    assert main(["--sim-factory", "arm_testlib:nothing_here", "--frames", "1"]) == 2
    assert main(["--sim-factory", "arm_testlib:echo_arm_factory", "--sim-option", "depth=3", "--frames", "1"]) == 2
    assert "no callable 'nothing_here'" in caplog.text and "unexpected keyword argument 'depth'" in caplog.text


def test_reply_ms_is_measured_not_clamped_when_the_server_overlaps_the_send():
    """A 40 KB frame on a slow link: the server's first byte arrives 2 ms into a 50 ms sendall,
    so its span (transfer 45 ms + server 10 ms) overlaps the send. The reply took 3 ms on the
    wire; ``wait_ms - server`` would have said max(0, 10 - 55) = 0."""
    from mjxlab_deploy.arm.client import BrainResult, reply_ms

    reply = Reply(0, (90.0,) * 5, timing={"transfer_ms": 45.0, "server_ms": 10.0})
    res = BrainResult(reply, encode_ms=0.1, send_ms=50.0, wait_ms=10.0, round_trip_ms=60.0)
    assert reply_ms(res) == pytest.approx(5.0)  # 2 ms first byte + 3 ms reply
    assert reply_ms(BrainResult(Reply(0, (90.0,) * 5, timing={"inference_ms": 3.0}), wait_ms=3.0)) == 0.0  # local: no wire


def test_loopback_breakdown_adds_up_and_reply_is_never_a_false_zero(server_factory, tmp_path):
    server, _ = server_factory()
    from mjxlab_deploy.arm.telemetry import TelemetryWriter

    with TelemetryWriter(tmp_path / "loop.csv") as tel:
        run_loop(EchoArmHAL(image_size=(48, 64)), RemoteBrain(*server.address), ClientConfig(rate_hz=50, frames=10), tel)
    rows = read_rows(tmp_path / "loop.csv")
    stages = ("capture_ms", "encode_ms", "transfer_ms", "decode_ms", "inference_ms", "ensemble_ms", "reply_ms", "actuation_ms")
    for r in rows:
        assert float(r["reply_ms"]) > 0.0
        # the stages do not overlap, so they cannot add up to more than the frame took
        assert sum(float(r[k]) for k in stages) <= float(r["total_ms"]) + 0.01


def test_client_warns_about_a_rate_mismatch_in_server_mode_too(server_factory, tiny_model, caplog):
    """The tiny model says it was trained at 6 Hz; the loops run at 5 Hz."""
    server, _ = server_factory()
    with caplog.at_level(logging.WARNING, logger="mjxlab_deploy.arm.client"):
        run_loop(EchoArmHAL(image_size=(24, 32)), RemoteBrain(*server.address), ClientConfig(rate_hz=5, frames=2, realtime=False))
    assert "model trained at 6 Hz, running at 5 Hz" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="mjxlab_deploy.arm.client"):
        assert main(["--local", str(tiny_model), "--image-size", "24x32", "--frames", "2", "--rate", "5", "--no-realtime"]) == 0
    assert "model trained at 6 Hz, running at 5 Hz" in caplog.text


class _SlowBrain:
    """Answers every frame after ``delays_s[n]`` seconds."""

    def __init__(self, delays_s: list[float]) -> None:
        self.delays_s, self.n = delays_s, 0

    def request(self, obs, timeout):
        from mjxlab_deploy.arm.client import BrainResult

        time.sleep(self.delays_s[min(self.n, len(self.delays_s) - 1)])
        self.n += 1
        return BrainResult(Reply(obs.frame_id, (90.0,) * 5))

    def close(self) -> None:
        pass


def test_loop_keeps_its_rate_on_absolute_deadlines_and_does_not_burst_after_a_late_frame(tmp_path):
    from mjxlab_deploy.arm.telemetry import TelemetryWriter

    period = 0.05
    delays = [0.005, 0.03] * 5 + [0.08] + [0.01] * 9  # frame 10 overruns the 50 ms period
    with TelemetryWriter(tmp_path / "t.csv") as tel:
        run_loop(EchoArmHAL(image_size=(24, 32)), _SlowBrain(delays), ClientConfig(rate_hz=1 / period, frames=20), tel)
    rows = read_rows(tmp_path / "t.csv")
    starts = np.array([float(r["wall_time"]) - float(r["total_ms"]) / 1e3 for r in rows])  # stamped when a frame ends
    # frames 1-9 took 5 or 30 ms: they still start a period apart, on the schedule
    # (frame 0 is left out: its capture pays for importing pillow)
    assert starts[9] - starts[1] == pytest.approx(8 * period, abs=0.005)
    assert starts[11] - starts[10] > 0.075  # the late frame held the next one up ...
    assert starts[11] - starts[10] < 0.1  # ... which then started at once
    # and from there the period again, not a burst of frames to catch up
    assert starts[19] - starts[11] == pytest.approx(8 * period, abs=0.005)
    assert np.all(np.diff(starts[11:]) > period / 2)


def test_wait_until_never_returns_before_its_deadline_and_a_stop_ends_it():
    from mjxlab_deploy.arm.client import wait_until

    stop = threading.Event()
    for wait_s in (0.0, 0.001, 0.004, 0.02):  # inside and beyond the spin window
        deadline = time.perf_counter() + wait_s
        assert wait_until(deadline, stop)
        assert time.perf_counter() >= deadline
    threading.Timer(0.05, stop.set).start()
    t0 = time.perf_counter()
    assert not wait_until(t0 + 30.0, stop)
    assert time.perf_counter() - t0 < 5.0  # the stop, not the 30 s deadline, ended it
