"""Fits side by side: `simulate.coalesce.Coalesced` merges several threads' `run_many` calls
into one `Simulation.run_many`, and `mjx-shm recover --side-by-side W` runs its fits that way.

  * several participant threads with different motions, signal seeds, row counts and a
    prefetch get exactly the responses of a `Simulation` of their own, asked one request at a
    time, and the merge happened: the underlying `run_many` ran once per round;
  * a participant that raises, a bad request and an error of the batch deadlock no one: the
    others get their responses (or the batch's error); an abort reaches every waiting call;
  * a small recovery study with --side-by-side 2 writes the references, labels, tables,
    calibration.json and recovery.md of --side-by-side 1, in the same order, with fewer
    batches than calls; interrupted by SIGINT it ends with the one line saying it resumes,
    its finished fits kept and the one that was starting saved as interrupted, and run again
    it ends with those tables.

Tolerance: EXACT, native backend, float64 (each row is the same C code whatever shares its
batch: tests/test_signal_seeds.py), apart from the studies' wall times. A thread that has not
ended after JOIN_S seconds counts as deadlocked.
"""

import contextlib
import io
import json
import signal
import threading

import numpy as np
import pandas as pd
import pytest
import yaml

from mjx_shm import cli
from mjx_shm.model import params as params_lib
from mjx_shm.simulate.coalesce import Coalesced
from mjx_shm.simulate.engines import native
from mjx_shm.simulate.settings import SimSettings
from mjx_shm.simulate.simulation import Simulation
from mjx_shm.sweep import recovery

pytestmark = pytest.mark.skipif(native.compiler() is None,
                                reason="no C compiler for the native backend")

JOIN_S = 60.0
TINY = SimSettings(timestep=0.001, duration=1.0, sample_rate=50.0, settle_time=0.2,
                   signal_seed=0, backend="native")
THETA = params_lib.get_set("thesis_grid").to_array()


def _rows(n: int, shift: float) -> np.ndarray:
    """n parameter sets near thesis_grid (Sp and Ds moved)."""
    out = np.repeat(THETA[None], n, axis=0)
    out[:, 26] *= 1.0 + shift + 0.05 * np.arange(n)
    return out


# per thread, its rounds: each a list of (motion, thetas, seed) requests
PLANS = [
    [[("vertical", _rows(2, 0.0), None)], [("fore_aft", _rows(1, 0.1), 7)],
     [("vertical", _rows(3, 0.2), None), ("lateral", _rows(1, 0.0), None)]],
    [[("lateral", _rows(3, 0.3), 5), ("vertical", _rows(1, 0.0), None)],
     [("vertical", _rows(1, 0.4), None)]],
    [[("fore_aft", _rows(4, 0.5), None)], [("vertical", _rows(2, 0.0), 7)],
     [("lateral", _rows(1, 0.6), None)], [("fore_aft", _rows(1, 0.7), None)]],
]
PREFETCHED = ("vertical", _rows(1, 0.9), None)   # thread 0 prefetches it, asks it last


def _same(got, want):
    for field in ("time", "platform", "segments", "diverged", "settle_time"):
        np.testing.assert_array_equal(getattr(got, field), getattr(want, field), err_msg=field)


def _threads(targets):
    threads = [threading.Thread(target=t, daemon=True) for t in targets]
    for t in threads:
        t.start()
    for t in threads:
        t.join(JOIN_S)
    assert not any(t.is_alive() for t in threads), "a participant is still waiting: deadlock"


@pytest.fixture(scope="module")
def direct():
    sim = Simulation(TINY)
    yield sim
    sim.close()


