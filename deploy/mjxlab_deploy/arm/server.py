"""``mjxlab-arm-server MODEL.onnx``: the arm's brain over TCP (seed 001's Mac side).

One thread per client session. A session owns its temporal ensembler, so two arms never mix
chunks, and a reconnect starts clean. A peer that breaks the protocol (truncated prefix,
absurd length, invalid JSON, missing field, JPEG size mismatch, slow or vanished) loses its
own session, with the reason logged; nothing it sends is allocated beyond ``Limits`` and no
read waits longer than its deadline, so the other sessions never notice. A frame that is well
framed but unusable (a JPEG that does not decode) gets an error reply and the session goes on.

Silent connections cannot lock the arm out: a connection has ``first_message_timeout_s`` to
complete its first message, and when ``max_clients`` sessions are open a newcomer takes the place
of the oldest one that has not completed a frame (or is told ``server full`` when every session
is serving). ``--single-controller`` lets only the newest client to send a frame drive the arm.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import signal
import socket
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Protocol, Sequence

import numpy as np

from .ensembling import HYSTERESIS, LATEST, GripperRule, TemporalEnsembler
from .protocol import (
    ConnectionClosed,
    Limits,
    Observation,
    ProtocolError,
    Received,
    Reply,
    recv_observation,
    rounded,
    send_reply,
)

log = logging.getLogger(__name__)
GRIPPER_INDEX = 4


class ArmPolicyLike(Protocol):
    """What a session needs from a policy (``policy_runner.ArmPolicy`` in practice)."""

    spec: object  # has .chunk_size, .limits and .control_hz

    def preprocess_jpeg(self, jpeg: bytes) -> np.ndarray: ...
    def predict(self, image: np.ndarray, state: Sequence[float]) -> np.ndarray: ...


def _ms(t0: float, t1: float) -> float:
    return round((t1 - t0) * 1e3, 3)


class PolicySession:
    """One control session: decode, infer, ensemble, clamp. Shared by the server (one per
    client) and by the client's ``--local`` mode, so both paths compute the same action."""

    def __init__(self, policy: ArmPolicyLike, k: float = 0.01, gripper: GripperRule = GripperRule(), send_chunk: bool = True) -> None:
        self.policy = policy
        self.limits = np.asarray(policy.spec.limits, dtype=np.float64)  # type: ignore[attr-defined]
        self.ensembler = TemporalEnsembler(policy.spec.chunk_size, 5, k, GRIPPER_INDEX, gripper)  # type: ignore[attr-defined]
        self.send_chunk = send_chunk
        self.control_hz = getattr(policy.spec, "control_hz", None)  # told to the client, which knows its own rate

    def reset(self) -> None:
        self.ensembler.reset()

    def step(self, obs: Observation) -> Reply:
        t0 = time.perf_counter()
        try:
            image = self.policy.preprocess_jpeg(obs.jpeg)
        except Exception as e:  # pillow raises many types for corrupt data
            return Reply(obs.frame_id, None, error=f"JPEG could not be decoded: {type(e).__name__}: {str(e)[:200]}")
        t1 = time.perf_counter()
        chunk = self.policy.predict(image, obs.state)
        t2 = time.perf_counter()
        if not np.all(np.isfinite(chunk)):
            return Reply(obs.frame_id, None, error="model produced non-finite actions")
        action = np.clip(self.ensembler.update(chunk), self.limits[:, 0], self.limits[:, 1])
        t3 = time.perf_counter()
        return Reply(
            frame_id=obs.frame_id,
            action=tuple(float(v) for v in action),
            chunk=tuple(rounded(row) for row in chunk) if self.send_chunk else None,
            timing={"decode_ms": _ms(t0, t1), "inference_ms": _ms(t1, t2), "ensemble_ms": _ms(t2, t3)},
            control_hz=self.control_hz,
        )


@dataclass(frozen=True)
class ServerConfig:
    host: str = "127.0.0.1"
    port: int = 5555
    limits: Limits = field(default_factory=Limits)
    message_timeout_s: float = 2.0  # a message, once started, must be complete within this
    first_message_timeout_s: float = 2.0  # a new connection must complete its first message within this
    idle_timeout_s: float = 30.0  # a session that has sent a frame, then silent this long, is dropped
    send_timeout_s: float = 2.0
    max_clients: int = 8
    single_controller: bool = False  # only the newest client to send a frame drives the arm
    k: float = 0.01
    gripper: GripperRule = field(default_factory=GripperRule)
    send_chunk: bool = True

    def __post_init__(self) -> None:
        for name in ("message_timeout_s", "first_message_timeout_s", "idle_timeout_s", "send_timeout_s"):
            value = getattr(self, name)
            if not value > 0:
                raise ValueError(f"ServerConfig.{name} must be a positive number of seconds, got {value!r}")
        if isinstance(self.max_clients, bool) or not isinstance(self.max_clients, int) or self.max_clients < 1:
            raise ValueError(f"ServerConfig.max_clients must be an integer >= 1, got {self.max_clients!r}")


