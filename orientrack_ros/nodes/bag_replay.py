"""bag_replay: publish a recorded bag as ``ros2 bag play`` would, built on ``rosbags``.

Reads rosbag2 folders, single ``.mcap``/``.db3`` files and ROS 1 ``.bag`` files, and
publishes every selected topic with its recorded type, original header stamps and field
values, scheduled by the recorded (receive) time divided by ``rate``.
"""

import threading
import time

from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from std_srvs.srv import Trigger

from ..io.bags import BagError, BagSource, message_class
from . import qos
from .common import DropCounter, run_node
from .params import declare, declare_string_list, log_effective, result

NS = 1_000_000_000

#: discovery has settled when what the replay sees of its subscribers stayed the same
#: this long (s); see :meth:`BagReplay._wait_for_discovery`. Longer than the 0.25 s in
#: which an ``auto`` subscription (AdaptiveSubscription) replaces itself with a reliable
#: one after it sees the publisher, so that switch happens before the first message
DISCOVERY_SETTLE = 0.6


class DiscoveryWatch:
    """Decides when discovery has settled, from snapshots of what a player sees.

    A snapshot per played topic is ``(matched, known)``: subscriptions matched with our
    publisher, and compatible subscriptions the ROS graph knows of. Discovery has settled
    when some subscriber is matched, every known one is matched, and the snapshot stayed
    the same for ``settle`` seconds. Pure logic (times are passed in) so it is testable.
    """

    def __init__(self, settle=DISCOVERY_SETTLE):
        self.settle = settle
        self._last = None
        self._since = None

    def update(self, now, snapshot):
        """Feed one snapshot ``{topic: (matched, known)}`` at time ``now``; True if settled."""
        snapshot = dict(snapshot)
        if snapshot != self._last:
            self._last, self._since = snapshot, now
            return False
        matched = sum(m for m, _ in snapshot.values())
        complete = all(m >= k for m, k in snapshot.values())
        return matched > 0 and complete and now - self._since >= self.settle


def recorded_qos(info, reliability='', depth=0):
    """Choose the QoS of a replayed topic.

    The recorded one when the recorded publishers agreed, else the ROS 1 latching
    flag, else reliable depth 10; then the overrides.
    """
    from rosbags.interfaces import QosDurability, QosReliability
    rel = ReliabilityPolicy.RELIABLE
    dur = DurabilityPolicy.VOLATILE
    d = 10
    profiles = info.qos
    if profiles and len({(p.reliability, p.durability) for p in profiles}) == 1:
        p = profiles[0]
        if p.reliability == QosReliability.BEST_EFFORT:
            rel = ReliabilityPolicy.BEST_EFFORT
        if p.durability == QosDurability.TRANSIENT_LOCAL:
            dur = DurabilityPolicy.TRANSIENT_LOCAL
        if p.depth > 0:
            d = p.depth
    elif info.latching:
        dur, d = DurabilityPolicy.TRANSIENT_LOCAL, 1
    if reliability:
        rel = (ReliabilityPolicy.BEST_EFFORT if reliability == 'best_effort'
               else ReliabilityPolicy.RELIABLE)
    if depth:
        d = depth
    return QoSProfile(depth=d, history=HistoryPolicy.KEEP_LAST, reliability=rel, durability=dur)


