"""When a device took a sample, on the host's clock: a one-way minimum-delay filter, as in NTP.

A sample's arrival is not when it was taken: it waited on the link and for the receiving
thread, by milliseconds, tens of them on a loaded PC. The device's own time (a sample number
times its period, an instrument clock) is exact but on the device's clock. So a sample's host
time is its device time plus the smallest ``arrival - device time`` seen (the least-delayed
sample's); a late sample keeps its true, older time. The Galil's data records
(``galil_protocol.RecordClock``) and the HYPERION's peak frames share it. Not in a library.
"""

from __future__ import annotations

import math


class MinDelayOffset:
    """The smallest ``arrival - device time`` seen, allowed to rise by ``drift`` (s per s of
    arrival time) so that the two clocks' rate difference is followed.

    ``hold_beyond`` (s; default never): while a sample arrives more than this above the offset
    (a stream that runs behind), the offset does not rise: a lag is never taken for drift.
    ``confirm`` (samples; default 1): an offset more than ``hold_beyond`` below the current one
    is taken only when that many samples in a row agree on it within ``hold_beyond`` (one sample
    with a wrong device time does not throw every later stamp into the past); with the default
    ``hold_beyond`` every lower offset is taken at once."""

    def __init__(self, drift: float, hold_beyond: float = math.inf, confirm: int = 1) -> None:
        self.drift, self.hold_beyond, self.confirm = drift, hold_beyond, confirm
        self.offset: float | None = None
        self._t_arrival = 0.0
        self._lower: list[float] = []  # far lower offsets in a row, not yet confirmed

    def take(self, arrival: float, device_t: float) -> float:
        """The offset after a sample taken at ``device_t`` (device clock) arrived at ``arrival``."""
        candidate = arrival - device_t
        offset, hold = self.offset, self.hold_beyond
        if offset is None:
            offset = candidate
        else:
            if candidate - offset <= hold:
                offset += self.drift * max(arrival - self._t_arrival, 0.0)
            if candidate < offset - hold:  # far below: a step of the device's clock, or one wrong time
                self._lower = [o for o in self._lower if abs(o - candidate) <= hold] + [candidate]
                if len(self._lower) >= self.confirm:
                    offset = max(self._lower)
            else:
                self._lower = []
                if candidate - offset <= hold:
                    offset = min(offset, candidate)
        self.offset, self._t_arrival = offset, arrival
        return offset


class ClockPair:
    """One instant read on two clocks (the node's, and one NTP does not slew) as a bracketed
    triple raw, node, raw: a thread preempted between its reads (a loaded PC: milliseconds) would
    otherwise put the two at different instants, and a record's node stamp, its raw stamp plus
    ``node - raw``, would move by the preemption (a Galil record stamped 0.39 ms before the one
    taken a millisecond earlier faulted the follower on ``joint_stamp``). A triple whose raw reads
    are more than ``tight_s`` apart is read again, up to ``tries`` times; then the raw clock is
    read once and the last tight triple's difference places it (the two clocks part by at most
    NTP's 500 ppm slew, microseconds per second)."""

    def __init__(self, node, raw, tight_s: float = 5e-5, tries: int = 3) -> None:
        self.node, self.raw, self.tight_s, self.tries = node, raw, tight_s, tries
        self.difference: float | None = None  # node - raw at the last tight triple
        self.loose = 0  # reads that found no tight triple (the machine was busy)
        self._last: float | None = None  # the node time last returned

    def read(self) -> tuple[float, float]:
        """(node time, raw time) of one instant; the node time never goes back between calls."""
        node, raw = self.node, self.raw
        best = None  # the tightest triple of the tries: (width, node, raw)
        for _ in range(self.tries):
            before = raw()
            t = node()
            after = raw()
            width = after - before
            if best is None or width < best[0]:
                best = (width, t, 0.5 * (before + after))
            if width <= self.tight_s:
                break
        width, t, t_raw = best
        if width <= self.tight_s:
            self.difference = t - t_raw
        else:
            self.loose += 1
            t_raw = raw()
            if self.difference is not None:
                t = t_raw + self.difference
        # a tight triple is exact to half its width: consecutive reads may differ by that much the wrong way
        if self._last is not None and t < self._last:
            t = self._last
        self._last = t
        return t, t_raw
