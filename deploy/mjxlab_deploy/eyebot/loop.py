"""The EyeBot control loop: seed 004's LCD menu and a fixed-period loop on an injected platform.

The behaviour of seed 004's ``runONNXModel.py`` (LCD menu train / eval / model / exit,
camera frame on the LCD, pause/play in eval, front-PSD failsafe, model switching through
a folder's ``*.onnx``, episode and step budgets), plus what the seed lacked on the robot:

* the contract is checked before anything moves (``LanePolicy`` raises ``ContractError``);
* a fixed-period loop on absolute deadlines ``t0 + k * period``: each cycle sleeps the
  period minus what capture, preprocessing, inference and actuation took, never drifts,
  and after an overrun skips to the next free slot instead of bursting to catch up;
* per-frame telemetry (``eyebot/telemetry.py``: stage times, period, jitter, command, PSD,
  pause state);
* motors stopped at start-up, after every episode and on every way out of ``run``.

The ``eye`` module, the clock and the episode oracle are injected (``hal.Platform``), so
the same loop runs on RoBIOS, in the lane simulator (sim time) and under a fake in tests.
Signals and exit codes: ``eyebot/shutdown.py``; the command line: ``eyebot/runner.py``.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from mjxlab_deploy.contract import ContractError
from mjxlab_deploy.eyebot.telemetry import TELEMETRY_COLUMNS, Cycle, EpisodeResult, cycle_row
from mjxlab_deploy.hal import Platform
from mjxlab_deploy.lane_policy import EVAL, TRAIN, LanePolicy
from mjxlab_deploy.lanesim.camera import FRAME_HEIGHT, FRAME_WIDTH
from mjxlab_deploy.lanesim.rules import EVAL_MAX_STEPS
from mjxlab_deploy.telemetry import TelemetryWriter

PROG = "mjxlab-eyebot"
DEFAULT_EPISODES = 9_999_999  # seed: "run until stopped"
DEFAULT_FRONT_THRESHOLD_MM = 150  # seed: PSD(front) pause threshold
IDLE_POLL_MS = 50  # menu key polling; the seed busy-waited
STOP_RETRIES = 3


def log(message: str) -> None:
    """Operator messages go to stderr, prefixed so they stand out from onnxruntime's."""
    print(f"[{PROG}] {message}", file=sys.stderr, flush=True)


# ----- small pure pieces -------------------------------------------------------------------
def next_slot(t0: float, period: float, k: int, now: float) -> int:
    """Index of the next deadline ``t0 + j * period`` not in the past, ``j > k``.

    Absolute deadlines keep the loop on its grid (no drift); when a cycle overruns the
    missed slots are skipped (``j - k - 1`` of them) rather than run back to back.
    """
    j = k + 1
    if t0 + j * period >= now:
        return j
    j = max(j, math.ceil((now - t0) / period))
    while t0 + j * period < now:  # guard against float rounding in ceil
        j += 1
    return j


def is_blocked(psd_mm: int | None, threshold_mm: int) -> bool:
    """Front PSD failsafe: block on a valid reading nearer than the threshold.

    ``<= 0`` is the sensor's "no return" (clear, as in the seed); ``None`` is a failed
    read, treated as blocked because a robot that cannot see ahead must not drive.
    A threshold ``<= 0`` disables the failsafe.
    """
    if threshold_mm <= 0:
        return False
    if psd_mm is None:
        return True
    return 0 < psd_mm < threshold_mm


def read_psd(eye: Any) -> int | None:
    """Front PSD in mm, None if the read failed (lists: first element, as the seed did)."""
    try:
        d = eye.PSDGet(eye.PSD_FRONT)
        if isinstance(d, (list, tuple)):
            d = d[0] if d else 0
        return int(d)
    except Exception:
        return None


