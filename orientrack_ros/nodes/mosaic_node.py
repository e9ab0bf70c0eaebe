"""mosaic_node: orientation stream + camera frames -> a published panorama."""

import collections
import os
import threading
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import QuaternionStamped
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, Imu
from std_srvs.srv import Trigger

from ..core import warmup
from ..core.errors import OrientrackError
from ..core.panorama import (BLENDS, CORRECTION_GAIN, DEFAULT_BLEND, MAX_CORRECTION_STEP,
                             PROJECTIONS, RECENT_AGE, R_BODY_OPTICAL, REGISTRATIONS, Camera,
                             Mosaic)
from ..core.registration import REASONS
from ..core.shedding import SHED_POLICIES, choose_shed
from ..core.sync import GapCounter, OrientationBuffer, PairedStamps
from ..io.images import save_panorama  # noqa: F401 (also this module's API)
from . import conversions as conv
from . import qos
from .common import (AdaptiveSubscription, DropCounter, LatencyStats, on_time_jump_back,
                     run_node, steady_timer)
from .params import declare, log_effective, result


def warm_up(mosaic):
    """Compile (or load from the cache) every kernel the mosaic uses: :func:`warmup.mosaic`."""
    warmup.mosaic(mosaic.projection, mosaic.extrinsic)


