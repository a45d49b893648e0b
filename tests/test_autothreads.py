"""AutoThreads: the online serial/threaded chooser, on fake steps whose speed the test sets.

Every step advances a fake clock by its path's current cost, so the tests are deterministic and
take no real time; noise comes from a seeded generator.
"""

from __future__ import annotations

import numpy as np
import pytest

from particle_gym.autothreads import SERIAL, THREADED, AutoThreads


class FakeSteps:
    """A clock and two steps: calling ``path`` costs ``cost[path]`` fake seconds, times a
    jitter factor from ``jitter()`` if given; both return the same value."""

    def __init__(self, serial: float, threaded: float, jitter=None):
        self.now = 0.0
        self.cost = {SERIAL: serial, THREADED: threaded}
        self.jitter = jitter
        self.ran: list[str] = []

    def clock(self) -> float:
        return self.now

    def step(self, path):
        def run(x, scale=1):
            factor = 1.0 if self.jitter is None else self.jitter()
            self.now += self.cost[path] * factor
            self.ran.append(path)
            return 2 * x * scale
        return run

    def chooser(self, **kwargs) -> AutoThreads:
        return AutoThreads(self.step(SERIAL), self.step(THREADED), clock=self.clock, **kwargs)


def run_calls(chooser, n):
    for i in range(n):
        assert chooser(i, scale=3) == 6 * i


def finish_first_round(chooser):
    while chooser.probing:
        chooser(0)


@pytest.mark.parametrize(("serial", "threaded", "winner"), [(1.0, 0.5, THREADED),
                                                           (1.0, 3.0, SERIAL)])
def test_first_round_picks_the_faster_path(serial, threaded, winner):
    fake = FakeSteps(serial, threaded)
    chooser = fake.chooser(probes=3, warmup=1)
    assert chooser.probing
    run_calls(chooser, 8)  # threaded: 1 warm-up + 3 probes, then serial alike
    assert fake.ran == [THREADED] * 4 + [SERIAL] * 4
    assert not chooser.probing
    assert chooser.current == winner
    rates = chooser.rates()
    assert rates[SERIAL] == pytest.approx(1 / serial)
    assert rates[THREADED] == pytest.approx(1 / threaded)
    run_calls(chooser, 500)
    assert fake.ran[8:].count(winner) > 0.95 * 500


@pytest.mark.parametrize(("threaded", "winner"), [(0.95, SERIAL), (0.85, THREADED)])
def test_threads_need_a_clear_lead(threaded, winner):
    """threaded_margin = 0.10: 5 % faster threads are not worth their risk, 15 % are."""
    fake = FakeSteps(1.0, threaded)
    chooser = fake.chooser(threaded_margin=0.10)
    finish_first_round(chooser)
    assert chooser.current == winner


def test_serial_takes_over_on_a_small_lead():
    fake = FakeSteps(1.0, 0.5)
    chooser = fake.chooser(margin=0.03)
    finish_first_round(chooser)
    assert chooser.current == THREADED
    fake.cost[THREADED] = 1.05  # serial now 5 % faster
    run_calls(chooser, 200)
    assert chooser.current == SERIAL


def test_warmup_absorbs_what_threads_leave_behind():
    """A serial call right after a threaded one costs double (OpenMP workers still spinning):
    the serial probes run in a block after a warm-up, so serial, the faster, is kept."""
    fake = FakeSteps(1.0, 1.2)
    step = fake.step(SERIAL)

    def serial_after_threads(x, scale=1):
        if fake.ran and fake.ran[-1] == THREADED:
            fake.now += fake.cost[SERIAL]  # the penalty: one more call's time
        return step(x, scale)

    chooser = AutoThreads(serial_after_threads, fake.step(THREADED), clock=fake.clock)
    finish_first_round(chooser)
    assert chooser.current == SERIAL  # interleaved pairs would have seen serial at 2.0
    start, n = fake.now, 2000
    run_calls(chooser, n)
    assert chooser.current == SERIAL
    # re-probes (2 % budget) and the penalty after each stay a few % over serial throughout
    assert fake.now - start <= 1.05 * n


def test_arguments_and_results_are_forwarded():
    fake = FakeSteps(1.0, 1.0)
    chooser = fake.chooser()
    assert chooser(5, scale=2) == 20
    assert chooser(1) == 2


