"""Helpers for the arm runtime tests: a tiny ACT-shaped ONNX model built with onnx.helper,
JPEG frames, log capture across threads, socket round trips. No JAX: deploy stands alone."""

from __future__ import annotations

import io
import json
import logging
import socket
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