class MosaicNode(Node):
    """Panorama from ``camera/image_raw`` placed with ``orientation`` (slerped at each stamp).

    Publishes ``panorama`` (rgb8), ``panorama/compressed`` (JPEG) and
    ``panorama/coverage`` (mono8, 255 = painted), reliable + transient-local depth 1, at
    ``publish_rate``. ``image_transport:=compressed`` reads sensor_msgs/CompressedImage
    on ``camera/image_raw/compressed`` instead of ``camera/image_raw``. Services ``~/save``
    (std_srvs/Trigger, writes ``save_path``) and ``~/reset``; ``/diagnostics``.
    """

    NODE_NAME = 'mosaic_node'

    def __init__(self, **kwargs):
        super().__init__(self.NODE_NAME, **kwargs)
        p = {}
        p['width'] = declare(self, 'width', 2048, 'canvas width, px', 16, 32768, True)
        p['height'] = declare(self, 'height', 1024, 'canvas height, px', 8, 16384, True)
        p['projection'] = declare(self, 'projection', 'equirectangular',
                                  f'canvas projection: {", ".join(PROJECTIONS)}', read_only=True)
        self.blend = declare(self, 'blend', DEFAULT_BLEND, f'blending: {", ".join(BLENDS)}')
        self.smooth = declare(self, 'smooth_sigma', 0.0, 'Gaussian smoothing of the output, '
                              'px (0: none)', 0.0, 50.0)
        self.registration = declare(self, 'registration', 'rotation', 'register each frame '
                                    'against the canvas and track a world-frame orientation '
                                    'correction: rotation (all three angles), heading '
                                    '(about world z only) or off')
        c_gain = declare(self, 'correction_gain', CORRECTION_GAIN, 'fraction of each measured '
                         'orientation residual applied to the correction', 0.0, 1.0)
        c_step = declare(self, 'max_correction_step', MAX_CORRECTION_STEP, 'largest change of the '
                         'correction per frame, rad', 0.0, 0.5)
        h_age = declare(self, 'register_age', 15, 'register only against canvas pixels '
                        'first painted this many frames ago or earlier', 1, 100000,
                        read_only=True)
        r_age = declare(self, 'recent_age', RECENT_AGE, 'when too little canvas is '
                        'register_age frames old (the camera explores), register against '
                        'content first painted this many frames ago (0: never)', 0, 100000,
                        read_only=True)
        self.source = declare(self, 'orientation_source', 'orientation',
                              "'orientation' (QuaternionStamped on orientation) or 'imu' "
                              '(sensor_msgs/Imu on imu/data)', read_only=True)
        self.hfov = declare(self, 'hfov_deg', 60.0, 'horizontal field of view when neither '
                            'camera_info nor fx/fy is available, deg', 1.0, 179.0)
        self.fxyc = [declare(self, n, 0.0, f'intrinsic {n}, px (0: from camera_info or '
                             f'hfov_deg)', 0.0, 1e6) for n in ('fx', 'fy', 'cx', 'cy')]
        self.use_info = declare(self, 'use_camera_info', True,
                                'take intrinsics from camera/camera_info when it arrives')
        ext = declare(self, 'extrinsic', [float(v) for v in R_BODY_OPTICAL.ravel()],
                      'R_body_optical, row-major 3x3 (default: camera looks along body +x)',
                      read_only=True)
        self.time_offset = declare(self, 'time_offset', 0.0, 'added to image stamps before '
                                   'looking up the orientation, s', -10.0, 10.0)
        self.max_wait = declare(self, 'max_wait', 0.5, 'longest a frame waits for its '
                                'orientation, s (wall time)', 0.0, 60.0)
        self.max_pending = declare(self, 'max_pending', 10, 'frames waiting at most; more '
                                   'are dropped (oldest first)', 1, 1000)
        self.max_backlog = declare(self, 'max_backlog', 3, 'frames waiting for the painter '
                                   'at most; past it one is dropped per new frame (see '
                                   'shed_policy): a slow mosaic sheds frames instead of '
                                   'lagging', 1, 1000)
        self.shed_policy = declare(self, 'shed_policy', 'near_duplicate', 'which frame a full '
                                   'backlog drops: near_duplicate (the one that adds least new '
                                   'view: nearest in orientation to a frame around it, counted '
                                   'near_duplicate when nearer than near_duplicate_deg, else '
                                   'painter_busy) or oldest (counted painter_busy)')
        self.near_dup = np.radians(declare(
            self, 'near_duplicate_deg', 1.0, 'a waiting frame less than this (deg) from one '
            'around it (waiting or last painted) is a near duplicate', 0.0, 180.0))
        span = declare(self, 'buffer_length', 10.0, 'orientation history kept, s', 0.1, 3600.0,
                       read_only=True)
        gap = declare(self, 'max_interp_gap', 0.1, 'orientations further apart than this (s) '
                      'are not interpolated between', 1e-4, 10.0, read_only=True)
        self.jump_back = declare(self, 'time_jump_threshold', 0.5, 'a backward stamp step '
                                 'longer than this (s) is a time jump: reset', 1e-6, 1e9)
        self.reset_on_jump = declare(self, 'reset_canvas_on_time_jump', True,
                                     'clear the canvas too when time jumps back (bag loop)')
        rate = declare(self, 'publish_rate', 1.0, 'panorama publication rate, Hz', 0.01, 100.0,
                       read_only=True)
        self.save_path = declare(self, 'save_path', '', 'file for ~/save and save_on_shutdown '
                                 '(.png with alpha = coverage, or .jpg); empty: panorama.png')
        self.save_on_shutdown = declare(self, 'save_on_shutdown', False,
                                        'save the panorama when the node stops')
        img_rel = declare(self, 'image_reliability', 'auto', 'QoS reliability of '
                          'camera/image_raw: auto (best effort until every publisher offers '
                          'reliable, then reliable), best_effort or reliable', read_only=True)
        img_depth = declare(self, 'image_depth', 5, 'QoS depth of camera/image_raw', 1, 1000,
                            read_only=True)
        transport = declare(self, 'image_transport', 'raw', "'raw' (sensor_msgs/Image on "
                            "camera/image_raw) or 'compressed' (sensor_msgs/CompressedImage, "
                            'JPEG or PNG, on camera/image_raw/compressed)', read_only=True)
        self.jpeg_quality = declare(self, 'panorama_jpeg_quality', 90, 'JPEG quality of '
                                    'panorama/compressed', 1, 100)
        diag_period = declare(self, 'diagnostics_period', 1.0, 'period of /diagnostics, s',
                              0.05, 3600.0, read_only=True)
        if transport not in ('raw', 'compressed'):
            raise SystemExit(f"image_transport must be 'raw' or 'compressed', got "
                             f'{transport!r}')
        self._decode = conv.image_to_rgb if transport == 'raw' else conv.compressed_to_rgb
        if self.registration not in REGISTRATIONS:
            raise SystemExit(f'registration must be one of {", ".join(REGISTRATIONS)}, got '
                             f'{self.registration!r}')
        if self.shed_policy not in SHED_POLICIES:
            raise SystemExit(f'shed_policy must be one of {", ".join(SHED_POLICIES)}, got '
                             f'{self.shed_policy!r}')
        if self.source not in ('orientation', 'imu'):
            raise SystemExit(f"orientation_source must be 'orientation' or 'imu', got "
                             f'{self.source!r}')
        try:
            extrinsic = np.asarray(ext, dtype=float).reshape(3, 3)
            self.mosaic = Mosaic(p['width'], p['height'], p['projection'], self.blend,
                                 extrinsic, self.smooth, registration=self.registration,
                                 correction_gain=c_gain, max_correction_step=c_step,
                                 register_age=h_age, recent_age=r_age)
        except (OrientrackError, ValueError) as e:
            raise SystemExit(f'bad mosaic parameters: {e}') from None
        self.buffer = OrientationBuffer(span, max_gap=gap)
        self.pending = collections.deque()   # frames waiting for their orientation
        self.ready = collections.deque()     # frames with orientation, waiting for the painter
        self._handed_q = None                # orientation of the last frame the painter took
        self._lock = threading.RLock()
        self._work = threading.Condition(self._lock)
        self._paint_lock = threading.Lock()
        self.drops = DropCounter(self.get_logger())
        self.paint_time = LatencyStats(5000)
        self.image_cb_time = LatencyStats(5000)
        self.orient_cb_time = LatencyStats(5000)
        self.frames_in = 0
        self.frames_painted = 0
        self.orient_in = 0
        self.resets = 0
        # frames lost before the node; a low quantile of the steps as the period: a slow
        # best-effort consumer loses most frames, so most steps span several periods
        self.gaps = GapCounter(quantile=0.1, hold=3, window=100)
        # frames lost upstream, counted against camera_info's stamps (while each image
        # has its camera_info; see missing_input_frames in the diagnostics)
        self.paired = PairedStamps()
        # orientation samples lost before the node (a lossy link; interpolated over)
        self.orient_gaps = GapCounter(quantile=0.5, hold=20)
        self.world_frame = 'odom'
        self._cam_info = None
        self._cam = None
        self._last_img_stamp = None
        self._last_size = None
        self._dirty = False
        self._last_stamp_msg = None
        self._rate_imgs = collections.deque(maxlen=200)
        self.published = 0
        self._render_request = threading.Event()
        self._stop_render = False
        self._render_thread = threading.Thread(target=self._render_loop, name='render',
                                               daemon=True)
        self._render_thread.start()
        self._paint_thread = threading.Thread(target=self._paint_loop, name='paint',
                                              daemon=True)
        self._paint_thread.start()
        t0 = time.perf_counter()
        warm_up(self.mosaic)
        self.get_logger().info(f'mosaic kernels ready in {time.perf_counter() - t0:.2f} s')
        self.add_on_set_parameters_callback(self._validate)
        self.add_post_set_parameters_callback(self._apply)
        latched = qos.LATCHED
        self.pub = self.create_publisher(Image, 'panorama', latched)
        self.pub_cov = self.create_publisher(Image, 'panorama/coverage', latched)
        self.pub_jpeg = self.create_publisher(CompressedImage, 'panorama/compressed', latched)
        self.pub_q = self.create_publisher(QuaternionStamped, 'mosaic/orientation', qos.OUTPUT)
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', qos.DIAGNOSTICS)
        in_orient = qos.sensor_input('best_effort', 200)
        if self.source == 'imu':
            self.sub_q = self.create_subscription(Imu, 'imu/data', self._on_orientation,
                                                  in_orient)
        else:
            self.sub_q = self.create_subscription(QuaternionStamped, 'orientation',
                                                  self._on_orientation, in_orient)
        self.sub_img = AdaptiveSubscription(
            self, *((Image, 'camera/image_raw') if transport == 'raw' else
                    (CompressedImage, 'camera/image_raw/compressed')),
            self._on_image, img_depth, img_rel)
        self.sub_info = self.create_subscription(CameraInfo, 'camera/camera_info',
                                                 self._on_info, qos.sensor_input('reliable', 5))
        self.create_service(Trigger, '~/save', self._srv_save)
        self.create_service(Trigger, '~/reset', self._srv_reset)
        self._jump_handle = on_time_jump_back(self, self.jump_back, self._on_clock_jump)
        self._clock_jump = None
        steady_timer(self, 1.0 / rate, self._publish)
        steady_timer(self, diag_period, self._publish_diagnostics)
        steady_timer(self, 0.05, self._expire_pending)
        log_effective(self, ['width', 'height', 'projection', 'blend', 'smooth_sigma',
                             'registration', 'correction_gain', 'max_correction_step',
                             'register_age', 'recent_age',
                             'orientation_source', 'hfov_deg', 'fx', 'fy', 'cx', 'cy',
                             'use_camera_info', 'time_offset', 'max_wait', 'max_pending',
                             'max_backlog', 'shed_policy', 'near_duplicate_deg',
                             'buffer_length', 'max_interp_gap', 'publish_rate', 'save_path',
                             'save_on_shutdown', 'image_reliability', 'image_depth',
                             'image_transport', 'panorama_jpeg_quality'])
        self.get_logger().info(
            f'subscribed {self.sub_img.topic_name} ({self.sub_img.describe()}), '
            f'{self.sub_q.topic_name}, {self.sub_info.topic_name}; publishing '
            f'{self.pub.topic_name} ({qos.describe(latched)})')

    # parameters -----------------------------------------------------------------
    def _validate(self, params):
        for p in params:
            if p.name == 'blend' and p.value not in BLENDS:
                return result(False, f'blend must be one of {BLENDS}')
            if p.name == 'registration' and p.value not in REGISTRATIONS:
                return result(False, f'registration must be one of {REGISTRATIONS}')
            if p.name == 'shed_policy' and p.value not in SHED_POLICIES:
                return result(False, f'shed_policy must be one of {SHED_POLICIES}')
        return result(True)

    def _apply(self, params):
        for p in params:
            if p.name == 'blend' and p.value != self.blend:
                self.blend = p.value
                m = self.mosaic
                self.mosaic = Mosaic(m.width, m.height, m.projection, p.value, m.extrinsic,
                                     self.smooth, registration=m.registration,
                                     correction_gain=m.correction_gain,
                                     max_correction_step=m.max_correction_step,
                                     register_age=m.register_age,
                                     recent_age=m.recent_age)
                self.get_logger().info(f'blend set to {p.value}: canvas cleared')
            elif p.name == 'registration':
                self.registration = self.mosaic.registration = p.value
            elif p.name == 'correction_gain':
                self.mosaic.correction_gain = p.value
            elif p.name == 'max_correction_step':
                self.mosaic.max_correction_step = p.value
            elif p.name == 'smooth_sigma':
                self.smooth = self.mosaic.smooth_sigma = p.value
            elif p.name == 'near_duplicate_deg':
                self.near_dup = np.radians(p.value)
            elif p.name in ('time_offset', 'max_wait', 'hfov_deg', 'use_camera_info',
                            'time_jump_threshold', 'reset_canvas_on_time_jump', 'save_path',
                            'save_on_shutdown', 'max_pending', 'max_backlog',
                            'panorama_jpeg_quality', 'shed_policy'):
                attr = {'time_offset': 'time_offset', 'max_wait': 'max_wait',
                        'hfov_deg': 'hfov', 'use_camera_info': 'use_info',
                        'time_jump_threshold': 'jump_back',
                        'reset_canvas_on_time_jump': 'reset_on_jump',
                        'save_path': 'save_path', 'save_on_shutdown': 'save_on_shutdown',
                        'max_pending': 'max_pending', 'max_backlog': 'max_backlog',
                        'panorama_jpeg_quality': 'jpeg_quality',
                        'shed_policy': 'shed_policy'}[p.name]
                setattr(self, attr, p.value)
                self._cam = None
            elif p.name in ('fx', 'fy', 'cx', 'cy'):
                self.fxyc[('fx', 'fy', 'cx', 'cy').index(p.name)] = p.value
                self._cam = None

    # inputs ---------------------------------------------------------------------
    def _reset(self, why, canvas=True):
        with self._lock:
            self.buffer.clear()
            self.paired.clear()
            for _ in range(len(self.pending) + len(self.ready)):
                self.drops.drop('reset', 'frame pending at a reset')
            self.pending.clear()
            self.ready.clear()
            self._handed_q = None
            self._last_img_stamp = None
        with self._paint_lock:
            if canvas:
                self.mosaic.reset()
            else:   # the correction belongs to the old session: start it again
                self.mosaic.reset_correction()
        if canvas:
            self._dirty = True
        self.resets += 1
        self.get_logger().warning(f'mosaic reset ({why}){"" if canvas else "; canvas kept"}')

    def _on_clock_jump(self, seconds):
        self._clock_jump = seconds

    def _check_clock_jump(self):
        if self._clock_jump is not None:
            jump, self._clock_jump = self._clock_jump, None
            if len(self.buffer) or self.pending or self.frames_painted:
                self._reset(f'ROS time jumped back by {jump:.3f} s (/clock: bag loop?)',
                            canvas=self.reset_on_jump)

    def _on_orientation(self, msg):
        self._timed(self._handle_orientation, msg, self.orient_cb_time)

    def _on_image(self, msg):
        self._timed(self._handle_image, msg, self.image_cb_time)

    def _timed(self, handler, msg, stats):
        self._check_clock_jump()
        t0 = time.perf_counter()
        handler(msg)
        stats.add(time.perf_counter() - t0)

    def _handle_orientation(self, msg):
        self.orient_in += 1
        q = conv.quaternion_of(msg)
        t = conv.stamp_to_sec(msg.header.stamp)
        n = float(np.linalg.norm(q))
        if not np.all(np.isfinite(q)) or abs(n - 1.0) > 0.01:
            self.drops.drop('bad_orientation', f'|q| = {n:.4g}')
            return
        if t == 0.0:
            self.drops.drop('zero_stamp_orientation', 'orientation stamp is 0')
            return
        newest = self.buffer.newest
        if newest is not None and t <= newest:
            if newest - t > self.jump_back:
                self._reset(f'orientation time jumped back by {newest - t:.3f} s',
                            canvas=self.reset_on_jump)
            else:
                self.drops.drop('orientation_not_newer', f'stamp {t:.6f} <= {newest:.6f}')
                return
        if newest is not None and t > newest:
            self.orient_gaps.add(t - newest)
            if t - newest > 1.0:
                self.get_logger().info(f'orientation stream resumed after {t - newest:.2f} s')
        self.world_frame = msg.header.frame_id or self.world_frame
        with self._lock:
            self.buffer.add(t, q / n)
        if self.pending:
            self._process_pending()

    def _on_info(self, msg):
        t = conv.stamp_to_sec(msg.header.stamp)
        if t != 0.0:
            self.paired.info(t, time.monotonic())
        k = conv.camera_info_intrinsics(msg)
        if k is None:
            self.drops.drop('bad_camera_info', 'K is not set')
            return
        if k != self._cam_info:
            self._cam_info = k
            self._cam = None

    def _camera_for(self, w, h):
        """Intrinsics for a w x h frame: fx/fy parameters, camera_info, or hfov_deg."""
        if self._cam is not None and (self._cam.width, self._cam.height) == (w, h):
            return self._cam
        fx, fy, cx, cy = self.fxyc
        if fx > 0 and fy > 0:
            cam = Camera(w, h, fx, fy, cx or (w - 1) / 2.0, cy or (h - 1) / 2.0)
        elif self.use_info and self._cam_info is not None:
            iw, ih, fx, fy, cx, cy = self._cam_info
            if (iw, ih) != (w, h):
                raise conv.BadImage('camera_info_mismatch', f'camera_info is {iw}x{ih}, '
                                    f'image is {w}x{h}')
            cam = Camera(w, h, fx, fy, cx, cy)
        else:
            cam = Camera.from_hfov(w, h, self.hfov)
        self._cam = cam.check()
        return cam

    def _handle_image(self, msg):
        self.frames_in += 1
        self._rate_imgs.append(time.monotonic())
        if msg.header.stamp.sec or msg.header.stamp.nanosec:
            self.paired.image(conv.stamp_to_sec(msg.header.stamp))   # it arrived
        try:
            rgb = self._decode(msg)
        except conv.BadImage as e:
            self.drops.drop(e.reason, str(e))
            return
        t = conv.stamp_to_sec(msg.header.stamp)
        if t == 0.0:
            self.drops.drop('zero_stamp_image', 'image stamp is 0')
            return
        size = (rgb.shape[1], rgb.shape[0])
        if self._last_size is not None and size != self._last_size:
            self.get_logger().warning(f'image size changed from {self._last_size} to {size}')
        self._last_size = size
        last = self._last_img_stamp
        if last is not None:
            dt = t - last
            if dt <= 0:
                if -dt > self.jump_back:
                    self._reset(f'image time jumped back by {-dt:.3f} s',
                                canvas=self.reset_on_jump)
                else:
                    self.drops.drop('image_not_newer', f'stamp {t:.6f} <= {last:.6f}')
                    return
            else:
                self.gaps.add(dt)
        self._last_img_stamp = t
        self._last_stamp_msg = msg.header.stamp
        with self._lock:
            self._enqueue(t, rgb)
        self._process_pending()

    def _enqueue(self, t, rgb):
        if len(self.pending) >= self.max_pending:
            self.pending.popleft()
            self.drops.drop('queue_full', f'more than {self.max_pending} frames waiting for '
                            f'orientation (newest frame {t:.3f} s, newest orientation '
                            f'{self.buffer.newest} s)')
        self.pending.append((t + self.time_offset, rgb, time.monotonic(),
                             self._last_stamp_msg))

    def _process_pending(self):
        """Move frames whose orientation is known to the painter's queue (executor)."""
        with self._lock:
            while self.pending:
                t, rgb, _arrived, stamp = self.pending[0]
                q, why = self.buffer.at(t)
                if q is None and why in ('not_yet', 'empty'):
                    return    # wait (up to max_wait, see _expire_pending)
                self.pending.popleft()
                if q is None:
                    self.drops.drop(f'orientation_{why}', f'no orientation for the frame at '
                                    f'{t:.3f} s ({why})')
                    continue
                self.ready.append((rgb, q, stamp))
                while len(self.ready) > self.max_backlog:
                    self._shed()
                self._work.notify()

    def _shed(self):
        """Drop one frame of the painter's queue (lock held): the one ``shed_policy`` picks."""
        k, near = choose_shed(self._handed_q, [f[1] for f in self.ready], self.near_dup,
                              self.shed_policy)
        del self.ready[k]
        if near:
            self.drops.drop('near_duplicate', f'painting cannot keep up: more than '
                            f'{self.max_backlog} frames waiting to be painted; shed one that '
                            f'turned less than {np.degrees(self.near_dup):g} deg from a '
                            f'neighbour')
        else:
            self.drops.drop('painter_busy', f'painting cannot keep up: more than '
                            f'{self.max_backlog} frames waiting to be painted')

    def _expire_pending(self):
        now = time.monotonic()
        with self._lock:
            while self.pending and now - self.pending[0][2] > self.max_wait:
                t = self.pending.popleft()[0]
                why = 'no_orientation' if len(self.buffer) == 0 else 'orientation_late'
                self.drops.drop(why, f'frame at {t:.3f} s waited {self.max_wait:g} s '
                                f'(newest orientation {self.buffer.newest})')

    def _paint_loop(self):
        """Worker: paint ready frames.

        The kernels release the GIL, so the executor keeps taking messages meanwhile and
        every frame that cannot be painted is counted.
        """
        while True:
            with self._work:
                while not self.ready and not self._stop_render:
                    self._work.wait(0.5)
                if self._stop_render:
                    return
                rgb, q, stamp = self.ready.popleft()
                self._handed_q = q
            with self._paint_lock:
                self._paint(rgb, q, stamp)

    def _paint(self, rgb, q, stamp=None):
        try:
            cam = self._camera_for(rgb.shape[1], rgb.shape[0])
        except conv.BadImage as e:
            self.drops.drop(e.reason, str(e))
            return
        except OrientrackError as e:
            self.drops.drop('bad_intrinsics', str(e))
            return
        t0 = time.perf_counter()
        try:
            self.mosaic.add(rgb, q, cam)
        except Exception as e:   # a frame must never end the node: count it, go on
            self.drops.drop('paint_error', f'{type(e).__name__}: {e}')
            return
        self.paint_time.add(time.perf_counter() - t0)
        self.frames_painted += 1
        self._dirty = True
        if stamp is not None and self.mosaic.orientation is not None:
            try:
                self.pub_q.publish(conv.make_quaternion_stamped(stamp, self.world_frame,
                                                                self.mosaic.orientation))
            except Exception as e:  # context gone at shutdown: say so, go on
                if not self._stop_render:
                    self.get_logger().error(f'mosaic/orientation publish failed: {e}')

    # outputs --------------------------------------------------------------------
    def _publish(self):
        """Timer: hand the render to the worker thread (never blocks the executor)."""
        if self._dirty and not self._render_request.is_set():
            self._dirty = False
            self._render_request.set()

    def _render_loop(self):
        """Worker: render and publish the panorama.

        The kernels release the GIL, so orientation and frames keep arriving meanwhile.
        """
        while True:
            self._render_request.wait()
            if self._stop_render:
                return
            try:
                img, cov = self.mosaic.render()
                stamp = self._last_stamp_msg or self.get_clock().now().to_msg()
                self.pub.publish(conv.make_image(stamp, self.world_frame, img))
                self.pub_cov.publish(conv.make_image(stamp, self.world_frame,
                                                     np.where(cov, 255, 0).astype(np.uint8)))
                self.pub_jpeg.publish(conv.make_compressed_image(stamp, self.world_frame, img,
                                                                 self.jpeg_quality))
                self.published += 1
            except Exception as e:  # context gone at shutdown, or a bug: say so, go on
                if not self._stop_render:
                    self.get_logger().error(f'panorama render failed: {e}')
            finally:
                self._render_request.clear()

    def save(self, path=None):
        """Save the current panorama; return the path."""
        path = path or self.save_path or 'panorama.png'
        img, cov = self.mosaic.render()
        save_panorama(path, img, cov)
        return path

    def _srv_save(self, req, resp):
        try:
            path = self.save()
            resp.success, resp.message = True, f'saved {os.path.abspath(path)}'
        except OrientrackError as e:
            resp.success, resp.message = False, str(e)
        self.get_logger().info(resp.message)
        return resp

    def _srv_reset(self, req, resp):
        self._reset('~/reset service called')
        resp.success, resp.message = True, 'canvas cleared'
        return resp

    def _publish_diagnostics(self):
        now = time.monotonic()
        rate = sum(1 for t in self._rate_imgs if now - t <= 2.0) / 2.0
        p50, p99, pmax = self.paint_time.percentiles()
        self.paired.expire(time.monotonic())   # the stream's last frames
        cov = float(np.count_nonzero(self.mosaic.wsum)) / self.mosaic.wsum.size
        level, message = DiagnosticStatus.OK, 'running'
        if self.frames_in == 0:
            level, message = DiagnosticStatus.WARN, f'waiting for {self.sub_img.topic_name}'
        elif len(self.buffer) == 0:
            level, message = DiagnosticStatus.WARN, 'waiting for orientation'
        elif self.drops.total():
            level, message = DiagnosticStatus.WARN, f'{self.drops.total()} frames dropped'
        values = {
            'frames_received': self.frames_in,
            'frames_painted': self.frames_painted,
            'panoramas_published': self.published,
            'dropped': self.drops.total(),
            **self.drops.as_dict(),
            # the larger of two lower bounds: camera_info stamps with no image (exact
            # while camera_info gets through; a cut takes both), and the image stamps'
            # steps (exact while enough images arrive to show the camera's rate)
            'missing_input_frames': max(self.gaps.missing, self.paired.missing or 0),
            'missing_input_frames_by_stamp_gaps': self.gaps.missing,
            'missing_input_frames_by_camera_info': (self.paired.missing if self.paired.trusted
                                                    else 'untrusted'),
            'newest_frame_stamp': (f'{self._last_img_stamp:.6f}' if self._last_img_stamp
                                   is not None else 'none'),
            'pending': len(self.pending),
            'backlog': len(self.ready),
            'shed_policy': self.shed_policy,
            'image_rate_hz': f'{rate:.1f}',
            'orientations_received': self.orient_in,
            'missing_orientations': self.orient_gaps.missing,
            'orientation_buffer': len(self.buffer),
            'resets': self.resets,
            'coverage': f'{cov:.4f}',
            'paint_ms_p50': f'{p50:.3f}',
            'paint_ms_p99': f'{p99:.3f}',
            'paint_ms_max': f'{pmax:.3f}',
            'image_callback_ms_p50_p99': '{:.3f} / {:.3f}'.format(
                *self.image_cb_time.percentiles((50, 99))),
            'orientation_callback_ms_p50_p99': '{:.3f} / {:.3f}'.format(
                *self.orient_cb_time.percentiles((50, 99))),
            'blend': self.blend,
            'registration': self.mosaic.registration,
            'heading_correction_deg': f'{np.degrees(self.mosaic.heading_correction):.3f}',
            'correction_deg': f'{np.degrees(np.linalg.norm(self.mosaic.correction)):.3f}',
            'frames_registered': self.mosaic.registered,
            'frames_registered_from_last_orientation': self.mosaic.registrar.alternative,
            'large_corrections_confirmed': self.mosaic.registrar.verified,
            'frames_held_fill_only': self.mosaic.held,
            **{f'registration_fallback_{r}': self.mosaic.registrar.counts[r] for r in REASONS},
        }
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        arr.status = [conv.diagnostic_status(f'{self.get_name()}: panorama',
                                             self.get_fully_qualified_name(), level, message,
                                             values)]
        self.pub_diag.publish(arr)

    def workers_alive(self):
        """Tell whether a worker thread is still inside a kernel (after :meth:`on_shutdown`)."""
        return self._render_thread.is_alive() or self._paint_thread.is_alive()

    def on_shutdown(self):
        """Stop the render worker; save the panorama if configured."""
        self._stop_render = True
        self._render_request.set()
        with self._work:
            self._work.notify_all()
        # one budget for both workers: a frame or render in progress on a huge canvas (or a
        # loaded machine) may outlast it; then run_node exits without finalising under them
        deadline = time.monotonic() + 4.0
        for worker in (self._render_thread, self._paint_thread):
            worker.join(max(0.0, deadline - time.monotonic()))
        if self.save_on_shutdown:
            try:
                path = self.save()
                print(f'[INFO] [{self.NODE_NAME}]: saved {os.path.abspath(path)}', flush=True)
            except OrientrackError as e:
                print(f'[ERROR] [{self.NODE_NAME}]: {e}', flush=True)


def main(args=None):
    """Entry point of ``mosaic_node``."""
    raise SystemExit(run_node(MosaicNode, args))


if __name__ == '__main__':
    main()