def test_merged_calls_give_each_thread_its_own_responses(direct):
    sim = Simulation(TINY)
    sent = []
    run_many = sim.run_many
    sim.run_many = lambda requests: sent.append(len(requests)) or run_many(requests)
    shared = Coalesced(sim)
    ready = threading.Barrier(len(PLANS))     # every participant registered before round 1
    got = [[] for _ in PLANS]

    def participant(i):
        def run():
            with shared.participant():
                ready.wait()
                if i == 0:
                    shared.prefetch([PREFETCHED])
                for round_ in PLANS[i] + ([[PREFETCHED]] if i == 0 else []):
                    got[i].append(shared.run_many(round_))
        return run

    _threads([participant(i) for i in range(len(PLANS))])
    shared.close()
    # one underlying call per round: the rounds of every thread merged, the longest plan's
    # count (thread 0's prefetched round included); the prefetch joined the first batch
    assert len(sent) == max(len(p) + (i == 0) for i, p in enumerate(PLANS))
    assert shared.batches == len(sent)
    assert shared.calls == sum(len(p) for p in PLANS) + 1
    assert sent[0] == sum(len(p[0]) for p in PLANS)
    for i, plan in enumerate(PLANS):
        for round_, responses in zip(plan + ([[PREFETCHED]] if i == 0 else []), got[i]):
            assert len(responses) == len(round_)
            for req, resp in zip(round_, responses):
                _same(resp, direct.run_many([req])[0])


def test_the_rest_of_the_interface_is_the_simulations(direct):
    shared = Coalesced(Simulation(TINY))
    try:
        assert (shared.backend, shared.accelerated, shared.segments_dtype) == (
            direct.backend, direct.accelerated, direct.segments_dtype)
        assert shared.settings == direct.settings and shared.config == direct.config
        for m in ("vertical", "lateral"):
            np.testing.assert_array_equal(shared.record(m, 5)[1], direct.record(m, 5)[1])
            np.testing.assert_array_equal(shared.signal(m).displacement,
                                          direct.signal(m).displacement)
            assert len(shared.signals(m)) == len(direct.signals(m))
        # a thread that is no participant (here the test's own) is served at once
        _same(shared.run("vertical", _rows(2, 0.0)), direct.run("vertical", _rows(2, 0.0)))
        assert shared.device_summary() == direct.device_summary()
    finally:
        shared.close()
    with pytest.raises(RuntimeError, match="closed"):
        shared.run("vertical", _rows(1, 0.0))


def test_a_participant_that_raises_blocks_no_one(direct):
    shared = Coalesced(Simulation(TINY))
    ready = threading.Barrier(3)
    got, errors = {}, {}

    def steady(i):
        def run():
            with shared.participant():
                ready.wait()
                got[i] = [shared.run("vertical", _rows(1, 0.1 * r + i)) for r in range(3)]
        return run

    def failing():
        try:
            with shared.participant():
                ready.wait()
                shared.run("vertical", _rows(1, 0.0))
                raise ValueError("this fit failed")      # leaves while the others compute
        except ValueError as err:
            errors["failing"] = err

    def bad_request():
        try:
            shared.run_many([("sideways", _rows(1, 0.0))])
        except ValueError as err:                          # its own call only
            errors["bad"] = err

    _threads([steady(1), steady(2), failing, bad_request])
    shared.close()
    assert "failed" in str(errors["failing"]) and "unknown motion 'sideways'" in str(errors["bad"])
    for i in (1, 2):
        for r, resp in enumerate(got[i]):
            _same(resp, direct.run("vertical", _rows(1, 0.1 * r + i)))


def test_an_error_of_the_batch_reaches_every_caller():
    sim = Simulation(TINY)
    sim.run_many = lambda requests: (_ for _ in ()).throw(RuntimeError("backend broke"))
    shared = Coalesced(sim)
    ready = threading.Barrier(2)
    errors = []

    def caller():
        with shared.participant():
            ready.wait()
            try:
                shared.run("vertical", _rows(1, 0.0))
            except RuntimeError as err:
                errors.append(str(err))

    _threads([caller, caller])
    shared.close()
    assert errors == ["backend broke", "backend broke"]


