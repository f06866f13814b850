"""The EyeBot runner on a fake ``eye``: safety on every exit path, timing, telemetry, menu."""

from __future__ import annotations

import csv
import os
import signal
from pathlib import Path

import numpy as np
import pytest

import _lane_onnx as lane
from mjxlab_deploy.eyebot.loop import EyeBotRunner, RunConfig, is_blocked, load_policy, next_slot
from mjxlab_deploy.eyebot.runner import main
from mjxlab_deploy.eyebot.shutdown import SignalGuard, execute
from mjxlab_deploy.eyebot.telemetry import TELEMETRY_COLUMNS
from mjxlab_deploy.hal import Platform
from mjxlab_deploy.hal.fake_eye import KEY1, KEY2, KEY3, KEY4, NOKEY, FakeClock, FakeEye, synthetic_frame

SPEED = 150  # forward_speed_mm_s of the test models
BRIEF_COLUMNS = (
    "episode", "step", "t", "capture_ms", "preprocess_ms", "inference_ms", "actuation_ms",
    "period_ms", "jitter_ms", "steer_cmd", "mu", "psd_mm", "paused",
)  # fmt: skip


@pytest.fixture
def model(tmp_path) -> Path:
    return lane.lane_model(tmp_path / "models" / "a.onnx")


def fake(**kwargs) -> tuple[FakeEye, Platform]:
    """A fake eye on a scripted clock: nothing sleeps, every call is recorded."""
    clock = FakeClock()
    eye = FakeEye(clock=clock, **kwargs)
    return eye, Platform(eye=eye, clock=clock, timer=clock.now, name="fake")


def scripted(models, **kw) -> RunConfig:
    kw.setdefault("mode", "eval")
    kw.setdefault("episodes", 1)
    kw.setdefault("max_steps", 5)
    return RunConfig(models=tuple(models), **kw)


def driving(eye: FakeEye) -> list[tuple[int, int]]:
    return [s for s in eye.speeds if s != (0, 0)]


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


# ----- a normal run --------------------------------------------------------------------------
def test_scripted_eval_drives_with_policy_commands_then_stops(model):
    frame = synthetic_frame(10)
    eye, platform = fake(frames=[frame])
    results = EyeBotRunner(platform, scripted([model], max_steps=5)).run()
    policy = load_policy(model, scripted([model]))
    cmd = policy.act(policy.preprocess(frame)).steer_cmd
    assert driving(eye) == [(SPEED, cmd)] * 5
    assert eye.motors_stopped and results[0].steps == 5 and results[0].reason == "budget"
    assert eye.frames_shown == 5  # every frame went to the LCD


# ----- safety: every exit path stops the motors ----------------------------------------------
def test_exception_in_loop_stops_motors_and_reraises(model):
    eye, platform = fake(frames=[synthetic_frame(), synthetic_frame(), RuntimeError("camera unplugged")])
    with pytest.raises(RuntimeError, match="camera unplugged"):
        EyeBotRunner(platform, scripted([model], max_steps=50)).run()
    assert len(driving(eye)) == 2 and eye.motors_stopped


def test_exception_exit_code_and_message(model, capsys):
    eye, platform = fake(frames=[synthetic_frame(), RuntimeError("camera unplugged")])
    assert execute(scripted([model], max_steps=50), platform) == 1
    err = capsys.readouterr().err
    assert "camera unplugged" in err and "Motors stopped" in err
    assert eye.motors_stopped


def test_psd_obstacle_stops_motors_while_blocked_and_resumes(model, tmp_path, capsys):
    psd = [1000, 1000, 90, 60, 90, 1000, 1000]
    eye, platform = fake(psd=psd)
    cfg = scripted([model], max_steps=4, telemetry=tmp_path / "t.csv")
    results = EyeBotRunner(platform, cfg).run()
    # what the motors were told right after each PSD reading
    after = []
    for i, (name, _) in enumerate(eye.calls):
        if name == "PSDGet":
            after.append(next(args for n, args in eye.calls[i:] if n == "VWSetSpeed"))
    blocked = [mm < 150 for mm in psd]
    assert all((cmd == (0, 0)) == b for cmd, b in zip(after, blocked)), after
    assert after[-1][0] == SPEED  # resumed once clear
    assert results[0].steps == 4 and results[0].paused_cycles == 3  # paused cycles don't count
    rows = read_csv(tmp_path / "t.csv")
    assert [r["pause_reason"] for r in rows] == ["", "", "psd", "psd", "psd", "", ""]
    err = capsys.readouterr().err
    assert "obstacle ahead: front PSD 90 mm < 150 mm" in err and "resuming" in err
    assert err.count("obstacle ahead") == 1  # said once, not every cycle


