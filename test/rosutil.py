"""Helpers for tests that run nodes for real: processes, a test-side rclpy node."""

import os
import signal
import sys
import threading
import time

import numpy as np

from orientrack_ros.demo import Proc

VENV_BIN = os.path.dirname(sys.executable)

#: every NodeProcess started and not yet stopped (conftest stops leftovers after a test)
RUNNING = []

#: waits for a condition are this many times longer than the figure a test names: they end
#: as soon as the condition holds, so a fast machine loses nothing, and a machine several
#: times slower (or loaded) still passes (ORIENTRACK_TEST_TIMEOUT_SCALE overrides)
TIMEOUT_SCALE = float(os.environ.get('ORIENTRACK_TEST_TIMEOUT_SCALE', '5'))


class NodeProcess(Proc):
    """:class:`orientrack_ros.demo.Proc`, registered so a failed test cannot leak it."""

    def __init__(self, name, args=(), log_dir=None, env=None):
        super().__init__(name, args, log_dir, env)
        RUNNING.append(self)

    def stop(self, sig=signal.SIGINT, timeout=10.0):
        """Stop as :meth:`Proc.stop` and forget the process."""
        code = super().stop(sig, timeout)
        if self in RUNNING:
            RUNNING.remove(self)
        return code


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
        """Poll ``predicate`` until true (at most ``timeout`` x TIMEOUT_SCALE s); return it."""
        end = time.time() + timeout * TIMEOUT_SCALE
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