def test_an_abort_reaches_every_waiting_call():
    shared = Coalesced(Simulation(TINY))
    waiting, errors = threading.Event(), []

    def caller():
        with shared.participant():
            waiting.set()
            try:
                shared.run("vertical", _rows(1, 0.0))     # waits for the other participant
            except KeyboardInterrupt as err:
                errors.append(err)

    def idle():
        with shared.participant():
            waiting.wait()
            shared.abort(KeyboardInterrupt("stop"))
            try:
                shared.run("vertical", _rows(1, 0.0))     # a later call raises too
            except KeyboardInterrupt as err:
                errors.append(err)

    _threads([caller, idle])
    shared.close(kill=True)
    assert [str(e) for e in errors] == ["stop", "stop"]


# ---- a recovery study side by side ---------------------------------------------------------

STUDY = {
    "name": "side",
    "reference": {"synthetic": {"params": "thesis_grid", "seed": 0, "noise": 0.0}},
    "start": "thesis_initial",
    "simulation": {"duration": 1.0, "sample_rate": 50.0, "settle_time": 0.3,
                   "backend": "native"},
    "criterion": "new",
    "pairs": [{"motion": "vertical", "params": ["Sp", "Ds"], "grid": "table"}],
    # no pre-fit, no steps along the linearised model: these fits are about merging batches
    # and Ctrl-C; the linearised model's own interplay with them is
    # tests/test_least_squares.py's and test_linear_search.py's
    "loop": {"least_squares": {"iterations": 2, "noise_draws": 2, "polish": 0,
                               "prefit_starts": 0, "surrogate_steps": 0}},
    "identify": {"motions": ["vertical"], "excitation_draws": 0},   # the labels' analysis
}


def _recover(path, out, width) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = cli.main(["recover", "--sweep", str(path), "--hidden", "2", "--seed", "3",
                         "--conditions", "same,noisy", "--no-identify", "--side-by-side",
                         str(width), "--out", str(out)])
    return code, err.getvalue()


@pytest.fixture(scope="module")
def studies(tmp_path_factory):
    """The study one fit at a time, and side by side: interrupted (Ctrl-C, i.e. SIGINT to
    the main thread, as the first fit of the second condition starts), then run again to its
    end. Why in one fixture: three small studies (~10 s on 2 cores, labels included) check
    what side by side must keep, the same tables, and Ctrl-C's conventions."""
    tmp = tmp_path_factory.mktemp("side_by_side")
    path = tmp / "s.yaml"
    path.write_text(yaml.safe_dump(STUDY, sort_keys=False))
    one, two = tmp / "w1", tmp / "w2"
    assert _recover(path, one, 1)[0] == 0
    stats, sent, once, aborted = [], [], threading.Lock(), threading.Event()
    real_run, real_close, real_abort = recovery._run, Coalesced.close, Coalesced.abort

    def cut(config, evaluator):
        with once:
            first = config.output.name.startswith("noisy") and not sent
            if first:
                sent.append(config.output)
        if first:                           # one SIGINT, from the first such fit
            signal.pthread_kill(threading.main_thread().ident, signal.SIGINT)
            aborted.wait(JOIN_S)            # the main thread has reached every participant
        return real_run(config, evaluator)

    def abort(self, error):
        real_abort(self, error)
        if isinstance(error, KeyboardInterrupt):      # not a close's
            aborted.set()

    def close(self, kill=False):
        stats.append((self.batches, self.calls))
        real_close(self, kill)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(recovery, "_run", cut)
        mp.setattr(Coalesced, "abort", abort)
        mp.setattr(Coalesced, "close", close)
        # as at a terminal: a background job of a non-interactive shell inherits SIGINT
        # ignored, and the CLI rightly keeps it so (mjx_shm.interrupt), which would lose
        # this test's Ctrl-C
        previous = signal.signal(signal.SIGINT, signal.default_int_handler)
        try:
            interrupted = _recover(path, two, 2)
        finally:
            signal.signal(signal.SIGINT, previous)
        partial = {t: pd.read_parquet(two / f"{t}.parquet")
                   for t in ("recovery_params", "recovery_sets")
                   if (two / f"{t}.parquet").is_file()}
        manifests = {f"set_{k}/{c}": json.loads((two / f"set_{k}" / f"{c}_least_squares" /
                                                  "sweep.json").read_text())["status"]
                     for k in (0, 1) for c in ("same", "noisy")
                     if (two / f"set_{k}" / f"{c}_least_squares" / "sweep.json").is_file()}
        resumed = _recover(path, two, 2)
    return {"one": one, "two": two, "interrupted": interrupted, "resumed": resumed,
            "stats": stats, "manifests": manifests, "partial": partial}