def test_overhead_bound_when_threads_are_much_slower():
    """Threads 6x slower (a loaded machine): the re-probes cost at most ~overhead of the run."""
    fake = FakeSteps(1.0, 6.0)
    chooser = fake.chooser(overhead=0.02)
    finish_first_round(chooser)
    start = fake.now
    n = 20000
    run_calls(chooser, n)
    extra = (fake.now - start) - n * 1.0  # time beyond running serial throughout
    assert chooser.stats()["rounds"] >= 3  # it kept looking
    assert 0 < extra <= 0.025 * (fake.now - start)
    assert chooser.stats()["lost_s"] == pytest.approx(extra)
    assert chooser.current == SERIAL


def test_overhead_bound_with_noise():
    rng = np.random.default_rng(0)
    # log-normal jitter, and one call in 50 a 10x stall (another process took the core)
    fake = FakeSteps(1.0, 3.0,
                     jitter=lambda: float(rng.lognormal(0, 0.1)) * (10 if rng.random() < 0.02
                                                                    else 1))
    chooser = fake.chooser(overhead=0.02)
    finish_first_round(chooser)
    n = 20000
    ran_before = len(fake.ran)
    run_calls(chooser, n)
    threaded_calls = fake.ran[ran_before:].count(THREADED)
    # each threaded call instead of a serial one costs ~2 units of ~1.04 per call on average
    assert threaded_calls * 2.0 <= 0.03 * n
    assert chooser.current == SERIAL


def test_switches_to_serial_soon_after_threads_slow_down():
    fake = FakeSteps(1.0, 0.5)
    chooser = fake.chooser(min_interval=16, window=5)
    run_calls(chooser, 200)
    assert chooser.current == THREADED
    fake.cost[THREADED] = 4.0  # another process takes a core
    for i in range(60):
        chooser(i)
        if chooser.current == SERIAL:
            break
    assert chooser.current == SERIAL, chooser.stats()
    assert i < 16 + 5 + 11  # a check interval, a window to notice, a round
    assert chooser.stats()["switches"] == 1


def test_switches_back_when_threads_recover():
    fake = FakeSteps(1.0, 4.0)
    chooser = fake.chooser(overhead=0.02)
    run_calls(chooser, 50)
    assert chooser.current == SERIAL
    fake.cost[THREADED] = 0.5  # the load is gone
    t0 = fake.now
    while chooser.current == SERIAL and fake.now - t0 < 10000:
        chooser(0)
    assert chooser.current == THREADED
    # the wait is what a round is expected to lose (6 calls x 3 units) over the budget rate
    assert chooser.warmup + chooser.probes == 6
    assert fake.now - t0 <= 6 * 3.0 / 0.02 + 100


def test_no_flapping_between_equal_paths():
    rng = np.random.default_rng(1)
    fake = FakeSteps(1.0, 1.0, jitter=lambda: float(rng.lognormal(0, 0.01)))
    chooser = fake.chooser(margin=0.03)
    run_calls(chooser, 5000)
    assert chooser.stats()["switches"] <= 2
    assert chooser.stats()["lost_fraction"] < 0.01


def test_allow_threads_false_never_runs_threaded():
    fake = FakeSteps(1.0, 0.1)
    chooser = fake.chooser(allow_threads=False)
    run_calls(chooser, 100)
    assert set(fake.ran) == {SERIAL}
    assert chooser.current == SERIAL and chooser.reason == "threads disabled"
    assert chooser.rates() == {SERIAL: None, THREADED: None}


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"probes": 0}, "probes must be an int >= 1, got 0"),
    ({"warmup": -1}, "warmup must be an int >= 0, got -1"),
    ({"window": 2.5}, "window must be an int >= 1, got 2.5"),
    ({"min_interval": True}, "min_interval must be an int >= 1, got True"),
    ({"overhead": 0.0}, r"overhead must be in \(0, 1\), got 0.0"),
    ({"margin": 1.0}, r"margin must be in \[0, 1\), got 1.0"),
])
def test_bad_arguments_raise(kwargs, message):
    with pytest.raises(ValueError, match=message):
        AutoThreads(lambda: None, lambda: None, **kwargs)


def test_not_callable_raises():
    with pytest.raises(ValueError, match="threaded must be callable"):
        AutoThreads(lambda: None, 3)