def _peer(addr: object) -> str:
    if isinstance(addr, tuple) and len(addr) >= 2:
        return f"{addr[0]}:{addr[1]}"
    return str(addr)


@dataclass(eq=False)
class _Client:
    """One connection. ``frames``, ``evicted`` and ``superseded_by`` change under the server's lock."""

    conn: socket.socket
    peer: str
    connected_at: float  # time.monotonic
    thread: threading.Thread | None = None
    frames: int = 0  # complete, well-framed observations received
    evicted: str | None = None  # why the accept loop gave this connection's place to another
    superseded_by: str | None = None  # single-controller mode: the peer that took the arm from it


class ArmServer:
    """A threaded TCP inference server. ``start()`` returns the bound address (use port 0 for
    an ephemeral one); ``stop()`` closes every session and joins the threads.

    A connection must complete its first message within ``first_message_timeout_s``. When
    ``max_clients`` sessions are open, a new connection takes the place of the oldest one that
    has not completed a frame yet (in single-controller mode, then of the oldest that lost the
    arm); if there is none, it is told ``server full`` and closed."""

    def __init__(self, policy: ArmPolicyLike, config: ServerConfig = ServerConfig()) -> None:
        self.policy = policy
        self.config = config
        self.stats: Counter[str] = Counter()
        self._lock = threading.Lock()
        self._clients: dict[socket.socket, _Client] = {}
        self._controller: _Client | None = None  # single-controller mode: who drives the arm
        self._stopping = threading.Event()
        self._sock: socket.socket | None = None
        self._accept_thread: threading.Thread | None = None
        self.address: tuple[str, int] | None = None

    # -- lifecycle
    def start(self) -> tuple[str, int]:
        sock = socket.create_server((self.config.host, self.config.port), backlog=16)
        sock.settimeout(0.1)  # lets the accept loop notice stop()
        self._sock = sock
        host, port = sock.getsockname()[:2]
        self.address = (host, port)
        self._accept_thread = threading.Thread(target=self._accept_loop, name="arm-server-accept", daemon=True)
        self._accept_thread.start()
        log.info("arm server listening on %s:%d", host, port)
        return self.address

    def stop(self, timeout: float = 2.0) -> None:
        self._stopping.set()
        if self._accept_thread is not None:
            self._accept_thread.join(timeout)
        if self._sock is not None:
            self._sock.close()
        with self._lock:
            clients = list(self._clients.values())
        for client in clients:
            try:
                client.conn.shutdown(socket.SHUT_RDWR)  # wakes a session blocked in recv
            except OSError:
                pass
        for client in clients:
            if client.thread is not None:
                client.thread.join(timeout)

    def __enter__(self) -> "ArmServer":
        if self.address is None:
            self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def active_sessions(self) -> int:
        with self._lock:
            return len(self._clients)

    @property
    def alive(self) -> bool:
        return self._accept_thread is not None and self._accept_thread.is_alive()

    @property
    def controller(self) -> str | None:
        """Single-controller mode: the peer that drives the arm now (None: nobody)."""
        with self._lock:
            return None if self._controller is None else self._controller.peer

    # -- accept: admission and eviction
    def _accept_loop(self) -> None:
        assert self._sock is not None
        while not self._stopping.is_set():
            try:
                conn, addr = self._sock.accept()
            except (socket.timeout, TimeoutError):
                continue
            except OSError as e:
                if self._stopping.is_set():
                    break
                log.warning("accept failed: %s", e)  # e.g. out of file descriptors
                time.sleep(0.05)
                continue
            self._admit(_Client(conn, _peer(addr), time.monotonic()))

    def _admit(self, client: _Client) -> None:
        cfg = self.config
        victim = None
        with self._lock:
            open_sessions = [c for c in self._clients.values() if c.evicted is None]
            full = len(open_sessions) >= cfg.max_clients
            if full:
                victim = self._eviction_candidate(open_sessions)
                if victim is not None:
                    victim.evicted = self._eviction_reason(victim, client)
                    full = False
            if not full:
                client.thread = threading.Thread(target=self._session, args=(client,), name=f"arm-session-{client.peer}", daemon=True)
                self._clients[client.conn] = client
        if victim is not None:
            try:
                victim.conn.shutdown(socket.SHUT_RD)  # wakes its thread, which says why and closes
            except OSError:
                pass
        if full:
            self.stats["rejected"] += 1
            message = f"server full: {cfg.max_clients} sessions, each has completed a frame (max_clients)"
            log.warning("client %s rejected: %s", client.peer, message)
            self._send_error(client.conn, None, message)
            client.conn.close()
            return
        assert client.thread is not None
        client.thread.start()

    def _eviction_candidate(self, open_sessions: list[_Client]) -> _Client | None:
        """The oldest session that never completed a frame; in single-controller mode, else the
        oldest that lost the arm. Sessions serving an arm are never evicted."""
        never_spoke = [c for c in open_sessions if c.frames == 0]
        if never_spoke:
            return min(never_spoke, key=lambda c: c.connected_at)
        superseded = [c for c in open_sessions if c.superseded_by is not None]
        if superseded:
            return min(superseded, key=lambda c: c.connected_at)
        return None

    def _eviction_reason(self, victim: _Client, newcomer: _Client) -> str:
        age = time.monotonic() - victim.connected_at
        if victim.frames == 0:
            why = f"had completed no message in {age:.1f} s"
        else:
            why = f"no longer drives the arm ({victim.superseded_by} took it)"
        return f"server full ({self.config.max_clients} sessions) and this connection {why}; {newcomer.peer} took its place"

    # -- single-controller arbitration
    def _claim_arm(self, client: _Client) -> tuple[str | None, bool]:
        """Called under the lock after each frame of ``client``: ``(refusal, regained)``. A
        session's first frame takes the arm; later frames drive it only while the session still
        holds it, or take it back when nobody does (``regained``: start the ensembler over)."""
        current = self._controller
        if current is client:
            return None, False
        if current is not None and client.frames > 1:
            return (
                f"single-controller mode: {current.peer} took the arm after this session; "
                "this session's frames are refused",
                False,
            )
        if current is not None:
            current.superseded_by = client.peer
            log.warning("single controller: %s takes the arm from %s", client.peer, current.peer)
        else:
            log.info("single controller: %s drives the arm", client.peer)
        regained = client.superseded_by is not None
        client.superseded_by = None
        self._controller = client
        return None, regained

    # -- sessions
    def _session(self, client: _Client) -> None:
        conn, peer, cfg = client.conn, client.peer, self.config
        first_deadline = client.connected_at + cfg.first_message_timeout_s
        try:
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # small replies, no Nagle delay
            session = PolicySession(self.policy, cfg.k, cfg.gripper, cfg.send_chunk)
            log.info("client %s connected", peer)
            while not self._stopping.is_set():
                spoken = client.frames > 0
                try:
                    if spoken:
                        got = recv_observation(conn, cfg.limits, cfg.message_timeout_s, cfg.idle_timeout_s)
                    else:
                        got = recv_observation(conn, cfg.limits, cfg.message_timeout_s, cfg.first_message_timeout_s, first_deadline)
                except ConnectionClosed:
                    if client.evicted is None:
                        log.info("client %s closed the connection after %d frames", peer, client.frames)
                    break
                except ProtocolError as e:
                    if self._stopping.is_set() or client.evicted is not None:
                        break
                    self.stats[e.kind] += 1
                    when = "" if spoken else " before completing a first message"
                    log.warning("client %s dropped (%s)%s: %s", peer, e.kind, when, e)
                    self._send_error(conn, None, f"{e.kind}: {e}")
                    break
                with self._lock:
                    if client.evicted is not None:
                        break
                    client.frames += 1
                    refusal, regained = self._claim_arm(client) if cfg.single_controller else (None, False)
                if regained:
                    session.reset()  # its chunks are from before it lost the arm
                reply = self._answer(session, got, refusal, peer)
                try:
                    send_reply(conn, reply, cfg.send_timeout_s)
                except ProtocolError as e:
                    self.stats["send_failed"] += 1
                    log.warning("client %s vanished while we replied (%s): %s", peer, e.kind, e)
                    break
                self.stats["frames"] += 1
            if client.evicted is not None and not self._stopping.is_set():
                self.stats["evicted"] += 1
                log.warning("client %s evicted: %s", peer, client.evicted)
                self._send_error(conn, None, f"evicted: {client.evicted}")
        except Exception:  # a bug must cost one session, never the server
            self.stats["internal_error"] += 1
            log.exception("client %s: unexpected error, session closed", peer)
        finally:
            conn.close()
            with self._lock:
                self._clients.pop(conn, None)
                if self._controller is client:
                    self._controller = None
                    log.info("single controller: %s released the arm", peer)

    def _answer(self, session: PolicySession, got: Received, refusal: str | None, peer: str) -> Reply:
        t_recv = time.monotonic()
        obs = got.observation
        if refusal is not None:
            self.stats["refused"] += 1
            reply = Reply(obs.frame_id, None, error=refusal)
        else:
            reply = session.step(obs)
            if reply.error is not None:
                self.stats["bad_frame"] += 1
                log.warning("client %s frame %d: %s", peer, obs.frame_id, reply.error)
        timing = {**reply.timing, "transfer_ms": _ms(got.started, got.finished), "server_ms": _ms(t_recv, time.monotonic())}
        return dataclasses.replace(reply, timing=timing)

    def _send_error(self, conn: socket.socket, frame_id: int | None, message: str) -> None:
        """Best effort: tell a misbehaving client why it is being dropped. Closing with
        unread input would reset the connection and destroy the reply, so half-close and
        drain a bounded amount (64 KiB, 0.1 s) first."""
        try:
            send_reply(conn, Reply(frame_id, None, error=message[:500]), 0.2)
            conn.shutdown(socket.SHUT_WR)
            deadline = time.monotonic() + 0.1
            drained = 0
            while drained < 65536 and (left := deadline - time.monotonic()) > 0:
                conn.settimeout(left)
                chunk = conn.recv(65536 - drained)
                if not chunk:
                    break
                drained += len(chunk)
        except (ProtocolError, OSError):
            pass


