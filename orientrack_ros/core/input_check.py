"""Catch an IMU stream in the wrong units from the samples a filter receives.

Two checks, fed sample by sample (or in batches) with stamps, gyro and accelerometer:

* **accelerometer magnitude at rest.** While the gyro says the sensor is still, a
  REP-145 accelerometer reads the specific force of gravity, ``|a| = g``. A median
  ``|a|`` over at least ``rest_evidence`` seconds of rest far from ``g`` is reported,
  with its likely cause: about 1.0 (the driver publishes g, not m/s^2), near 0 (gravity
  removed: linear acceleration instead of specific force), or another scale.
* **gyro scale against the accelerometer's tilt.** The direction ``u`` of gravity seen
  in the body turns as ``du/dt = u x w`` for the true rate ``w``. Over blocks of motion
  the measured change of ``u`` (from the accelerometer) is regressed on ``u x gyro dt``;
  the slope is the factor the gyro is off by (1/57.3 for a gyro in deg/s). Reported
  when consecutive blocks agree on a factor outside ``[1/gyro_band, gyro_band]``.
  Rotation about gravity (heading) moves ``u`` not at all and is no evidence either way.

Plain numpy, no ROS; :class:`InputCheck` averages 50 ms chunks and keeps a few numbers
per chunk, so feeding it costs a few microseconds per sample.
"""

import collections
import math
from dataclasses import dataclass, field

import numpy as np

GRAVITY = 9.80665
DEG_PER_RAD = 180.0 / math.pi


@dataclass
class Finding:
    """One suspected unit problem: ``name`` (a key), a sentence, and measured values."""

    name: str
    message: str
    values: dict = field(default_factory=dict)