def stop_motors(eye: Any) -> bool:
    """``VWSetSpeed(0, 0)``, retried; True once a stop was accepted."""
    for _ in range(STOP_RETRIES):
        try:
            eye.VWSetSpeed(0, 0)
            return True
        except Exception as err:  # keep trying: this is the safety path
            last = err
    log(f"WARNING: could not stop the motors: {last!r}")
    return False


def discover_models(initial: str | Path | None) -> tuple[list[Path], int]:
    """The ``*.onnx`` of the folder (of ``initial``), sorted, and the index to start at."""
    if initial is None:
        models = sorted(Path.cwd().glob("*.onnx"))
        return [m.resolve() for m in models], 0
    p = Path(initial)
    if p.is_dir():
        return sorted(m.resolve() for m in p.glob("*.onnx")), 0
    if not p.is_file():
        raise FileNotFoundError(f"no such model file or folder: {p}")
    p = p.resolve()
    models = sorted(m.resolve() for m in p.parent.glob("*.onnx"))
    if p not in models:
        models.insert(0, p)
    return models, models.index(p)


class KeyEdges:
    """Report a key once per press: a held key must not toggle pause every cycle."""

    def __init__(self, read: Callable[[], int]) -> None:
        self.read = read
        self.last = 0

    def __call__(self) -> int:
        key = self.read()
        pressed = key if key != self.last else 0
        self.last = key
        return pressed


# ----- configuration -----------------------------------------------------------------------
@dataclass(frozen=True)
class RunConfig:
    """Everything the runner needs besides the platform; built from the CLI or by tests."""

    models: tuple[Path, ...]
    model_index: int = 0
    mode: str | None = None  # None: interactive LCD menu; "eval"/"train": scripted
    episodes: int = DEFAULT_EPISODES
    max_steps: int = EVAL_MAX_STEPS
    front_threshold_mm: int = DEFAULT_FRONT_THRESHOLD_MM
    limit_deg: float | None = None  # overrides the model metadata
    speed_mm_s: float | None = None
    period_ms: float | None = None
    seed: int | None = None
    threads: int = 1
    telemetry: Path | None = None
    summary: Path | None = None
    show_frames: bool = True