class BagReplay(Node):
    """Bag player node.

    Parameters: ``bag`` (path), ``rate`` (dynamic), ``loop``, ``start_offset``,
    ``duration``, ``delay``, ``start_paused``, ``topics``, ``exclude_topics``,
    ``clock``/``clock_rate``, ``qos_reliability``/``qos_depth`` overrides,
    ``wait_for_subscribers``/``wait_timeout``, ``wait_for_discovery``. Services
    ``~/pause``, ``~/resume``,
    ``~/toggle_paused``, ``~/is_paused``, ``~/play_next`` (std_srvs/Trigger).
    """

    NODE_NAME = 'bag_replay'

    def __init__(self, on_finished=None, **kwargs):
        super().__init__(self.NODE_NAME, **kwargs)
        path = declare(self, 'bag', '', 'bag to play: rosbag2 folder, .mcap, .db3 or ROS 1 '
                       '.bag', read_only=True)
        self.rate = declare(self, 'rate', 1.0, 'playback rate factor (dynamic)', 0.01, 1000.0)
        self.loop = declare(self, 'loop', False, 'play again from the start at the end')
        offset = declare(self, 'start_offset', 0.0, 'skip this much of the bag, s', 0.0, 1e9,
                         read_only=True)
        duration = declare(self, 'duration', 0.0, 'play at most this much, s (0: all)',
                           0.0, 1e9, read_only=True)
        self.delay = declare(self, 'delay', 0.0, 'wait this long before playing, s', 0.0,
                             3600.0, read_only=True)
        paused = declare(self, 'start_paused', False, 'start paused (see ~/resume, '
                         '~/play_next)', read_only=True)
        topics = declare_string_list(self, 'topics', 'topics to play (empty: all)')
        exclude = declare_string_list(self, 'exclude_topics', 'topics not to play')
        self.clock_on = declare(self, 'clock', True, 'publish /clock from the bag time',
                                read_only=True)
        clock_rate = declare(self, 'clock_rate', 40.0, '/clock publication rate, Hz',
                             0.1, 10000.0, read_only=True)
        rel = declare(self, 'qos_reliability', '', "override: 'reliable' or 'best_effort' "
                      "('' = recorded, else reliable)", read_only=True)
        depth = declare(self, 'qos_depth', 0, 'override of the QoS depth (0 = recorded, '
                        'else 10)', 0, 100000, read_only=True)
        self.wait_topics = declare_string_list(
            self, 'wait_for_subscribers', 'topics that must have a subscriber before playing')
        self.wait_timeout = declare(self, 'wait_timeout', 10.0, 'longest wait for those '
                                    'subscribers, s', 0.0, 3600.0, read_only=True)
        self.wait_discovery = declare(
            self, 'wait_for_discovery', 3.5, 'longest wait before playing for discovery to '
            'settle (every subscriber the graph knows matched, no change for '
            f'{DISCOVERY_SETTLE:g} s), s (0: play at once)', 0.0, 60.0, read_only=True)
        self.progress_period = declare(self, 'progress_period', 5.0, 'progress log period, s',
                                       0.1, 3600.0, read_only=True)
        if rel not in ('', 'reliable', 'best_effort'):
            raise SystemExit(f"qos_reliability must be '', 'reliable' or 'best_effort', got "
                             f'{rel!r}')
        try:
            self.bag = BagSource(path)
            self.selected = self.bag.select(topics, exclude)
        except BagError as e:
            raise SystemExit(str(e)) from None
        self.drops = DropCounter(self.get_logger())
        self.pubs = {}
        self._pub_qos = {}
        for name in self.selected:
            info = self.bag.topics[name]
            cls = message_class(info.msgtype)
            if cls is None:
                if name in topics:
                    raise SystemExit(f'cannot publish {name}: message type {info.msgtype} '
                                     f'is not installed')
                self.get_logger().error(f'skipping {name}: message type {info.msgtype} is '
                                        f'not installed ({info.count} messages)')
                self.drops.counts['unknown_type'] += info.count
                continue
            prof = recorded_qos(info, rel, depth)
            self.pubs[name] = self.create_publisher(cls, name, prof)
            self._pub_qos[name] = prof
            self.get_logger().info(f'{name} [{info.msgtype}] {info.count} messages, '
                                   f'{qos.describe(prof)}')
        if not self.pubs:
            raise SystemExit(f'nothing to play in {path!r}: no topic with an installed type')
        absent = [w for w in self.wait_topics if w not in self.pubs]
        if absent:
            self.get_logger().info(f'not waiting for subscribers on {absent}: not played')
            self.wait_topics = [w for w in self.wait_topics if w in self.pubs]
        self.pub_clock = (self.create_publisher(Clock, '/clock', qos.CLOCK)
                          if self.clock_on else None)
        self.clock_period = 1.0 / clock_rate
        self.start_ns = self.bag.start_ns + int(offset * NS)
        self.stop_ns = (self.start_ns + int(duration * NS)) if duration > 0 else None
        if self.start_ns > self.bag.end_ns:
            raise SystemExit(f'start_offset {offset} s is past the end of the bag '
                             f'({self.bag.duration:.3f} s)')
        self.published = {n: 0 for n in self.pubs}
        self.loops = 0
        self._cond = threading.Condition()
        self._paused = paused
        self._play_next = 0
        self._stopping = False
        self._anchor_wall = time.monotonic()
        self._anchor_bag = self.start_ns
        self._paused_at = self.start_ns
        self._last_clock = -1.0
        self._on_finished = on_finished
        self.add_on_set_parameters_callback(lambda ps: result(True))
        self.add_post_set_parameters_callback(self._apply_params)
        for srv, cb in (('~/pause', self._srv_pause), ('~/resume', self._srv_resume),
                        ('~/toggle_paused', self._srv_toggle), ('~/is_paused', self._srv_is),
                        ('~/play_next', self._srv_next)):
            self.create_service(Trigger, srv, cb)
        log_effective(self, ['bag', 'rate', 'loop', 'start_offset', 'duration', 'delay',
                             'start_paused', 'topics', 'exclude_topics', 'clock',
                             'clock_rate', 'qos_reliability', 'qos_depth', 'wait_for_discovery'])
        self.get_logger().info(
            f'{self.bag.kind} bag {path!r}: {self.bag.duration:.3f} s, playing '
            f'{len(self.pubs)} topic(s){" (paused)" if paused else ""}')
        self._thread = threading.Thread(target=self._run, name='playback', daemon=True)
        self._thread.start()

    # timing ---------------------------------------------------------------------
    def bag_now(self):
        """Return the current playback time in bag ns."""
        if self._paused:
            return self._paused_at
        return self._anchor_bag + int((time.monotonic() - self._anchor_wall) * self.rate * NS)

    def _reanchor(self, bag_ns):
        self._anchor_bag = bag_ns
        self._anchor_wall = time.monotonic()

    def _apply_params(self, params):
        with self._cond:
            for p in params:
                if p.name == 'rate':
                    now = self.bag_now()
                    self.rate = p.value
                    self._reanchor(now)
                    self.get_logger().info(f'rate set to {p.value:g}')
                elif p.name == 'loop':
                    self.loop = p.value
            self._cond.notify_all()

    def _publish_clock(self, force=False):
        if self.pub_clock is None:
            return
        now = time.monotonic()
        if force or now - self._last_clock >= self.clock_period:
            self._last_clock = now
            t = self.bag_now()
            msg = Clock()
            msg.clock.sec, msg.clock.nanosec = divmod(t, NS)
            self.pub_clock.publish(msg)

    def _wait_until(self, t_ns):
        """Sleep until bag time t_ns is due; False if stopping. Publishes /clock."""
        with self._cond:
            while True:
                if self._stopping:
                    return False
                if self._paused:
                    if self._play_next > 0:
                        self._play_next -= 1
                        self._paused_at = t_ns
                        return True
                    self._publish_clock()
                    self._cond.wait(self.clock_period)
                    continue
                due = self._anchor_wall + (t_ns - self._anchor_bag) / (self.rate * NS)
                now = time.monotonic()
                if now >= due:
                    return True
                self._publish_clock()
                self._cond.wait(min(due - now, self.clock_period))

    # playback thread ------------------------------------------------------------
    def _run(self):
        try:
            self._wait_for_subscribers()
            self._wait_for_discovery()
            if self.delay > 0:
                time.sleep(self.delay)
            while True:
                done = self._play_once()
                if not done or not self.loop or self._stopping:
                    break
                self.loops += 1
                jump = (self.bag_now() - self.start_ns) * 1e-9
                self.get_logger().warning(
                    f'loop {self.loops}: restarting at bag time {self.start_ns * 1e-9:.3f} s; '
                    f'time jumps back by {jump:.3f} s')
            if done and not self._stopping:
                self._finish()
        except BagError as e:
            self.get_logger().error(str(e))
            self.exit_code = 1
            self._shutdown()
        except Exception as e:  # never die silently in the background
            if self._stopping or not self.context.ok():
                return      # SIGINT/SIGTERM shut the context down under a publish
            self.get_logger().error(f'playback failed: {type(e).__name__}: {e}')
            self.exit_code = 1
            self._shutdown()

    def _wait_for_subscribers(self):
        if not self.wait_topics:
            return
        end = time.monotonic() + self.wait_timeout
        while time.monotonic() < end and not self._stopping:
            if all(self.pubs[w].get_subscription_count() > 0 for w in self.wait_topics):
                return      # _wait_for_discovery lets the rest of discovery settle
            self._reanchor(self.start_ns)   # /clock holds the start while waiting
            self._publish_clock()
            time.sleep(0.02)
        self.get_logger().warning(f'no subscriber on {self.wait_topics} after '
                                  f'{self.wait_timeout:g} s: playing anyway')

    def _discovery_snapshot(self):
        """``{topic: (matched, known)}`` for every publisher (see DiscoveryWatch)."""
        from rclpy.qos import QoSCompatibility, qos_check_compatible
        pubs = dict(self.pubs)
        if self.pub_clock is not None:
            pubs['/clock'] = self.pub_clock
        out = {}
        for name, pub in pubs.items():
            mine = self._pub_qos.get(name, qos.CLOCK)
            known = sum(1 for i in self.get_subscriptions_info_by_topic(name)
                        if qos_check_compatible(mine, i.qos_profile)[0]
                        != QoSCompatibility.ERROR)
            out[name] = (pub.get_subscription_count(), known)
        return out

    def _wait_for_discovery(self):
        """Wait (at most ``wait_for_discovery`` s) until discovery has settled.

        Publishing at once loses the first messages to subscribers that exist already:
        DDS matches them with a new publisher only some time after it appears (on a
        loaded machine, over 0.5 s), and a volatile publisher's messages before that are
        gone. Waiting for the matched count to equal what the graph knows and stay
        unchanged also gives the subscriber's side time to match us (a reliable reader
        then fetches what it missed from the publisher's history; a best-effort one
        cannot). With no subscriber at all it waits the whole bound.
        """
        if self.wait_discovery <= 0:
            return
        t0 = time.monotonic()
        end = t0 + self.wait_discovery
        watch = DiscoveryWatch()
        snap = {}
        while not self._stopping:
            now = time.monotonic()
            snap = self._discovery_snapshot()
            if watch.update(now, snap):
                self.get_logger().info(
                    f'discovery settled after {now - t0:.2f} s: '
                    f'{self._describe_matches(snap)}')
                return
            if now >= end:
                break
            self._reanchor(self.start_ns)   # /clock holds the start while waiting
            self._publish_clock()
            time.sleep(0.02)
        if not self._stopping:
            self.get_logger().info(f'playing after waiting {self.wait_discovery:g} s for '
                                   f'discovery: {self._describe_matches(snap)}')

    @staticmethod
    def _describe_matches(snap):
        subs = {n: m for n, (m, _k) in snap.items() if m}
        if not subs:
            return 'no subscriber'
        return ', '.join(f'{n}: {m} subscriber{"s" if m > 1 else ""}'
                         for n, m in subs.items())

    def _play_once(self):
        with self._cond:
            self._reanchor(self.start_ns)
            self._paused_at = self.start_ns
        self._publish_clock(force=True)
        last_log = time.monotonic()
        for topic, typ, t, data, err in self.bag.messages(list(self.pubs), self.start_ns,
                                                          self.stop_ns):
            if data is None:
                self.drops.drop('undeserializable', f'{typ} on {topic}: {err}')
                continue
            if not self._wait_until(t):
                return False
            self.pubs[topic].publish(data)
            self.published[topic] += 1
            if time.monotonic() - last_log >= self.progress_period:
                last_log = time.monotonic()
                self._log_progress(t)
        return True

    def _log_progress(self, t_ns):
        span = ((self.stop_ns or self.bag.end_ns) - self.start_ns) or 1
        frac = (t_ns - self.start_ns) / span
        self.get_logger().info(
            f'bag time {(t_ns - self.bag.start_ns) * 1e-9:.1f} s ({100 * frac:.0f} %), '
            f'{sum(self.published.values())} messages published, rate {self.rate:g}'
            f'{", paused" if self._paused else ""}')

    def _finish(self):
        for p in self.pubs.values():
            p.wait_for_all_acked(Duration(seconds=2.0))   # reliable subscribers got all
        counts = ', '.join(f'{n}: {c}' for n, c in self.published.items())
        dropped = self.drops.total()
        self.get_logger().info(f'finished: {sum(self.published.values())} messages ({counts})'
                               f'{f", {dropped} skipped" if dropped else ""}')
        self.exit_code = 0
        if self._on_finished is not None:
            self._on_finished(self)
        else:
            self._shutdown()

    def _shutdown(self):
        import rclpy
        rclpy.try_shutdown(context=self.context)

    # services -------------------------------------------------------------------
    def _set_paused(self, paused):
        with self._cond:
            if paused and not self._paused:
                self._paused_at = self.bag_now()
                self._paused = True
            elif not paused and self._paused:
                self._reanchor(self._paused_at)
                self._paused = False
            self._cond.notify_all()
        self.get_logger().info('paused' if paused else 'resumed')

    def _srv_pause(self, req, resp):
        self._set_paused(True)
        resp.success, resp.message = True, 'paused'
        return resp

    def _srv_resume(self, req, resp):
        self._set_paused(False)
        resp.success, resp.message = True, 'resumed'
        return resp

    def _srv_toggle(self, req, resp):
        self._set_paused(not self._paused)
        resp.success, resp.message = True, 'paused' if self._paused else 'resumed'
        return resp

    def _srv_is(self, req, resp):
        resp.success, resp.message = self._paused, 'paused' if self._paused else 'playing'
        return resp

    def _srv_next(self, req, resp):
        if not self._paused:
            resp.success, resp.message = False, 'play_next works only while paused'
            return resp
        before = sum(self.published.values())
        with self._cond:
            self._play_next += 1
            self._cond.notify_all()
        end = time.monotonic() + 2.0
        while sum(self.published.values()) == before and time.monotonic() < end:
            time.sleep(0.002)
        resp.success = sum(self.published.values()) > before
        resp.message = 'published one message' if resp.success else 'no message left'
        return resp

    def on_shutdown(self):
        """Stop the playback thread and close the bag."""
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        self._thread.join(2.0)
        self.bag.close()


def main(args=None):
    """Entry point of ``bag_replay``."""
    raise SystemExit(run_node(BagReplay, args))


if __name__ == '__main__':
    main()
