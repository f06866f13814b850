"""Helpers for the arm runtime tests: a tiny ACT-shaped ONNX model built with onnx.helper,
JPEG frames, log capture across threads, socket round trips. No JAX: deploy stands alone."""

from __future__ import annotations

import io
import json
import logging
import socket
import struct
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np
import onnx
from onnx import TensorProto, helper

CHUNK = 8
HEIGHT, WIDTH = 24, 32
LIMITS = [[0.0, 180.0]] * 5
DRIFT_DEG = 1.0  # the tiny model moves joint 0 by this much per chunk step


def tiny_act_props(**overrides: object) -> dict[str, str]:
    """The arm metadata props; an override of None deletes the key."""
    props: dict[str, object] = {
        "chunk_size": CHUNK,
        "image_height": HEIGHT,
        "image_width": WIDTH,
        "joint_limits_deg": json.dumps(LIMITS),
        "control_hz": 6.0,
        "home_deg": json.dumps([90.0] * 5),
    }
    props.update(overrides)
    return {k: str(v) for k, v in props.items() if v is not None}


def make_tiny_act(
    path: Path,
    chunk: int = CHUNK,
    height: int | str = HEIGHT,
    width: int | str = WIDTH,
    channels: int = 3,
    state_dim: int = 5,
    image_name: str = "image",
    drift_deg: float = DRIFT_DEG,
    props: dict[str, str] | None = None,
) -> Path:
    """An ACT-shaped graph: actions[n, t] = state[n] + (t + 1) * drift on joint 0, plus
    0 * mean(image) so the image input is really consumed. image mean-pool ++ state -> Gemm
    -> Reshape [N, chunk, 5]."""
    d = 5
    w = np.zeros((state_dim + 1, chunk * d), np.float32)
    b = np.zeros(chunk * d, np.float32)
    for t in range(chunk):
        for j in range(min(state_dim, d)):
            w[j, t * d + j] = 1.0
        b[t * d + 0] = (t + 1) * drift_deg
    nodes = [
        helper.make_node("ReduceMean", [image_name], ["pooled"], axes=[1, 2, 3], keepdims=1),
        helper.make_node("Flatten", ["pooled"], ["pooled2"], axis=1),
        helper.make_node("Concat", ["state", "pooled2"], ["feat"], axis=1),
        helper.make_node("Gemm", ["feat", "W", "B"], ["flat"]),
        helper.make_node("Reshape", ["flat", "shape"], ["actions"]),
    ]
    graph = helper.make_graph(
        nodes,
        "tiny_act",
        [
            helper.make_tensor_value_info(image_name, TensorProto.FLOAT, ["N", channels, height, width]),
            helper.make_tensor_value_info("state", TensorProto.FLOAT, ["N", state_dim]),
        ],
        [helper.make_tensor_value_info("actions", TensorProto.FLOAT, ["N", chunk, d])],
        initializer=[
            helper.make_tensor("W", TensorProto.FLOAT, w.shape, w.ravel()),
            helper.make_tensor("B", TensorProto.FLOAT, b.shape, b),
            helper.make_tensor("shape", TensorProto.INT64, [3], [-1, chunk, d]),
        ],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)
    helper.set_model_props(model, tiny_act_props() if props is None else props)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def make_jpeg(height: int = 48, width: int = 64, seed: int = 0) -> bytes:
    from PIL import Image

    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", quality=70)
    return buf.getvalue()


