"""Ctrl-C and SIGTERM in loops of CasADi calls (the simulator's DOP853 fallback).

CasADi checks for signals inside its calls: the Python handler runs there, and the exception it
raises (KeyboardInterrupt, the CLI's Terminated) can be lost - CasADi clears it and returns a
result computed from an interrupted evaluation - or surface as another error (``SystemError:
... returned a result with an exception set``).  A lost interruption leaves the loop running
(and may corrupt one guard evaluation, so that an event is missed and the run goes on until its
step bound).

Inside :class:`keep_signals` the handlers in force are wrapped so that the exception they raise
is also kept; :func:`checkpoint` (called by the loops between integration steps) raises it
again, and leaving the context raises it when nothing else did, or in place of the other error it
became.  Only in the main thread and only over callable handlers (worker processes, which ignore
SIGINT, are left alone); nested contexts share the one pending exception.
"""
from __future__ import annotations

__all__ = ["keep_signals", "checkpoint"]

_PENDING: list = []  # the exception a wrapped handler raised, until raised again
_NAMES = ("SIGINT", "SIGTERM", "SIGHUP")


class keep_signals:
    """Context: keep the exception of a signal handler for :func:`checkpoint` (module docstring)."""

    def __enter__(self):
        import signal
        import threading

        self.previous = {}
        if threading.current_thread() is threading.main_thread():
            for name in _NAMES:
                sig = getattr(signal, name, None)
                old = signal.getsignal(sig) if sig is not None else None
                if callable(old):
                    self.previous[sig] = old
                    signal.signal(sig, _wrap(old))
        return self

    def __exit__(self, exc_type, exc, tb):
        import signal

        for sig, old in self.previous.items():
            signal.signal(sig, old)
        pending = _PENDING.pop() if _PENDING else None
        _PENDING.clear()
        if pending is None or pending is exc:
            return False
        raise pending from exc  # lost by CasADi, or turned into another error


def _wrap(old):
    def handler(signum, frame):
        try:
            old(signum, frame)
        except BaseException as exc:
            _PENDING[:] = [exc]
            raise
    return handler


def checkpoint(*_):
    """Raise the exception of a signal handler that a CasADi call swallowed (arguments ignored,
    so that it also serves as a progress callback)."""
    if _PENDING:
        raise _PENDING.pop()
