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

    With ``p`` the source period and ``i`` the count of samples received, the stamp
    ``t_i`` minus ``i * p`` stays on a floor (the source's schedule) while nothing is
    lost: a late sample (a driver that stamps at publish time and fell behind) only lifts
    it until the next ones catch up, however slowly. Each lost sample raises the floor by
    one period. So each block of ``5 * hold`` samples keeps its least late sample (the
    floor), and the samples lost between two floor samples a, b are
    ``round((t_b - t_a) / p) - (i_b - i_a)``: only these two stamps and the count between
    them matter, never the jitter of the others, and an error of ``p`` only matters over
    the two blocks. A rise counts once it holds over two blocks (a block whose samples
    were all late does not count). Exact for stamps on a grid. Losses are confirmed
    ``delay`` samples late; :attr:`missing` includes the provisional estimate
    :attr:`pending` of the newest ones (it can shrink if they turn out late, not lost).

    Counting starts once three period estimates in a row agree within 1 % (the losses
    since the first sample included). The period starts as the step length that the
    last ``window`` steps are most often whole multiples of (robust to catch-up steps
    and to losing most samples; see :meth:`_estimate_period`), then comes from the floor
    samples themselves (stamp span over periods, to 1e-5 and better). ``quantile`` is
    kept for compatibility.
    """

    def __init__(self, quantile=0.1, hold=20, window=200):
        self.quantile = float(quantile)
        self.hold = int(hold)
        self.block = 5 * self.hold
        self.delay = 3 * self.block   #: samples after a loss until it is confirmed
        self._steps = collections.deque(maxlen=int(window))
        # the last SPAN_WINDOW relative stamps, for :meth:`_span_period`
        self._stamps = collections.deque(maxlen=self.SPAN_WINDOW + self.SPAN)
        self._fits = collections.deque(maxlen=16)   # periods measured between floor samples
        self._n = 0
        self.period = None     #: s, current estimate of the source period
        self.confirmed = 0     #: samples judged lost, confirmed
        self._t = 0.0          # stamp (relative) of the last sample
        self._i = 0            # samples received since the period is known
        self._ref = None       # (t, i) of the floor sample already accounted for
        self._prev = None      # floor (s, t, i) of the previous block
        self._cur = None       # floor of the current block
        self._recent = collections.deque(maxlen=self.hold)   # the last steps
        self._estimates = collections.deque(maxlen=3)
        self._changes = collections.deque(maxlen=3)   # estimates far from a settled period
        self._floors = collections.deque(maxlen=32)   # (t, i) of the recent block floors
        self._stable = False   # three period estimates in a row within 1 %: count
        # ... and a quarter of the window seen: the first steps of a stream stamped at
        # publish time can all be a catch-up burst (steps of the publish cost, not the period)
        self._settle = max(32, int(window) // 4)
        self._in_block = 0

    def _lost_since_ref(self, floor):
        _, t, i = floor
        return int(round((t - self._ref[0]) / self.period)) - (i - self._ref[1])

    @property
    def missing(self):
        """Samples judged lost so far: confirmed, plus the provisional ``pending``."""
        return self.confirmed + self.pending

    @property
    def pending(self):
        """Samples lost by the current estimate but not yet confirmed."""
        floors = [f for f in (self._prev, self._cur) if f is not None]
        if self._ref is None or self.period is None:
            return 0
        p = self.period
        if (len(self._recent) == self.hold
                and abs(sum(self._recent) - self.hold * p) < 0.5 * p):
            # the last hold steps were on the schedule: the newest sample is on the floor
            floors.append((0.0, self._t, self._i))
            return max(0, self._lost_since_ref(floors[-1]))
        return max(0, self._lost_since_ref(min(floors))) if floors else 0

    def add(self, dt):
        """Account for one stamp step dt > 0 (s); return the samples newly judged lost."""
        confirmed = 0
        p = self.period
        self._t += dt
        self._i += 1
        self._recent.append(dt)
        if self._ref is None:
            self._ref = (0.0, 0)   # the first sample: where counting starts
        if self._stable:           # the period estimate has settled
            s = self._t - self._i * p
            if self._cur is None or s < self._cur[0]:
                self._cur = (s, self._t, self._i)
            self._in_block += 1
            if self._in_block >= self.block:
                if self._prev is not None:
                    floor = min(self._prev, self._cur)
                    lost = self._lost_since_ref(floor)
                    if floor[2] > self._ref[1] and lost >= 0:
                        confirmed = lost
                        self.confirmed += lost
                        n = floor[2] - self._ref[1] + lost
                        if n >= self.block:
                            self._fits.append((floor[1] - self._ref[0]) / n)
                        self._ref = floor[1:]
                    elif lost < 0:
                        # the reference was a late sample: a driver that stamps at publish
                        # time and stalled (a run of late samples longer than two blocks
                        # looks like a loss until the samples are back on schedule); what
                        # its lateness added to the count is given back
                        back = min(-lost, self.confirmed)
                        self.confirmed -= back
                        confirmed -= back
                        self._ref = floor[1:]
                self._floors.append(self._cur[1:])
                self._prev, self._cur, self._in_block = self._cur, None, 0
        self._steps.append(float(dt))
        self._stamps.append(self._t)
        self._n += 1
        if ((p is None and self._n >= 5) or self._n % 256 == 0
                or (self._n < 1024 and self._n % 32 == 0)):
            self._estimate_period()
            self._estimates.append(self.period)
            if (not self._stable and self._n >= self._settle and len(self._estimates) == 3
                    and max(self._estimates) < 1.01 * min(self._estimates)):
                self._stable = True
        return confirmed

    SPAN = 32             #: samples per span in :meth:`_span_period`
    SPAN_WINDOW = 2048    #: spans (the most recent) it looks at
    SPAN_AGREE = 1e-3     #: the floor fits may differ from the span period by this much

    def _span_period(self, p):
        """Return the period from the spans of ``SPAN`` steps near ``SPAN * p`` (or None).

        A span of 32 steps that lost no sample and starts and ends on schedule is 32
        periods long, to 1/32 of the stamp jitter; a lost sample makes it 3 % longer,
        one that ends late or in a catch-up is off by its lateness (mostly over 1 %).
        The median of the spans within 3 %, then 1 %, of ``p``: independent of the loss
        counts, unlike the floor fits (which confirm whatever period they started from).
        """
        m = self.SPAN
        ts = np.fromiter(self._stamps, float)
        if ts.size < 4 * m:
            return None
        r = (ts[m:] - ts[:-m]) / m
        for tol in (0.03, 0.01):
            near = r[np.abs(r / p - 1.0) < tol]
            if near.size < 0.05 * r.size:
                return None
            p = float(np.median(near))
        return p

    LONGER_AFTER = 10.0   #: s of stamps a settled period must be too short to grow
    _longer_since = None   # stamp (relative) of the first estimate longer than it

    def _ahead_of_schedule(self, p):
        """Whether the newest sample is two periods ``p`` ahead of the recent block floors.

        A source that really became faster runs ahead of its old schedule without bound;
        a driver catching up after a stall only comes back down to it (and losses only
        lift the floor).
        """
        if not self._floors:
            return True
        floor = min(t - i * p for t, i in self._floors)
        return self._t - self._i * p < floor - 2 * p

    def _estimate_period(self):
        steps = np.fromiter(self._steps, float)
        steps = steps[steps > 0]
        if steps.size == 0:
            return
        # candidates: step quantiles, each refined to the median of the steps within
        # 0.5-1.5 of it; score: the share of the steps longer than half a candidate that
        # are within 0.2 of a whole number of candidates (catch-up steps say nothing; a
        # multiple of the period misses the one-period steps, a fraction of it matches
        # by chance): the period is the largest candidate that scores nearly as well as
        # the best.
        # (the period is at most the mean step, and at least a quarter of it unless
        # three samples in four are lost: catch-up steps are far shorter)
        mean = float(steps.mean())
        # the lower bound also from all the steps so far: a catch-up burst can fill the
        # window, never the whole history
        lo = 0.25 * max(mean, self._t / max(self._n, 1))
        # (quantiles up to 0.95: at 5 kHz stamped at publish time most steps can be
        # catch-up steps, the one-period steps a minority above them). Every candidate at
        # once, on the sorted steps: a median of the steps in a range is that of a slice
        # (this runs every 256 samples in the input path of a 5 kHz node)
        steps = np.sort(steps)
        n = steps.size
        c = np.unique(np.quantile(steps, np.linspace(0.02, 0.95, 24)))
        c = c[(lo <= c) & (c <= 1.05 * mean)]
        for lo_f, hi_f in ((0.5, 1.5), (0.97, 1.03)):   # the steps near c, then its cluster
            a = np.searchsorted(steps, lo_f * c, 'left')
            b = np.searchsorted(steps, hi_f * c, 'right')
            has = b > a
            mid = np.where(has, (a + b - 1) // 2, 0)
            c = np.where(has, 0.5 * (steps[mid] + steps[np.where(has, (a + b) // 2, 0)]), c)
        c = c[(lo <= c) & (c <= 1.05 * mean)]
        longer = steps[None, :] >= 0.5 * c[:, None]
        count = longer.sum(axis=1)
        r = steps[None, :] / c[:, None]
        hit = (np.abs(r - np.round(r)) < 0.2) & longer
        keep = count >= 0.2 * n
        best = [(float(h) / float(k), float(cc))
                for h, k, cc in zip(hit.sum(axis=1)[keep], count[keep], c[keep])]
        if not best:   # nothing periodic: the mean step (undercounts, never explodes)
            if self._stable:
                return     # ... unless a period has settled: keep it
            best = [(1.0, mean)]
        top = max(sc for sc, _ in best)
        p = max(c for sc, c in best if sc >= 0.8 * top)
        if p <= 0:
            return
        cur = self.period
        if self._stable and abs(p / cur - 1) > 0.02:
            # counting with a settled period: a stall and its catch-up can fill the window
            # with steps of another length for seconds (a starved publisher catching up
            # at its own top speed: steps of 0.9 periods); a settled period moves by less
            # than 20 % only through the floor fits, by more only when three estimates
            # in a row agree (a source whose rate really changed)
            if abs(p / cur - 1) < 0.2:
                self._changes.clear()
                self._longer_since = None
                return
            if p < cur:
                self._longer_since = None
            elif self._longer_since is None:
                self._longer_since = self._t
            if p > cur and self._t - self._longer_since < self.LONGER_AFTER:
                # longer steps: a driver stamping at publish time and starved of CPU
                # publishes at its own top speed (1.6 periods at 5 kHz here) and falls
                # behind for a second or so, then catches up; only a source slower for
                # LONGER_AFTER seconds of stamps is taken to have changed its rate
                return
            if p < cur and not self._ahead_of_schedule(cur):
                # shorter steps, but the samples are not ahead of the recent floors: a
                # catch-up after a stall (it ends on the floor), not a faster source
                self._changes.clear()
                return
            self._changes.append(p)
            if (len(self._changes) < 3
                    or max(self._changes) > 1.02 * min(self._changes)):
                return
        self._changes.clear()
        self._longer_since = None
        if cur is not None:
            ratio = cur / p
            if round(ratio) >= 2 and abs(ratio - round(ratio)) < 0.1:
                self._fits.clear()   # cur was a multiple of the period: start again
                self.period = p
                return
        if len(self._fits) >= 3:     # the floor samples' period: exact, unbiased by
            fit = float(np.median(np.fromiter(self._fits, float)))   # catch-up steps
            # the fits measure spans in units of the current period, so they confirm
            # whatever period they started from: checked against the steps themselves
            if abs(fit / p - 1) < 0.05:
                # ... and against the spans: with stamps taken at publish time by a driver
                # that sleeps and catches up (no step is typically one period), the fits
                # of a period 0.8 % short counted 28 % too many lost (node_rate, 5 kHz)
                span = self._span_period(fit)
                if span is not None and abs(span / fit - 1) > self.SPAN_AGREE:
                    self._fits.clear()
                    self.period = span
                    return
                self.period = fit
                return
            self._fits.clear()
        self.period = p


class PairedStamps:
    """Frames lost before a node, counted against their companion stream.

    A camera driver publishes one ``camera_info`` per image with the image's stamp (the
    image_transport convention). ``camera_info`` is a few hundred bytes: over a link too
    thin for the images it still arrives, so the stamps seen on it and never on an image
    are the frames lost, however few images get through (where inferring losses from the
    image stamps alone fails: their steps no longer show the source's rate).

    A companion stamp counts as lost once an image with a later stamp arrived (a single
    DDS writer delivers in order), once it is ``horizon`` seconds older than the newest
    companion stamp, or once it waited ``horizon`` seconds of the caller's clock (see
    :meth:`expire`: the stream's last frames); an image that turns up after all is
    taken back off the count.
    The count is used only while it is trustworthy: at least ``min_paired`` of the
    images received so far had a companion with the same stamp (a driver that publishes
    ``camera_info`` at its own rate, or latched once, is not counted against).

    Over a link that loses the companions too, the frames lost with their companion are
    inferred from the companion stream's own stamp gaps (a :class:`GapCounter`): they
    are the companions lost minus the images that arrived without theirs, and those
    images count as paired for the trust rule. When fewer than five images arrived (none,
    or a handful over a link that carries almost nothing), the count is trusted once
    ``min_paired_infos`` companions were seen and each of those images paired.
    """

    def __init__(self, horizon=2.0, max_len=4096, min_paired=0.9, min_paired_infos=30):
        self.horizon = float(horizon)
        self.min_paired = float(min_paired)
        self.min_paired_infos = int(min_paired_infos)
        self.info_gaps = GapCounter(quantile=0.1, hold=3, window=100)   #: companions lost
        self.infos = 0       #: companion stamps seen
        self._open = collections.OrderedDict()     # companion stamps with no image yet
        self._lost = collections.OrderedDict()     # stamps counted lost (bounded memory)
        self._unpaired = collections.OrderedDict()  # images whose companion is not here yet
        self._max = int(max_len)
        self._newest_info = None
        self._newest_image = None
        self._last_info = None   # newest companion stamp (for its gaps)
        self.images = 0      #: images seen
        self.paired = 0      #: images whose stamp came on the companion stream
        self.lost = 0        #: companion stamps with no image: frames lost

    @staticmethod
    def _key(t):
        return round(float(t), 6)

    @property
    def _unpaired_images(self):
        return self.images - self.paired

    @property
    def trusted(self):
        """True while nearly every image had a companion: the count means something."""
        # an image whose companion the companion stream's gaps say was lost is no sign
        # of a companion at another rate
        explained = self.paired + min(self._unpaired_images, self.info_gaps.missing)
        if self.images < 5:
            # too few images to judge by share (none, or a handful over a link that
            # carries almost nothing): every one of them must pair, and the companion
            # stream must have shown itself
            return self.infos >= self.min_paired_infos and explained >= self.images
        return explained >= self.min_paired * self.images

    @property
    def lost_with_companion(self):
        """Frames whose companion was lost too (inferred from the companion stamps)."""
        return max(0, self.info_gaps.missing - self._unpaired_images)

    @property
    def missing(self):
        """Frames lost, or None while the companion stream does not pair with images."""
        return self.lost + self.lost_with_companion if self.trusted else None

    def info(self, t, now=None):
        """Take a companion (``camera_info``) stamp, arrived at ``now`` on the caller's clock."""
        k = self._key(t)
        if k in self._lost or k in self._open:
            return
        if self._last_info is not None and k > self._last_info:
            self.info_gaps.add(k - self._last_info)
        if self._last_info is None or k > self._last_info:
            self._last_info = k
        self.infos += 1
        if self._unpaired.pop(k, None) is not None:
            self.paired += 1        # its image came first
            return
        if self._newest_image is not None and k < self._newest_image:
            self._lost[k] = True    # a later image came already: this one never will
            self.lost += 1
            self._bound(self._lost)
            return
        self._open[k] = now
        if self._newest_info is None or k > self._newest_info:
            self._newest_info = k
        self._expire(self._newest_info - self.horizon)
        while len(self._open) > self._max:
            self._close(next(iter(self._open)))

    def image(self, t):
        """Take an image stamp: pair it, and close every older open stamp as lost."""
        k = self._key(t)
        self.images += 1
        if k in self._open:
            del self._open[k]
            self.paired += 1
        elif self._lost.pop(k, None) is not None:
            self.paired += 1
            self.lost -= 1          # it came after all (late, over a slow link)
        else:
            self._unpaired[k] = True
            self._bound(self._unpaired)
        if self._newest_image is None or k > self._newest_image:
            self._newest_image = k
        self._expire(k)

    def expire(self, now):
        """Close as lost the companion stamps that arrived ``horizon`` s before ``now``."""
        while self._open:
            k, arrived = next(iter(self._open.items()))
            if arrived is None or now - arrived < self.horizon:
                break
            self._close(k)

    def _expire(self, before):
        while self._open:
            k = next(iter(self._open))
            if k >= before:
                break
            self._close(k)

    def _close(self, k):
        del self._open[k]
        self._lost[k] = True
        self.lost += 1
        self._bound(self._lost)

    def _bound(self, d):
        while len(d) > self._max:
            d.popitem(last=False)

    def clear(self):
        """Forget the open stamps (a time jump); the count so far stays."""
        self._open.clear()
        self._lost.clear()
        self._unpaired.clear()
        self._newest_info = self._newest_image = self._last_info = None
