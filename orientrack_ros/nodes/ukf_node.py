"""ukf_node: raw IMU (``imu/data_raw``) in, orientation (``imu/data``, ``orientation``) out."""

import math
import os
import threading
import time
from dataclasses import fields

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import QuaternionStamped, Vector3Stamped
from rclpy.node import Node
from sensor_msgs.msg import Imu
from std_srvs.srv import Trigger

from ..core import _kernel as K
from ..core import quaternion as quat
from ..core.errors import OrientrackError
from ..core.input_check import InputCheck
from ..core.jit_handover import KernelHandover, cache_dir_note
from ..core.sync import GapCounter
from ..core.ukf import OrientationUKF, UKFParams, initial_state
from . import conversions as conv
from . import qos
from .common import (AdaptiveSubscription, DropCounter, InputThread, LatencyStats,
                     RateWindow, on_time_jump_back, run_node, steady_timer)
from .params import declare, log_effective, result

#: UKF parameters: description, range
UKF_PARAMS = {
    'gyro_noise': ('process noise, rad/sqrt(s) (angle random walk)', 1e-6, 10.0),
    'gyro_rate_noise': ('process noise per rad/s of rotation rate, sqrt(s) (gyro scale and '
                        'misalignment errors; 0: off)', 0.0, 1.0),
    'bias_noise': ('gyro bias random walk, rad/s/sqrt(s)', 1e-9, 1.0),
    'accel_noise': ('noise of the measured gravity direction, rad', 1e-4, 3.0),
    'accel_gate': ('skip the accel update when ||a_lp|-g|/g exceeds this (a_lp: the '
                   'low-passed accel)', 1e-3, 10.0),
    'accel_adapt': ('||a_lp|-g|/g at which the accel noise doubles', 1e-3, 10.0),
    'accel_activity': ('accel noise added per g of rms linear acceleration (the accel minus '
                       'its low-pass, averaged over 0.1 s, rms over accel_tau), rad; 0: off',
                       0.0, 100.0),
    'gravity': ('gravity, m/s^2', 1.0, 20.0),
    'max_iterations': ('cap of the quaternion-mean iterations', 1, 100),
    'mean_tolerance': ('quaternion-mean convergence threshold, rad', 1e-15, 1e-2),
    'rest_gyro': ('rest detection: gyro deviation threshold, rad/s', 1e-5, 10.0),
    'rest_accel': ('rest detection: accel deviation threshold, m/s^2', 1e-4, 50.0),
    'rest_time': ('time at rest before zero-rate bias updates, s', 1e-3, 1e6),
    'rest_noise': ('noise of the zero-rate bias measurement, rad/s', 1e-6, 10.0),
    'frozen_gyro_std': ('frozen gyro: max per-axis std over 10 samples, rad/s', 1e-6, 10.0),
    'frozen_gyro_offset': ('frozen gyro: min |gyro - bias|, rad/s', 1e-6, 100.0),
    'frozen_accel_range': ('frozen gyro: min accel range over 10 samples, m/s^2', 1e-6, 100.0),
    'frozen_accel_ratio': ('frozen gyro: accel range / range the gyro rate explains', 1e-3, 1e3),
    'gyro_fault_noise': ('process noise while the gyro is frozen, rad/sqrt(s)', 1e-6, 100.0),
    'max_dt': ('larger stamp steps are clamped to this, s', 1e-4, 10.0),
    'rest_tau': ('low-pass time constant of the rest detector, s', 1e-3, 100.0),
    'accel_tau': ('accel low-pass time constant in the gyro-strapdown frame, s', 1e-3, 100.0),
    'estimate_bias': ('keep the gyro bias in the filter state', None, None),
    'init_duration': ('seconds of input used to initialise (not published)', 0.0, 60.0),
    'init_tilt_std': ('initial roll/pitch std at rest, rad', 1e-6, 3.2),
    'init_yaw_std': ('initial yaw std, rad', 1e-6, 3.2),
    'init_bias_std': ('initial bias std after a rest start, rad/s', 1e-6, 10.0),
    'moving_bias_std': ('initial bias std when the start is not at rest, rad/s', 1e-6, 10.0),
}

#: parameters that need a re-initialisation when changed
REINIT_PARAMS = {'estimate_bias', 'init_duration'}