class Records(logging.Handler):
    """Collects log records from every thread (caplog is function-scoped; servers are not)."""

    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.records: list[logging.LogRecord] = []
        self._lock2 = threading.Lock()

    def emit(self, record: logging.LogRecord) -> None:
        with self._lock2:
            self.records.append(record)

    def messages(self) -> list[str]:
        with self._lock2:
            return [r.getMessage() for r in self.records]

    def wait_for(self, predicate: Callable[[str], bool], timeout: float = 3.0) -> str:
        """The first message satisfying ``predicate``, waiting for the server thread."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for m in self.messages():
                if predicate(m):
                    return m
            time.sleep(0.01)
        raise AssertionError(f"no log message matched within {timeout} s; got {self.messages()[-10:]}")


def connect(address: tuple[str, int], timeout: float = 2.0) -> socket.socket:
    sock = socket.create_connection(address, timeout=timeout)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return sock


def round_trip(sock: socket.socket, jpeg: bytes, frame_id: int, state=(90.0,) * 5):
    """One well-behaved observation -> reply exchange."""
    from mjxlab_deploy.arm.protocol import Limits, Observation, recv_reply, send_observation

    send_observation(sock, Observation(tuple(state), jpeg, time.time(), frame_id), 2.0)
    return recv_reply(sock, Limits(), 2.0)


def trickle(sock: socket.socket, data: bytes, interval_s: float, stop: threading.Event | None = None) -> None:
    """A slow-loris peer: sends `data` one byte every `interval_s` until it is all sent, `stop` is
    set, or the other end hangs up."""
    stop = stop or threading.Event()
    for byte in data:
        if stop.wait(interval_s):
            return
        try:
            sock.send(bytes([byte]))
        except OSError:
            return  # the other end hung up


def wait_until(predicate: Callable[[], bool], timeout: float = 3.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


class ScriptedServer:
    """A stand-in server on an ephemeral port: ``answer(obs, n)`` returns the reply to the
    n-th observation overall, or None to stay silent (the connection stays open)."""

    def __init__(self, answer: Callable[[object, int], object]) -> None:
        self.answer = answer
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.address = self.sock.getsockname()[:2]
        self.received = 0
        self.connections = 0
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._accept = threading.Thread(target=self._loop, daemon=True)
        self._accept.start()

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except OSError:
                continue
            self.connections += 1
            t = threading.Thread(target=self._serve, args=(conn,), daemon=True)
            t.start()
            self._threads.append(t)

    def _serve(self, conn: socket.socket) -> None:
        from mjxlab_deploy.arm.protocol import Limits, ProtocolError, recv_observation, send_reply

        with conn:
            while not self._stop.is_set():
                try:
                    got = recv_observation(conn, Limits(), 1.0, idle_timeout=0.1)
                except ProtocolError as e:
                    if e.kind == "timeout":
                        continue
                    return
                n = self.received
                self.received += 1
                reply = self.answer(got.observation, n)
                if reply is not None:
                    send_reply(conn, reply, 1.0)

    def close(self) -> None:
        self._stop.set()
        self._accept.join(1.0)
        for t in self._threads:
            t.join(1.0)
        self.sock.close()


def echo_arm_factory(height: int, width: int, start_deg: list[float] | None = None):
    """A ``--sim-factory`` with keyword arguments, for the ``--sim-option`` plumbing tests."""
    from mjxlab_deploy.arm.hal import EchoArmHAL

    return EchoArmHAL(image_size=(height, width), start_deg=start_deg or [90.0] * 5)


def read_to_end(sock: socket.socket, timeout: float = 3.0) -> bytes:
    """Everything the peer sends until it closes (a reset ends it too)."""
    sock.settimeout(timeout)
    data = b""
    try:
        while chunk := sock.recv(65536):
            data += chunk
    except (ConnectionResetError, TimeoutError):
        pass
    return data


def server_error(data: bytes) -> str | None:
    """The error of the first framed reply in ``data`` (None when there is none)."""
    from mjxlab_deploy.arm import protocol as P

    try:
        reply, _ = P.decode_reply(data)
    except P.ProtocolError:
        return None
    return reply.error


def fuzzed_frames(jpeg: bytes, count: int, seed: int = 0):
    """``count`` (kind, bytes) observations, valid and mutated: truncated anywhere, absurd or
    lying lengths, broken JSON, bad fields, undecodable JPEGs, bit flips and raw noise. Only
    ``valid`` and ``undecodable_jpeg`` leave a session open; every other kind ends it."""
    from mjxlab_deploy.arm import protocol as P

    rng = np.random.default_rng(seed)
    good = P.encode_observation(P.Observation((90.0,) * 5, jpeg, 1.0, 0))

    def header(**fields: object) -> bytes:
        h: dict[str, object] = {"state": [90.0] * 5, "jpeg_size": len(jpeg), "timestamp": 1.0, "frame_id": 0}
        h.update(fields)
        return P.frame(json.dumps(h).encode())

    def noise(n: int) -> bytes:
        return rng.integers(0, 256, n, dtype=np.uint8).tobytes()

    makers = {
        "valid": lambda: good,
        "truncated": lambda: good[: int(rng.integers(1, len(good)))],
        "absurd_length": lambda: struct.pack(">I", int(rng.integers(2**20, 2**32))) + noise(int(rng.integers(0, 64))),
        "framed_noise": lambda: P.frame(noise(int(rng.integers(0, 300)))),
        "raw_noise": lambda: noise(int(rng.integers(1, 400))),
        "bit_flip": lambda: _flip(good, rng, limit=200),
        "missing_field": lambda: P.frame(b'{"state":[1,2,3,4,5],"timestamp":1,"frame_id":0}') + jpeg,
        "bad_field": lambda: header(state=[1, 2, 3, 4]) + jpeg,
        "nan": lambda: P.frame(b'{"state":[NaN,1,2,3,4],"jpeg_size":6,"timestamp":1,"frame_id":0}') + P.SOI + b"ab" + P.EOI,
        "deep_nesting": lambda: P.frame(b"[" * int(rng.integers(1000, 60000))),
        "jpeg_size_lie": lambda: header(jpeg_size=len(jpeg) + int(rng.integers(-100, 100)) or 7) + jpeg,
        "absurd_jpeg_size": lambda: header(jpeg_size=int(rng.integers(2**23, 2**40))),
        "undecodable_jpeg": lambda: header(jpeg_size=40) + P.SOI + noise(36) + P.EOI,
    }
    kinds = list(makers)
    for i in range(count):
        kind = kinds[i % len(kinds)] if i < len(kinds) else kinds[int(rng.integers(len(kinds)))]
        yield kind, makers[kind]()


def _flip(data: bytes, rng: np.random.Generator, limit: int) -> bytes:
    """A few bit flips in the first ``limit`` bytes (the prefix and header)."""
    out = bytearray(data)
    for _ in range(int(rng.integers(1, 4))):
        i = int(rng.integers(0, min(limit, len(out))))
        out[i] ^= 1 << int(rng.integers(0, 8))
    return bytes(out)


def send_fuzzed(address: tuple[str, int], frame: bytes) -> None:
    """One fuzzed frame on its own connection, then read whatever the server says until it closes."""
    with socket.create_connection(address, timeout=3.0) as sock:
        try:
            sock.sendall(frame)
            sock.shutdown(socket.SHUT_WR)
        except OSError:
            pass  # the server may already have refused what it read
        read_to_end(sock)


def process_rss_mib(pid: int) -> float:
    """Resident set size of a process, from /proc (Linux)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for pid {pid}")


