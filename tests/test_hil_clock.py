"""Fixed-rate clocks: period, lateness, skip-and-count overrun policy, --realtime fallback."""

from __future__ import annotations

import gc
import os
import time
import warnings

import pytest

from servotune.hil.clock import ExternalClock, SimulatedClock, Ticker, heap_frozen, realtime


@pytest.mark.realtime
def test_ticker_keeps_the_period_on_the_monotonic_clock():
    period = 0.002
    tk = Ticker(period)
    tk.start()
    t0 = time.perf_counter()
    ticks = [tk.wait() for _ in range(100)]
    elapsed = time.perf_counter() - t0
    # 100 ticks = 99 periods after tick 0 (which is due at start)
    assert elapsed >= 99 * period - 1e-4
    idx = [t.index for t in ticks]
    assert idx == sorted(idx) and len(set(idx)) == 100
    for t in ticks:
        assert t.lateness >= 0 and t.lateness < period
        assert t.t == pytest.approx(t.index * period)
    # index advances by 1 + missed every tick: the count of periods is exact
    assert idx[-1] == 99 + sum(t.missed for t in ticks)


def test_ticker_skips_missed_deadlines_and_counts_them():
    period = 0.002
    tk = Ticker(period)
    tk.start()
    # tick 0, or a later one when a loaded machine held this process up after start():
    # then the ticks it skipped are counted (the relations below hold either way)
    first = tk.wait()
    assert first.index == first.missed
    time.sleep(3.5 * period)  # the work of this tick overran by 2.5 periods
    late = tk.wait()
    assert late.missed >= 2 and late.index == first.index + 1 + late.missed
    assert late.lateness < period
    nxt = tk.wait()
    assert nxt.index == late.index + 1 + nxt.missed


def test_ticker_needs_start_and_checks_arguments():
    with pytest.raises(RuntimeError, match="start"):
        Ticker(0.001).wait()
    with pytest.raises(ValueError, match="period"):
        Ticker(0.0)
    with pytest.raises(ValueError, match="spin"):
        Ticker(0.001, spin=-1e-6)


def test_simulated_clock_never_waits_nor_lates():
    c = SimulatedClock(0.001)
    c.start()
    t0 = time.perf_counter()
    ticks = [c.wait() for _ in range(10000)]
    assert time.perf_counter() - t0 < 1.0
    assert [t.index for t in ticks] == list(range(10000))
    assert all(t.lateness == 0 and t.missed == 0 for t in ticks)
    assert c.now() == pytest.approx(10.0)


def test_external_clock_counts_samples_and_skips_when_behind(monkeypatch):
    # the real clock: relations that hold however long a loaded machine holds us up
    c = ExternalClock(0.002)
    c.start()
    first = c.wait()
    assert first.index == first.missed
    time.sleep(0.0065)
    t = c.wait()
    assert t.missed >= 2 and t.index == first.index + 1 + t.missed
    # and the exact books on a clock that only moves when told
    from servotune.hil import clock as clock_mod

    now = [10**9]
    monkeypatch.setattr(clock_mod, "time", type("T", (), {
        "perf_counter_ns": staticmethod(lambda: now[0])}))
    c = ExternalClock(0.002)
    c.start()
    t0 = c.wait()
    assert (t0.index, t0.t, t0.lateness, t0.missed) == (0, 0.0, 0.0, 0)
    now[0] += 6_500_000  # 6.5 ms: samples 1 and 2 were dropped, sample 3 is 0.5 ms old
    t = c.wait()
    assert (t.index, t.missed) == (3, 2) and t.t == pytest.approx(0.006)
    assert t.lateness == pytest.approx(0.0005)
    now[0] += 1_000_000  # 7.5 ms: sample 4 not due yet (due at 8 ms): not late
    t = c.wait()
    assert (t.index, t.missed, t.lateness) == (4, 0, 0.0) and c.now() == pytest.approx(0.0075)


def test_heap_frozen_keeps_the_live_objects_out_of_full_collections_for_the_block():
    assert gc.get_freeze_count() == 0
    before = [object() for _ in range(3)]
    with heap_frozen() as froze:
        assert froze and gc.get_freeze_count() >= len(before) and gc.isenabled()
        # a cycle made inside the block is still collected
        cycle = []
        cycle.append(cycle)
        del cycle
        assert gc.collect() >= 1
    assert gc.get_freeze_count() == 0


def test_heap_frozen_leaves_a_heap_frozen_by_someone_else_alone():
    gc.freeze()
    try:
        n = gc.get_freeze_count()
        with heap_frozen() as froze:
            assert not froze and gc.get_freeze_count() == n
        assert gc.get_freeze_count() == n  # not unfrozen: it was not ours
    finally:
        gc.unfreeze()


