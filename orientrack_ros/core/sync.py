"""Stream timing: orientation at an arbitrary stamp (slerp), samples lost upstream."""

import collections

import numpy as np

from . import quaternion as quat


class OrientationBuffer:
    """Stamped orientations, oldest dropped past ``span`` seconds or ``max_len`` samples.

    :meth:`at` slerps between the two samples around a stamp, never the nearest one.
    """

    def __init__(self, span=10.0, max_len=20000, max_gap=0.1):
        self.span = float(span)
        self.max_gap = float(max_gap)
        self._t = collections.deque(maxlen=int(max_len))
        self._q = collections.deque(maxlen=int(max_len))

    def __len__(self):
        """Return the number of samples held."""
        return len(self._t)

    def clear(self):
        """Forget everything (time jump, stream restart)."""
        self._t.clear()
        self._q.clear()

    @property
    def newest(self):
        """Stamp of the newest sample, or None."""
        return self._t[-1] if self._t else None

    @property
    def oldest(self):
        """Stamp of the oldest sample, or None."""
        return self._t[0] if self._t else None

    def add(self, t, q):
        """Append a sample; return False (not added) if t does not increase."""
        if self._t and t <= self._t[-1]:
            return False
        self._t.append(float(t))
        self._q.append(np.asarray(q, dtype=float))
        while self._t and self._t[-1] - self._t[0] > self.span:
            self._t.popleft()
            self._q.popleft()
        return True

    def at(self, t):
        """``(q, '')`` at stamp t, or ``(None, reason)``.

        Reasons: 'empty', 'too_old' (before the buffer), 'not_yet' (after the newest
        sample: wait), 'gap' (the samples around t are more than ``max_gap`` apart).
        """
        if not self._t:
            return None, 'empty'
        if t > self._t[-1]:
            return None, 'not_yet'
        if t < self._t[0]:
            return None, 'too_old'
        ts = self._t
        # binary search on the deque (O(log n) index access is O(n) worst case for a
        # deque, but the newest end is where frames land: search from there)
        i = len(ts) - 1
        while i > 0 and ts[i - 1] >= t:
            i -= 1
            if len(ts) - i > 64:   # far back: fall back to an array search
                arr = np.fromiter(ts, float, len(ts))
                i = int(np.searchsorted(arr, t))
                break
        if ts[i] == t:
            return self._q[i], ''
        t0, t1 = ts[i - 1], ts[i]
        if t1 - t0 > self.max_gap:
            return None, 'gap'
        return quat.slerp(self._q[i - 1], self._q[i], (t - t0) / (t1 - t0)), ''


class GapCounter:
    """Samples lost before a node, inferred from the stamp steps of a constant-rate source.

    A step of about k periods means k - 1 samples missing, unless the source was only
    late: a driver that stamps at publish time and falls behind sends the late sample
    and then catches up with steps much shorter than a period. So gaps are held for
    ``hold`` samples, each catch-up step (shorter than half a period) cancels one, and
    what is left is then counted as missing.

    The period is the ``quantile`` of the last ``window`` steps (catch-up steps left
    out): the median suits a source that loses little; a low quantile one that loses
    most of its samples, where most steps span several periods.
    """

    def __init__(self, quantile=0.5, hold=20, window=200):
        self.quantile = float(quantile)
        self.hold = int(hold)
        self._steps = collections.deque(maxlen=int(window))
        self._n = 0
        self.period = None     #: s, current estimate of the source period
        self.missing = 0       #: samples judged lost so far
        self._pending = 0
        self._age = 0

    def add(self, dt):
        """Account for one stamp step dt > 0 (s); return the samples newly judged lost."""
        confirmed = 0
        if self.period is not None:
            if dt > 1.9 * self.period:
                if not self._pending:
                    self._age = 0
                self._pending += int(round(dt / self.period)) - 1
            elif dt < 0.5 * self.period and self._pending:
                self._pending -= 1          # a late sample catching up, not a loss
            if self._pending:
                self._age += 1
                if self._age > self.hold:
                    confirmed, self._pending = self._pending, 0
                    self.missing += confirmed
        if self.period is None or dt >= 0.5 * self.period:   # catch-ups say nothing of it
            self._steps.append(float(dt))
        self._n += 1
        if (self.period is None and self._n >= 5) or self._n % 32 == 0:
            self.period = float(np.quantile(np.fromiter(self._steps, float),
                                            self.quantile))
        return confirmed
