"""ukf_node: raw IMU (``imu/data_raw``) in, orientation (``imu/data``, ``orientation``) out."""

import time
from dataclasses import fields

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import QuaternionStamped, Vector3Stamped
from rclpy.node import Node
from sensor_msgs.msg import Imu
from std_srvs.srv import Trigger

from ..core import _kernel as K
from ..core import quaternion as quat
from ..core.errors import OrientrackError
from ..core.input_check import InputCheck
from ..core.sync import GapCounter
from ..core.ukf import OrientationUKF, UKFParams, initial_state
from . import conversions as conv
from . import qos
from .common import (AdaptiveSubscription, DropCounter, LatencyStats, on_time_jump_back,
                     run_node, steady_timer)
from .params import declare, log_effective, result

#: UKF parameters: description, range
UKF_PARAMS = {
    'gyro_noise': ('process noise, rad/sqrt(s) (angle random walk)', 1e-6, 10.0),
    'bias_noise': ('gyro bias random walk, rad/s/sqrt(s)', 1e-9, 1.0),
    'accel_noise': ('noise of the measured gravity direction, rad', 1e-4, 3.0),
    'accel_gate': ('skip the accel update when ||a_lp|-g|/g exceeds this (a_lp: the '
                   'low-passed accel)', 1e-3, 10.0),
    'accel_adapt': ('||a_lp|-g|/g at which the accel noise doubles', 1e-3, 10.0),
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


class UkfNode(Node):
    """Quaternion UKF over sensor_msgs/Imu.

    Subscribes ``imu/data_raw`` (sensor-data QoS); publishes ``imu/data``
    (sensor_msgs/Imu), ``orientation`` (geometry_msgs/QuaternionStamped in
    ``world_frame``) and, if ``publish_rpy``, ``rpy`` (Vector3Stamped, rad), reliable.
    Service ``~/reset`` (std_srvs/Trigger); ``/diagnostics`` at ``diagnostics_period``.
    """

    NODE_NAME = 'ukf_node'

    def __init__(self, **kwargs):
        super().__init__(self.NODE_NAME, **kwargs)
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
        depth = declare(self, 'input_depth', 50, 'QoS depth of imu/data_raw (50 ms at 1 kHz)',
                        1, 10000, read_only=True)
        self.accel_scale = declare(self, 'accel_scale', 1.0, 'factor applied to the incoming '
                                   'linear_acceleration (9.80665 for a driver that '
                                   'publishes g)', 1e-6, 1e6)
        self.gyro_scale = declare(self, 'gyro_scale', 1.0, 'factor applied to the incoming '
                                  'angular_velocity (0.0174533 for a driver that publishes '
                                  'deg/s)', 1e-6, 1e6)
        diag_period = declare(self, 'diagnostics_period', 1.0,
                              'period of /diagnostics, s', 0.05, 3600.0, read_only=True)
        self._params = self._read_ukf_params()
        self.filter = OrientationUKF(self._params)
        t0 = time.perf_counter()
        self.filter.warm_up()
        self.get_logger().info(f'filter kernel ready in {time.perf_counter() - t0:.2f} s')
        self.drops = DropCounter(self.get_logger())
        self.latency = LatencyStats()
        self.received = 0
        self.published = 0
        self.resets = 0
        self.flag_counts = {'accel_gated': 0, 'rest': 0, 'frozen_gyro': 0, 'cov_repaired': 0}
        self._buffer = []
        self._last_stamp = None
        self._last_frame = None
        self._rate_window = []
        self.gaps = GapCounter(quantile=0.5, hold=20)   # losses upstream of the node
        self.input_check = InputCheck(gravity=self._params.gravity)   # wrong units
        self._finding_logged = {}
        self.add_on_set_parameters_callback(self._validate_params)
        self.add_post_set_parameters_callback(self._apply_params)
        self.pub_imu = self.create_publisher(Imu, 'imu/data', qos.OUTPUT)
        self.pub_q = self.create_publisher(QuaternionStamped, 'orientation', qos.OUTPUT)
        self.pub_rpy = (self.create_publisher(Vector3Stamped, 'rpy', qos.OUTPUT)
                        if self.publish_rpy else None)
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', qos.DIAGNOSTICS)
        self.sub = AdaptiveSubscription(self, Imu, 'imu/data_raw', self._on_imu, depth,
                                        reliability)
        self.srv = self.create_service(Trigger, '~/reset', self._on_reset)
        self._clock_jump = None   # set by the clock jump callback, handled before the next sample
        self._jump_handle = on_time_jump_back(self, self.jump_back, self._on_clock_jump)
        self.timer = steady_timer(self, diag_period, self._publish_diagnostics)
        log_effective(self, list(UKF_PARAMS) + [
            'world_frame', 'publish_rpy', 'max_gap', 'time_jump_threshold', 'max_accel',
            'min_accel', 'max_gyro', 'accel_scale', 'gyro_scale', 'input_reliability',
            'input_depth', 'diagnostics_period'])
        self.get_logger().info(
            f'subscribed {self.sub.topic_name} ({self.sub.describe()}); publishing '
            f'{self.pub_imu.topic_name}, {self.pub_q.topic_name} ({qos.describe(qos.OUTPUT)})')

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
        names = {p.name for p in params}
        for p in params:
            if p.name == 'world_frame':
                self.world_frame = p.value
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
        if names & set(UKF_PARAMS):
            self._params = self._read_ukf_params()
            self.input_check.gravity = self._params.gravity
            old = self.filter
            self.filter = OrientationUKF(self._params)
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
        self.resets += 1
        self.get_logger().warning(f'filter reset: {why}')

    def _on_reset(self, request, response):
        self._reset('~/reset service called')
        response.success = True
        response.message = 'filter reset; re-initialising from the next samples'
        return response

    def _on_clock_jump(self, seconds):
        self._clock_jump = seconds

    def _on_imu(self, msg):
        t_in = time.perf_counter()
        self.received += 1
        self._rate_window.append(t_in)
        try:
            self._handle(msg)
        except OrientrackError as e:  # defensive: a bad sample must never end spin
            self.drops.drop('filter_error', str(e))
        self.latency.add(time.perf_counter() - t_in)

    def _handle(self, msg):
        if self._clock_jump is not None:
            jump, self._clock_jump = self._clock_jump, None
            if self.filter.initialised or self._buffer:
                self._reset(f'ROS time jumped back by {jump:.3f} s (/clock: bag loop?)')
        absent = conv.imu_fields_marked_absent(msg)
        if absent:
            self.drops.drop('field_not_provided', f'{absent} has covariance[0] = -1')
            return
        gyro, accel = conv.imu_arrays(msg)
        if not (np.all(np.isfinite(gyro)) and np.all(np.isfinite(accel))):
            self.drops.drop('non_finite', f'gyro={gyro.tolist()}, accel={accel.tolist()}')
            return
        if self.gyro_scale != 1.0 or self.accel_scale != 1.0:
            gyro, accel = gyro * self.gyro_scale, accel * self.accel_scale
        stamp = conv.stamp_to_sec(msg.header.stamp)
        if stamp != 0.0:    # before the range checks: gravity removed is a zero vector
            self.input_check.add(stamp, gyro, accel)
        an = float(np.linalg.norm(accel))
        if an < self.min_accel:
            self.drops.drop('zero_accel', f'|a|={an:.3g} m/s^2')
            return
        if an > self.max_accel or float(np.linalg.norm(gyro)) > self.max_gyro:
            self.drops.drop('absurd_value', f'|a|={an:.3g}, |w|={np.linalg.norm(gyro):.3g}')
            return
        if stamp == 0.0:
            self.drops.drop('zero_stamp', 'header.stamp is 0: the driver sets no time')
            return
        if self._last_frame is not None and msg.header.frame_id != self._last_frame:
            self.get_logger().warning(
                f'frame_id changed from {self._last_frame!r} to {msg.header.frame_id!r}',
                throttle_duration_sec=5.0)
        self._last_frame = msg.header.frame_id
        if self._last_stamp is not None:
            dt = stamp - self._last_stamp
            if dt == 0.0:
                self.drops.drop('duplicate_stamp', f'stamp {stamp:.9f} repeated')
                return
            if dt < 0.0:
                if -dt > self.jump_back:
                    self._reset(f'time jumped back by {-dt:.3f} s (bag loop?)')
                else:
                    self.drops.drop('stamp_backwards', f'stamp went back by {-dt * 1e3:.3f} ms')
                    return
            elif dt > self.max_gap:
                self._reset(f'gap of {dt:.3f} s in the input')
        if not self.filter.initialised:
            self._initialise_with(stamp, gyro, accel)
            return
        dt = stamp - self._last_stamp
        self._track_gaps(dt)
        flags = self.filter.step(dt, gyro, accel)
        self._last_stamp = stamp
        self._count_flags(flags)
        self._publish(msg, gyro, accel)

    def _track_gaps(self, dt):
        """Infer samples lost before the node (DDS, driver) from stamp gaps."""
        lost = self.gaps.add(dt)
        if lost:
            self.get_logger().warning(
                f'{lost} input sample(s) missing (stamp gap at period '
                f'{self.gaps.period * 1e3:.2f} ms, not caught up); {self.gaps.missing} so far',
                throttle_duration_sec=5.0)

    def _initialise_with(self, stamp, gyro, accel):
        self._buffer.append((stamp, gyro, accel))
        self._last_stamp = stamp
        if stamp - self._buffer[0][0] < self._params.init_duration:
            return
        t = np.array([b[0] for b in self._buffer])
        g = np.array([b[1] for b in self._buffer])
        a = np.array([b[2] for b in self._buffer])
        init = initial_state(t, g, a, self._params)
        self.filter.initialise(init)
        for k in range(1, t.shape[0]):
            self._count_flags(self.filter.step(t[k] - t[k - 1], g[k], a[k]))
        self._buffer = []
        self.get_logger().info(
            f'initialised from {t.shape[0]} samples ({"at rest" if init.at_rest else "moving"}):'
            f' bias {np.round(init.bias, 5).tolist()} rad/s, roll/pitch/yaw '
            f'{np.round(np.degrees(quat.to_euler(self.filter.q)), 2).tolist()} deg')

    def _count_flags(self, flags):
        if flags & K.F_ACCEL_GATED:
            self.flag_counts['accel_gated'] += 1
        if flags & K.F_REST:
            self.flag_counts['rest'] += 1
        if flags & K.F_FROZEN:
            if self.flag_counts['frozen_gyro'] == 0 or not (self._prev_flags & K.F_FROZEN):
                self.get_logger().warning(
                    'gyro output frozen while the accelerometer shows motion: not integrating '
                    'it, tilt follows the accelerometer', throttle_duration_sec=5.0)
            self.flag_counts['frozen_gyro'] += 1
        if flags & K.F_COV_REPAIRED:
            self.flag_counts['cov_repaired'] += 1
            self.get_logger().warning('covariance lost positive definiteness: repaired',
                                      throttle_duration_sec=5.0)
        self._prev_flags = flags

    _prev_flags = 0

    def _publish(self, msg, gyro, accel):
        f = self.filter
        q = f.q
        cov = f.covariance_world()
        self.pub_imu.publish(conv.make_imu(msg, q, cov, gyro - f.b,
                                           None if self.accel_scale == 1.0 else accel))
        self.pub_q.publish(conv.make_quaternion_stamped(msg.header.stamp, self.world_frame, q))
        if self.pub_rpy is not None:
            self.pub_rpy.publish(conv.make_rpy(msg.header.stamp, self.world_frame,
                                               quat.to_euler(q)))
        self.published += 1

    def on_shutdown(self):
        """Nothing to save: the filter state is not persisted."""

    # diagnostics ----------------------------------------------------------------
    def _publish_diagnostics(self):
        now = time.perf_counter()
        self._rate_window = [t for t in self._rate_window if now - t <= 2.0]
        rate = len(self._rate_window) / 2.0
        p50, p99, pmax = self.latency.percentiles()
        if not self.filter.initialised:
            state = 'initialising' if self._buffer else 'waiting for imu/data_raw'
        else:
            state = 'running'
        level = DiagnosticStatus.OK
        message = state
        if self.received == 0 or rate == 0.0:
            level, message = DiagnosticStatus.WARN, f'{state}: no input in the last 2 s'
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
            'gyro_bias_rad_s': np.round(self.filter.b, 6).tolist(),
            'orientation_std_deg': (np.round(np.degrees(np.sqrt(np.diag(
                self.filter.P[:3, :3]))), 3).tolist() if self.filter.initialised else 'n/a'),
            **{f'samples.{k}': v for k, v in self.flag_counts.items()},
            'input_check.rest_accel_magnitude': f'{m:.4g}' if m is not None else 'n/a',
            'input_check.gyro_factor': f'{fac:.4g}' if fac is not None else 'n/a',
            **{f'input_check.{k}': v for f in findings for k, v in f.values.items()},
            'input_check.findings': ', '.join(f.name for f in findings) or 'none',
        }
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        arr.status = [conv.diagnostic_status(f'{self.get_name()}: orientation filter',
                                             self.get_fully_qualified_name(), level,
                                             message, values)]
        self.pub_diag.publish(arr)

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
