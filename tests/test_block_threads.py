"""BlockThreads: results in order, a worker's exception re-raised, and no thread left behind.

Plain Python callables stand in for the compiled entry point: the class only hands argument
tuples to threads. Each vector env with threads owns one; a user who builds envs in a loop (a
hyperparameter sweep, a test suite) must not collect idle threads.
"""

from __future__ import annotations

import gc
import threading
import time

import pytest

from particle_gym.physics.threads import BlockThreads


def step_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name == "particle_gym-step"]


def wait_until(condition, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.01)
    return condition()


def test_results_in_order_and_computed_on_other_threads():
    pool = BlockThreads(2)
    seen = pool.run(lambda k: (k * k, threading.current_thread().name), [(1,), (2,), (3,)])
    assert [square for square, _ in seen] == [1, 4, 9]
    assert seen[0][1] == threading.current_thread().name
    assert {name for _, name in seen[1:]} == {"particle_gym-step"}


def test_worker_exception_is_raised_in_the_caller():
    def entry(k):
        if k == 2:
            raise ValueError("part 2 failed")
        return k

    pool = BlockThreads(1)
    with pytest.raises(ValueError, match="part 2 failed"):
        pool.run(entry, [(1,), (2,)])
    assert pool.run(entry, [(1,), (3,)]) == [1, 3]  # the worker survived


def test_workers_end_when_the_pool_is_collected():
    # pools that earlier tests left to the collector end their threads first
    gc.collect()
    previous = -1
    while previous != len(step_threads()):
        previous = len(step_threads())
        time.sleep(0.2)
    before = len(step_threads())
    pools = [BlockThreads(2) for _ in range(5)]
    for pool in pools:
        pool.run(lambda k: k, [(0,), (1,), (2,)])
    assert len(step_threads()) == before + 10
    del pool, pools
    gc.collect()
    assert wait_until(lambda: len(step_threads()) == before), len(step_threads())
