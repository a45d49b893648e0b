"""Pick, while running, the faster of two interchangeable steps: serial or threaded.

The threaded batch kernels beat the serial ones on an idle machine and lose to them, by several
times, when another process or another thread of this one holds a core. Which one is faster is
a property of the moment, so :class:`AutoThreads` measures it instead of guessing: it wraps the
serial and the threaded callable of the same batch step (they must give bitwise the same
results, so that which one ran is invisible to the caller), times every call with a monotonic
clock, and keeps calling the one that is faster now.

Schedule (all times are wall-clock seconds of one call):

1. **Start.** A *round*: ``warmup`` calls of the threaded path whose times are not used (a
   first call binds or compiles a kernel and wakes threads), ``probes`` timed calls of it, then
   the same for the serial path (its warm-up also keeps out of the probes what a threaded call
   may leave behind: OpenMP workers spin for a while after a parallel region, which can take a
   core from the next serial call). Serial is the starting *current* path; the other path
   takes over if the median of its probes is below ``1 - margin`` times the current path's
   (``1 - threaded_margin`` when the other path is the threaded one: threads win by up to the
   thread count on an idle machine and lose by more than that under load, and their times
   scatter more, so they must show a clear lead).
2. **Run.** Every call runs the current path and is timed; ``t_current`` is the median of its
   last ``window`` calls.
3. **Re-probe.** A round again, the other path first, the same rule. A round is started when
   the time it is expected to lose,
   ``(warmup + probes) * max(0, t_other - t_current)`` with ``t_other`` the other path's
   median in its last round, is covered by a budget that grows by ``overhead`` times the time
   of every call and shrinks by the time each round actually lost (its other-path calls minus
   as many calls of the current path at its median in the round). So rounds are rare while
   the other path is much slower (threads on a loaded machine: every few seconds), frequent
   while the two are close, and come at once when the current path slows down to the other's
   last time (load arrived); over a run the probes cost at most about ``overhead`` of the time
   (plus the misjudged part of one round).

**Fork.** The threaded path's workers are Python threads (``physics.threads``); a forked
child has none of them and starts its own, so a chooser inherited through ``fork()`` goes on
working (tests/test_threads_fork.py).

The module needs neither numba nor numpy; its clock can be injected for tests.
"""

from __future__ import annotations

import statistics
import time
from collections import deque
from collections.abc import Callable

SERIAL = "serial"
THREADED = "threaded"
_PATHS = (SERIAL, THREADED)

# --- the chooser ----------------------------------------------------------------------------


