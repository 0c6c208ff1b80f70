"""Child processes of the project's drivers (demo, paper, soak, benchmarks), never left behind.

    with Children() as children:
        proc = children.start("sim_plant_node", cmd, log_path)
        ...

- Every child leads its own session (so a terminal's Ctrl-C reaches the driver only, and
  the driver stops the children in order) and is asked by the kernel to get SIGTERM if the
  driver dies (``PR_SET_PDEATHSIG``), even by SIGKILL.
- SIGTERM to the driver raises :class:`Stopped` in its main thread (SIGINT raises
  ``KeyboardInterrupt`` as usual), so its ``finally`` blocks and this context manager run:
  on leaving, every child still running gets SIGINT, then SIGTERM, then SIGKILL, each after
  a grace period, and is waited for. An exception raised by a signal handler can surface as
  another one where the signal interrupts a C extension (pybind11, in rclpy's
  ``take_message``, turns it into ``RuntimeError: Unable to convert call argument``), so the
  handlers also record the signal, and :func:`guarded` treats whatever ends ``main`` after a
  signal as that signal's stop.
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import FrameType

__all__ = ["Children", "Stopped", "stop_on_signals", "ros_defaults", "guarded", "stop_group"]

_PR_SET_PDEATHSIG = 1


class Stopped(KeyboardInterrupt):
    """The driver got SIGTERM (a subclass of KeyboardInterrupt, so both stop it the same way)."""


#: The stop signals received, first first (see the module docstring).
_received: list[int] = []


def _raise_stopped(signum: int, _frame: FrameType | None) -> None:
    _received.append(signum)
    if signum == signal.SIGINT:
        raise KeyboardInterrupt
    raise Stopped(signal.Signals(signum).name)


def stop_on_signals() -> None:
    """SIGTERM raises :class:`Stopped`; SIGINT raises KeyboardInterrupt, also in a background job."""
    signal.signal(signal.SIGTERM, _raise_stopped)
    signal.signal(signal.SIGINT, _raise_stopped)


def guarded(main, argv=None, name: str = "") -> int:
    """Run a driver's ``main(argv)``: SIGINT and SIGTERM stop it (its children stopped by then),
    with one line on stderr and exit status 130 (SIGINT) or 143 (SIGTERM); also when the
    handler's exception surfaced as another one (the module docstring)."""
    stop_on_signals()
    try:
        return main(argv)
    except BaseException as exc:
        if not _received and not isinstance(exc, KeyboardInterrupt):
            raise
        sig = signal.Signals(_received[0]) if _received else signal.SIGINT  # Stopped comes only with a signal
        how = "" if isinstance(exc, KeyboardInterrupt) else f" (it surfaced as {type(exc).__name__}: {exc})"
        print(f"{name or Path(sys.argv[0]).name} stopped by {sig.name}{how}; every process it started has been "
              f"stopped", file=sys.stderr)
        return 128 + int(sig)


def ros_defaults() -> None:
    """The project's networking defaults for this process and its children (as tools/rosenv.sh)."""
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.setdefault("ROS_DOMAIN_ID", "42")
    os.environ.pop("ROS_LOCALHOST_ONLY", None)
    paths = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    if sys.prefix not in paths:
        os.environ["AMENT_PREFIX_PATH"] = os.pathsep.join([sys.prefix] + paths)


def stop_group(proc: subprocess.Popen, steps: tuple[tuple[int, float], ...]) -> int:
    """Signal the process group that ``proc`` leads with each (signal, seconds to wait) of ``steps``
    in turn until it has exited; its exit status (waited for)."""
    for sig, wait in steps:
        if proc.poll() is not None:
            break
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            break
        try:
            proc.wait(timeout=wait)
        except subprocess.TimeoutExpired:
            continue
    return proc.wait()


def _die_with_parent() -> None:  # runs in the child between fork and exec
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):  # not Linux: the driver's finally blocks still stop the children
        pass


class Children:
    """The child processes of one driver; see the module docstring."""

    def __init__(self, grace_s: float = 15.0) -> None:
        self.grace_s = grace_s
        self.items: list[tuple[str, subprocess.Popen]] = []
        self.codes: dict[str, int] = {}

    def __enter__(self) -> "Children":
        stop_on_signals()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop_all()

    def start(self, name: str, cmd: list[str], log: Path | None = None, **kwargs) -> subprocess.Popen:
        """Start ``cmd`` in its own session, its output to ``log`` (or inherited)."""
        out = open(log, "wb") if log is not None else None
        if out is not None:
            kwargs.update(stdout=out, stderr=subprocess.STDOUT)
        try:
            proc = subprocess.Popen(cmd, start_new_session=True, preexec_fn=_die_with_parent, **kwargs)
        finally:
            if out is not None:
                out.close()
        self.items.append((name, proc))
        return proc

    def run(self, name: str, cmd: list[str], timeout_s: float | None = None, **kwargs) -> subprocess.CompletedProcess:
        """Run ``cmd`` to the end (stopped with the others if the driver is stopped)."""
        proc = self.start(name, cmd, **kwargs)
        try:
            out, err = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.stop(proc)
            out, err = proc.communicate()
            self._forget(proc)
            raise subprocess.TimeoutExpired(cmd, timeout_s, out, err) from None
        # (a SIGINT/SIGTERM of the driver leaves the child listed: leaving the context stops it)
        self._forget(proc)
        return subprocess.CompletedProcess(cmd, proc.returncode, out, err)

    def _forget(self, proc: subprocess.Popen) -> None:
        self.items = [(n, p) for n, p in self.items if p is not proc]

    def dead(self) -> list[tuple[str, int]]:
        """Children that have exited, with their status."""
        return [(n, p.returncode) for n, p in self.items if p.poll() is not None]

    def stop(self, proc: subprocess.Popen) -> int:
        """SIGINT, then SIGTERM, then SIGKILL to the child's process group, each after the grace period."""
        return stop_group(proc, ((signal.SIGINT, self.grace_s), (signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)))

    def stop_all(self) -> dict[str, int]:
        """Stop every child (all signalled at once, then waited for); their exit statuses by name."""
        # A second Ctrl-C or SIGTERM must not cut the clean-up short.
        previous = {s: signal.signal(s, signal.SIG_IGN) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            return self._stop_all()
        finally:
            for s, h in previous.items():
                signal.signal(s, h)

    def _stop_all(self) -> dict[str, int]:
        for _, proc in self.items:
            if proc.poll() is None:
                try:
                    os.killpg(proc.pid, signal.SIGINT)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + self.grace_s
        for name, proc in self.items:
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
            self.codes[name] = self.stop(proc)
        self.items = []
        return self.codes
