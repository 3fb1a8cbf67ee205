"""Ctrl-C and SIGTERM as one exception, raised where Python can raise it (issue 32).

The CLI installs `handler` for SIGINT and SIGTERM before it imports anything heavy, so a
signal at any instant, the first second's imports included, ends the command with one line
and exit 130 (SIGINT) or 143 (SIGTERM): `Interrupted` and `Terminated` are KeyboardInterrupts,
so every cleanup that Ctrl-C runs (a sweep's "interrupted" manifest, its workers ended) runs
for both.

Python runs a signal handler between two bytecodes of the main thread, wherever they are.
Where that is a garbage-collection callback (JAX's `_xla_gc_callback` runs at every
collection) or a `__del__`, an exception raised there is printed as "Exception ignored in
..." and dropped, and the run went on to its end. So the handler raises only outside such
frames; inside one it asks for the signal again `RETRY_S` later
(`_thread.interrupt_main`), and it is raised at the next ordinary bytecode.
"""

from __future__ import annotations

import _thread
import contextlib
import gc
import os
import signal
import sys
import threading

RETRY_S = 0.05          # a signal deferred out of a gc callback or __del__ comes back after this
_SWALLOWING_NAMES = ("__del__",)


class Interrupted(KeyboardInterrupt):
    """SIGINT (Ctrl-C), raised by `handler`."""

    exit_code = 130                    # 128 + SIGINT, as a shell reports it


class Terminated(Interrupted):
    """SIGTERM, raised by `handler`."""

    exit_code = 143                    # 128 + SIGTERM


_EXCEPTIONS = {signal.SIGINT: Interrupted, signal.SIGTERM: Terminated}


def _in_swallowing_frame(frame) -> bool:
    """Whether `frame` or a caller of it is a gc callback or a `__del__`: an exception
    raised there would be printed and dropped."""
    callbacks = {getattr(cb, "__code__", None) for cb in gc.callbacks}
    while frame is not None:
        code = frame.f_code
        if code in callbacks or code.co_name in _SWALLOWING_NAMES:
            return True
        frame = frame.f_back
    return False


def handler(signum, frame) -> None:
    """Raise `Interrupted`/`Terminated`, or, inside a frame that would swallow it, deliver the
    signal again shortly."""
    if _in_swallowing_frame(frame):
        timer = threading.Timer(RETRY_S, _thread.interrupt_main, (signum,))
        timer.daemon = True
        timer.start()
        return
    raise _EXCEPTIONS.get(signum, Interrupted)()


def _exit_quietly(signum, frame) -> None:
    """After the command returned: the signal ends the process at once, without a traceback
    from the interpreter's clean-up."""
    sys.stderr.write("mjx-shm: interrupted\n")
    sys.stderr.flush()
    os._exit(_EXCEPTIONS.get(signum, Interrupted).exit_code)


def _install(function) -> dict:
    """`function` for SIGINT and SIGTERM where they are not ignored (a background job of a
    non-interactive shell ignores SIGINT, and keeps ignoring it); the previous handlers."""
    old = {}
    if threading.current_thread() is not threading.main_thread():
        return old
    for signum in _EXCEPTIONS:
        current = signal.getsignal(signum)
        if current is not signal.SIG_IGN:
            old[signum] = signal.signal(signum, function)
    return old


@contextlib.contextmanager
def handled(restore: bool = True):
    """`handler` for SIGINT and SIGTERM while the block runs. After it, the previous handlers
    again (`restore`, for a host process: tests, a notebook), or, for the program itself, a
    handler that ends the process quietly during the interpreter's clean-up."""
    old = _install(handler)
    try:
        yield
    finally:
        if restore:
            for signum, previous in old.items():
                signal.signal(signum, previous)
        elif old:
            _install(_exit_quietly)