class AutoThreads:
    """Calls whichever of ``serial`` and ``threaded`` is faster now; see the module docstring.

    Args:
        serial, threaded: callables with the same signature and bitwise the same effect and
            result; ``chooser(*args, **kwargs)`` forwards to one of them and returns its result.
        probes: timed calls of each path per round, >= 1.
        warmup: untimed calls of each path before its probes in a round, >= 0.
        overhead: fraction of the running time the re-probes may cost, in (0, 1).
        margin: relative lead, in [0, 1), the serial path needs to take over from threads.
        threaded_margin: relative lead, in [0, 1), the threaded path needs to take over.
        window: recent calls of the current path whose median is its time, >= 1.
        min_interval: calls of the current path between two rounds, >= 1.
        clock: seconds, monotonic (``time.perf_counter``; inject a fake one in tests).
        allow_threads: False pins the serial path from the start.

    Attributes read for reporting: :attr:`current`, :attr:`reason`, :meth:`rates`,
    :meth:`stats`.
    """

    def __init__(self, serial: Callable, threaded: Callable, *, probes: int = 5,
                 warmup: int = 1, overhead: float = 0.02, margin: float = 0.03,
                 threaded_margin: float = 0.10, window: int = 5, min_interval: int = 16,
                 clock: Callable[[], float] = time.perf_counter, allow_threads: bool = True):
        for name, fn in (("serial", serial), ("threaded", threaded)):
            if not callable(fn):
                raise ValueError(f"{name} must be callable, got {fn!r}")
        _check_int("probes", probes, 1)
        _check_int("warmup", warmup, 0)
        _check_int("window", window, 1)
        _check_int("min_interval", min_interval, 1)
        if not 0.0 < overhead < 1.0:
            raise ValueError(f"overhead must be in (0, 1), got {overhead!r}")
        for name, value in (("margin", margin), ("threaded_margin", threaded_margin)):
            if not 0.0 <= value < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {value!r}")
        self._fns = {SERIAL: serial, THREADED: threaded}
        self.probes, self.warmup, self.overhead = probes, warmup, overhead
        self.margin, self.threaded_margin = margin, threaded_margin
        self.window, self.min_interval = window, min_interval
        self._clock = clock
        self.current = SERIAL  # the path run outside probe rounds
        self.reason = "probing"
        self._pinned = False
        self._recent: deque[float] = deque(maxlen=window)  # the current path's last call times
        self._median = {SERIAL: None, THREADED: None}  # each path's median in its last round
        self._plan: deque[tuple[str, bool]] = deque()  # (path, timed) calls of the round on
        self._round: dict[str, list[float]] = {SERIAL: [], THREADED: []}
        self._round_warmup_s = 0.0  # s of the other path's untimed calls in this round
        self._first_round = True
        self._budget = 0.0  # s of probing the budget allows now (negative: overspent)
        self._since_round = 0  # calls of the current path since the last round
        self._next_check = min_interval
        self._calls = {SERIAL: 0, THREADED: 0}
        self._seconds = {SERIAL: 0.0, THREADED: 0.0}
        self._rounds = self._switches = 0
        self._lost = 0.0  # s the rounds cost against running the winner
        if not allow_threads:
            self._pin_serial("threads disabled")
        else:
            self._start_round(first=True)

    def replace_paths(self, serial: Callable, threaded: Callable) -> None:
        """Call these from now on (the same two paths with new arguments bound), keeping the
        timings."""
        self._fns = {SERIAL: serial, THREADED: threaded}

    # --- calling -------------------------------------------------------------------------

    def __call__(self, *args, **kwargs):
        if self._plan:
            return self._probe_call(args, kwargs)
        path = self.current
        clock = self._clock
        start = clock()
        result = self._fns[path](*args, **kwargs)
        elapsed = clock() - start
        self._calls[path] += 1
        self._seconds[path] += elapsed
        if not self._pinned:
            self._recent.append(elapsed)
            self._budget += self.overhead * elapsed
            self._since_round += 1
            if self._since_round >= self._next_check:
                self._consider_round()
        return result

    def _probe_call(self, args, kwargs):
        path, timed = self._plan.popleft()
        start = self._clock()
        result = self._fns[path](*args, **kwargs)
        elapsed = self._clock() - start
        self._account(path, elapsed)
        if not self._first_round:
            self._budget += self.overhead * elapsed
        if timed:
            self._round[path].append(elapsed)
        elif not self._first_round and path != self.current:
            self._round_warmup_s += elapsed
        if not self._plan:
            self._finish_round()
        return result

    def _account(self, path: str, elapsed: float) -> None:
        self._calls[path] += 1
        self._seconds[path] += elapsed

    # --- rounds --------------------------------------------------------------------------

    def _start_round(self, first: bool = False) -> None:
        """Queue a round: the other path's warm-ups and probes, then the current path's."""
        self._first_round = first
        self._round = {SERIAL: [], THREADED: []}
        self._round_warmup_s = 0.0
        for path in (self._other(), self.current):
            self._plan.extend((path, False) for _ in range(self.warmup))
            self._plan.extend((path, True) for _ in range(self.probes))
        if not first:
            self._rounds += 1

    def _finish_round(self) -> None:
        current, other = self.current, self._other()
        med = {p: statistics.median(self._round[p]) for p in _PATHS}
        self._median.update(med)
        ratio = _ratio(med[other], med[current])
        lead = self.threaded_margin if other == THREADED else self.margin
        take_over = ratio < 1.0 - lead
        if not self._first_round:
            # what the round cost against running the current path throughout
            lost = max(0.0, sum(self._round[other]) + self._round_warmup_s
                       - (self.probes + self.warmup) * med[current])
            self._lost += lost
            self._budget = min(self._budget - lost, 0.0)
        if take_over:
            self.current = other
            if not self._first_round:
                self._switches += 1
        if self._first_round:
            self.reason = ("threads clearly faster in the first probes" if take_over else
                           "threads not clearly faster in the first probes")
        elif take_over:
            self.reason = "faster in a re-probe"
        self._recent.clear()
        self._recent.append(med[self.current])
        self._since_round = 0
        self._next_check = self.min_interval

    def _consider_round(self) -> None:
        """Start a round if the budget covers what it is expected to lose; else look again in
        a few calls (the median below is the only cost of looking)."""
        recent = sorted(self._recent)
        t_current = recent[len(recent) // 2]  # the median for an odd window (the default)
        t_other = self._median[self._other()]
        expected = (self.warmup + self.probes) * max(0.0, t_other - t_current)
        if self._budget >= expected:
            self._start_round()
        else:
            self._next_check = self._since_round + self.window

    def _other(self) -> str:
        return THREADED if self.current == SERIAL else SERIAL

    def _pin_serial(self, reason: str) -> None:
        self._pinned = True
        self._plan.clear()
        self.current = SERIAL
        self.reason = reason

    # --- reporting -----------------------------------------------------------------------

    @property
    def probing(self) -> bool:
        """True while a round of probes is under way (the next call may run either path)."""
        return bool(self._plan)

    def rates(self) -> dict[str, float | None]:
        """Calls per second of each path: the current one's recent median call, the other's
        median in its last round (None before it has been timed)."""
        times = dict(self._median)
        if self._recent and not self._pinned:
            times[self.current] = statistics.median(self._recent)
        return {p: (1.0 / t if t else None) for p, t in times.items()}

    def stats(self) -> dict:
        """Counters for reports: calls and seconds per path, re-probe rounds, switches, and
        ``lost_s`` / ``lost_fraction`` (of all the calls' time): what the re-probes cost against
        running the path that was current throughout each round, measured by the round's
        medians (a round whose other path won costs nothing; the first round is not counted)."""
        total = self._seconds[SERIAL] + self._seconds[THREADED]
        return {
            "current": self.current, "reason": self.reason,
            "calls": dict(self._calls), "seconds": dict(self._seconds),
            "rounds": self._rounds, "switches": self._switches,
            "lost_s": self._lost, "lost_fraction": self._lost / total if total else 0.0,
        }


def _ratio(a: float, b: float) -> float:
    """a / b for call times (b = 0 only with a coarse clock: then equal times compare as 1)."""
    if b > 0.0:
        return a / b
    return 1.0 if a <= 0.0 else float("inf")


def _check_int(name: str, value, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"{name} must be an int >= {low}, got {value!r}")
