"""Ctrl-C during training: the episode in progress finishes and is checkpointed before the job stops."""

from __future__ import annotations

import logging

log = logging.getLogger("ems.train")


class DeferredInterrupt:
    """Ctrl-C during training: finish the current episode, checkpoint it, then stop (a second Ctrl-C stops at once).

    A checkpoint taken in the middle of an episode would hold half-updated tables with the previous episode's
    counters, and a resume from it would not reproduce the uninterrupted run.
    """

    def __init__(self):
        self.requested = False
        self._previous = None

    def __enter__(self):
        import signal
        import threading

        if threading.current_thread() is threading.main_thread():
            self._previous = signal.getsignal(signal.SIGINT)
            signal.signal(signal.SIGINT, self._handle)
        return self

    def _handle(self, signum, frame):
        import signal

        if self.requested:
            signal.signal(signal.SIGINT, signal.default_int_handler)
            raise KeyboardInterrupt
        self.requested = True
        log.warning("interrupted: finishing the current episode, saving a checkpoint, then stopping "
                    "(press Ctrl-C again to stop at once)")

    def __exit__(self, *exc):
        import signal

        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
        return False
