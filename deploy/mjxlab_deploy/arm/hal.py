"""Hardware abstraction for the 5-DOF SG90 arm.

Two interfaces, because the real arm and a simulated one differ in what they can report:

* ``ServoHAL``: what a servo driver can do (``set_joint_angles`` in degrees, ``home``,
  ``stop``). ``PCA9685ServoHAL`` implements it for a PCA9685 16-channel PWM board.
* ``SimArmHAL``: what the client loop needs from a whole arm (``set_joints``,
  ``capture_jpeg``, ``joint_state``, ``step``). The MJX-backed sim arm implements this
  (outside this package: deploy never imports JAX); ``PiArm`` adapts real servos plus a
  camera to it, and ``EchoArmHAL`` is a kinematic stand-in for tests.

SG90s have no encoders, so on the real arm the observed joint state is the last command,
exactly as during teleoperation; a sim may report its true state instead.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from typing import Any, Protocol, Sequence, runtime_checkable

import numpy as np

from . import NUM_JOINTS

SG90_LIMITS_DEG = np.array([[0.0, 180.0]] * NUM_JOINTS)
DEFAULT_HOME_DEG = np.array([90.0] * NUM_JOINTS)


def joint_vector(deg: Sequence[float], what: str = "joint angles") -> np.ndarray:
    """A finite float vector of 5 angles; NaN must never reach a servo."""
    a = np.asarray(deg, dtype=np.float64).reshape(-1)
    if a.shape != (NUM_JOINTS,):
        raise ValueError(f"{what} must have {NUM_JOINTS} values, got {a.shape[0]}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what} must be finite, got {a.tolist()}")
    return a


def limits_array(limits: Sequence[Sequence[float]]) -> np.ndarray:
    """Validate ``[[lo, hi]] * 5`` joint limits in degrees."""
    lim = np.asarray(limits, dtype=np.float64)
    if lim.shape != (NUM_JOINTS, 2) or not np.all(np.isfinite(lim)) or np.any(lim[:, 0] >= lim[:, 1]):
        raise ValueError(f"joint limits must be {NUM_JOINTS} finite [lo, hi] pairs with lo < hi, got {lim.tolist()}")
    return lim


def clamp_joints(deg: Sequence[float], limits: np.ndarray) -> np.ndarray:
    """Clamp a command into the servo limits (the last line of defence before PWM)."""
    return np.clip(joint_vector(deg), limits[:, 0], limits[:, 1])


# ----------------------------------------------------------------------------- interfaces


@runtime_checkable
class ServoHAL(Protocol):
    def set_joint_angles(self, deg: Sequence[float]) -> None: ...
    def home(self) -> None: ...
    def stop(self) -> None: ...


@runtime_checkable
class SimArmHAL(Protocol):
    """The arm as the client loop sees it. A sim implementation advances physics in
    ``step(dt)``; a real one lets wall-clock time do it."""

    def set_joints(self, deg: Sequence[float]) -> None: ...
    def capture_jpeg(self) -> bytes: ...
    def joint_state(self) -> np.ndarray: ...
    def step(self, dt: float) -> None: ...


class Camera(Protocol):
    def capture_jpeg(self) -> bytes: ...


# ----------------------------------------------------------------------------- PCA9685


@dataclass(frozen=True)
class ServoCalibration:
    """Pulse width at the two ends of a servo's travel; SG90 is about 500-2400 us over 180 deg.
    ``offset_deg`` trims a horn mounted one spline off; ``inverted`` mirrors a servo mounted
    the other way round."""

    min_us: float = 500.0
    max_us: float = 2400.0
    min_deg: float = 0.0
    max_deg: float = 180.0
    offset_deg: float = 0.0
    inverted: bool = False


def angle_to_pulse_us(deg: float, cal: ServoCalibration) -> float:
    """Linear servo model; angles outside the calibrated travel are clamped to it."""
    a = deg + cal.offset_deg
    if cal.inverted:
        a = cal.max_deg - (a - cal.min_deg)
    a = min(max(a, cal.min_deg), cal.max_deg)
    frac = (a - cal.min_deg) / (cal.max_deg - cal.min_deg)
    return cal.min_us + frac * (cal.max_us - cal.min_us)


def pulse_to_duty16(pulse_us: float, frequency_hz: float) -> int:
    """16-bit duty cycle (the adafruit PCA9685 API) for a pulse width at a PWM frequency."""
    period_us = 1e6 / frequency_hz
    return int(round(min(max(pulse_us / period_us, 0.0), 1.0) * 0xFFFF))


class PCA9685ServoHAL:
    """Five servos on a PCA9685 board (``adafruit-circuitpython-pca9685``, imported only when
    no ``driver`` is injected). Commands are clamped to ``limits_deg`` before they become
    pulses. ``stop`` moves to home and, with ``release_on_stop``, cuts PWM: an unpowered arm
    falls, so by default the board keeps holding the home pose after the process exits."""

    def __init__(
        self,
        channels: Sequence[int] = (0, 1, 2, 3, 4),
        limits_deg: Sequence[Sequence[float]] = SG90_LIMITS_DEG,
        home_deg: Sequence[float] = DEFAULT_HOME_DEG,
        calibrations: Sequence[ServoCalibration] | None = None,
        address: int = 0x40,
        frequency_hz: float = 50.0,
        release_on_stop: bool = False,
        driver: Any | None = None,
    ) -> None:
        if len(channels) != NUM_JOINTS:
            raise ValueError(f"need {NUM_JOINTS} PWM channels, got {list(channels)}")
        self.channels = tuple(int(c) for c in channels)
        self.limits = limits_array(limits_deg)
        self.home_deg = clamp_joints(home_deg, self.limits)
        self.calibrations = tuple(calibrations or [ServoCalibration()] * NUM_JOINTS)
        self.frequency_hz = float(frequency_hz)
        self.release_on_stop = release_on_stop
        self._driver = driver if driver is not None else self._open_board(address)
        self._driver.frequency = self.frequency_hz
        self.last_command: np.ndarray | None = None

    @staticmethod
    def _open_board(address: int) -> Any:
        try:
            import board  # type: ignore[import-not-found]
            import busio  # type: ignore[import-not-found]
            from adafruit_pca9685 import PCA9685  # type: ignore[import-not-found]
        except ImportError as e:
            raise RuntimeError(
                "PCA9685 servos need 'adafruit-circuitpython-pca9685' (and Blinka) on the Pi: "
                f"pip install adafruit-circuitpython-pca9685 ({e})"
            ) from None
        return PCA9685(busio.I2C(board.SCL, board.SDA), address=address)

    def duty_cycles(self, deg: Sequence[float]) -> list[int]:
        """The 16-bit duty per channel a command becomes, after clamping."""
        cmd = clamp_joints(deg, self.limits)
        return [pulse_to_duty16(angle_to_pulse_us(a, c), self.frequency_hz) for a, c in zip(cmd, self.calibrations)]

    def set_joint_angles(self, deg: Sequence[float]) -> None:
        for ch, duty in zip(self.channels, self.duty_cycles(deg)):
            self._driver.channels[ch].duty_cycle = duty
        self.last_command = clamp_joints(deg, self.limits)

    def home(self) -> None:
        self.set_joint_angles(self.home_deg)

    def stop(self) -> None:
        self.home()
        if self.release_on_stop:
            for ch in self.channels:
                self._driver.channels[ch].duty_cycle = 0
            deinit = getattr(self._driver, "deinit", None)
            if callable(deinit):
                deinit()


class Picamera2Camera:
    """The Pi camera at the seed's 640x480, JPEG-encoded by picamera2 (imported lazily)."""

    def __init__(self, width: int = 640, height: int = 480, quality: int = 85) -> None:
        try:
            from picamera2 import Picamera2  # type: ignore[import-not-found]
        except ImportError as e:
            raise RuntimeError(f"the Pi camera needs picamera2 (apt install python3-picamera2): {e}") from None
        self._cam = Picamera2()
        self._cam.configure(self._cam.create_still_configuration(main={"size": (width, height)}))
        self._cam.options["quality"] = quality
        self._cam.start()

    def capture_jpeg(self) -> bytes:
        buf = io.BytesIO()
        self._cam.capture_file(buf, format="jpeg")
        return buf.getvalue()

    def close(self) -> None:
        self._cam.stop()


