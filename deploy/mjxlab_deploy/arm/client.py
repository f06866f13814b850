"""``mjxlab-arm-client``: the Pi side of seed 001's loop, plus local inference and teleop.

Each frame: capture (JPEG + joint state) -> encode -> send -> wait for the reply -> actuate.
Safety first: every command is clamped to the servo limits; a watchdog holds the last safe
pose when a reply is late and sends the arm home (ending the run) once no good reply has come
for ``home_timeout_s``; SIGINT/SIGTERM and every other way out move the servos to the home
pose. Each frame's latency breakdown goes to a telemetry CSV (``telemetry.py``).

Modes: remote (``--server HOST:PORT``, default), ``--local MODEL.onnx`` (the policy runs on the
Pi, no server) and ``--teleop DIR`` (keyboard control, recording episodes).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import signal
import socket
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Callable, Protocol, Sequence

import numpy as np

from ..import_path import load_callable
from ..sim_options import parse_sim_options
from .hal import DEFAULT_HOME_DEG, SG90_LIMITS_DEG, SimArmHAL, clamp_joints, limits_array
from .protocol import Limits, Observation, ProtocolError, Reply, encode_observation, recv_reply, send_all
from .telemetry import TelemetryWriter

log = logging.getLogger(__name__)

OK, HOLD, HOME, ERROR = "ok", "hold", "home", "error"
EXIT_OK, EXIT_USAGE, EXIT_WATCHDOG = 0, 2, 3  # stopped by a signal: 128 + signum


@dataclass(frozen=True)
class ClientConfig:
    rate_hz: float = 5.0
    reply_timeout_s: float = 1.0  # no reply within this -> hold the last safe pose
    home_timeout_s: float = 3.0  # no good reply for this long -> go home and stop
    connect_timeout_s: float = 1.0
    frames: int | None = None  # None: run until stopped
    realtime: bool = True  # sleep to hold the rate (off: as fast as replies come)
    limits_deg: np.ndarray = field(default_factory=lambda: SG90_LIMITS_DEG.copy())
    home_deg: np.ndarray = field(default_factory=lambda: DEFAULT_HOME_DEG.copy())
    protocol_limits: Limits = field(default_factory=Limits)


@dataclass(frozen=True)
class BrainResult:
    """One request's outcome: the reply (None if none came in time) and client-side times.
    ``round_trip_ms`` runs from the first byte sent to the reply read (0 without a wire)."""

    reply: Reply | None
    encode_ms: float = 0.0
    send_ms: float = 0.0
    wait_ms: float = 0.0
    note: str = ""
    round_trip_ms: float = 0.0


class Brain(Protocol):
    def request(self, obs: Observation, timeout: float) -> BrainResult: ...
    def close(self) -> None: ...


def _ms(dt: float) -> float:
    return dt * 1e3


class RemoteBrain:
    """The server over TCP. A connection that fails or times out is dropped and reopened on
    the next frame: a fresh session also gives a fresh ensembler, so chunks from before the
    gap never steer the arm after it."""

    def __init__(self, host: str, port: int, limits: Limits = Limits(), connect_timeout_s: float = 1.0) -> None:
        self.host, self.port = host, port
        self.limits = limits
        self.connect_timeout_s = connect_timeout_s
        self.sock: socket.socket | None = None
        self._last_note = ""

    def _note(self, message: str) -> str:
        if message != self._last_note:  # one log line per distinct problem, not one per frame
            log.warning("%s", message)
        self._last_note = message
        return message

    def _drop(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    def _connect(self) -> None:
        sock = socket.create_connection((self.host, self.port), timeout=self.connect_timeout_s)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock = sock
        log.info("connected to %s:%d", self.host, self.port)
        self._last_note = ""

    def request(self, obs: Observation, timeout: float) -> BrainResult:
        t0 = time.perf_counter()
        data = encode_observation(obs, self.limits)
        t1 = time.perf_counter()
        enc = _ms(t1 - t0)
        if self.sock is None:
            try:
                self._connect()
            except OSError as e:
                return BrainResult(None, enc, note=self._note(f"cannot connect to {self.host}:{self.port}: {e}"))
        assert self.sock is not None
        t1 = time.perf_counter()
        try:
            send_all(self.sock, data, timeout)
            t2 = time.perf_counter()
            while True:
                remaining = timeout - (time.perf_counter() - t1)
                if remaining <= 0:
                    raise ProtocolError("timeout", f"no reply to frame {obs.frame_id} within {timeout:g} s")
                reply = recv_reply(self.sock, self.limits, remaining)
                if reply.frame_id is None or reply.frame_id == obs.frame_id:
                    break  # a None id is the server dropping us; stale ids are skipped
        except ProtocolError as e:
            self._drop()
            return BrainResult(None, enc, note=self._note(f"server {self.host}:{self.port}: {e}"))
        t3 = time.perf_counter()
        if reply.frame_id is None:
            self._drop()
            self._note(f"server dropped the session: {reply.error}")
        elif not reply.ok:
            self._note(f"server could not use frame {obs.frame_id}: {reply.error}")
        return BrainResult(reply, enc, _ms(t2 - t1), _ms(t3 - t2), round_trip_ms=_ms(t3 - t1))

    def close(self) -> None:
        self._drop()


class LocalBrain:
    """The policy on the Pi itself (``--local``): same session code as the server."""

    def __init__(self, session: object) -> None:
        self.session = session

    def request(self, obs: Observation, timeout: float) -> BrainResult:
        t0 = time.perf_counter()
        reply = self.session.step(obs)  # type: ignore[attr-defined]
        return BrainResult(reply, wait_ms=_ms(time.perf_counter() - t0))

    def close(self) -> None:
        pass


class Watchdog:
    """Decides, per frame, between acting (``ok``), holding the last safe pose (``hold``:
    no good reply this frame) and going home (``home``: none for ``home_after_s``)."""

    def __init__(self, home_after_s: float, now: float) -> None:
        self.home_after_s = home_after_s
        self.last_ok = now

    def update(self, got_good_reply: bool, now: float) -> str:
        if got_good_reply:
            self.last_ok = now
            return OK
        return HOME if now - self.last_ok >= self.home_after_s else HOLD


@dataclass(frozen=True)
class RunResult:
    frames: int
    reason: str  # "frames" (done), "stopped" (signal/stop event), "watchdog_home"
    statuses: dict[str, int]


def _good_action(reply: Reply | None) -> bool:
    return reply is not None and reply.ok and all(math.isfinite(v) for v in reply.action or ())


def run_loop(
    arm: SimArmHAL,
    brain: Brain,
    cfg: ClientConfig = ClientConfig(),
    telemetry: TelemetryWriter | None = None,
    stop: threading.Event | None = None,
) -> RunResult:
    """The control loop. Whatever ends it (frames done, stop, watchdog, an exception), the
    servos are sent to the home pose on the way out."""
    stop = stop or threading.Event()
    period = 1.0 / cfg.rate_hz
    limits = limits_array(cfg.limits_deg)
    home = clamp_joints(cfg.home_deg, limits)
    watchdog = Watchdog(cfg.home_timeout_s, time.monotonic())
    last_safe = clamp_joints(arm.joint_state(), limits)
    statuses: Counter[str] = Counter()
    n, reason = 0, "frames"
    rate_checked = False
    next_start = time.perf_counter()
    try:
        while True:
            if stop.is_set():
                reason = "stopped"
                break
            if cfg.frames is not None and n >= cfg.frames:
                break
            t0 = time.perf_counter()
            state = arm.joint_state()
            jpeg = arm.capture_jpeg()
            t1 = time.perf_counter()
            res = brain.request(Observation(tuple(float(v) for v in state), jpeg, time.time(), n), cfg.reply_timeout_s)
            good = _good_action(res.reply)
            if good and not rate_checked:
                _warn_rate_mismatch(res.reply.control_hz, cfg.rate_hz)  # type: ignore[union-attr]
                rate_checked = True
            status = watchdog.update(good, time.monotonic())
            if good:
                cmd = clamp_joints(res.reply.action, limits)  # type: ignore[union-attr, arg-type]
            else:
                cmd = last_safe if status == HOLD else home
            t2 = time.perf_counter()
            arm.set_joints(cmd)
            t3, wall_end = time.perf_counter(), time.time()
            if good:
                last_safe = cmd
            label = ERROR if status == HOLD and res.reply is not None else status
            statuses[label] += 1
            if telemetry is not None:
                telemetry.write(_row(n, label, res, cmd, t0, t1, t2, t3, wall_end))
            arm.step(period)
            n += 1
            if status == HOME:
                reason = "watchdog_home"
                log.error("no good reply for %.1f s: arm sent home, stopping", cfg.home_timeout_s)
                break
            if cfg.realtime:
                # Absolute deadlines, so the rate is the rate; a late frame starts the next at
                # once and the schedule restarts from there (no burst to catch up).
                next_start = max(next_start + period, time.perf_counter())
                wait_until(next_start, stop)
    finally:
        try:
            arm.set_joints(home)
            log.info("shutdown: servos to safe pose %s", [round(float(v), 1) for v in home])
        finally:
            brain.close()
    return RunResult(n, reason, dict(statuses))


def wait_until(deadline: float, stop: threading.Event, spin_s: float = 0.002) -> bool:
    """Wait until ``time.perf_counter()`` reaches ``deadline``; False if ``stop`` was set first.

    A timed wait wakes up to ~0.5 ms late, so the loop period would wander by that much: the
    wait sleeps until ``spin_s`` before the deadline and yields in a loop for the rest.
    """
    while True:
        remaining = deadline - time.perf_counter()
        if remaining <= 0.0:
            return True
        if stop.is_set():
            return False
        if remaining > spin_s:
            stop.wait(remaining - spin_s)
        else:
            time.sleep(0)


def _warn_rate_mismatch(model_hz: float | None, rate_hz: float) -> None:
    if model_hz is not None and abs(model_hz - rate_hz) > 1e-6:
        log.warning("model trained at %g Hz, running at %g Hz: the arm moves more per step than in the demos",
                    model_hz, rate_hz)


def reply_ms(res: BrainResult) -> float:
    """The reply's time on the wire plus scheduling: the round trip (first byte sent to reply
    read, client clock) less the server's span (first byte in to reply sent, server clock).
    Both are durations, so the two clocks need not agree; the request's first-byte latency is
    the only other thing left in it. ``wait_ms - server`` would not do: the server's span
    starts while ``sendall`` is still running, so it overlaps ``send_ms``."""
    timing = res.reply.timing if res.reply is not None else {}
    if "server_ms" not in timing or "transfer_ms" not in timing:
        return 0.0  # no wire (local mode) or no reply
    return res.round_trip_ms - timing["transfer_ms"] - timing["server_ms"]


def _row(n: int, status: str, res: BrainResult, cmd: np.ndarray, t0: float, t1: float, t2: float, t3: float,
         wall_end: float) -> dict[str, object]:
    timing = dict(res.reply.timing) if res.reply is not None else {}
    row: dict[str, object] = {
        "frame_id": n,
        "wall_time": f"{wall_end:.6f}",  # when the frame ended (t3): start = wall_time - total_ms
        "status": status,
        "capture_ms": _ms(t1 - t0),
        "encode_ms": res.encode_ms,
        "send_ms": res.send_ms,
        "reply_ms": reply_ms(res),
        "actuation_ms": _ms(t3 - t2),
        "total_ms": _ms(t3 - t0),
    }
    for key in ("transfer_ms", "decode_ms", "inference_ms", "ensemble_ms"):
        if key in timing:
            row[key] = float(timing[key])
    row.update({f"cmd_{i}": f"{float(v):.3f}" for i, v in enumerate(cmd)})
    return row


# ----------------------------------------------------------------------------- CLI


def parse_hostport(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return host.strip("[]"), int(port)


def _json_arg(text: str | None, what: str) -> object:
    if text is None:
        return None
    try:
        return json.loads(text)
    except ValueError:
        raise SystemExit(f"--{what} must be JSON, got {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mjxlab-arm-client", description=__doc__.splitlines()[0])
    p.add_argument("--server", type=parse_hostport, default=("127.0.0.1", 5555), help="HOST:PORT of mjxlab-arm-server")
    p.add_argument("--hal", choices=("sim", "pca9685"), default="sim", help="sim: --sim-factory arm, else the kinematic echo arm")
    p.add_argument("--rate", type=float, default=5.0, help="control rate in Hz (the seed ran at 5)")
    p.add_argument("--frames", type=int, default=None, help="stop after this many frames")
    p.add_argument("--telemetry", default=None, metavar="CSV", help="per-frame latency breakdown")
    p.add_argument("--reply-timeout", type=float, default=1.0, help="seconds without a reply before holding")
    p.add_argument("--home-timeout", type=float, default=3.0, help="seconds without a good reply before going home")
    p.add_argument("--local", metavar="MODEL.onnx", help="run the policy here, no server")
    p.add_argument("--teleop", metavar="DIR", help="keyboard teleop, recording episodes under DIR")
    p.add_argument("--step-deg", type=float, default=2.0, help="teleop: degrees per key press")
    p.add_argument("--limits", help="servo limits, JSON [[lo,hi]]*5 in deg (default 0..180)")
    p.add_argument("--home", help="home pose, JSON 5 deg (default 90s)")
    p.add_argument("--gripper", choices=("latest", "hysteresis"), default="latest", help="--local gripper rule")
    p.add_argument("--sim-factory", metavar="MODULE:CALLABLE", help="callable returning a SimArmHAL, e.g. mjxlab.tasks.arm.sim_hal:make (the MJX arm)")
    p.add_argument("--sim-option", action="append", default=[], metavar="KEY=VALUE",
                   help="keyword argument for --sim-factory, repeatable; VALUE is JSON if it parses, else text")
    p.add_argument("--image-size", default="480x640", help="echo arm camera HxW")
    p.add_argument("--channels", default="0,1,2,3,4", help="PCA9685 channels, base to gripper")
    p.add_argument("--i2c-address", type=lambda s: int(s, 0), default=0x40)
    p.add_argument("--release-on-stop", action="store_true", help="cut servo PWM on exit (the arm will drop)")
    p.add_argument("--no-realtime", action="store_true", help="do not sleep to hold the rate")
    p.add_argument("--log-level", default="INFO")
    return p


def load_sim_factory(spec: str) -> Callable[..., SimArmHAL]:
    return load_callable(spec, "--sim-factory", "mjxlab.tasks.arm.sim_hal:make")


def make_arm(args: argparse.Namespace, limits: np.ndarray, home: np.ndarray) -> SimArmHAL:
    if args.hal == "pca9685":
        from .hal import PCA9685ServoHAL, PiArm, Picamera2Camera

        channels = [int(c) for c in args.channels.split(",")]
        servos = PCA9685ServoHAL(channels, limits, home, address=args.i2c_address, release_on_stop=args.release_on_stop)
        return PiArm(servos, Picamera2Camera(), start_deg=home)
    if args.sim_factory:
        return load_sim_factory(args.sim_factory)(**parse_sim_options(args.sim_option))
    if args.sim_option:
        raise ValueError(f"--sim-option {args.sim_option[0]!r} needs --sim-factory (the echo arm takes no options; use --image-size)")
    from .hal import EchoArmHAL

    h, w = (int(v) for v in args.image_size.lower().split("x"))
    return EchoArmHAL(limits, home, image_size=(h, w))


def _close(arm: object) -> None:
    close = getattr(arm, "close", None)
    if callable(close):
        close()


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        limits = limits_array(_json_arg(args.limits, "limits") or SG90_LIMITS_DEG)
        home = clamp_joints(_json_arg(args.home, "home") or DEFAULT_HOME_DEG, limits)
    except ValueError as e:
        log.error("%s", e)
        return EXIT_USAGE
    stop = threading.Event()
    caught: list[int] = []

    def on_signal(signum: int, _frame: object) -> None:
        caught.append(signum)
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            arm = make_arm(args, limits, home)
        except (ValueError, TypeError) as e:  # bad --sim-factory / --sim-option, named in the message
            log.error("cannot build the --hal %s arm: %s", args.hal, e)
            return EXIT_USAGE
        try:
            if args.teleop:
                return _teleop(args, arm, limits, home, stop, caught)
            brain = _make_brain(args, limits)
            if brain is None:
                return EXIT_USAGE
            cfg = ClientConfig(
                rate_hz=args.rate, reply_timeout_s=args.reply_timeout, home_timeout_s=args.home_timeout,
                frames=args.frames, realtime=not args.no_realtime, limits_deg=limits, home_deg=home,
            )
            telemetry = TelemetryWriter(args.telemetry) if args.telemetry else None
            try:
                result = run_loop(arm, brain, cfg, telemetry, stop)
            finally:
                if telemetry is not None:
                    telemetry.close()
            log.info("ran %d frames (%s): %s", result.frames, result.reason, result.statuses)
            if result.reason == "watchdog_home":
                return EXIT_WATCHDOG
            return 128 + caught[0] if caught else EXIT_OK  # shell convention, as the EyeBot runner
        finally:
            _close(arm)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _make_brain(args: argparse.Namespace, limits: np.ndarray) -> Brain | None:
    if not args.local:
        return RemoteBrain(*args.server)
    from .ensembling import GripperRule
    from .policy_runner import ArmPolicy, PolicyLoadError
    from .server import PolicySession

    try:
        policy = ArmPolicy(args.local)
    except PolicyLoadError as e:
        log.error("%s", e)
        return None
    gripper = GripperRule()
    if args.gripper == "hysteresis":
        gripper = GripperRule.hysteresis_between(*policy.spec.joint_limits_deg[4])
    return LocalBrain(PolicySession(policy, gripper=gripper))


def _teleop(
    args: argparse.Namespace, arm: SimArmHAL, limits: np.ndarray, home: np.ndarray, stop: threading.Event, caught: list[int]
) -> int:
    from . import teleop as teleop_module
    from .episodes import EpisodeWriter
    from .teleop import TeleopConfig, TerminalKeys, teleop_loop

    if not sys.stdin.isatty():
        log.error("--teleop reads keys from a terminal; stdin is not one")
        return EXIT_USAGE
    cfg = TeleopConfig(rate_hz=args.rate, step_deg=args.step_deg, limits_deg=limits, home_deg=home)
    writer = EpisodeWriter(args.teleop, fps=args.rate, source="teleop")
    print(teleop_module.__doc__, flush=True)
    try:
        with TerminalKeys() as keys:
            kept = teleop_loop(arm, keys, writer, cfg, stop)
    finally:
        arm.set_joints(home)
    log.info("kept %d episodes under %s", len(kept), args.teleop)
    return 128 + caught[0] if caught else EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