def make_tiny_conv_act(path: Path, seed: int = 0, chunk: int = CHUNK) -> Path:
    """An ACT-shaped graph with a convolutional backbone written the way the exporter writes it:
    frozen batch norm as Conv -> Sub(mean) -> Mul(1/std) -> Mul(gamma) -> Add(beta) -> Relu,
    twice, with the stem's Pad(-inf) -> MaxPool(VALID) between, then mean-pool ++ state -> Gemm
    -> Reshape [N, chunk, 5]. Actions stay near the state (the backbone adds a few degrees), so
    an int8 copy can be compared in degrees."""
    rng = np.random.default_rng(seed)
    c1, c2, d = 8, 8, 5
    inits: list = []

    def const(name: str, value: np.ndarray) -> str:
        inits.append(helper.make_tensor(name, TensorProto.FLOAT, value.shape, value.astype(np.float32).ravel()))
        return name

    def bn_chain(x: str, c: int, tag: str) -> tuple[list, str]:
        shape = (1, c, 1, 1)
        nodes = [
            helper.make_node("Sub", [x, const(f"mean_{tag}", rng.normal(0, 0.1, shape))], [f"sub_{tag}"]),
            helper.make_node("Mul", [f"sub_{tag}", const(f"rstd_{tag}", rng.uniform(0.5, 2.0, shape))], [f"mul_{tag}"]),
            helper.make_node("Mul", [f"mul_{tag}", const(f"gamma_{tag}", rng.uniform(0.5, 1.5, shape))], [f"gam_{tag}"]),
            helper.make_node("Add", [f"gam_{tag}", const(f"beta_{tag}", rng.normal(0, 0.1, shape))], [f"bn_{tag}"]),
            helper.make_node("Relu", [f"bn_{tag}"], [f"relu_{tag}"]),
        ]
        return nodes, f"relu_{tag}"

    w1 = const("w1", rng.normal(0, 0.3, (c1, 3, 3, 3)))
    w2 = const("w2", rng.normal(0, 0.2, (c2, c1, 3, 3)))
    head = np.zeros((d + c2, chunk * d))
    for t in range(chunk):
        for j in range(d):
            head[j, t * d + j] = 1.0
    head[d:] = rng.normal(0, 2.0, (c2, chunk * d))
    nodes = [helper.make_node("Conv", ["image", w1], ["conv1"], pads=[1, 1, 1, 1], strides=[2, 2])]
    chain1, x = bn_chain("conv1", c1, "1")
    inits.append(helper.make_tensor("pool_pads", TensorProto.INT64, [8], [0, 0, 1, 1, 0, 0, 1, 1]))
    nodes += chain1 + [
        # the ResNet stem's pooling as the exporter writes it: an explicit -inf pad, a VALID pool
        helper.make_node("Pad", [x, "pool_pads", const("minus_inf", np.array(-np.inf))], ["padded"], mode="constant"),
        helper.make_node("MaxPool", ["padded"], ["pooled1"], kernel_shape=[3, 3], strides=[2, 2], auto_pad="VALID"),
        helper.make_node("Conv", ["pooled1", w2], ["conv2"], pads=[1, 1, 1, 1]),
    ]
    chain2, x = bn_chain("conv2", c2, "2")
    nodes += chain2 + [
        helper.make_node("ReduceMean", [x], ["pooled"], axes=[2, 3], keepdims=0),
        helper.make_node("Concat", ["state", "pooled"], ["feat"], axis=1),
        helper.make_node("Gemm", ["feat", const("head", head), const("head_b", np.zeros(chunk * d))], ["flat"]),
        helper.make_node("Reshape", ["flat", "shape"], ["actions"]),
    ]
    inits.append(helper.make_tensor("shape", TensorProto.INT64, [3], [-1, chunk, d]))
    graph = helper.make_graph(
        nodes,
        "tiny_conv_act",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["N", 3, HEIGHT, WIDTH]),
         helper.make_tensor_value_info("state", TensorProto.FLOAT, ["N", d])],
        [helper.make_tensor_value_info("actions", TensorProto.FLOAT, ["N", chunk, d])],
        initializer=inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)
    helper.set_model_props(model, tiny_act_props(chunk_size=chunk))
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def write_episodes(root: Path, episodes: int = 2, frames: int = 12, seed: int = 0) -> Path:
    """Recorded episodes (the teleop / sim format) of random camera frames and states."""
    from mjxlab_deploy.arm.episodes import EpisodeWriter

    rng = np.random.default_rng(seed)
    writer = EpisodeWriter(root, fps=5.0, source="sim")
    for e in range(episodes):
        writer.begin()
        for k in range(frames):
            state = rng.uniform(60.0, 120.0, 5)
            writer.add(make_jpeg(HEIGHT * 2, WIDTH * 2, seed=1000 * e + k), state, state, k / 5.0)
        writer.end()
    return root