def test_side_by_side_gives_the_sequential_study(studies):
    one, two = studies["one"], studies["two"]
    assert studies["resumed"][0] == 0, studies["resumed"][1]
    # the analyses at the truth, then the fits, shared batches: fewer batches than calls,
    # in both runs
    assert len(studies["stats"]) == 4
    # the run again reads its labels at the truth back: its analyses' simulation has no call
    assert studies["stats"][2] == (0, 0), studies["stats"]
    assert all(batches < calls for batches, calls in studies["stats"] if calls), studies["stats"]
    for table in ("recovery_params", "recovery_sets"):
        a = pd.read_parquet(one / f"{table}.parquet")
        b = pd.read_parquet(two / f"{table}.parquet")
        pd.testing.assert_frame_equal(a.drop(columns=["wall_s"], errors="ignore"),
                                      b.drop(columns=["wall_s"], errors="ignore"))
    sets = pd.read_parquet(one / "recovery_sets.parquet")
    assert list(zip(sets["set"], sets["condition"])) == [(0, "same"), (0, "noisy"),
                                                         (1, "same"), (1, "noisy")]
    labels = pd.read_parquet(one / "recovery_params.parquet")["label_at_truth"]
    assert labels.astype(bool).all()                  # the analysis at the truth ran
    assert (one / "calibration.json").read_text() == (two / "calibration.json").read_text()
    wall = lambda text: [line.rsplit("|", 2)[0] for line in text.splitlines()]  # noqa: E731
    assert wall((one / "recovery.md").read_text()) == wall((two / "recovery.md").read_text())
    for k in (0, 1):
        for name in ("reference_same.parquet", "reference_noisy.parquet",
                     "identify_at_truth/identify.parquet", "same_least_squares/nodes.parquet",
                     "noisy_least_squares/nodes.parquet"):
            pd.testing.assert_frame_equal(pd.read_parquet(one / f"set_{k}" / name),
                                          pd.read_parquet(two / f"set_{k}" / name))


def test_an_interrupted_study_side_by_side_keeps_its_finished_fits(studies):
    code, err = studies["interrupted"]
    assert code == 130
    lines = err.strip().splitlines()
    assert lines[-1] == (f"mjx-shm recover: interrupted: the finished fits are saved in "
                         f"{studies['two']}; run the same command again to resume"), err
    status = studies["manifests"]
    # the first condition's fits had finished; the one that was starting saved its state
    assert status["set_0/same"] == status["set_1/same"] == "finished", status
    assert "interrupted" in {status.get("set_0/noisy"), status.get("set_1/noisy")}, status
    # the tables were written as the fits finished: the interrupted study's hold the
    # finished fits' rows, equal to the whole study's
    partial, whole = studies["partial"], studies["one"]
    sets = partial["recovery_sets"]
    done = [(k, c) for k in (0, 1) for c in ("same", "noisy")
            if status.get(f"set_{k}/{c}") == "finished"]
    assert list(zip(sets["set"], sets["condition"])) == done and len(done) >= 2
    for table, key in (("recovery_sets", ["set", "condition"]),
                       ("recovery_params", ["set", "condition", "param"])):
        full = pd.read_parquet(whole / f"{table}.parquet").set_index(key)
        got = partial[table].set_index(key)
        pd.testing.assert_frame_equal(got.drop(columns=["wall_s"], errors="ignore"),
                                      full.loc[got.index].drop(columns=["wall_s"],
                                                               errors="ignore"))