class PiArm:
    """Real servos plus a camera seen through ``SimArmHAL``: the state is the last command
    (open loop, no encoders) and ``step`` is a no-op because time passes by itself."""

    def __init__(self, servos: ServoHAL, camera: Camera, start_deg: Sequence[float] = DEFAULT_HOME_DEG) -> None:
        self.servos = servos
        self.camera = camera
        self._state = joint_vector(start_deg)

    def set_joints(self, deg: Sequence[float]) -> None:
        self.servos.set_joint_angles(deg)
        clamped = getattr(self.servos, "last_command", None)  # what the servos really got
        self._state = joint_vector(deg if clamped is None else clamped)

    def capture_jpeg(self) -> bytes:
        return self.camera.capture_jpeg()

    def joint_state(self) -> np.ndarray:
        return self._state.copy()

    def step(self, dt: float) -> None:
        pass

    def close(self) -> None:
        self.servos.stop()
        close = getattr(self.camera, "close", None)
        if callable(close):
            close()


# ----------------------------------------------------------------------------- echo arm


def _pil_image() -> Any:
    try:
        from PIL import Image
    except ImportError as e:
        raise RuntimeError(f"JPEG encoding needs pillow (pip install 'mjxlab-deploy[jpeg]'): {e}") from None
    return Image


