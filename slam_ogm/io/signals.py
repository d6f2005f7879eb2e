"""SIGINT, SIGTERM and SIGHUP held while a set of files is published, and delivered after."""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager
from typing import Iterator

# Signals that end a process unless handled: held while a set of files is being published.
_HELD_SIGNALS = tuple(getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, name))


@contextmanager
def deferred_signals(*, deliver: bool = True) -> Iterator[list[int]]:
    """Hold SIGINT, SIGTERM and SIGHUP for the block; then deliver them (or, with deliver=False, drop them).

    Yields the list of signals received so far. Only the main thread can set handlers;
    elsewhere (where Python delivers no signals anyway) the block just runs.
    """
    pending: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield pending
        return
    previous = {}
    for signum in _HELD_SIGNALS:
        handler = signal.getsignal(signum)
        if handler is None:  # installed outside Python: leave it alone
            continue
        previous[signum] = signal.signal(signum, lambda s, _frame: pending.append(s))
    try:
        yield pending
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        if deliver:
            for signum in dict.fromkeys(pending):
                _deliver(signum, previous.get(signum))


def _deliver(signum: int, handler) -> None:
    if handler is None or handler == signal.SIG_IGN:
        return
    if handler == signal.SIG_DFL:
        signal.raise_signal(signum)  # the default action, now that the handler is back
    else:
        handler(signum, None)
