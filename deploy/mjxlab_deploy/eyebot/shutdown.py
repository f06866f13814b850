"""How an EyeBot run ends: Ctrl-C / SIGTERM, errors, exit codes, and the motors stopped on every path.

``execute`` runs an ``EyeBotRunner`` under a ``SignalGuard``. The first SIGINT or SIGTERM
raises ``StopRequested`` inside the loop, so it leaves through the loop's ``finally`` blocks:
motors stopped, telemetry closed (every row written is already flushed), then the summary
JSON of the episodes finished so far. A second signal during that clean-up is only recorded.
Exit codes follow the shell: 128 + signum when stopped by a signal.
"""

from __future__ import annotations

import signal
import threading
import traceback
from typing import Any

from mjxlab_deploy.contract import ContractError
from mjxlab_deploy.eyebot.loop import EyeBotRunner, RunConfig, log, stop_motors
from mjxlab_deploy.eyebot.telemetry import mean_progress, write_summary
from mjxlab_deploy.hal import Platform

EXIT_OK, EXIT_ERROR, EXIT_CONTRACT = 0, 1, 2

SIGNAL_NAMES = {signal.SIGINT: "SIGINT (Ctrl-C)", signal.SIGTERM: "SIGTERM"}


class StopRequested(BaseException):
    """Raised by the signal handler; a BaseException so no ``except Exception`` eats it."""

    def __init__(self, signum: int) -> None:
        super().__init__(SIGNAL_NAMES.get(signum, signal.Signals(signum).name))
        self.signum = signum


class SignalGuard:
    """SIGINT/SIGTERM raise ``StopRequested`` once; later ones are only recorded.

    Disarming before the cleanup means a second Ctrl-C cannot interrupt the motor stop.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.armed = False
        self.pending: int | None = None
        self._previous: dict[int, Any] = {}

    def _handler(self, signum: int, frame: Any) -> None:
        if self.armed:
            self.armed = False
            raise StopRequested(signum)
        self.pending = signum

    def install(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return  # signal handlers can only be set from the main thread
        for s in self.SIGNALS:
            self._previous[s] = signal.signal(s, self._handler)
        self.armed = True

    def disarm(self) -> None:
        self.armed = False

    def restore(self) -> None:
        for s, h in self._previous.items():
            signal.signal(s, h)
        self._previous.clear()


def execute(config: RunConfig, platform: Platform) -> int:
    """Run with signal handling and exit codes; the motors are stopped before returning."""
    guard = SignalGuard()
    guard.install()
    code, message, stopped = EXIT_OK, "", False
    runner: EyeBotRunner | None = None
    try:
        runner = EyeBotRunner(platform, config)
        runner.run()
    except StopRequested as stop:
        code, message = 128 + stop.signum, f"stopped by {stop}"
    except KeyboardInterrupt:
        code, message = 128 + signal.SIGINT, "stopped by Ctrl-C (KeyboardInterrupt)"
    except ContractError as err:
        code, message = EXIT_CONTRACT, f"model rejected before anything moved: {err}"
    except FileNotFoundError as err:
        code, message = EXIT_CONTRACT, str(err)
    except Exception as err:
        traceback.print_exc()
        code, message = EXIT_ERROR, f"error in the control loop: {type(err).__name__}: {err}"
    finally:
        guard.disarm()
        stopped = stop_motors(platform.eye)
        guard.restore()
    if guard.pending is not None and code == EXIT_OK:
        code, message = 128 + guard.pending, f"stopped by {signal.Signals(guard.pending).name}"
    if runner is not None and config.summary is not None:
        write_summary(config.summary, runner.results, config.mode)
    if runner is not None:
        mean = mean_progress(runner.results)
        if mean is not None:
            log(f"{len(runner.results)} episodes, mean progress {mean:.4f}")
    if message:
        log(f"{message}. Motors {'stopped' if stopped else 'NOT CONFIRMED STOPPED'}.")
    return code
