"""recorder: write the topics the graph publishes into a rosbag2 bag (rosbags).

There is no ``ros2 bag record`` here; this node is the small stand-in. It waits for each
requested topic to appear, subscribes with QoS compatible with its publishers (latched
topics are picked up late, as ``ros2 bag record`` does), records the serialized messages
untouched with their receive time and the offered QoS, and closes the bag on shutdown.
"""

import time

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from ..io.bags import BagError, BagWriter, message_class, qos_profile
from .common import DropCounter, run_node, steady_timer
from .params import declare, declare_string_list, log_effective

#: what the orientrack graph publishes
DEFAULT_TOPICS = ['/imu/data', '/orientation', '/panorama', '/panorama/coverage',
                  '/mosaic/orientation', '/diagnostics']


class Recorder(Node):
    """Records ``topics`` (default: the graph's outputs) to the bag ``output``."""

    NODE_NAME = 'recorder'

    def __init__(self, **kwargs):
        super().__init__(self.NODE_NAME, **kwargs)
        out = declare(self, 'output', '', 'bag folder to create', read_only=True)
        storage = declare(self, 'storage', 'mcap', 'mcap or sqlite3', read_only=True)
        self.topics = declare_string_list(self, 'topics', 'absolute topic names to record '
                                          f'(empty: {DEFAULT_TOPICS})') or list(DEFAULT_TOPICS)
        overwrite = declare(self, 'overwrite', False, 'replace an existing bag', read_only=True)
        if not out:
            raise SystemExit('parameter output (the bag to write) is required')
        try:
            self.writer = BagWriter(out, storage, overwrite).__enter__()
        except BagError as e:
            raise SystemExit(str(e)) from None
        self.out = out
        self.subs = {}
        self.counts = {}
        self.drops = DropCounter(self.get_logger())
        self._closed = False
        log_effective(self, ['output', 'storage', 'topics', 'overwrite'])
        steady_timer(self, 0.1, self._discover)

    def _discover(self):
        """Subscribe to each requested topic once its publishers are known."""
        for name in self.topics:
            if name in self.subs:
                continue
            infos = self.get_publishers_info_by_topic(name)
            if not infos:
                continue
            msgtype = infos[0].topic_type
            cls = message_class(msgtype)
            if cls is None:
                self.get_logger().error(f'cannot record {name}: type {msgtype} not installed')
                self.subs[name] = None
                continue
            reliable = all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE
                           for i in infos)
            latched = all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
                          for i in infos)
            prof = QoSProfile(depth=1 if latched else 1000, history=HistoryPolicy.KEEP_LAST,
                              reliability=(ReliabilityPolicy.RELIABLE if reliable
                                           else ReliabilityPolicy.BEST_EFFORT),
                              durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched
                                          else DurabilityPolicy.VOLATILE))
            self.writer.add_topic(name, msgtype, qos_profile(reliable, 1 if latched else 10,
                                                             latched))
            self.counts[name] = 0
            self.subs[name] = self.create_subscription(
                cls, name, lambda data, n=name: self._on_msg(n, data), prof, raw=True)
            self.get_logger().info(f'recording {name} [{msgtype}]')

    def _on_msg(self, name, data):
        if self._closed:
            return
        self.writer.write_raw(name, time.time_ns(), data)
        self.counts[name] += 1

    def on_shutdown(self):
        """Close the bag (renamed from its temporary name only now)."""
        if self._closed:
            return
        self._closed = True
        self.writer.__exit__(None, None, None)
        counts = ', '.join(f'{k}: {v}' for k, v in self.counts.items()) or 'nothing'
        missing = [t for t in self.topics if t not in self.subs]
        print(f'[INFO] [{self.NODE_NAME}]: wrote {self.out} ({counts})'
              f'{f"; never published: {missing}" if missing else ""}', flush=True)


def main(args=None):
    """Entry point of ``orientrack_recorder``."""
    raise SystemExit(run_node(Recorder, args))


if __name__ == '__main__':
    main()
