"""Several threads' simulations in one batch: `Coalesced` wraps a `Simulation` with its public
interface and merges the `run_many` calls of several threads into ONE `Simulation.run_many`.

Why: on a GPU a batch of 500 rows costs about what 65 rows do (bench/RESULTS.md), so N fits
that each ask a few dozen rows per round (a least-squares fit's Jacobian) take about one
fit's time when their rounds share a batch, instead of N fits' one after another
(`mjx-shm recover --side-by-side`, docs/search.md).

How: each fit runs in its own thread, registered as a participant (`Coalesced.participant`,
a context manager). A `run_many` call blocks; once every registered participant is waiting
in `run_many` (a finished one has left), their requests go to the simulation as one batch in
the order they were asked, and each caller gets exactly its own responses, as if it had run
alone: a row's responses do not depend on the rows beside it on the native and MuJoCo C
backends (tests/test_coalesce.py), and the simulation's row caches (`prefetch`, the recent
small requests) work on the merged call as on any other. A call from a thread that is no
participant joins the next batch as a participant for that call.

Only one thread, the wrapper's own, ever calls the `Simulation` (its caches are not
thread-safe): batches and every other method (`record`, `signal`, `prefetch`, ...) go to it in
the order they are made. The one exception is `close(kill=True)` (Ctrl-C, SIGTERM, an
error), which ends the backend's workers at once from the calling thread, under a batch that
may still be running, as `Simulation.close` does for one thread.

Errors: a bad request (an unknown motion, a seed that is no integer) fails its own call only;
an error of the batch itself reaches every caller in it; a participant that raises leaves
(the context manager), so the others' batch goes on without it; `abort` makes every waiting
and later call raise the error it is given (an interrupt reaching the fits' threads).

Layer: `simulate` (imports `simulate.simulation` only).
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import queue
import threading
from typing import Callable

import numpy as np

from mjx_shm.simulate.simulation import Simulation


class _Call:
    """One `run_many` call waiting for its batch."""

    __slots__ = ("requests", "done", "responses", "error")

    def __init__(self, requests: list):
        self.requests = requests
        self.done, self.responses, self.error = False, None, None


class Coalesced:
    """`simulation` shared by several threads, their `run_many` calls merged (module docstring).

    Attributes:
      settings, config: the simulation's (frozen).
      batches: merged batches sent to the simulation so far.
      calls: `run_many` calls answered so far.
    """

    def __init__(self, simulation: Simulation):
        self._sim = simulation
        self.settings = simulation.settings
        self.config = simulation.config
        self.batches = self.calls = 0
        self._cond = threading.Condition()
        self._members = 0            # participants (and guests: one call each) registered
        self._queued: list[_Call] = []
        self._busy = False           # a merged batch is with the simulation
        self._stop: BaseException | None = None
        self._local = threading.local()
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        # a daemon thread: a batch running when the process ends (Ctrl-C) must not hold it
        self._thread = threading.Thread(target=self._serve, name="mjx_shm-simulation",
                                        daemon=True)
        self._thread.start()

    # ---- the simulation's own thread ----------------------------------------------------

    def _serve(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            fn, future = job
            try:
                result = fn()
            except BaseException as err:  # noqa: BLE001 - handed to the caller
                future.set_exception(err)
            else:
                future.set_result(result)

    def _do(self, fn: Callable):
        """`fn()` on the simulation's thread, after what was asked before it."""
        if threading.current_thread() is self._thread:
            return fn()
        if not self._thread.is_alive():
            raise RuntimeError("the shared simulation is closed")
        future = cf.Future()
        self._jobs.put((fn, future))
        return future.result()

    def _batch(self, calls: list[_Call]) -> None:
        """The merged `run_many` of `calls` (on the simulation's thread); each call gets its
        own responses, or the error of its own requests, or that of the batch."""
        good = []
        try:
            for call in calls:
                try:
                    # checked one call at a time: a bad request fails its own call only
                    call.requests = self._sim.checked(call.requests)
                    good.append(call)
                except Exception as err:  # noqa: BLE001 - that call's own error
                    call.error = err
            out = self._sim.run_many([q for c in good for q in c.requests]) if good else []
            at = 0
            for call in good:
                call.responses = out[at:at + len(call.requests)]
                at += len(call.requests)
        except BaseException as err:  # noqa: BLE001 - reaches every caller of the batch
            for call in good:
                call.error = err
        finally:
            with self._cond:
                for call in calls:
                    call.done = True
                self.batches += bool(good)
                self.calls += len(calls)
                self._busy = False
                self._dispatch()
                self._cond.notify_all()

    def _dispatch(self) -> None:
        """Sends the waiting calls as one batch once every participant waits (call with
        `_cond` held)."""
        if self._busy or not self._queued or len(self._queued) < self._members:
            return
        calls, self._queued = self._queued, []
        self._busy = True
        self._jobs.put((lambda: self._batch(calls), cf.Future()))

    # ---- participants -------------------------------------------------------------------

    @contextlib.contextmanager
    def participant(self):
        """The calling thread takes part in the batches while the block runs: no batch is
        sent while it computes (outside `run_many`); leaving, by an error too, lets the
        others' batch go."""
        if getattr(self._local, "member", False):
            raise RuntimeError("this thread is already a participant of the shared simulation")
        with self._cond:
            self._members += 1
            self._local.member = True
        try:
            yield self
        finally:
            with self._cond:
                self._members -= 1
                self._local.member = False
                self._dispatch()

    def abort(self, error: BaseException) -> None:
        """Every waiting `run_many` call and every later one raises `error` (e.g. the
        KeyboardInterrupt that reached the main thread, so that each fit saves its state);
        the first error given stays."""
        with self._cond:
            self._stop = self._stop or error
            self._queued = []
            self._cond.notify_all()

    def run_many(self, requests) -> list:
        """`Simulation.run_many` of `requests`, simulated in one batch with the other
        participants' waiting calls."""
        call = _Call(list(requests))
        guest = not getattr(self._local, "member", False)
        with self._cond:
            if self._stop is not None:
                raise self._stop
            self._members += guest
            self._queued.append(call)
            try:
                self._dispatch()
                while not call.done:
                    if self._stop is not None:
                        raise self._stop
                    self._cond.wait()
            finally:
                if call in self._queued:          # interrupted before its batch was sent
                    self._queued.remove(call)
                self._members -= guest
                self._dispatch()
        if call.error is not None:
            raise call.error
        return call.responses

    def run(self, motion: str, thetas: np.ndarray):
        return self.run_many([(motion, thetas)])[0]

    # ---- the rest of Simulation's interface, on its thread --------------------------------

    def prefetch(self, requests) -> None:
        """`Simulation.prefetch`: the rows join the next batch."""
        requests = list(requests)
        self._do(lambda: self._sim.prefetch(requests))

    def record(self, motion: str, seed: int | None = None):
        return self._do(lambda: self._sim.record(motion, seed))

    def signal(self, motion: str):
        return self._do(lambda: self._sim.signal(motion))

    def signals(self, motion: str):
        return self._do(lambda: self._sim.signals(motion))

    @property
    def backend(self) -> str:
        return self._do(lambda: self._sim.backend)

    @property
    def accelerated(self) -> bool:
        return self._do(lambda: self._sim.accelerated)

    @property
    def segments_dtype(self) -> np.dtype:
        return self._do(lambda: self._sim.segments_dtype)

    def device_summary(self) -> str:
        return self._do(self._sim.device_summary)

    def close(self, kill: bool = False) -> None:
        """Closes the simulation (`Simulation.close`) and ends its thread: after the work
        asked before (kill=False), or at once (kill=True; module docstring). Calls still
        waiting, and later ones, raise."""
        self.abort(RuntimeError("the shared simulation is closed"))
        if kill:
            self._sim.close(kill=True)
        elif self._thread.is_alive():
            self._do(self._sim.close)
        self._jobs.put(None)