def test_psd_semantics():
    assert is_blocked(149, 150) and not is_blocked(150, 150)
    assert not is_blocked(0, 150) and not is_blocked(-1, 150)  # no return: clear, as in the seed
    assert is_blocked(None, 150)  # a failed read: stop, a blind robot must not drive
    assert not is_blocked(10, 0)  # threshold 0 disables the failsafe


def test_psd_read_failure_holds_motors(model):
    eye, platform = fake(psd=[OSError("i2c"), OSError("i2c"), 1000])
    results = EyeBotRunner(platform, scripted([model], max_steps=2)).run()
    assert results[0].paused_cycles == 2 and results[0].steps == 2 and eye.motors_stopped


@pytest.mark.parametrize("signum, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_stops_motors_with_message(model, capsys, signum, code):
    before = signal.getsignal(signum)
    kill = lambda: os.kill(os.getpid(), signum)  # noqa: E731
    eye, platform = fake(keys=[NOKEY, NOKEY, kill])
    assert execute(scripted([model], max_steps=100), platform) == code
    err = capsys.readouterr().err
    assert signal.Signals(signum).name in err and "Motors stopped" in err
    assert len(driving(eye)) == 2 and eye.motors_stopped
    assert signal.getsignal(signum) is before  # handler restored


def test_keyboard_interrupt_from_hal_stops_motors(model, capsys):
    eye, platform = fake(keys=[NOKEY, KeyboardInterrupt])
    assert execute(scripted([model], max_steps=100), platform) == 130
    assert "Ctrl-C" in capsys.readouterr().err and eye.motors_stopped


def test_second_signal_during_cleanup_cannot_abort_the_stop():
    guard = SignalGuard()
    guard.install()
    try:
        guard.disarm()
        os.kill(os.getpid(), signal.SIGINT)  # would raise if still armed
        assert guard.pending == signal.SIGINT
    finally:
        guard.restore()


def test_wrong_contract_model_never_moves(tmp_path, capsys):
    broken = lane.lane_model(tmp_path / "bad.onnx", output_names=("mu_u", "sigma", "value"))
    eye, platform = fake()
    assert execute(scripted([broken]), platform) == 2
    err = capsys.readouterr().err
    assert "std_u" in err and "'sigma'" in err and "Motors stopped" in err
    assert driving(eye) == [] and eye.speeds and eye.motors_stopped
    assert eye.count("CAMInit") == 0  # rejected before the robot was even set up


def test_wrong_contract_via_cli(tmp_path, capsys):
    broken = lane.lane_model(tmp_path / "bad.onnx", obs_shape=("N", 3, 120, 160))
    assert main(["--hal", "fake", "--onnx", str(broken), "--episodes", "1"]) == 2
    assert "[N,3,120,160]" in capsys.readouterr().err


# ----- fixed-rate loop -----------------------------------------------------------------------
def test_next_slot_arithmetic():
    assert next_slot(0.0, 0.1, 0, 0.02) == 1  # on time: the next grid point
    assert next_slot(0.0, 0.1, 0, 0.1) == 1  # exactly at the deadline: zero sleep, no skip
    assert next_slot(0.0, 0.1, 0, 0.25) == 3  # overran 2.5 periods: skip slots 1 and 2
    assert next_slot(0.0, 0.1, 7, 0.0) == 8  # never goes back
    t0, k = 12345.678, 0
    for _ in range(1000):  # 1000 cycles of 30 ms work: deadline 1000 is exactly t0 + 100 s
        k = next_slot(t0, 0.1, k, t0 + k * 0.1 + 0.03)
    assert k == 1000 and t0 + k * 0.1 == pytest.approx(t0 + 100.0, abs=1e-9)


class SlowPolicy:
    """The real policy, but preprocessing and inference cost scripted clock time."""

    def __init__(self, policy, clock: FakeClock, pre_ms: float, inf_ms: float) -> None:
        self._p, self._clock, self._pre, self._inf = policy, clock, pre_ms, inf_ms

    def __getattr__(self, name):
        return getattr(self._p, name)

    def preprocess(self, frame):
        self._clock.advance(self._pre / 1e3)
        return self._p.preprocess(frame)

    def act(self, obs, mode):
        self._clock.advance(self._inf / 1e3)
        return self._p.act(obs, mode)


def test_loop_sleeps_period_minus_work_on_absolute_deadlines(model, tmp_path):
    clock = FakeClock()
    stall = lambda: (clock.advance(0.250), synthetic_frame())[1]  # noqa: E731  one slow capture
    costs = {"KEYRead": 1, "CAMGetGray": 10, "LCDImageGray": 1, "PSDGet": 1, "VWSetSpeed": 2}
    frames = [synthetic_frame()] * 4 + [stall] + [synthetic_frame()]
    eye = FakeEye(clock=clock, costs_ms=costs, frames=frames)
    platform = Platform(eye=eye, clock=clock, timer=clock.now)
    cfg = scripted([model], max_steps=8, telemetry=tmp_path / "t.csv")
    runner = EyeBotRunner(platform, cfg, load=lambda p, c: SlowPolicy(load_policy(p, c), clock, 3, 5))
    runner.run()
    t0 = 0.002  # the start-up stop cost 2 ms
    sleeps = clock.sleeps
    work = 0.001 + 0.010 + 0.001 + 0.001 + 0.003 + 0.005 + 0.002  # 23 ms
    for k, (called, deadline) in enumerate(sleeps[:4], start=1):
        assert deadline == pytest.approx(t0 + k * 0.1)  # on the grid, no drift
        assert deadline - called == pytest.approx(0.1 - work)  # period minus the work
    # cycle 5 took 273 ms: slots 5 and 6 are skipped, the grid is kept
    assert sleeps[4][1] == pytest.approx(t0 + 0.7)
    assert [d for _, d in sleeps[5:]] == pytest.approx([t0 + 0.8, t0 + 0.9, t0 + 1.0])
    rows = read_csv(tmp_path / "t.csv")
    assert [int(r["overrun"]) for r in rows] == [0, 0, 0, 0, 2, 0, 0, 0]
    assert [float(r["period_ms"]) for r in rows[1:]] == pytest.approx([100] * 4 + [300, 100, 100])
    assert all(float(r["jitter_ms"]) == pytest.approx(0) for r in rows)
    assert float(rows[0]["inference_ms"]) == pytest.approx(5) and float(rows[0]["capture_ms"]) == pytest.approx(10)
    assert float(rows[0]["preprocess_ms"]) == pytest.approx(3) and float(rows[0]["actuation_ms"]) == pytest.approx(2)


# ----- telemetry -----------------------------------------------------------------------------
def test_telemetry_csv_is_complete_and_matches_the_motors(model, tmp_path):
    eye, platform = fake(psd=[1000, 1000, 50, 1000], keys=[NOKEY, NOKEY, NOKEY, NOKEY, KEY1, NOKEY, KEY1])
    cfg = scripted([model], episodes=2, max_steps=4, telemetry=tmp_path / "run" / "t.csv")
    results = EyeBotRunner(platform, cfg).run()
    rows = read_csv(tmp_path / "run" / "t.csv")
    assert set(BRIEF_COLUMNS) <= set(rows[0]) and tuple(rows[0]) == TELEMETRY_COLUMNS
    assert len(rows) == sum(r.steps + r.paused_cycles for r in results)
    assert [int(r["cycle"]) for r in rows] == list(range(len(rows)))
    assert sorted({int(r["episode"]) for r in rows}) == [0, 1]
    for r in rows:
        for col in ("t", "capture_ms", "preprocess_ms", "inference_ms", "actuation_ms", "jitter_ms", "psd_mm"):
            float(r[col])  # every number present
        assert (r["mu"] == "") == (r["paused"] == "1")  # no action only while paused
    # KEY1 toggles on a press (a held key is not a new press), so play needs a second press
    assert [r["pause_reason"] for r in rows if r["paused"] == "1"] == ["psd", "user", "user"]
    assert sum(r["period_ms"] == "" for r in rows) == 2  # undefined only at an episode's first cycle
    sent = [a for n, a in eye.calls if n == "VWSetSpeed"][1:]  # after the start-up stop
    logged = [(int(r["speed_mm_s"]), int(r["steer_cmd"])) for r in rows]
    assert [s for s in sent if s != (0, 0)] == [s for s in logged if s != (0, 0)]
    t = [float(r["t"]) for r in rows]
    assert t == sorted(t)


# ----- menu, pause, model switching ------------------------------------------------------------
def test_menu_eval_pause_play_then_exit(model):
    keys = [KEY2, NOKEY, KEY1, NOKEY, KEY1, NOKEY, NOKEY, NOKEY, KEY4]
    eye, platform = fake(keys=keys)
    results = EyeBotRunner(platform, RunConfig(models=(model,), episodes=1, max_steps=4)).run()
    assert eye.menus[0] == ("train", "eval", "model", "exit")
    assert ("pause", "", "", "exit") in eye.menus and ("play", "", "", "exit") in eye.menus
    assert eye.menus[-1] == ("train", "eval", "model", "exit")  # back to idle, then KEY4
    assert results[0].mode == "eval" and results[0].steps == 4 and results[0].paused_cycles == 2
    assert eye.motors_stopped and eye.count("LCDClear") == 2


def test_held_key_toggles_pause_once(model):
    eye, platform = fake(keys=[NOKEY, KEY1, KEY1, KEY1, NOKEY, KEY1])  # KEY1 held for 3 cycles
    results = EyeBotRunner(platform, scripted([model], max_steps=3)).run()
    assert results[0].paused_cycles == 4 and results[0].steps == 3
    # KEY4 held while aborting an episode must not also exit from the menu
    keys = [KEY2, NOKEY, KEY4, KEY4, NOKEY, KEY2, NOKEY, NOKEY, NOKEY, KEY4]
    eye, platform = fake(keys=keys)
    results = EyeBotRunner(platform, RunConfig(models=(model,), episodes=1, max_steps=3)).run()
    assert [r.reason for r in results] == ["aborted", "budget"] and eye.motors_stopped


def test_menu_key4_aborts_an_episode_and_train_mode_explores(model):
    keys = [KEY1, NOKEY, NOKEY, KEY4, NOKEY, KEY4]
    eye, platform = fake(keys=keys)
    results = EyeBotRunner(platform, RunConfig(models=(model,), episodes=5, max_steps=100, seed=3)).run()
    assert len(results) == 1 and results[0].reason == "aborted" and results[0].steps == 2
    assert results[0].mode == "train" and ("running", "", "", "exit") in eye.menus
    assert len(set(driving(eye))) == 2  # u = mu + std * eps: the commands differ
    assert eye.motors_stopped


def test_model_switching_cycles_the_folder(tmp_path):
    folder = tmp_path / "models"
    a = lane.lane_model(folder / "a.onnx")
    lane.lane_model(folder / "b.onnx", metadata=lane.meta_with(steering_limit_deg="30"))
    c = lane.lane_model(folder / "c.onnx", obs_shape=("N", 1, 60, 80))  # broken: skipped
    loaded = []

    def load(path, cfg):
        loaded.append(path.name)
        return load_policy(path, cfg)

    keys = [KEY3, NOKEY, KEY3, NOKEY, KEY3, NOKEY, KEY4]
    eye, platform = fake(keys=keys)
    runner = EyeBotRunner(platform, RunConfig(models=(a.resolve(),)), load=load)
    runner.run()
    assert loaded == ["a.onnx", "b.onnx", "c.onnx", "a.onnx", "b.onnx"]
    assert runner.policy.path.name == "b.onnx" and runner.policy.steering_limit_deg == 30.0
    assert c.exists() and driving(eye) == []


def test_cli_discovers_the_folder_and_starts_at_the_given_model(tmp_path, capsys):
    from mjxlab_deploy.eyebot.loop import discover_models

    folder = tmp_path / "m"
    paths = [lane.lane_model(folder / f"{n}.onnx") for n in ("x", "y", "z")]
    models, index = discover_models(paths[1])
    assert [m.name for m in models] == ["x.onnx", "y.onnx", "z.onnx"] and index == 1
    assert discover_models(folder) == (models, 0)
    assert main(["--hal", "fake", "--onnx", str(tmp_path / "nope.onnx")]) == 2
    assert "nope.onnx" in capsys.readouterr().err


def test_frames_as_bytes_like_robios(model):
    eye, platform = fake(frames=[np.full((120, 160), 200, np.uint8).tobytes()])
    results = EyeBotRunner(platform, scripted([model], max_steps=2)).run()
    assert results[0].steps == 2 and driving(eye)[0][1] == int(90 * np.tanh(4 * 200 / 255 - 2))