# ----- the runner ----------------------------------------------------------------------------
class EyeBotRunner:
    """The seed's menu and control loop on an injected platform; motors stop on any exit."""

    def __init__(
        self,
        platform: Platform,
        config: RunConfig,
        load: Callable[[Path, RunConfig], LanePolicy] | None = None,
    ) -> None:
        if not config.models:
            raise FileNotFoundError("no .onnx model found; pass --onnx FILE_OR_FOLDER")
        self.platform = platform
        self.eye = platform.eye
        self.config = config
        self.load = load or load_policy
        self.models = list(config.models)
        self.index = config.model_index
        self.policy: LanePolicy | None = None
        self.results: list[EpisodeResult] = []
        self.telemetry: TelemetryWriter | None = None
        self._episode = 0
        self._cycle = 0
        self._t_run0 = 0.0
        self._blocked = False
        self._keys = KeyEdges(self.eye.KEYRead)  # one keypad: a key held across menu/loop is one press

    # -- derived settings
    @property
    def period_s(self) -> float:
        assert self.policy is not None
        return (self.config.period_ms or self.policy.meta.control_period_ms) / 1000.0

    @property
    def speed(self) -> int:
        assert self.policy is not None
        return int(round(self.config.speed_mm_s or self.policy.meta.forward_speed_mm_s))

    # -- top level
    def run(self) -> list[EpisodeResult]:
        """Load (contract check first), then the menu or the scripted mode; always stop."""
        try:
            stop_motors(self.eye)  # whatever ran before us
            self.policy = self.load(self.models[self.index], self.config)
            log(f"model {self.policy.describe()}")
            if self.config.telemetry is not None:
                self.telemetry = TelemetryWriter(self.config.telemetry, TELEMETRY_COLUMNS)
            self._init_devices()
            self._t_run0 = self.platform.clock.now()
            if self.config.mode is None:
                self._menu()
            else:
                self._run_mode(self.config.mode)
        finally:
            stop_motors(self.eye)
            if self.telemetry is not None:
                self.telemetry.close()
        return self.results

    def _init_devices(self) -> None:
        eye = self.eye
        eye.CAMInit(eye.QQVGA)
        eye.LCDClear()
        eye.LCDImageStart(0, 0, FRAME_WIDTH, FRAME_HEIGHT)

    # -- LCD menus (seed layout)
    def _draw_idle(self) -> None:
        self.eye.LCDMenu("train", "eval", "model", "exit")

    def _draw_running(self, mode: str, paused: bool) -> None:
        if mode == EVAL:
            self.eye.LCDMenu("play" if paused else "pause", "", "", "exit")
        else:
            self.eye.LCDMenu("running", "", "", "exit")

    def _lcd_text(self, text: str) -> None:
        printf = getattr(self.eye, "LCDPrintf", None)
        if printf is not None:
            try:
                printf(text + "\n")
            except Exception:
                pass

    def _menu(self) -> None:
        """Idle: KEY1 train, KEY2 eval, KEY3 next model, KEY4 exit (seed 004)."""
        eye, keys = self.eye, self._keys
        self._draw_idle()
        while True:
            key = keys()
            if key == eye.KEY1:
                self._run_mode(TRAIN)
                self._draw_idle()
            elif key == eye.KEY2:
                self._run_mode(EVAL)
                self._draw_idle()
            elif key == eye.KEY3:
                self._switch_model()
                self._draw_idle()
            elif key == eye.KEY4:
                eye.LCDClear()
                return
            else:
                eye.OSWait(IDLE_POLL_MS)

    def _switch_model(self) -> None:
        """Next loadable model of the folder (rescanned); broken ones are reported, skipped."""
        current = self.models[self.index]
        models, _ = discover_models(current.parent)
        if current not in models:  # deleted meanwhile: still the one that is loaded
            models = sorted([*models, current])
        start = models.index(current)
        for j in range(1, len(models) + 1):
            candidate = models[(start + j) % len(models)]
            if candidate == current:
                break
            try:
                policy = self.load(candidate, self.config)
            except ContractError as err:
                log(f"skipping model: {err}")
                self._lcd_text(f"bad model {candidate.name}")
                continue
            self.policy, self.models, self.index = policy, models, models.index(candidate)
            log(f"model {policy.describe()}")
            self._lcd_text(f"model {candidate.name}")
            return
        self.models, self.index = models, start
        log(f"no other loadable model in {current.parent}; keeping {current.name}")

    def _run_mode(self, mode: str) -> bool:
        """The episode budget of one mode; False if the operator aborted with KEY4."""
        for _ in range(self.config.episodes):
            result = self._run_episode(mode)
            self.results.append(result)
            prog = "" if result.progress is None else f", progress {result.progress:.3f}"
            log(
                f"episode {result.episode} {mode} {result.model}: {result.steps} steps "
                f"({result.reason}){prog}, paused {result.paused_cycles}, overruns {result.overruns}"
            )
            if result.reason == "aborted":
                return False
        return True

    # -- the control loop
    def _run_episode(self, mode: str) -> EpisodeResult:
        """Fixed-period cycles until the step budget, the simulator's end or KEY4."""
        assert self.policy is not None
        eye, clock, timer, keys = self.eye, self.platform.clock, self.platform.timer, self._keys
        episode = self._episode
        self._episode += 1
        self.platform.episodes.begin(episode)
        period = self.period_s
        user_paused = False
        self._draw_running(mode, user_paused)
        steps = paused = overruns = 0
        reason = "budget"
        t0, k, prev_start = clock.now(), 0, None
        try:
            while steps < self.config.max_steps:
                start = clock.now()
                if self.platform.episodes.done():
                    reason = "done"
                    break
                tk = timer()
                key = keys()
                key_s = timer() - tk
                if key == eye.KEY4:
                    reason = "aborted"
                    break
                if mode == EVAL and key == eye.KEY1:
                    user_paused = not user_paused
                    self._draw_running(mode, user_paused)
                c = self._cycle_once(mode, user_paused)
                c.io_s += key_s
                if c.pause_reason:
                    paused += 1
                else:
                    steps += 1
                k_next = next_slot(t0, period, k, clock.now())
                overrun = k_next - k - 1
                overruns += overrun > 0
                self._write_row(mode, episode, steps, start, t0 + k * period, prev_start, overrun, c)
                prev_start, k = start, k_next
                clock.sleep_until(t0 + k * period)
        finally:
            stop_motors(eye)
        return EpisodeResult(
            episode=episode,
            mode=mode,
            model=self.models[self.index].name,
            steps=steps,
            reason=reason,
            progress=self.platform.episodes.progress(),
            paused_cycles=paused,
            overruns=overruns,
        )

    def _cycle_once(self, mode: str, user_paused: bool) -> Cycle:
        """Capture, show, failsafe, then infer and drive (or stop while paused)."""
        assert self.policy is not None
        eye, timer, c = self.eye, self.platform.timer, Cycle()
        t1 = timer()
        frame = eye.CAMGetGray()
        t2 = timer()
        if self.config.show_frames:
            eye.LCDImageGray(frame)
        c.psd_mm = read_psd(eye) if self.config.front_threshold_mm > 0 else None
        blocked = is_blocked(c.psd_mm, self.config.front_threshold_mm)
        self._report_obstacle(blocked, c.psd_mm)
        t3 = timer()
        c.capture_s, c.io_s = t2 - t1, t3 - t2
        c.pause_reason = "user" if (mode == EVAL and user_paused) else ("psd" if blocked else "")
        if c.pause_reason:
            stop_motors(eye)
            c.actuation_s = timer() - t3
            return c
        obs = self.policy.preprocess(frame)
        t4 = timer()
        c.action = self.policy.act(obs, mode)
        t5 = timer()
        c.speed = self.speed
        eye.VWSetSpeed(c.speed, c.action.steer_cmd)
        t6 = timer()
        c.preprocess_s, c.inference_s, c.actuation_s = t4 - t3, t5 - t4, t6 - t5
        return c

    def _report_obstacle(self, blocked: bool, psd_mm: int | None) -> None:
        """Say so when the failsafe engages and releases (not every cycle)."""
        if blocked and not self._blocked:
            if psd_mm is None:
                log("front PSD read failed: motors stopped until it reads clear "
                    "(--front-threshold-mm 0 disables the failsafe)")
            else:
                log(f"obstacle ahead: front PSD {psd_mm} mm < {self.config.front_threshold_mm} mm, "
                    "motors stopped until clear")
            self._lcd_text("obstacle: stopped")
        elif self._blocked and not blocked:
            log(f"front clear (PSD {psd_mm} mm): resuming")
        self._blocked = blocked

    def _write_row(
        self,
        mode: str,
        episode: int,
        step: int,
        start: float,
        deadline: float,
        prev_start: float | None,
        overrun: int,
        c: Cycle,
    ) -> None:
        if self.telemetry is not None:
            row = cycle_row(
                c,
                cycle=self._cycle,
                episode=episode,
                step=step,
                mode=mode,
                model=self.models[self.index].name,
                t=start - self._t_run0,
                period_s=None if prev_start is None else start - prev_start,
                jitter_s=start - deadline,
                overrun=overrun,
                progress=self.platform.episodes.progress(),
            )
            self.telemetry.write(row)
        self._cycle += 1


def load_policy(path: Path, config: RunConfig) -> LanePolicy:
    """The shared ONNX runner with this run's threads, noise seed and limit override."""
    return LanePolicy(path, threads=config.threads, seed=config.seed, steering_limit_deg=config.limit_deg)
