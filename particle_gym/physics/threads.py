"""Threads over a batch: one compiled, GIL-releasing call run on disjoint parts of the batch.

The batch entry points (``lanes.advance_batch``, ``envs.step.env_step``) step the blocks of the
workspace they are given and release the GIL (``nogil=True``), so ``k`` Python threads step a
batch by each calling the same compiled function on one of ``k`` disjoint parts of the
workspace (``Work.split``). There is one compiled version of the step, serial and threaded
alike, and the results are bitwise those of one thread.

Why Python threads rather than numba's ``prange``: a ``prange`` kernel is a second compilation
of every driver (and of the whole step under it), numba's parallel loops cannot take nested
bundles of arrays as arguments, GNU OpenMP's idle workers spin and steal the cores that other
work on the machine needs, and a process that forks after using OpenMP kills its children when
they use it. Here idle workers block on a queue, and a forked child (which has none of its
parent's threads) starts its own.
"""

from __future__ import annotations

import os
import queue
import threading
import weakref

_STOP = None  # put on a worker's task queue: the worker returns


def available_cores() -> int:
    """The CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


class BlockThreads:
    """Runs ``entry(*args)`` for each of several argument tuples at once: the first on the
    calling thread, the others on worker threads started at the first call (and again in a
    forked child). ``run`` returns the results in order and re-raises a worker's exception.
    The workers end when the object is garbage-collected (they hold no reference to it).

    Args:
        workers: worker threads, >= 1 (the caller is one more).
    """

    def __init__(self, workers: int):
        self.workers = workers
        self._pid = None
        self._tasks: list[queue.SimpleQueue] = []
        self._done: queue.SimpleQueue | None = None

    def _start(self) -> None:
        self._pid = os.getpid()
        self._tasks = [queue.SimpleQueue() for _ in range(self.workers)]
        self._done = queue.SimpleQueue()
        for tasks in self._tasks:
            threading.Thread(target=self._work, args=(tasks, self._done), daemon=True,
                             name="particle_gym-step").start()
        weakref.finalize(self, self._stop, self._tasks)

    @staticmethod
    def _stop(task_queues: list[queue.SimpleQueue]) -> None:
        for tasks in task_queues:
            tasks.put(_STOP)

    @staticmethod
    def _work(tasks: queue.SimpleQueue, done: queue.SimpleQueue) -> None:
        while True:
            task = tasks.get()
            if task is _STOP:
                return
            index, entry, args = task
            try:
                done.put((index, entry(*args), None))
            except BaseException as exc:  # noqa: BLE001 - handed to the caller
                done.put((index, None, exc))

    def run(self, entry, calls: list[tuple]) -> list:
        """``[entry(*args) for args in calls]``, computed concurrently (``len(calls)`` <=
        workers + 1)."""
        if self._pid != os.getpid():
            self._start()
        for index, args in enumerate(calls[1:], start=1):
            self._tasks[index - 1].put((index, entry, args))
        results = [None] * len(calls)
        error = None
        try:
            results[0] = entry(*calls[0])
        except BaseException as exc:  # noqa: BLE001 - re-raised after the workers finish
            error = exc
        for _ in range(len(calls) - 1):
            index, value, exc = self._done.get()
            results[index] = value
            error = error or exc
        if error is not None:
            raise error
        return results

    def __getstate__(self):
        return {"workers": self.workers}  # threads and queues do not pickle; restarted on use

    def __setstate__(self, state):
        self.__init__(state["workers"])