# ----------------------------------------------------------------------------- CLI


def _is_loopback(host: str) -> bool:
    return host in ("localhost", "::1") or host.startswith("127.")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mjxlab-arm-server", description=__doc__.splitlines()[0])
    p.add_argument("model", help="ACT policy exported to ONNX (arm contract)")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default loopback; 0.0.0.0 exposes the arm's brain to the network)")
    p.add_argument("--port", type=int, default=5555, help="TCP port (0: pick a free one)")
    p.add_argument("--gripper", choices=(LATEST, HYSTERESIS), default=LATEST, help="gripper rule (never averaged)")
    p.add_argument("--gripper-band", type=float, default=0.25, help="hysteresis band, fraction of gripper travel")
    p.add_argument("--k", type=float, default=0.01, help="temporal ensembling decay, w_i = exp(-k i), i=0 oldest")
    p.add_argument("--max-clients", type=int, default=8)
    p.add_argument("--single-controller", action="store_true",
                   help="one arm: the newest client to send a frame drives it, the others get an error reply")
    p.add_argument("--message-timeout", type=float, default=2.0, help="seconds a started message may take")
    p.add_argument("--first-message-timeout", type=float, default=2.0,
                   help="seconds a new connection has to complete its first message")
    p.add_argument("--idle-timeout", type=float, default=30.0, help="seconds a client that has sent a frame may then stay silent")
    p.add_argument("--max-header-bytes", type=int, default=Limits.max_header_bytes)
    p.add_argument("--max-jpeg-bytes", type=int, default=Limits.max_jpeg_bytes)
    p.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads")
    p.add_argument("--no-chunk", action="store_true", help="omit the raw chunk from replies")
    p.add_argument("--log-level", default="INFO")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from .policy_runner import ArmPolicy, PolicyLoadError

    try:
        policy = ArmPolicy(args.model, threads=args.threads)
    except PolicyLoadError as e:
        log.error("%s", e)
        return 2
    spec = policy.spec
    gripper = GripperRule()
    if args.gripper == HYSTERESIS:
        lo, hi = spec.joint_limits_deg[GRIPPER_INDEX]
        gripper = GripperRule.hysteresis_between(lo, hi, args.gripper_band)
    try:
        config = ServerConfig(
            host=args.host,
            port=args.port,
            limits=Limits(args.max_header_bytes, args.max_jpeg_bytes),
            message_timeout_s=args.message_timeout,
            first_message_timeout_s=args.first_message_timeout,
            idle_timeout_s=args.idle_timeout,
            max_clients=args.max_clients,
            single_controller=args.single_controller,
            k=args.k,
            gripper=gripper,
            send_chunk=not args.no_chunk,
        )
    except ValueError as e:
        log.error("%s", e)
        return 2
    if not _is_loopback(args.host):
        log.warning("serving on %s, not loopback: anyone on that network can drive this policy", args.host)
    log.info(
        "model %s: chunk %d, image %dx%d, trained at %g Hz, gripper %s%s",
        args.model, spec.chunk_size, spec.image_height, spec.image_width, spec.control_hz, args.gripper,
        ", single controller" if args.single_controller else "",
    )
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    server = ArmServer(policy, config)
    host, port = server.start()
    print(f"listening on {host}:{port}", flush=True)
    while not stop.wait(0.5):
        pass
    log.info("shutting down (%s)", dict(server.stats))
    server.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
