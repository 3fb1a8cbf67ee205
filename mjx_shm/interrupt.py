"""Ctrl-C and SIGTERM as one exception, raised where Python can raise it (issue 32).

The CLI installs `handler` for SIGINT and SIGTERM before it imports anything heavy, so a
signal at any instant, the first second's imports included, ends the command with one line
and exit 130 (SIGINT) or 143 (SIGTERM): `Interrupted` and `Terminated` are KeyboardInterrupts,
so every cleanup that Ctrl-C runs (a sweep's "interrupted" manifest, its workers ended) runs
for both.

Python runs a signal handler between two bytecodes of the main thread, wherever they are.
Some places cannot take an exception: in a garbage-collection callback (JAX's
`_xla_gc_callback` runs at every collection) or a `__del__` it is printed as "Exception
ignored in ..." and dropped, and the run went on to its end; in Python code that a C
extension's initialisation runs (its own imports) it leaves the extension half made (a
Cython module then fails with an AttributeError, a nanobind one aborts the process:
"terminate called after throwing an instance of 'nanobind::python_error'"). So the handler
raises only outside such frames; inside one it asks for the signal again `RETRY_S` later
(`signal.pthread_kill`), until it lands in an ordinary bytecode (the callback returned,
the extension made).

Even a raised one can be lost: a library may catch BaseException around an optional import
and go on (trimesh, which `mujoco.mjx` imports, wraps scipy's that way), and the command
then ran to its end with exit 0. So until the command has taken the interrupt
(`acknowledge`, which the CLI calls where it reports it), a watchdog thread delivers the
signal again every `RETRY_S`; each delivery raises again unless the interrupt is already
being handled (an `Interrupted` in the exception being handled or its context: a cleanup
in an `except` or `finally` block runs undisturbed). A second signal from outside still
raises at once, as Ctrl-C twice does.
"""

from __future__ import annotations

import contextlib
import gc
import os
import signal
import sys
import threading
from importlib.machinery import ExtensionFileLoader

RETRY_S = 0.05          # a signal deferred (`_cannot_raise`) comes back after this
_SWALLOWING_NAMES = ("__del__",)
_LOADER_STEPS = ("create_module", "exec_module")   # ExtensionFileLoader's, around a C init


class Interrupted(KeyboardInterrupt):
    """SIGINT (Ctrl-C), raised by `handler`."""

    exit_code = 130                    # 128 + SIGINT, as a shell reports it


class Terminated(Interrupted):
    """SIGTERM, raised by `handler`."""

    exit_code = 143                    # 128 + SIGTERM


_EXCEPTIONS = {signal.SIGINT: Interrupted, signal.SIGTERM: Terminated}
_received: list[int] = []      # signals `handler` got while `handled` ran, in order


def received() -> int | None:
    """The first signal `handler` got in the current `handled` block (None: none). A library
    may turn the KeyboardInterrupt into an error of its own (pybind11 makes one raised in a
    module's initialisation an ImportError "initialization failed"); the CLI then still
    reports the interrupt."""
    return _received[0] if _received else None


def exit_code(signum: int | None) -> int:
    """128 + the signal, as a shell reports it (130 for SIGINT, 143 for SIGTERM)."""
    return _EXCEPTIONS.get(signum, Interrupted).exit_code


def _cannot_raise(frame) -> bool:
    """Whether `frame` or a caller of it is a gc callback, a `__del__` (an exception raised
    there is printed and dropped) or a C extension's initialisation (see the module
    docstring)."""
    callbacks = {getattr(cb, "__code__", None) for cb in gc.callbacks}
    while frame is not None:
        code = frame.f_code
        if code in callbacks or code.co_name in _SWALLOWING_NAMES:
            return True
        if code.co_name in _LOADER_STEPS and isinstance(frame.f_locals.get("self"),
                                                        ExtensionFileLoader):
            return True                  # a C extension being made (its init's imports)
        frame = frame.f_back
    return False


class _Watchdog:
    """Delivers the first signal again every `RETRY_S` until `stop` (the command took the
    interrupt, or `handled` ended). Started with `handled`, before the heavy imports, so
    that no thread is started inside a signal handler."""

    def __init__(self) -> None:
        self._armed = threading.Event()       # a signal was received
        self._stopped = threading.Event()
        self._lock = threading.Lock()
        self.signum: int | None = None
        self.pending = 0                      # deliveries of ours not yet handled
        self._thread = threading.Thread(target=self._run, name="mjx-shm-interrupt",
                                        daemon=True)
        self._thread.start()

    def arm(self, signum: int) -> None:
        if self.signum is None:
            self.signum = signum
        self._armed.set()

    def ours(self) -> bool:
        """Whether the delivery being handled is one of the watchdog's (counted down)."""
        with self._lock:
            if self.pending:
                self.pending -= 1
                return True
            return False

    def stopped(self) -> bool:
        return self._stopped.is_set()

    def stop(self) -> None:
        self._stopped.set()
        self._armed.set()
        if self._thread is not threading.current_thread():
            self._thread.join()

    def _run(self) -> None:
        self._armed.wait()
        main = threading.main_thread().ident
        while not self._stopped.wait(RETRY_S):
            with self._lock:
                if self.pending:      # the last one not handled yet (a long C call)
                    continue
                self.pending = 1
            signal.pthread_kill(main, self.signum)


_watchdog: _Watchdog | None = None


def _interrupt_in_flight() -> bool:
    """Whether an `Interrupted` is being handled: the exception that an `except` or
    `finally` block of the main thread is in, or one in its context chain (a library's
    error or a `SweepInterrupted` made of it)."""
    err, seen = sys.exc_info()[1], set()
    while err is not None and id(err) not in seen:
        if isinstance(err, Interrupted):
            return True
        seen.add(id(err))
        err = err.__cause__ or err.__context__
    return False


def acknowledge() -> None:
    """The command has taken the interrupt (it reports it now): no more deliveries."""
    if _watchdog is not None:
        _watchdog.stop()


def handler(signum, frame) -> None:
    """Raise `Interrupted`/`Terminated`, or, inside a frame that cannot take it, leave it to
    the watchdog's next delivery; a delivery of the watchdog's raises only where the
    interrupt is not already being handled."""
    watchdog = _watchdog
    ours = watchdog is not None and watchdog.ours()
    if not ours:
        _received.append(signum)
        if watchdog is not None:
            watchdog.arm(signum)
    elif watchdog.stopped() or _interrupt_in_flight():
        return
    if _cannot_raise(frame):
        return                      # the watchdog delivers it again
    raise _EXCEPTIONS.get(signum, Interrupted)()


def _exit_quietly(signum, frame) -> None:
    """After the command returned: the signal ends the process at once, without a traceback
    from the interpreter's clean-up."""
    for stream in (sys.stdout, sys.stderr):      # what the command printed is kept
        try:
            stream.flush()
        except (OSError, ValueError, AttributeError):
            pass
    sys.stderr.write("mjx-shm: interrupted\n")
    sys.stderr.flush()
    os._exit(exit_code(signum))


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
    global _watchdog
    _received.clear()
    if threading.current_thread() is threading.main_thread():
        _watchdog = _Watchdog()
    old = _install(handler)
    try:
        yield
    finally:
        if _watchdog is not None:
            _watchdog.stop()
            _watchdog = None
        if restore:
            for signum, previous in old.items():
                signal.signal(signum, previous)
        elif old:
            _install(_exit_quietly)
