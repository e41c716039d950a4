"""Graceful stop of a training job on SIGTERM / SIGINT.

``timeout``, a batch scheduler or Ctrl-C send the signal to the whole process group, collector
workers included. Left to themselves the workers die (exit code -15) and TorchRL's collector
raises ``RuntimeError: At least one process failed`` in the main process, which marks the MLflow
run FAILED and leaves no checkpoint of the last batches. Instead:

- the main process turns the first signal into a request (:class:`GracefulStop`): the current
  batch and its PPO update finish, then the job writes a checkpoint, uploads it with the
  artifacts and marks the run KILLED; a second signal stops at once (``KeyboardInterrupt``);
- collector workers (:func:`shield_worker`) leave the signal to the main process, which shuts
  them down; a worker whose main process has gone still exits on SIGTERM.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
import threading
import time
from typing import Self

_STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


class GracefulStop:
    """Context manager: the first SIGTERM / SIGINT sets :attr:`requested` (the signal's name);
    a second one at least ``repeat_s`` seconds later raises ``KeyboardInterrupt``. Signals within
    ``repeat_s`` of the first are the same request: one stop often arrives twice (``timeout make
    run``: ``timeout`` signals the process group, and make passes SIGTERM on to its children).
    Previous handlers are restored on exit. A no-op off the main thread (where Python cannot
    install signal handlers)."""

    def __init__(self, message: str = "finishing the current batch, then checkpoint and stop "
                                      "(signal again to stop at once)", repeat_s: float = 2.0):
        self.message = message
        self.repeat_s = float(repeat_s)
        self.requested: str | None = None
        self._first: float | None = None
        self._previous: dict = {}

    def _handle(self, signum, frame):
        now = time.monotonic()
        if self.requested is not None:
            if now - self._first < self.repeat_s:
                return  # the same stop, delivered twice
            raise KeyboardInterrupt(f"second {signal.Signals(signum).name}")
        self.requested, self._first = signal.Signals(signum).name, now
        print(f"\n{self.requested}: {self.message}", file=sys.stderr, flush=True)

    def __enter__(self) -> Self:
        if threading.current_thread() is threading.main_thread():
            for sig in _STOP_SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()


def _worker_sigterm(signum, frame):
    # The main process coordinates the stop and shuts the workers down; only an orphaned
    # worker (its main process killed) ends here.
    if multiprocessing.parent_process() is None or not multiprocessing.parent_process().is_alive():
        os._exit(128 + signum)


def shield_worker() -> None:
    """In a collector worker process: ignore SIGINT, and SIGTERM while the main process lives.
    Does nothing in the main process (e.g. the in-process ``"sync"`` collector)."""
    if multiprocessing.parent_process() is None:
        return
    if threading.current_thread() is not threading.main_thread():
        return
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _worker_sigterm)