def render_echo_frame(state_deg: np.ndarray, height: int, width: int) -> np.ndarray:
    """A synthetic RGB frame that depends on the pose: a grey gradient with a bright square
    whose position follows base yaw (x) and shoulder (y), so a policy sees the arm move."""
    ys = np.linspace(40, 120, height, dtype=np.float32)[:, None]
    xs = np.linspace(0, 40, width, dtype=np.float32)[None, :]
    grey = (ys + xs).astype(np.uint8)
    img = np.repeat(grey[:, :, None], 3, axis=2)
    s = max(2, min(height, width) // 8)
    cx = int(np.clip(state_deg[0] / 180.0, 0, 1) * (width - s))
    cy = int(np.clip(state_deg[1] / 180.0, 0, 1) * (height - s))
    img[cy : cy + s, cx : cx + s] = (230, 200, 60)
    return img


class EchoArmHAL:
    """A kinematic arm for tests and dry runs: commands are clamped and become the state
    (instantly, or at ``max_speed_deg_s`` during ``step``); the camera renders a small
    synthetic scene and JPEG-encodes it with pillow. Every command is kept in ``commands``."""

    def __init__(
        self,
        limits_deg: Sequence[Sequence[float]] = SG90_LIMITS_DEG,
        start_deg: Sequence[float] = DEFAULT_HOME_DEG,
        image_size: tuple[int, int] = (480, 640),
        jpeg_quality: int = 80,
        max_speed_deg_s: float | None = None,
    ) -> None:
        self.limits = limits_array(limits_deg)
        self._state = clamp_joints(start_deg, self.limits)
        self._target = self._state.copy()
        self.height, self.width = image_size
        self.jpeg_quality = jpeg_quality
        self.max_speed = max_speed_deg_s
        self.commands: list[np.ndarray] = []
        self.sim_time = 0.0
        self.closed = False

    def set_joints(self, deg: Sequence[float]) -> None:
        self._target = clamp_joints(deg, self.limits)
        self.commands.append(self._target.copy())
        if self.max_speed is None:
            self._state = self._target.copy()

    def joint_state(self) -> np.ndarray:
        return self._state.copy()

    def step(self, dt: float) -> None:
        self.sim_time += dt
        if self.max_speed is not None:
            delta = np.clip(self._target - self._state, -self.max_speed * dt, self.max_speed * dt)
            self._state = self._state + delta

    def capture_jpeg(self) -> bytes:
        image = _pil_image().fromarray(render_echo_frame(self._state, self.height, self.width))
        buf = io.BytesIO()
        image.save(buf, format="JPEG", quality=self.jpeg_quality)
        return buf.getvalue()

    def close(self) -> None:
        self.closed = True

