"""The one lifecycle of the drone's background parts: a named daemon thread running ``_run`` until stopped.

Camera capture, the MAVLink link and its components, the uplink and the recorded-flight player
all share it, so start, stop, join and health mean the same everywhere:

* ``start()`` calls ``_open()`` first (open the device or socket; errors raise here, in the
  caller's thread), then starts the thread;
* ``stop(timeout)`` sets ``_stop`` (``request_stop``), calls ``_wake()`` (for a thread blocked on something other
  than ``_stop``), joins, then calls ``_close()`` (release what ``_open`` took);
* ``alive`` is what a supervisor checks (the daemon's watchdog and heartbeat).
"""

from __future__ import annotations

import threading

__all__ = ["Worker"]


class Worker:
    """Subclasses set ``thread_name``, call ``Worker.__init__`` and implement ``_run``, which must
    return soon after ``self._stop`` is set."""

    thread_name = "worker"
    stop_timeout_s = 2.0

    def __init__(self) -> None:
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self):
        self._open()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=self.thread_name, daemon=True)
        self._thread.start()
        return self

    def request_stop(self) -> None:
        """Ask the thread to end, without waiting for it (``join`` waits)."""
        self._stop.set()
        self._wake()

    def stop(self, timeout: float | None = None) -> None:
        self.request_stop()
        self.join(self.stop_timeout_s if timeout is None else timeout)
        self._close()

    def join(self, timeout: float | None = None) -> bool:
        """Wait for the thread; True once it has ended (or never started)."""
        if self._thread is not None:
            self._thread.join(timeout)
            return not self._thread.is_alive()
        return True

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _open(self) -> None:
        """Take what the thread needs before it starts (hook; raises on failure)."""

    def _wake(self) -> None:
        """Wake a thread waiting on something other than ``_stop`` (hook)."""

    def _close(self) -> None:
        """Release what ``_open`` took, after the thread has been joined (hook)."""

    def _run(self) -> None:
        raise NotImplementedError
