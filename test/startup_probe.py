"""Start a node process and time its first output (tests and benchmarks/startup.py).

The caller's environment decides the cache (``NUMBA_CACHE_DIR`` etc.). Every rclpy
process here discovers on localhost only: the caller sets ROS_DOMAIN_ID and
ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST in ``env`` and in its own environment.
"""

import os
import re
import subprocess
import tempfile
import time

import numpy as np


class Started:
    """Result: seconds from process start to its topics, to its first output."""

    def __init__(self, name, topics, first, kernel_ready, log):
        self.name, self.topics, self.first, self.kernel_ready, self.log = (
            name, topics, first, kernel_ready, log)

    def __repr__(self):
        def f(v):
            return 'never' if v is None else f'{v:.2f} s'
        return (f'{self.name}: topics after {f(self.topics)}, first output after '
                f'{f(self.first)}, kernels ready in {f(self.kernel_ready)}')


def _kernel_ready(log):
    m = re.search(r'(?:filter kernel|mosaic kernels) ready in ([0-9.]+) s', log)
    return float(m.group(1)) if m else None


def _run(name, exe, args, env, timeout, make_io, step):
    from rosutil import Spinner
    log_path = os.path.join(tempfile.mkdtemp(), f'{name}.log')
    log = open(log_path, 'w')
    peer = Spinner(f'startup_probe_{name}')
    got, pubs = make_io(peer)
    t0 = time.monotonic()
    p = subprocess.Popen([exe, '--ros-args', *args], env=env, stdout=log,
                         stderr=subprocess.STDOUT, start_new_session=True)
    topics = first = None
    k = 0
    try:
        end = t0 + timeout
        while time.monotonic() < end and p.poll() is None:
            if topics is None and all(pb.get_subscription_count() > 0 for pb in pubs):
                topics = time.monotonic() - t0
            if topics is not None:
                step(k)
                k += 1
            if got:
                first = got[0] - t0
                break
            time.sleep(0.005)
    finally:
        peer.close()
        if p.poll() is None:
            os.killpg(p.pid, 2)
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, 9)
                p.wait()
        log.close()
    text = open(log_path).read()
    return Started(name, topics, first, _kernel_ready(text), text)


def ukf_first_output(exe, env, timeout=180.0):
    """Start ukf_node, feed a resting IMU at 200 Hz, time the first ``imu/data``."""
    from rclpy.qos import qos_profile_sensor_data
    from rosutil import imu_msg
    from sensor_msgs.msg import Imu

    def make_io(peer):
        got = []
        peer.node.create_subscription(Imu, 'imu/data', lambda m: got.append(time.monotonic()),
                                      qos_profile_sensor_data)
        pub = peer.node.create_publisher(Imu, 'imu/data_raw', 100)
        make_io.pub = pub
        return got, [pub]

    def step(k):
        make_io.pub.publish(imu_msg(1000.0 + 0.005 * k, [0.0, 0.0, 0.0], [0.0, 0.0, 9.81]))

    return _run('ukf_node', exe, ['-p', 'input_reliability:=reliable'], env, timeout,
                make_io, step)


def mosaic_first_output(exe, env, timeout=180.0):
    """Start mosaic_node, feed orientation (100 Hz) and frames (10 Hz), time the first
    ``panorama`` with painted pixels."""
    from geometry_msgs.msg import QuaternionStamped
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image

    from orientrack_ros.core import panorama as P
    from orientrack_ros.core import quaternion as quat

    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    cam = P.Camera.from_hfov(160, 120, 60.0)
    scene = P.procedural_scene(512, 256, seed=3)

    def orientation(t):
        return quat.from_euler(np.array([0.0, 0.0, 0.3 * t]))

    def stamp(m, t):
        m.header.stamp.sec = int(np.floor(t))
        m.header.stamp.nanosec = int(round((t - np.floor(t)) * 1e9)) % 1_000_000_000

    def make_io(peer):
        got = []

        def on_pano(m):
            if not got and any(bytes(m.data)):
                got.append(time.monotonic())
        peer.node.create_subscription(Image, 'panorama', on_pano, latched)
        reliable = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE)
        make_io.q = peer.node.create_publisher(QuaternionStamped, 'orientation', reliable)
        make_io.img = peer.node.create_publisher(Image, 'camera/image_raw', reliable)
        return got, [make_io.q, make_io.img]

    def step(k):
        t = 100.0 + 0.01 * k
        m = QuaternionStamped()
        stamp(m, t)
        m.header.frame_id = 'odom'
        q = orientation(t)
        m.quaternion.x, m.quaternion.y, m.quaternion.z, m.quaternion.w = (float(v) for v in q)
        make_io.q.publish(m)
        if k % 10 == 5:   # a frame between two orientation samples
            tf = t - 0.005
            view = np.ascontiguousarray(P.render_view(scene, orientation(tf), cam,
                                                      supersample=1))
            img = Image()
            stamp(img, tf)
            img.header.frame_id = 'camera_optical'
            img.height, img.width, img.encoding, img.step = 120, 160, 'rgb8', 160 * 3
            img.data = view.tobytes()
            make_io.img.publish(img)

    args = ['-p', 'width:=512', '-p', 'height:=256', '-p', 'publish_rate:=5.0',
            '-p', 'image_reliability:=reliable', '-p', 'image_depth:=100',
            '-p', 'hfov_deg:=60.0']
    return _run('mosaic_node', exe, args, env, timeout, make_io, step)


PROBES = {'ukf_node': ukf_first_output, 'mosaic_node': mosaic_first_output}