def world_covariances(q, p_body, idx):
    """``R p R^T`` for the steps ``idx``: orientation covariances about the world axes.

    :param q: (N, 4) orientations (x, y, z, w).  :param p_body: (N, 3, 3) body-axes
        covariances.  :returns: a list of 9-element rows (row-major 3x3), one per index.

    A few steps (the usual batch at 1 kHz): plain floats, which cost less than the numpy
    calls; more: vectorised.
    """
    if len(idx) > 8:
        sel = np.asarray(idx)
        R = quat.to_matrix(q[sel])
        return (R @ p_body[sel] @ np.swapaxes(R, -1, -2)).reshape(-1, 9).tolist()
    out = []
    for k in idx:
        x, y, z, w = q[k].tolist()
        (p00, p01, p02), (p10, p11, p12), (p20, p21, p22) = p_body[k].tolist()
        r00, r01, r02 = 1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)
        r10, r11, r12 = 2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)
        r20, r21, r22 = 2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)
        m00 = r00 * p00 + r01 * p10 + r02 * p20
        m01 = r00 * p01 + r01 * p11 + r02 * p21
        m02 = r00 * p02 + r01 * p12 + r02 * p22
        m10 = r10 * p00 + r11 * p10 + r12 * p20
        m11 = r10 * p01 + r11 * p11 + r12 * p21
        m12 = r10 * p02 + r11 * p12 + r12 * p22
        m20 = r20 * p00 + r21 * p10 + r22 * p20
        m21 = r20 * p01 + r21 * p11 + r22 * p21
        m22 = r20 * p02 + r21 * p12 + r22 * p22
        out.append([m00 * r00 + m01 * r01 + m02 * r02, m00 * r10 + m01 * r11 + m02 * r12,
                    m00 * r20 + m01 * r21 + m02 * r22, m10 * r00 + m11 * r01 + m12 * r02,
                    m10 * r10 + m11 * r11 + m12 * r12, m10 * r20 + m11 * r21 + m12 * r22,
                    m20 * r00 + m21 * r01 + m22 * r02, m20 * r10 + m21 * r11 + m22 * r12,
                    m20 * r20 + m21 * r21 + m22 * r22])
    return out


