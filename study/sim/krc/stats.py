"""The KRC's view of the link: the ``intf.stat`` block and the ``intf.quality`` it implies.

KUKA does not publish the KRC's exact algorithm; the virtual KRC uses this documented model
(``docs/fri.md``).  Over the last ``window`` cycles a cycle counts as *answered* if a command
packet echoing that cycle's measurement (``reflSeqCount``) arrived before the next measurement was
sent:

* ``answerRate`` = answered cycles / window (a window not yet full counts its empty slots as
  unanswered, so a fresh link starts UNACCEPTABLE and climbs);
* ``latency`` = mean answer latency of the answered cycles (s);
* ``jitter`` = max - min answer latency of the answered cycles (s);
* ``missRate`` = 1 - answerRate; ``missCounter`` counts every unanswered cycle since ``friOpen``.

Quality: UNACCEPTABLE if the answer rate is below 0.80 or 10 cycles in a row went unanswered; BAD
below 0.95; OK below 0.99 or with a mean latency above half a cycle; PERFECT otherwise.

The window holds the cycles whose measurement the KRC sent.  A send slot the KRC itself missed (its
own overrun: the process was late) is counted in ``krc_overruns`` and enters neither the window nor
``missCounter``: it never lowers the quality, which rates the remote and the link.
"""

from __future__ import annotations

from collections import deque

from study.devices.fri.codec import FriQuality

__all__ = ["CommStats"]

PERFECT_ANSWER_RATE = 0.99
OK_ANSWER_RATE = 0.95
BAD_ANSWER_RATE = 0.80
MAX_CONSECUTIVE_MISSES = 10


#: every finite float is a whole number of these (2**-1074, the smallest subnormal): the window's latencies are
#: summed exactly as whole numbers, and one correctly rounded division gives math.fsum's sum
_FLOAT_UNITS = 1 << 1074


def _units(x: float) -> int:
    """``x`` as an exact whole number of 2**-1074 (``x`` finite)."""
    numerator, denominator = x.as_integer_ratio()  # the denominator is 2**k, k <= 1074
    return numerator << (1075 - denominator.bit_length())  # numerator * 2**(1074 - k)


class CommStats:
    """Sliding-window statistics of the remote's answers.

    The KRC reads the rates, the latency, the jitter and the quality every cycle, so the window is kept
    summarised as it slides: a running count for the answer rate, the exact sum of the answered
    latencies (whole numbers of 2**-1074, so the mean is math.fsum's to the bit) and monotonic queues for
    their maximum and minimum.  The summary is formed once after each :meth:`close_cycle` and kept until
    the next one.

    Parameters
    ----------
    cycle_s : float
        The FRI cycle (s).
    window : int
        Number of cycles the rates are computed over.
    """

    def __init__(self, cycle_s: float, window: int = 100) -> None:
        if window < 10:
            raise ValueError(f"window must be at least 10 cycles, got {window}")
        self.cycle_s = float(cycle_s)
        self.window = int(window)
        self._latency: deque[float | None] = deque(maxlen=self.window)  # None for an unanswered cycle
        self._n_answered_in_window = 0
        self._latency_units = 0  # the answered latencies in the window, summed exactly (see _units)
        # (cycle number, latency) of the answered cycles that may still become the window's maximum / minimum:
        # the latencies fall / rise from the front, the front is the window's extreme
        self._highest: deque[tuple[int, float]] = deque()
        self._lowest: deque[tuple[int, float]] = deque()
        self._summary: tuple[float, float, FriQuality] | None = None  # latency, jitter, quality
        self.miss_counter = 0
        self.consecutive_misses = 0
        self.n_cycles = 0
        self.n_answered = 0
        self.krc_overruns = 0  # send slots the KRC missed itself: not the remote's, outside the window
        self.latencies_s: list[float] = []  # every in-time answer of the run, for the report

    def note_krc_overrun(self, n_slots: int) -> None:
        """Count ``n_slots`` send slots the KRC missed itself (the window, the rates and the quality stay)."""
        if n_slots < 0:
            raise ValueError(f"n_slots: expected a number of slots >= 0, got {n_slots}")
        self.krc_overruns += int(n_slots)

    def close_cycle(self, answered: bool, latency_s: float | None) -> None:
        """Account for one finished cycle (``latency_s``: finite, s)."""
        self.n_cycles += 1
        if len(self._latency) == self.window:
            leaving = self._latency[0]
            if leaving is not None:  # the oldest cycle leaves the window
                self._n_answered_in_window -= 1
                self._latency_units -= _units(leaving)
        if answered:
            lat = float(latency_s if latency_s is not None else 0.0)
            self._latency.append(lat)
            self._n_answered_in_window += 1
            self._latency_units += _units(lat)
            self._enter_extremes(lat)
            self.latencies_s.append(lat)
            self.n_answered += 1
            self.consecutive_misses = 0
        else:
            self._latency.append(None)
            self.miss_counter += 1
            self.consecutive_misses += 1
        first_in_window = self.n_cycles - self.window + 1
        for queue in (self._highest, self._lowest):
            while queue and queue[0][0] < first_in_window:
                queue.popleft()
        self._summary = None

    def _enter_extremes(self, lat: float) -> None:
        """Queue this cycle's latency for the window's maximum and minimum."""
        highest, lowest = self._highest, self._lowest
        while highest and highest[-1][1] <= lat:
            highest.pop()
        highest.append((self.n_cycles, lat))
        while lowest and lowest[-1][1] >= lat:
            lowest.pop()
        lowest.append((self.n_cycles, lat))

    @property
    def answer_rate(self) -> float:
        return self._n_answered_in_window / self.window

    @property
    def miss_rate(self) -> float:
        return 1.0 - self.answer_rate

    def _summarise(self) -> tuple[float, float, FriQuality]:
        if self._summary is None:
            n = self._n_answered_in_window
            if n:
                # math.fsum of the answered latencies (an int quotient is correctly rounded), then the mean
                latency = self._latency_units / _FLOAT_UNITS / n
                jitter = self._highest[0][1] - self._lowest[0][1]
            else:
                latency = jitter = 0.0
            self._summary = (latency, jitter, self._quality(latency))
        return self._summary

    @property
    def latency_s(self) -> float:
        return self._summarise()[0]

    @property
    def jitter_s(self) -> float:
        return self._summarise()[1]

    @property
    def quality(self) -> FriQuality:
        return self._summarise()[2]

    def _quality(self, latency_s: float) -> FriQuality:
        rate = self.answer_rate
        if rate < BAD_ANSWER_RATE or self.consecutive_misses >= MAX_CONSECUTIVE_MISSES:
            return FriQuality.UNACCEPTABLE
        if rate < OK_ANSWER_RATE:
            return FriQuality.BAD
        if rate < PERFECT_ANSWER_RATE or latency_s > 0.5 * self.cycle_s:
            return FriQuality.OK
        return FriQuality.PERFECT
