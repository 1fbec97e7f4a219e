"""Ctrl-C (SIGINT) during training stops at the next step boundary, after a checkpoint.

Python raises ``KeyboardInterrupt`` at whatever bytecode runs when the signal lands. In a training
loop that is most often just after the jitted step returned and before its result is bound: the
new state is lost and the old one was donated to the step, so nothing could be saved. Within
``deferred_sigint()`` the first SIGINT only records the request; the loop checks it once the step's
state is bound, checkpoints that step and raises ``KeyboardInterrupt`` itself. A second SIGINT
interrupts at once.
"""
from __future__ import annotations

import signal
import threading
from contextlib import contextmanager
from typing import Iterator


class StopRequest:
    """``requested`` turns true on the first SIGINT inside ``deferred_sigint``."""

    def __init__(self) -> None:
        self.requested = False


@contextmanager
def deferred_sigint() -> Iterator[StopRequest]:
    """Defer SIGINT to ``StopRequest.requested`` for the block. SIGINT is left as it was outside
    the main thread (only it may set handlers) and where it is ignored or custom-handled."""
    request = StopRequest()
    if (threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGINT) is not signal.default_int_handler):
        yield request
        return

    def handler(signum, frame):
        if request.requested:
            raise KeyboardInterrupt
        request.requested = True

    signal.signal(signal.SIGINT, handler)
    try:
        yield request
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)
