"""Helpers for tests that run nodes for real: processes, a test-side rclpy node."""

import os
import shutil
import signal
import subprocess
import sys
import threading
import time

import numpy as np

VENV_BIN = os.path.dirname(sys.executable)


def executable(name):
    """Path of an installed console script (the venv's bin, else PATH)."""
    p = os.path.join(VENV_BIN, name)
    if os.path.exists(p):
        return p
    found = shutil.which(name)
    if not found:
        raise RuntimeError(f'{name} is not installed: run make install')
    return found


#: every NodeProcess started and not yet stopped (conftest stops leftovers after a test)
RUNNING = []


class NodeProcess:
    """A node in its own process group; stopped with SIGINT, output kept in a file."""

    def __init__(self, name, args=(), log_dir=None):
        import tempfile
        self.log_path = os.path.join(log_dir or tempfile.mkdtemp(), f'{name}.log')
        self._log = open(self.log_path, 'w')
        self.proc = subprocess.Popen([executable(name), *args], stdout=self._log,
                                     stderr=subprocess.STDOUT, start_new_session=True,
                                     env=dict(os.environ))
        RUNNING.append(self)

    def output(self):
        """All output so far."""
        if not self._log.closed:
            self._log.flush()
        with open(self.log_path) as f:
            return f.read()

    def wait_for_output(self, text, timeout=20.0):
        """Wait until ``text`` appears in the output; return True if it did."""
        end = time.time() + timeout
        while time.time() < end:
            if text in self.output():
                return True
            if self.proc.poll() is not None:
                return text in self.output()
            time.sleep(0.05)
        return False

    def alive(self):
        """True while the process runs."""
        return self.proc.poll() is None

    def stop(self, sig=signal.SIGINT, timeout=10.0):
        """Send ``sig`` to the process group and wait; return the exit code."""
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                pass
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        self._log.close()
        if self in RUNNING:
            RUNNING.remove(self)
        return self.proc.returncode


class Spinner:
    """A test-side rclpy node spun in a background thread."""

    def __init__(self, name='test_peer'):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        self.rclpy = rclpy
        self.context = rclpy.context.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._stop = False
        self._thread.start()

    def _spin(self):
        while not self._stop and self.context.ok():
            self.executor.spin_once(timeout_sec=0.05)

    def collect(self, msg_type, topic, qos=10):
        """Subscribe and return the list that fills with received messages."""
        out = []
        self.node.create_subscription(msg_type, topic, out.append, qos)
        return out

    def wait_for(self, predicate, timeout=20.0):
        """Poll ``predicate`` until true; return its last value."""
        end = time.time() + timeout
        while time.time() < end:
            v = predicate()
            if v:
                return v
            time.sleep(0.02)
        return predicate()

    def wait_for_subscriber(self, pub, timeout=20.0):
        """Wait until ``pub`` has a subscriber."""
        return self.wait_for(lambda: pub.get_subscription_count() > 0, timeout)

    def close(self):
        """Stop spinning and shut down."""
        self._stop = True
        self._thread.join(2.0)
        self.executor.shutdown()
        self.node.destroy_node()
        self.rclpy.try_shutdown(context=self.context)


def imu_msg(t, gyro, accel, frame_id='imu_link'):
    """sensor_msgs/Imu with the given stamp (s), gyro and accel."""
    from sensor_msgs.msg import Imu
    m = Imu()
    sec = int(np.floor(t))
    m.header.stamp.sec = sec
    m.header.stamp.nanosec = int(round((t - sec) * 1e9)) % 1_000_000_000
    m.header.frame_id = frame_id
    m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z = (float(v) for v in gyro)
    m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z = (
        float(v) for v in accel)
    return m


def stamp_of(msg):
    """header.stamp in s."""
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


def diagnostics_values(diag_msgs, name_part):
    """The key/value dict of the newest DiagnosticStatus whose name contains name_part."""
    for arr in reversed(diag_msgs):
        for st in arr.status:
            if name_part in st.name:
                return {kv.key: kv.value for kv in st.values}
    return {}