def test_realtime_disabled_is_a_no_op():
    with realtime(False) as st:
        assert not st.requested and not st.sched_fifo and gc.isenabled()


def test_realtime_falls_back_with_a_warning_when_not_permitted(monkeypatch):
    def refuse(*a):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(os, "sched_setaffinity", refuse)
    assert gc.isenabled()
    with pytest.warns(RuntimeWarning) as rec:
        with realtime(True) as st:
            assert st.requested and not st.sched_fifo and st.cpu is None
            assert st.gc_disabled and not gc.isenabled()
            assert len(st.warnings) == 2 and "pinning" in st.warnings[1]
    assert gc.isenabled()
    msgs = [str(w.message) for w in rec]
    assert any("SCHED_FIFO not granted" in m for m in msgs)
    assert any("CPU pinning not granted" in m for m in msgs)


def test_realtime_restores_scheduler_and_affinity():
    policy, affinity = os.sched_getscheduler(0), os.sched_getaffinity(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # unprivileged CI: fallback path
        with realtime(True, priority=10) as st:
            if st.sched_fifo:
                assert os.sched_getscheduler(0) == os.SCHED_FIFO and st.priority == 10
            if st.cpu is not None:
                assert os.sched_getaffinity(0) == {st.cpu}
            assert st.to_dict()["requested"] is True
    assert os.sched_getscheduler(0) == policy and os.sched_getaffinity(0) == affinity
    assert gc.isenabled()


def test_overrun_policy_invariants_on_a_fake_clock(monkeypatch):
    """Ticker against a fake monotonic clock with random oversleep and random work: every
    tick is a real deadline, never early, less than a period late, and the skipped count
    closes the books (index = ticks run + deadlines skipped - 1)."""
    from hypothesis import given, settings
    from hypothesis import strategies as st

    import servotune.hil.clock as clock_mod

    @settings(max_examples=60, deadline=None)
    @given(st.lists(st.tuples(st.integers(0, 3_000_000), st.integers(0, 400_000)),
                    min_size=1, max_size=60))
    def check(steps):
        now = [10**9]

        class FakeTime:
            @staticmethod
            def perf_counter_ns():
                now[0] += 50  # reading the clock costs a little, so spinning terminates
                return now[0]

            @staticmethod
            def sleep(s):
                now[0] += int(s * 1e9) + jitter[0]

        jitter = [0]
        monkeypatch.setattr(clock_mod, "time", FakeTime)
        period_ns = 1_000_000
        tk = Ticker(period_ns * 1e-9, spin=200e-6)
        tk.start()
        t0 = now[0]
        ran = skipped = 0
        prev = -1
        for work_ns, oversleep_ns in steps:
            jitter[0] = oversleep_ns
            tick = tk.wait()
            wake = now[0]
            deadline = t0 + tick.index * period_ns
            assert wake >= deadline  # never early
            assert tick.lateness * 1e9 < period_ns + 1  # a later tick would have been skipped
            assert tick.index == prev + 1 + tick.missed
            ran += 1
            skipped += tick.missed
            prev = tick.index
            now[0] += work_ns  # the tick's work, sometimes longer than several periods
        assert prev == ran + skipped - 1

    check()


def _fake_time(monkeypatch, oversleep_ns):
    """Patch the clock module's ``time``: sleeps overshoot by ``oversleep_ns[0]``."""
    import servotune.hil.clock as clock_mod

    now = [10**9]

    class FakeTime:
        @staticmethod
        def perf_counter_ns():
            now[0] += 50
            return now[0]

        @staticmethod
        def sleep(s):
            now[0] += int(s * 1e9) + oversleep_ns[0]

    monkeypatch.setattr(clock_mod, "time", FakeTime)
    return now


def test_spin_margin_follows_the_sleep_overshoot_within_its_bounds(monkeypatch):
    over = [0]
    _fake_time(monkeypatch, over)
    tk = Ticker(0.001)  # spin 200 us .. spin_max 500 us (half the period)
    assert (tk.spin, tk.spin_max, tk.margin) == (200e-6, 500e-6, 200e-6)
    tk.start()
    over[0] = 120_000  # the kernel wakes 120 us late: margin 1.5 x 120 us = 180 < 200 us
    for _ in range(5):
        assert tk.wait().lateness < 1e-6
    assert tk.margin == pytest.approx(200e-6)
    over[0] = 300_000  # 300 us late: the margin grows to 450 us and the ticks stay on time
    ticks = [tk.wait() for _ in range(5)]
    assert tk.margin == pytest.approx(450e-6, abs=2e-6)
    assert all(t.lateness < 1e-6 for t in ticks[1:])
    over[0] = 2_000_000  # a 2 ms stall: that tick is late, the margin stops at spin_max
    assert tk.wait().missed >= 1
    assert tk.margin == pytest.approx(500e-6)
    over[0] = 0  # quiet again: the peak decays (time constant 1000 ticks) back to spin,
    for _ in range(500):  # from what spin_max absorbs (333 us), not from the 2 ms stall
        tk.wait()
    assert tk.margin == pytest.approx(500e-6 * 0.999**500, rel=0.01)  # 1.5 x 333 us x decay
    for _ in range(1000):
        tk.wait()
    assert tk.margin == pytest.approx(200e-6)


def test_fixed_margin_and_plain_sleep_do_not_adapt(monkeypatch):
    over = [300_000]
    _fake_time(monkeypatch, over)
    fixed = Ticker(0.001, spin=200e-6, spin_max=200e-6)
    plain = Ticker(0.001, spin=0.0)
    assert plain.spin_max == 0.0
    for tk in (fixed, plain):
        tk.start()
        late = [tk.wait().lateness for _ in range(20)]
        assert tk.margin == tk.spin
        # 300 us oversleep against a 200 us (or no) margin: every tick after the first late
        assert min(late[1:]) >= (100e-6 if tk is fixed else 300e-6) - 1e-6
    with pytest.raises(ValueError, match=r"spin_max: expected >= spin \(0.0002\)"):
        Ticker(0.001, spin_max=1e-4)
    with pytest.raises(ValueError, match="spin_max"):
        Ticker(0.001, spin_max=-1.0)


def test_margin_decays_when_work_leaves_no_time_to_sleep(monkeypatch):
    """A stall raises the margin to spin_max; if the work then fills the rest of every
    period the loop never sleeps, and the margin must still come back down."""
    over = [2_000_000]
    now = _fake_time(monkeypatch, over)
    tk = Ticker(0.001)
    tk.start()
    tk.wait()
    tk.wait()  # the 2 ms oversleep: margin to spin_max
    assert tk.margin == pytest.approx(500e-6)
    over[0] = 0
    for _ in range(3000):
        tk.wait()
        now[0] += 600_000  # 0.6 ms of work: 0.4 ms left < the 0.5 ms margin, no sleep
    assert tk.margin < 450e-6  # decayed although no tick slept


def test_fast_rates_spin_without_adapting():
    tk = Ticker(1 / 5000)  # 200 us period = the default spin: spin the whole period
    assert tk.spin_max == tk.spin == 200e-6
    tk.start()
    ticks = [tk.wait() for _ in range(50)]
    assert [t.index for t in ticks][-1] == 49 + sum(t.missed for t in ticks)
    assert tk.margin == 200e-6


def test_dodge_moves_the_grid_off_a_periodic_disturbance(monkeypatch):
    """A 10 ms disturbance phase-locked to the grid (the process is held for 400 us around
    every 10th deadline, sleeping or spinning) makes every 10th tick late; the ticker
    sees six in a row, shifts by half a period once, and the rest of the run is on time."""
    import servotune.hil.clock as clock_mod

    cycle, d0, length = 10_000_000, 5_000_000 - 250_000, 400_000
    now = [10**9]

    def held(t):  # inside the disturbance window: the process runs again at its end
        ph = (t - 10**9) % cycle
        return t - ph + d0 + length if d0 <= ph < d0 + length else t

    class FakeTime:
        @staticmethod
        def perf_counter_ns():
            now[0] = held(now[0] + 500)  # 0.5 us per reading: fine against 20 us
            return now[0]

        @staticmethod
        def sleep(s):
            now[0] = held(now[0] + int(s * 1e9))

    monkeypatch.setattr(clock_mod, "time", FakeTime)
    for dodge in (False, True):
        now[0] = 10**9
        tk = Ticker(0.001, dodge=dodge)
        tk.start()
        late = [tk.wait().lateness > 20e-6 for _ in range(3000)]
        if not dodge:
            assert sum(late) == 300 and tk.phase_shifts == 0  # every 10th tick, all run
        else:
            assert tk.phase_shifts == 1
            # the first late tick starts the count, six more at spacing 10 trigger it
            assert sum(late[:100]) == 7 and sum(late[100:]) == 0
    assert not Ticker(0.001).dodge  # opt-in
    assert not Ticker(0.001, spin=0.0, dodge=True).dodge  # the plain sleep loop: no tricks


def test_runner_passes_the_margin_bounds_and_dodge_to_its_ticker():
    from servotune.hil.runner import _choose_clock

    tk = _choose_clock(None, object(), 0.001, 150e-6, 300e-6, True)
    assert isinstance(tk, Ticker) and (tk.spin, tk.spin_max, tk.dodge) == (150e-6, 300e-6, True)
    assert not _choose_clock("realtime", object(), 0.001, 200e-6).dodge
