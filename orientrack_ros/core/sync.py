"""Orientation at an arbitrary stamp: a bounded buffer interpolated by slerp."""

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