class UkfNode(Node):
    """Quaternion UKF over sensor_msgs/Imu.

    Subscribes ``imu/data_raw`` (sensor-data QoS); publishes ``imu/data``
    (sensor_msgs/Imu), ``orientation`` (geometry_msgs/QuaternionStamped in
    ``world_frame``) and, if ``publish_rpy``, ``rpy`` (Vector3Stamped, rad), reliable.
    Service ``~/reset`` (std_srvs/Trigger); ``/diagnostics`` at ``diagnostics_period``.
    """

    NODE_NAME = 'ukf_node'

    _input = None   # the InputThread

    def __init__(self, **kwargs):
        super().__init__(self.NODE_NAME, **kwargs)
        self._lock = threading.RLock()   # filter state: input thread vs executor callbacks
        defaults = UKFParams()
        for name, (desc, lo, hi) in UKF_PARAMS.items():
            declare(self, name, getattr(defaults, name), desc, lo, hi)
        self.world_frame = declare(self, 'world_frame', 'odom',
                                   'frame_id of the orientation (ENU, z up)')
        self.publish_rpy = declare(self, 'publish_rpy', False,
                                   'also publish roll, pitch, yaw on "rpy"', read_only=True)
        self.max_gap = declare(self, 'max_gap', 1.0,
                               'a stamp gap longer than this (s) re-initialises', 1e-3, 3600.0)
        self.jump_back = declare(self, 'time_jump_threshold', 0.5,
                                 'a backward stamp step longer than this (s) is a time jump: '
                                 'reset; shorter ones are dropped', 1e-6, 1e9)
        self.max_accel = declare(self, 'max_accel', 160.0,
                                 '|a| above this (m/s^2) is absurd: dropped', 1.0, 1e4)
        self.min_accel = declare(self, 'min_accel', 0.1,
                                 '|a| below this (m/s^2) is a zero vector: dropped', 0.0, 100.0)
        self.max_gyro = declare(self, 'max_gyro', 70.0,
                                '|gyro| above this (rad/s) is absurd: dropped', 1.0, 1e4)
        reliability = declare(self, 'input_reliability', 'auto',
                              'QoS reliability of imu/data_raw: auto (best effort until every '
                              'publisher offers reliable, then reliable), best_effort '
                              '(REP-2003 sensor data) or reliable', read_only=True)
        depth = declare(self, 'input_depth', 200, 'QoS depth of imu/data_raw (200 ms at 1 kHz)',
                        1, 10000, read_only=True)
        self._queue_time = declare(
            self, 'input_queue_time', 0.2, 'the imu/data_raw queue holds at least this many '
            's of input at its measured rate: faster input re-creates the subscription '
            'deeper (losslessly, up to 10000; 0: input_depth only)', 0.0, 10.0,
            read_only=True)
        self.accel_scale = declare(self, 'accel_scale', 1.0, 'factor applied to the incoming '
                                   'linear_acceleration (9.80665 for a driver that '
                                   'publishes g)', 1e-6, 1e6)
        self.gyro_scale = declare(self, 'gyro_scale', 1.0, 'factor applied to the incoming '
                                  'angular_velocity (0.0174533 for a driver that publishes '
                                  'deg/s)', 1e-6, 1e6)
        self._gyro_k = self._gyro_matrix(declare(
            self, 'gyro_matrix', [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            'gyro scale/misalignment correction K (row-major 3x3, applied as K @ omega '
            'after gyro_scale; orientrack calibrate-gyro fits it against motion capture)',
            read_only=True))
        diag_period = declare(self, 'diagnostics_period', 1.0,
                              'period of /diagnostics, s', 0.05, 3600.0, read_only=True)
        self.publish_every = declare(self, 'publish_every', 1,
                                     'publish imu/data and orientation for every n-th sample '
                                     '(every sample is filtered)', 1, 100000)
        self.max_outputs = declare(self, 'max_outputs_per_batch', 0,
                                   'when more samples than this are waiting at once (the '
                                   'node fell behind), publish this many of them, evenly '
                                   'spaced, the newest included; all are filtered (0: publish '
                                   'all)', 0, 100000)
        batch_wait = declare(self, 'input_batch_wait', 0.001,
                             'while the input comes faster than input_batch_above_hz, the input '
                             'thread wakes at most once per this many s and takes every sample '
                             'waiting (less CPU per sample, up to this much more latency; 0: '
                             'wake for every sample)', 0.0, 0.1, read_only=True)
        batch_above = declare(self, 'input_batch_above_hz', 2000.0,
                              'input rate above which input_batch_wait applies', 0.0, 1e6,
                              read_only=True)
        self._params = self._read_ukf_params()
        # start on the numpy reference (same numbers, no compilation); the compiled kernel
        # is compiled in a subprocess (or loaded from numba's cache) and takes over
        self.filter = OrientationUKF(self._params, 'numpy')
        self.handover = KernelHandover('orientrack_ros.core.ukf:warm_up_kernels', 'UKF kernel',
                                       (K.ukf_step, K.run_batch))
        self.handover.start()
        if self.handover.state == 'ready':   # warm cache: compiled from the first sample
            self.filter.use('numba')
        self.drops = DropCounter(self.get_logger())
        self.latency = LatencyStats()
        self.rate = RateWindow()
        self.received = 0
        self.published = 0
        self.resets = 0
        self.flag_counts = {'accel_gated': 0, 'rest': 0, 'frozen_gyro': 0, 'cov_repaired': 0}
        self.load = {'merged': 0, 'outputs_thinned': 0, 'batches': 0, 'batch_samples': 0,
                     'batch_max': 0, 'batch_max_window': 0}
        self._overload_seen = 0   # batches that merged, thinned or found the queue full
        self._overload_at_diag = 0
        self._buffer = []         # (stamps, gyro, accel) arrays gathered for initialisation
        self._last_stamp = None
        self._last_frame = None
        self._out_count = 0       # filtered samples, for publish_every
        self.gaps = GapCounter(quantile=0.1, hold=20)   # losses upstream of the node
        self.input_check = InputCheck(gravity=self._params.gravity)   # wrong units
        self._finding_logged = {}
        self.add_on_set_parameters_callback(self._validate_params)
        self.add_post_set_parameters_callback(self._apply_params)
        self.pub_imu = self.create_publisher(Imu, 'imu/data', qos.OUTPUT)
        self.pub_q = self.create_publisher(QuaternionStamped, 'orientation', qos.OUTPUT)
        self.pub_rpy = (self.create_publisher(Vector3Stamped, 'rpy', qos.OUTPUT)
                        if self.publish_rpy else None)
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', qos.DIAGNOSTICS)
        # serialized messages in and out: no Python message objects per sample. The input
        # is taken by a thread of its own, every queued message per wake-up (the executor
        # keeps the timers, services and parameters); ORIENTRACK_UKF_INPUT_THREAD=0: the
        # executor calls _on_imu instead
        threaded = os.environ.get('ORIENTRACK_UKF_INPUT_THREAD', '1') != '0'
        self.sub = AdaptiveSubscription(self, Imu, 'imu/data_raw', self._on_imu, depth,
                                        reliability, raw=True, hidden=threaded,
                                        depth_for=(self._queue_needed if self._queue_time > 0
                                                   else None))
        self._input = (InputThread(self, self.sub, Imu, self._on_batch, name='ukf_input',
                                   batch_wait=batch_wait, batch_above_hz=batch_above)
                       if threaded else None)
        self.srv = self.create_service(Trigger, '~/reset', self._on_reset)
        self._clock_jump = None   # set by the clock jump callback, handled before the next sample
        self._jump_handle = on_time_jump_back(self, self.jump_back, self._on_clock_jump)
        self.timer = steady_timer(self, diag_period, self._publish_diagnostics)
        self._handover_timer = steady_timer(self, 0.05, self._check_handover_timer)
        self._out_q = conv.QuaternionStampedCdr(self.world_frame)
        log_effective(self, list(UKF_PARAMS) + [
            'world_frame', 'publish_rpy', 'max_gap', 'time_jump_threshold', 'max_accel',
            'min_accel', 'max_gyro', 'accel_scale', 'gyro_scale', 'gyro_matrix',
            'input_reliability',
            'input_depth', 'input_queue_time', 'input_batch_wait', 'input_batch_above_hz',
            'diagnostics_period',
            'publish_every', 'max_outputs_per_batch'])
        if self._input is not None:
            self._input.start()
        self.get_logger().info(
            f'subscribed {self.sub.topic_name} ({self.sub.describe()}); publishing '
            f'{self.pub_imu.topic_name}, {self.pub_q.topic_name} ({qos.describe(qos.OUTPUT)}); '
            + ('compiled filter kernel loaded from the numba cache'
               if self.filter.implementation == 'numba' else
               f'filtering with the numpy reference while the compiled kernel is prepared '
               f'in the background ({cache_dir_note()})'))

    @staticmethod
    def _gyro_matrix(values):
        """Return the rows of gyro_matrix as float tuples, or None for the identity."""
        k = np.asarray(list(values), dtype=float)
        if k.shape != (9,) or not np.all(np.isfinite(k)):
            raise SystemExit(f'gyro_matrix must be 9 finite numbers (row-major 3x3), got '
                             f'{list(values)!r}')
        k = k.reshape(3, 3)
        det = float(np.linalg.det(k))
        if not 0.5 <= det <= 2.0:
            raise SystemExit(f'gyro_matrix has determinant {det:.4g}: a scale/misalignment '
                             'correction is close to the identity (0.5 <= det <= 2)')
        if np.array_equal(k, np.eye(3)):
            return None
        return tuple(tuple(row) for row in k.tolist())

    def _queue_needed(self):
        """Queue depth that holds ``input_queue_time`` s at the input rate of the last 2 s."""
        with self._lock:
            rate = self.rate.measured()
        return 0.0 if rate is None else self._queue_time * rate

    def _check_handover_timer(self):
        with self._lock:
            self._check_handover()

    def _check_handover(self):
        """Switch to the compiled kernel once it is loaded (state kept, same numbers)."""
        if self._handover_done:
            return
        state = self.handover.poll()
        if state in ('compiling', 'loading'):
            return
        self._handover_done = True
        self._handover_timer.cancel()
        if state == 'ready':
            self.filter.use('numba')
            self.get_logger().info(
                f'filter kernel ready in {self.handover.ready_after:.2f} s: '
                f'{self.handover.describe()}')
        else:
            self.get_logger().warning(
                f'{self.handover.error}; staying on the numpy reference (same results, '
                f'about 1 ms per step: samples are merged into longer steps past ~500 Hz)')

    # parameters -----------------------------------------------------------------
    def _read_ukf_params(self, overrides=None):
        vals = {n: self.get_parameter(n).value for n in UKF_PARAMS}
        vals.update(overrides or {})
        ints = {f.name for f in fields(UKFParams) if f.type is int or f.type == 'int'}
        for n in ints:
            vals[n] = int(vals[n])
        return UKFParams(**vals)

    def _validate_params(self, params):
        new = {p.name: p.value for p in params if p.name in UKF_PARAMS}
        if new:
            try:
                self._read_ukf_params(new)
            except (OrientrackError, TypeError) as e:
                return result(False, str(e))
        return result(True)

    def _apply_params(self, params):
        with self._lock:
            self._apply_params_locked(params)

    def _apply_params_locked(self, params):
        names = {p.name for p in params}
        for p in params:
            if p.name == 'world_frame':
                self.world_frame = p.value
                self._out_q = conv.QuaternionStampedCdr(p.value)
            elif p.name == 'max_gap':
                self.max_gap = p.value
            elif p.name == 'time_jump_threshold':
                self.jump_back = p.value
            elif p.name == 'max_accel':
                self.max_accel = p.value
            elif p.name == 'min_accel':
                self.min_accel = p.value
            elif p.name == 'max_gyro':
                self.max_gyro = p.value
            elif p.name in ('accel_scale', 'gyro_scale'):
                setattr(self, p.name, p.value)
                self.input_check.reset()     # judge the stream afresh in the new units
            elif p.name == 'publish_every':
                self.publish_every = p.value
            elif p.name == 'max_outputs_per_batch':
                self.max_outputs = p.value
        if names & set(UKF_PARAMS):
            self._params = self._read_ukf_params()
            self.input_check.gravity = self._params.gravity
            old = self.filter
            self.filter = OrientationUKF(self._params, old.implementation)
            if names & REINIT_PARAMS or not old.initialised:
                self._reset('parameters changed')
            else:  # keep the state, new tunables
                self.filter.q, self.filter.b, self.filter.P = old.q, old.b, old.P
                self.filter.aux = old.aux
            self.get_logger().info(f'parameters updated: {sorted(names)}')

    # input ----------------------------------------------------------------------
    def _reset(self, why):
        self.filter.reset()
        self._buffer = []
        self._last_stamp = None
        self._run_last_stamp = None
        self.resets += 1
        self.get_logger().warning(f'filter reset: {why}')

    def _on_reset(self, request, response):
        with self._lock:
            self._reset('~/reset service called')
        response.success = True
        response.message = 'filter reset; re-initialising from the next samples'
        return response

    def _on_clock_jump(self, seconds):
        self._clock_jump = seconds

    def _on_imu(self, msg):
        """Executor callback (no input thread): take this message and every one queued."""
        t_in = time.perf_counter()
        batch = [msg]
        if self.sub.overlap is not None:   # a reliability switch: one message at a time,
            self._on_batch(batch, t_in)    # each de-duplicated by the callback
            return
        sub = self.sub.sub
        with sub.handle:
            take = sub.handle.take_message
            limit = 4 * self.sub.depth
            while len(batch) < limit:
                got = take(Imu, True)
                if got is None:
                    break
                batch.append(got[0])
        self._on_batch(batch, t_in)

    def _on_batch(self, batch, t_in):
        """Filter the (serialized) messages of one wake-up."""
        with self._lock:
            self._on_batch_locked(batch, t_in)

    def _on_batch_locked(self, batch, t_in):
        n = len(batch)
        self.received += n
        self.rate.add(n)
        ld = self.load
        ld['batches'] += 1
        ld['batch_samples'] += n
        ld['batch_max'] = max(ld['batch_max'], n)
        ld['batch_max_window'] = max(ld['batch_max_window'], n)
        if n >= self.sub.depth:   # the reader queue was full: the node fell behind
            self._overload_seen += 1
        try:
            self._handle_batch(batch, t_in)
        except OrientrackError as e:  # defensive: a bad sample must never end spin
            self.drops.drop('filter_error', str(e))

    def _handle_batch(self, batch, t_in):
        """Check each sample in order; filter the accepted ones in runs between resets."""
        if self._clock_jump is not None:
            jump, self._clock_jump = self._clock_jump, None
            if self.filter.initialised or self._buffer:
                self._reset(f'ROS time jumped back by {jump:.3f} s (/clock: bag loop?)')
        seg_t, seg_g, seg_a, seg_m = [], [], [], []
        isfinite, sqrt = math.isfinite, math.sqrt
        gyro_scale, accel_scale = self.gyro_scale, self.accel_scale
        scaled = gyro_scale != 1.0 or accel_scale != 1.0
        gk = self._gyro_k
        if gk is not None:
            (k00, k01, k02), (k10, k11, k12), (k20, k21, k22) = gk
        check_add = self.input_check.add
        for raw in batch:
            try:
                sec, nsec, frame, v, start, raw = conv.imu_from_cdr(raw)
            except Exception as e:  # noqa: BLE001 - any undecodable payload is a drop
                self.drops.drop('undecodable', f'{type(e).__name__}: {e}')
                continue
            gx, gy, gz = v[conv.IMU_GYRO:conv.IMU_GYRO + 3]
            ax, ay, az = v[conv.IMU_ACCEL:conv.IMU_ACCEL + 3]
            if v[conv.IMU_GYRO_COV] == -1.0 or v[conv.IMU_ACCEL_COV] == -1.0:
                absent = [name for name, i in (('angular_velocity', conv.IMU_GYRO_COV),
                                               ('linear_acceleration', conv.IMU_ACCEL_COV))
                          if v[i] == -1.0]
                self.drops.drop('field_not_provided', f'{absent} has covariance[0] = -1')
                continue
            if not (isfinite(gx) and isfinite(gy) and isfinite(gz) and isfinite(ax)
                    and isfinite(ay) and isfinite(az)):
                self.drops.drop('non_finite', f'gyro={[gx, gy, gz]}, accel={[ax, ay, az]}')
                continue
            acc_out = None    # the input's accel is published unless it was rescaled
            if scaled:
                gx, gy, gz = gx * gyro_scale, gy * gyro_scale, gz * gyro_scale
                ax, ay, az = ax * accel_scale, ay * accel_scale, az * accel_scale
                if accel_scale != 1.0:
                    acc_out = (ax, ay, az)
            if gk is not None:
                gx, gy, gz = (k00 * gx + k01 * gy + k02 * gz, k10 * gx + k11 * gy + k12 * gz,
                              k20 * gx + k21 * gy + k22 * gz)
            stamp = sec + nsec * 1e-9
            if stamp != 0.0:    # before the range checks: gravity removed is a zero vector
                check_add(stamp, (gx, gy, gz), (ax, ay, az))
            an = sqrt(ax * ax + ay * ay + az * az)
            if an < self.min_accel:
                self.drops.drop('zero_accel', f'|a|={an:.3g} m/s^2')
                continue
            wn = sqrt(gx * gx + gy * gy + gz * gz)
            if an > self.max_accel or wn > self.max_gyro:
                self.drops.drop('absurd_value', f'|a|={an:.3g}, |w|={wn:.3g}')
                continue
            if stamp == 0.0:
                self.drops.drop('zero_stamp', 'header.stamp is 0: the driver sets no time')
                continue
            if frame != self._last_frame:
                if self._last_frame is not None:
                    self.get_logger().warning(
                        f'frame_id changed from {self._last_frame!r} to {frame!r}',
                        throttle_duration_sec=5.0)
                self._last_frame = frame
            if self._last_stamp is not None:
                dt = stamp - self._last_stamp
                if dt == 0.0:
                    self.drops.drop('duplicate_stamp', f'stamp {stamp:.9f} repeated')
                    continue
                if dt < 0.0:
                    if -dt <= self.jump_back:
                        self.drops.drop('stamp_backwards',
                                        f'stamp went back by {-dt * 1e3:.3f} ms')
                        continue
                    self._filter_run(seg_t, seg_g, seg_a, seg_m, t_in)
                    seg_t, seg_g, seg_a, seg_m = [], [], [], []
                    self._reset(f'time jumped back by {-dt:.3f} s (bag loop?)')
                elif dt > self.max_gap:
                    self._filter_run(seg_t, seg_g, seg_a, seg_m, t_in)
                    seg_t, seg_g, seg_a, seg_m = [], [], [], []
                    self._reset(f'gap of {dt:.3f} s in the input')
            seg_t.append(stamp)
            seg_g.append((gx, gy, gz))
            seg_a.append((ax, ay, az))
            seg_m.append((raw, start, sec, nsec, gx, gy, gz, acc_out))
            self._last_stamp = stamp
        self._filter_run(seg_t, seg_g, seg_a, seg_m, t_in)

    def _filter_run(self, stamps, gyro, accel, msgs, t_in):
        """Filter accepted samples without a reset between them; publish; count gaps."""
        if not stamps:
            return
        prev = self._run_last_stamp
        # stamp steps as Python floats: a batch is usually one or a few samples, where
        # every numpy call costs more than the arithmetic
        steps = [stamps[0] - (stamps[0] if prev is None else prev)]
        steps += [b - a for a, b in zip(stamps, stamps[1:])]
        self._track_gaps(steps)
        if self.filter.initialised:
            dts, g, a = np.array(steps), np.array(gyro), np.array(accel)
            self._run_last_stamp = stamps[-1]
        else:
            t, g, a = np.array(stamps), np.array(gyro), np.array(accel)
            start = self._initialise_from(t, g, a)
            if start is None:
                self._run_last_stamp = stamps[-1]
                return
            t, g, a, msgs = t[start:], g[start:], a[start:], msgs[start:]
            if t.shape[0] == 0:
                return
            dts = np.diff(t, prepend=self._run_last_stamp)
            self._run_last_stamp = float(t[-1])
        dts, g, a, last = self._merge_if_behind(dts, g, a)
        q, p_body, flags = self._run_filter(dts, g, a)
        self._count_flags(flags)
        self._publish(q, p_body, last, msgs, t_in)

    def _run_filter(self, dts, g, a):
        """Run the filter over the batch.

        The numpy reference runs in chunks, so that the compiled kernel takes over as
        soon as it is loaded (the state is handed over between chunks).
        """
        self._check_handover()
        if self.filter.implementation == 'numba':
            out = self.filter.run(dts, g, a)
        else:
            parts = []
            for i in range(0, dts.shape[0], 32):
                parts.append(self.filter.run(dts[i:i + 32], g[i:i + 32], a[i:i + 32]))
                self._check_handover()
            out = tuple(np.concatenate([p[j] for p in parts]) for j in range(3))
        return out

    NUMPY_STEP = 0.005   # s: shortest step while on the numpy reference
    _handover_done = False
    _run_last_stamp = None   # stamp of the last sample filtered or buffered since a reset

    def _merge_if_behind(self, dts, g, a):
        """On the numpy reference (start-up, ~1-1.5 ms per step), merge fast input.

        Consecutive samples are merged into steps of about ``NUMPY_STEP`` (5 ms: the
        reference then needs at most ~30 % of a core whatever the input rate; at
        <= 200 Hz every sample is stepped) with the mean rate and mean accel over their
        summed dt. The compiled kernel steps every sample. Returns (dts, gyro, accel,
        index of the last sample of each step or None).
        """
        n = dts.shape[0]
        if self.filter.implementation != 'numpy' or n < 2:
            return dts, g, a, None
        k = int(round(self.NUMPY_STEP / max(float(dts.mean()), 1e-9)))
        k = max(1, min(k, n))
        if k == 1:
            return dts, g, a, None
        starts = np.arange(0, n, k)
        dt_m = np.add.reduceat(dts, starts)
        g_m = np.add.reduceat(g * dts[:, None], starts) / dt_m[:, None]
        cnt = np.diff(np.append(starts, n))
        a_m = np.add.reduceat(a, starts) / cnt[:, None]
        self.load['merged'] += n - starts.shape[0]
        return dt_m, g_m, a_m, np.append(starts[1:], n) - 1

    def _initialise_from(self, t, g, a):
        """Gather samples until init_duration is covered, then initialise.

        Returns where the published part of (t, g, a) starts, or None while gathering.
        """
        self._buffer.append((t, g, a))
        t_all = np.concatenate([b[0] for b in self._buffer])
        end = np.nonzero(t_all - t_all[0] >= self._params.init_duration)[0]
        if end.shape[0] == 0:
            return None
        j = int(end[0])
        g_all = np.concatenate([b[1] for b in self._buffer])[:j + 1]
        a_all = np.concatenate([b[2] for b in self._buffer])[:j + 1]
        used = t_all[:j + 1]
        self._buffer = []
        init = initial_state(used, g_all, a_all, self._params)
        self.filter.initialise(init)
        if j > 0:
            dts, g_r, a_r, _ = self._merge_if_behind(np.diff(used), g_all[1:], a_all[1:])
            _, _, flags = self._run_filter(dts, g_r, a_r)
            self._count_flags(flags)
        self._run_last_stamp = used[-1]
        self.get_logger().info(
            f'initialised from {j + 1} samples ({"at rest" if init.at_rest else "moving"}):'
            f' bias {np.round(init.bias, 5).tolist()} rad/s, roll/pitch/yaw '
            f'{np.round(np.degrees(quat.to_euler(self.filter.q)), 2).tolist()} deg')
        # samples of this run after the one that completed the window
        return j + 1 - (t_all.shape[0] - t.shape[0])

    def _track_gaps(self, dts):
        """Infer samples lost before the node (DDS, driver) from stamp gaps (s, a list)."""
        add = self.gaps.add
        lost = 0
        for dt in dts:
            if dt > 0.0:
                lost += add(dt)
        if lost:
            self._lost_unlogged += lost
            now = time.monotonic()
            # throttled here: rclpy's own throttle inspects the caller's frame on every
            # call, which under overload (losses every few ms) costs more than the filter
            if now - self._lost_logged_at >= 5.0 and self._lost_unlogged:
                self._lost_logged_at = now
                n = self._lost_unlogged
                what = (f'{n} input sample(s) missing (stamp gaps at period '
                        f'{self.gaps.period * 1e3:.2f} ms, not caught up)' if n > 0 else
                        f'{-n} sample(s) counted missing were late, not lost: given back')
                self.get_logger().warning(f'{what}; {self.gaps.missing} missing so far')
                self._lost_unlogged = 0

    def _count_flags(self, flags):
        n = flags.shape[0]
        if n == 0:
            return
        fc = self.flag_counts
        # one sample (the usual batch at 1 kHz): Python ints cost less than numpy calls
        bits = int(flags[0]) if n == 1 else int(np.bitwise_or.reduce(flags))
        for bit, name in ((K.F_ACCEL_GATED, 'accel_gated'), (K.F_REST, 'rest')):
            if bits & bit:
                fc[name] += 1 if n == 1 else int(np.count_nonzero(flags & bit))
        if not bits & (K.F_FROZEN | K.F_COV_REPAIRED):   # the usual case: no warning
            self._prev_flags = int(flags[-1])
            return
        frozen = (flags & K.F_FROZEN) != 0
        if frozen.any():
            starts = frozen & ~np.concatenate([[bool(self._prev_flags & K.F_FROZEN)],
                                               frozen[:-1]])
            if starts.any() or fc['frozen_gyro'] == 0:
                self.get_logger().warning(
                    'gyro output frozen while the accelerometer shows motion: not integrating '
                    'it, tilt follows the accelerometer', throttle_duration_sec=5.0)
            fc['frozen_gyro'] += int(np.count_nonzero(frozen))
        repaired = int(np.count_nonzero(flags & K.F_COV_REPAIRED))
        if repaired:
            fc['cov_repaired'] += repaired
            self.get_logger().warning('covariance lost positive definiteness: repaired',
                                      throttle_duration_sec=5.0)
        self._prev_flags = int(flags[-1])

    _prev_flags = 0
    _lost_unlogged = 0
    _lost_logged_at = -math.inf

    def _publish(self, q, p_body, last, msgs, t_in):
        """Publish the outputs of a run: every publish_every-th step, thinned past capacity.

        ``last`` maps steps to their last input sample (merged steps) or is None.
        """
        n = q.shape[0]
        every = self.publish_every
        first = (every - 1 - self._out_count) % every
        self._out_count += n
        if every == 1 and not 0 < self.max_outputs < n:
            idx = range(n)
        else:
            idx = np.arange(first, n, every)
            if 0 < self.max_outputs < idx.shape[0]:
                keep = np.unique(np.round(np.linspace(0, idx.shape[0] - 1,
                                                      self.max_outputs)).astype(int))
                self.load['outputs_thinned'] += idx.shape[0] - keep.shape[0]
                self._overload_seen += 1
                idx = idx[keep]
            idx = idx.tolist()
        if not idx:
            return
        covs = world_covariances(q, p_body, idx)
        b0, b1, b2 = self.filter.b.tolist()[:3]
        make_q = self._out_q.make
        add_latency = self.latency.add
        imu_cdr_with, perf_counter = conv.imu_cdr_with, time.perf_counter
        qs = q.tolist()
        # the outputs are serialized already: rclpy's Publisher.publish would check the
        # type and enter the handle's context for each message (a third of its cost);
        # here the handles are held once for the batch and written to directly
        h_imu, h_q = self.pub_imu.handle, self.pub_q.handle
        with h_imu, h_q:
            pub_imu, pub_q = h_imu.publish_raw, h_q.publish_raw
            for j, k in enumerate(idx):
                raw, start, sec, nsec, gx, gy, gz, acc = msgs[k if last is None
                                                              else int(last[k])]
                pub_imu(imu_cdr_with(raw, start, qs[k], covs[j], (gx - b0, gy - b1, gz - b2),
                                     acc))
                pub_q(make_q(sec, nsec, qs[k]))
                if self.pub_rpy is not None:
                    self.pub_rpy.publish(conv.make_rpy(Time(sec=sec, nanosec=nsec),
                                                       self.world_frame,
                                                       quat.to_euler(np.array(qs[k]))))
                add_latency(perf_counter() - t_in)
        self.published += len(idx)

    def on_shutdown(self):
        """Stop the input thread and a kernel compilation still running.

        The filter state is not persisted.
        """
        if self._input is not None:
            self._input.stop()
        self.handover.stop()

    def destroy_node(self):
        """Destroy the node; the input thread and a kernel compilation stop with it."""
        if self._input is not None:
            self._input.stop()
            self.sub.destroy()
            self._input = None
        self.handover.stop()
        return super().destroy_node()

    # diagnostics ----------------------------------------------------------------
    def _publish_diagnostics(self):
        # the figures are read under the lock the input thread filters under; the message
        # is built and published after it is released, so no sample waits for that
        with self._lock:
            level, message, values = self._diagnostics_locked()
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        arr.status = [conv.diagnostic_status(f'{self.get_name()}: orientation filter',
                                             self.get_fully_qualified_name(), level,
                                             message, values)]
        self.pub_diag.publish(arr)

    def _diagnostics_locked(self):
        rate = self.rate.rate()
        p50, p99, pmax = self.latency.percentiles()
        ld = self.load
        overloaded = self._overload_seen > self._overload_at_diag
        self._overload_at_diag = self._overload_seen
        if not self.filter.initialised:
            state = 'initialising' if self._buffer else 'waiting for imu/data_raw'
        else:
            state = 'running'
        level = DiagnosticStatus.OK
        message = state
        if self.received == 0 or rate == 0.0:
            level, message = DiagnosticStatus.WARN, f'{state}: no input in the last 2 s'
        elif overloaded:
            level, message = DiagnosticStatus.WARN, (
                f'{state}: input faster than the node can process (up to '
                f'{ld["batch_max_window"]} samples waiting at once; every received sample is '
                f'filtered, {ld["merged"]} merged into longer steps, {ld["outputs_thinned"]} '
                f'outputs not published; losses before the node are counted in '
                f'missing_input_samples)')
        elif self.drops.total():
            level, message = DiagnosticStatus.WARN, f'{state}, {self.drops.total()} inputs dropped'
        findings = self.input_check.findings()
        if findings:     # wrong units: say so first, whatever else is going on
            level = DiagnosticStatus.WARN
            message = '; '.join([f.message for f in findings] + [message])
            self._log_findings(findings)
        check = self.input_check
        m, fac = check.rest_accel_magnitude, check.gyro_factor
        values = {
            'state': state,
            'input_rate_hz': f'{rate:.1f}',
            'received': self.received,
            'published': self.published,
            'dropped': self.drops.total(),
            **self.drops.as_dict(),
            'resets': self.resets,
            'missing_input_samples': self.gaps.missing,
            'latency_p50_ms': f'{p50:.3f}',
            'latency_p99_ms': f'{p99:.3f}',
            'latency_max_ms': f'{pmax:.3f}',
            'kernel': self.handover.describe() if self.filter.implementation == 'numpy' else
            'compiled',
            'batch_mean': f'{ld["batch_samples"] / max(ld["batches"], 1):.2f}',
            'input_batching': ('on' if self._input is not None and self._input.batching
                               else 'off'),
            'batch_max': ld['batch_max'],
            'input_reliability': self.sub.current,
            'reliability_switches': self.sub.switches,
            'input_queue_depth': self.sub.depth,
            'input_queue_resizes': self.sub.resizes,
            'switch_duplicates': self.sub.duplicates,
            'samples.merged': ld['merged'],
            'outputs_thinned': ld['outputs_thinned'],
            'gyro_bias_rad_s': np.round(self.filter.b, 6).tolist(),
            'orientation_std_deg': (np.round(np.degrees(np.sqrt(np.diag(
                self.filter.P[:3, :3]))), 3).tolist() if self.filter.initialised else 'n/a'),
            **{f'samples.{k}': v for k, v in self.flag_counts.items()},
            'input_check.rest_accel_magnitude': f'{m:.4g}' if m is not None else 'n/a',
            'input_check.gyro_factor': f'{fac:.4g}' if fac is not None else 'n/a',
            **{f'input_check.{k}': v for f in findings for k, v in f.values.items()},
            'input_check.findings': ', '.join(f.name for f in findings) or 'none',
        }
        ld['batch_max_window'] = 0
        return level, message, values

    def _log_findings(self, findings, period=10.0):
        """One warning per finding at most every ``period`` s."""
        now = time.monotonic()
        for f in findings:
            if now - self._finding_logged.get(f.name, -period) >= period:
                self._finding_logged[f.name] = now
                self.get_logger().warning(f'input in the wrong units? {f.message}')


def main(args=None):
    """Entry point of ``ukf_node``."""
    raise SystemExit(run_node(UkfNode, args))


if __name__ == '__main__':
    main()