class SilentSockets(threading.Thread):
    """``count`` connections that never send a byte. Each is reopened every ``reconnect_s``
    (just inside the first-message deadline, the exploit of issue #16) and whenever the server
    drops it, so that the server is kept full of silent peers."""

    def __init__(self, address, count: int, reconnect_s: float | None = None, reopen_dropped: bool = True) -> None:
        super().__init__(daemon=True)
        self.address, self.count, self.reconnect_s, self.reopen_dropped = address, count, reconnect_s, reopen_dropped
        self.socks: list[socket.socket | None] = [None] * count
        self.opened_at = [0.0] * count
        self.connections = 0
        self.errors_seen: list[str] = []  # what the server said to silent peers it dropped
        self.stop_event = threading.Event()
        self.ready = threading.Event()

    def _open(self, i: int) -> None:
        try:
            self.socks[i] = socket.create_connection(self.address, timeout=1.0)
            self.socks[i].setblocking(False)
            self.opened_at[i] = time.monotonic()
            self.connections += 1
        except OSError:
            self.socks[i] = None

    def _dropped(self, sock: socket.socket) -> bool:
        try:
            data = sock.recv(4096)
        except BlockingIOError:
            return False
        except OSError:
            return True
        if data and (err := server_error(data)):
            self.errors_seen.append(err)
        return True

    def run(self) -> None:
        for i in range(self.count):
            self._open(i)
        self.ready.set()
        while not self.stop_event.wait(0.02):
            for i, sock in enumerate(self.socks):
                stale = self.reconnect_s is not None and time.monotonic() - self.opened_at[i] > self.reconnect_s
                if sock is None or stale or (self.reopen_dropped and self._dropped(sock)):
                    if sock is not None:
                        sock.close()
                    self._open(i)

    def finish(self) -> None:
        self.stop_event.set()
        self.join(3.0)
        for sock in self.socks:
            if sock is not None:
                sock.close()