class InputCheck:
    """Unit checks over an IMU stream (see the module docstring).

    :param gravity: the g the stream should show at rest, m/s^2.
    :param chunk: seconds of samples averaged into one chunk.
    :param window: seconds per rest decision (gyro std and mean over the window).
    :param rest_gyro_std: rest: largest per-axis gyro std in a window (input units).
    :param rest_gyro_rate: rest: largest |mean gyro| in a window (allows a bias).
    :param rest_evidence: seconds of rest windows needed before judging |a|.
    :param accel_band: |a| / g outside [1 / accel_band, accel_band] is reported.
    :param block: seconds per gyro-scale estimate.
    :param min_tilt: rad of tilt change (accelerometer and gyro each) a block needs.
    :param min_correlation: correlation of the fit a block needs to count.
    :param blocks: agreeing blocks needed before the gyro factor is reported.
    :param gyro_band: factor outside [1 / gyro_band, gyro_band] is reported.
    """

    def __init__(self, gravity=GRAVITY, chunk=0.05, window=0.5, rest_gyro_std=0.05,
                 rest_gyro_rate=0.3, rest_evidence=2.0, accel_band=1.25, block=4.0,
                 min_tilt=0.3, min_correlation=0.6, blocks=3, gyro_band=1.5):
        self.gravity = float(gravity)
        self.chunk = chunk
        self.window = window
        self.rest_gyro_std = rest_gyro_std
        self.rest_gyro_rate = rest_gyro_rate
        self.rest_windows = max(1, int(round(rest_evidence / window)))
        self.accel_band = accel_band
        self.block = block
        self.min_tilt = min_tilt
        self.min_correlation = min_correlation
        self.blocks = blocks
        self.gyro_band = gyro_band
        self.samples = 0
        self.reset()

    def reset(self):
        """Forget everything (new stream, or the scale parameters changed)."""
        self._rest_mags = collections.deque(maxlen=2 * self.rest_windows)
        self._factors = collections.deque(maxlen=self.blocks)
        self._restart_chain()

    def _restart_chain(self):
        self._last_t = None
        self._c_t0 = None         # current chunk: first stamp, gyro and accel samples
        self._cg, self._ca = [], []
        self._prev = None         # previous chunk (t, mean gyro, unit accel)
        self._win = []            # chunks of the current rest window
        self._blk_t0 = None
        self._blk_pairs = []      # (du, p) of consecutive chunks in this block
        self._blk_mags = []       # (|a| before, |a| after) of the same pairs

    # feeding ------------------------------------------------------------------
    def add(self, t, gyro, accel):
        """Feed one sample: stamp (s), gyro (3,) and accelerometer (3,)."""
        t = float(t)
        if self._last_t is not None and (t <= self._last_t or t - self._last_t > 1.0):
            self._restart_chain()     # a time jump or a gap: chunks must be contiguous
        self._last_t = t
        self.samples += 1
        if self._c_t0 is None:
            self._c_t0 = t
        self._cg.append(gyro)
        self._ca.append(accel)
        if t - self._c_t0 >= self.chunk:
            g, a = np.asarray(self._cg, dtype=float), np.asarray(self._ca, dtype=float)
            t0, self._c_t0, self._cg, self._ca = self._c_t0, None, [], []
            self._chunk_done(t0, t, g, a)

    def add_batch(self, t, gyro, accel):
        """Feed (N,) stamps and (N, 3) gyro and accelerometer arrays."""
        for k in range(len(t)):
            self.add(t[k], gyro[k], accel[k])

    # chunks -------------------------------------------------------------------
    def _chunk_done(self, t0, t_end, gs, accs):
        g = gs.mean(axis=0)
        var = gs.var(axis=0)
        a = accs.mean(axis=0)
        amag = float(np.mean(np.sqrt(np.einsum('ij,ij->i', accs, accs))))
        t_mid = 0.5 * (t0 + t_end)
        self._win.append((var, g, amag))
        if len(self._win) * self.chunk >= self.window:
            self._window_done()
        an = float(np.linalg.norm(a))
        if an <= 1e-9:
            self._prev = None
            return
        u = a / an
        if self._blk_t0 is None:
            self._blk_t0 = t_mid
        if self._prev is not None:
            tp, gp, up, anp = self._prev
            self._blk_mags.append((anp, an))
            du = u - up
            um = up + u
            um /= max(np.linalg.norm(um), 1e-12)
            p = np.cross(um, 0.5 * (g + gp)) * (t_mid - tp)
            self._blk_pairs.append((du, p))
        self._prev = (t_mid, g, u, an)
        if t_mid - self._blk_t0 >= self.block:
            self._block_done()
            self._blk_t0 = t_mid

    def _window_done(self):
        win, self._win = self._win, []
        var = np.mean([w[0] for w in win], axis=0) + np.var([w[1] for w in win], axis=0)
        mean_g = np.mean([w[1] for w in win], axis=0)
        if (float(np.sqrt(var.max())) < self.rest_gyro_std
                and float(np.linalg.norm(mean_g)) < self.rest_gyro_rate):
            self._rest_mags.append(float(np.mean([w[2] for w in win])))

    def _block_done(self):
        pairs, mags = self._blk_pairs, self._blk_mags
        self._blk_pairs, self._blk_mags = [], []
        if len(pairs) < 10:
            return
        # chunks with a linear acceleration (|a| off the block's median) are no evidence
        med = float(np.median([m for pair in mags for m in pair]))
        keep = [k for k, (m0, m1) in enumerate(mags)
                if abs(m0 - med) < 0.1 * med and abs(m1 - med) < 0.1 * med]
        if len(keep) < 10:
            return
        du = np.array([pairs[k][0] for k in keep])
        p = np.array([pairs[k][1] for k in keep])
        sxy = float(np.sum(du * p))
        sxx = float(np.sum(p * p))
        syy = float(np.sum(du * du))
        tilt_acc = float(np.sum(np.linalg.norm(du, axis=1)))
        tilt_gyro = float(np.sum(np.linalg.norm(p, axis=1)))
        if sxx <= 0 or syy <= 0 or tilt_acc < self.min_tilt or tilt_gyro < self.min_tilt:
            return
        r = sxy / math.sqrt(sxx * syy)
        if r < self.min_correlation:
            return
        self._factors.append(sxx / sxy)   # gyro angle per accelerometer angle

    # results ------------------------------------------------------------------
    @property
    def rest_accel_magnitude(self):
        """Median |a| over the recent rest windows (None until ``rest_evidence`` s)."""
        if len(self._rest_mags) < self.rest_windows:
            return None
        return float(np.median(self._rest_mags))

    @property
    def gyro_factor(self):
        """How many times the gyro's rotation exceeds the accelerometer's (None: unknown).

        The median of the last ``blocks`` block estimates once there are that many.
        """
        if len(self._factors) < self.blocks:
            return None
        return float(np.median(self._factors))

    def findings(self):
        """Return the unit problems the stream shows now (empty list: none)."""
        out = []
        m = self.rest_accel_magnitude
        g = self.gravity
        if m is not None and not 1.0 / self.accel_band <= m / g <= self.accel_band:
            values = {'rest_accel_magnitude': round(m, 4), 'accel_scale_suggested':
                      round(g / m, 4) if m > 1e-3 else 'n/a'}
            if m < 0.3 * g and not 0.8 <= m <= 1.25:
                cause = ('gravity removed (the driver publishes linear acceleration, not '
                         'REP-145 specific force; use its raw output)')
            elif 0.85 <= m <= 1.15:
                cause = f'accelerometer in g, not m/s^2 (set accel_scale to {g:g})'
            else:
                cause = f'wrong accelerometer scale (accel_scale {g / m:.4g} would fix it)'
            out.append(Finding('accel_magnitude', f'accelerometer reads |a| = {m:.3f} at '
                               f'rest, expected {g:.4g} m/s^2: {cause}', values))
        f = self.gyro_factor
        if f is not None and not 1.0 / self.gyro_band <= f <= self.gyro_band:
            spread = max(abs(x / f - 1.0) for x in self._factors)
            if spread < 0.3:      # a constant factor, not a fit that wanders
                values = {'gyro_factor': round(f, 4), 'gyro_scale_suggested': round(1 / f, 6)}
                if abs(f / DEG_PER_RAD - 1.0) < 0.15:
                    cause = (f'gyro in deg/s, not rad/s (set gyro_scale to '
                             f'{1 / DEG_PER_RAD:.6g})')
                else:
                    cause = f'wrong gyro sensitivity (gyro_scale {1 / f:.4g} would fix it)'
                out.append(Finding('gyro_scale', f'gyro rotates {f:.3g} times as far as the '
                                   f'accelerometer tilts: {cause}', values))
        return out
