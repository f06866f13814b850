"""A scriptable stand-in for RoBIOS's ``eye`` module: tests and dry runs without a robot.

Keys, PSD readings and camera frames come from scripts consumed one per call. A script
item may be a value, an exception (instance or class, raised at that call: a camera
failure, a Ctrl-C) or a zero-argument callable (called, e.g. to send a signal; its
return value, if not None, is used). Every call is recorded, every ``VWSetSpeed`` in
``speeds``, so a test can assert what the motors were told. With a ``FakeClock`` the calls
can cost scripted time, which makes loop timing testable without sleeping.
"""

from __future__ import annotations

import time
from typing import Any, Iterable, Mapping

import numpy as np

from mjxlab_deploy.hal import Platform, RealClock
from mjxlab_deploy.lanesim.camera import FRAME_HEIGHT, FRAME_WIDTH

# RoBIOS constants (values as in eyebot.h; the runner only compares them with themselves).
NOKEY, KEY1, KEY2, KEY3, KEY4, ANYKEY = 0, 1, 2, 4, 8, 0xFF
PSD_FRONT, PSD_LEFT, PSD_RIGHT = 1, 2, 3
QQVGA, QVGA, VGA = 0, 1, 2
CAMWIDTH, CAMHEIGHT = FRAME_WIDTH, FRAME_HEIGHT
PSD_CLEAR_MM = 1000


class FakeEyeExhausted(RuntimeError):
    """The key script ran dry long ago: a test would otherwise spin in the menu forever."""


class FakeClock:
    """Scripted time: ``sleep_until`` jumps, ``advance`` models the cost of a call."""

    def __init__(self, t0: float = 0.0) -> None:
        self.t = float(t0)
        self.sleeps: list[tuple[float, float]] = []  # (called at, deadline)

    def now(self) -> float:
        return self.t

    def advance(self, seconds: float) -> None:
        self.t += max(0.0, float(seconds))

    def sleep_until(self, deadline: float) -> None:
        self.sleeps.append((self.t, float(deadline)))
        self.t = max(self.t, float(deadline))


def synthetic_frame(offset_px: int = 0) -> np.ndarray:
    """A dark road with two bright lane lines, shifted by ``offset_px``: a plausible frame."""
    frame = np.full((CAMHEIGHT, CAMWIDTH), 40, dtype=np.uint8)
    for x in (30 + offset_px, 130 + offset_px):
        frame[:, max(0, x - 2) : max(0, x + 2)] = 220
    return frame


class _Script:
    """Items handed out one per call; exceptions raised, callables called, then a default."""

    def __init__(self, items: Iterable[Any], default: Any, repeat_last: bool) -> None:
        self.items = list(items)
        self.default = default
        self.repeat_last = repeat_last
        self.calls = 0

    def next(self) -> Any:
        i = self.calls
        self.calls += 1
        if i < len(self.items):
            item = self.items[i]
        elif self.repeat_last and self.items:
            item = self.items[-1]
        else:
            return self.default
        if isinstance(item, BaseException) or (isinstance(item, type) and issubclass(item, BaseException)):
            raise item
        if callable(item):
            value = item()
            return self.default if value is None else value
        return item


class FakeEye:
    """An object with the ``eye`` module's functions; pass it where the runner wants ``eye``."""

    NOKEY, KEY1, KEY2, KEY3, KEY4, ANYKEY = NOKEY, KEY1, KEY2, KEY3, KEY4, ANYKEY
    PSD_FRONT, PSD_LEFT, PSD_RIGHT = PSD_FRONT, PSD_LEFT, PSD_RIGHT
    QQVGA, QVGA, VGA = QQVGA, QVGA, VGA
    CAMWIDTH, CAMHEIGHT = CAMWIDTH, CAMHEIGHT

    def __init__(
        self,
        keys: Iterable[Any] = (),
        psd: Iterable[Any] = (),
        frames: Iterable[Any] = (),
        clock: FakeClock | None = None,
        costs_ms: Mapping[str, float] | None = None,
        max_key_reads: int = 100_000,
        real_sleep: bool = False,
        record: bool = True,
    ) -> None:
        self.keys = _Script(keys, NOKEY, repeat_last=False)
        self.psd = _Script(psd, PSD_CLEAR_MM, repeat_last=True)
        self.frames = _Script(frames, synthetic_frame(), repeat_last=True)
        self.clock = clock
        self.costs_ms = dict(costs_ms or {})
        self.max_key_reads = max_key_reads
        self.real_sleep = real_sleep
        self.record = record
        self.calls: list[tuple[str, tuple[Any, ...]]] = []
        self.speeds: list[tuple[int, int]] = []
        self.menus: list[tuple[str, str, str, str]] = []
        self.frames_shown = 0

    # -- bookkeeping
    def _record(self, name: str, *args: Any) -> None:
        if self.record:
            self.calls.append((name, args))
        if self.clock is not None and name in self.costs_ms:
            self.clock.advance(self.costs_ms[name] / 1000.0)

    @property
    def motors_stopped(self) -> bool:
        """True when the last motor command was a stop (or none was ever sent)."""
        return not self.speeds or self.speeds[-1] == (0, 0)

    def count(self, name: str) -> int:
        return sum(1 for n, _ in self.calls if n == name)

    # -- camera and LCD
    def CAMInit(self, resolution: int) -> int:
        self._record("CAMInit", resolution)
        return 0

    def CAMGetGray(self) -> Any:
        self._record("CAMGetGray")
        return self.frames.next()

    def LCDClear(self) -> int:
        self._record("LCDClear")
        return 0

    def LCDImageStart(self, x: int, y: int, xs: int, ys: int) -> int:
        self._record("LCDImageStart", x, y, xs, ys)
        return 0

    def LCDImageGray(self, img: Any) -> int:
        self._record("LCDImageGray")
        self.frames_shown += 1
        return 0

    def LCDMenu(self, s1: str, s2: str, s3: str, s4: str) -> int:
        self._record("LCDMenu", s1, s2, s3, s4)
        if self.record:
            self.menus.append((s1, s2, s3, s4))
        return 0

    def LCDPrintf(self, text: str, *args: Any) -> int:
        self._record("LCDPrintf", text, *args)
        return 0

    # -- keys, sensors, motors, time
    def KEYRead(self) -> int:
        self._record("KEYRead")
        if self.keys.calls >= self.max_key_reads:
            raise FakeEyeExhausted(f"KEYRead called {self.keys.calls} times; key script exhausted")
        return int(self.keys.next())

    def PSDGet(self, psd: int) -> int:
        self._record("PSDGet", psd)
        return int(self.psd.next())

    def VWSetSpeed(self, lin: int, ang: int) -> int:
        self._record("VWSetSpeed", lin, ang)
        if not self.record:
            self.speeds.clear()  # a long dry run keeps only the last command
        self.speeds.append((int(lin), int(ang)))
        return 0

    def OSWait(self, ms: int) -> int:
        self._record("OSWait", ms)
        if self.clock is not None:
            self.clock.advance(ms / 1000.0)
        elif self.real_sleep:
            time.sleep(ms / 1000.0)
        return 0


def make_fake_platform() -> Platform:
    """``--hal fake``: synthetic frames, clear PSD, no keys, real clock (a dry run of timing)."""
    eye = FakeEye(real_sleep=True, max_key_reads=10**12, record=False)
    return Platform(eye=eye, clock=RealClock(), name="fake")
