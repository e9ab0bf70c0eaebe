"""Pieces every node shares.

Drop counting with throttled logs, latency statistics, the ``main()`` shape.
"""

import collections
import math
import os
import signal
import struct
import sys
import time

import numpy as np


class DropCounter:
    """Counts dropped inputs by reason and logs each reason at most every throttle_sec."""

    def __init__(self, logger, throttle_sec=5.0):
        self.counts = collections.Counter()
        self._logger = logger
        self._throttle = throttle_sec
        self._last_log = {}

    def drop(self, reason, detail=''):
        """Count one drop of ``reason`` and warn (throttled per reason)."""
        self.counts[reason] += 1
        now = time.monotonic()
        if now - self._last_log.get(reason, -math.inf) >= self._throttle:
            self._last_log[reason] = now
            self._logger.warning(
                f'dropped input ({reason}){": " + detail if detail else ""}; '
                f'{self.counts[reason]} so far')

    def total(self):
        """All drops."""
        return sum(self.counts.values())

    def as_dict(self):
        """``{'drops.<reason>': n}``."""
        return {f'drops.{k}': v for k, v in sorted(self.counts.items())}


class LatencyStats:
    """Ring buffer of processing times (s) with percentiles."""

    def __init__(self, size=20000):
        self._buf = np.zeros(size)
        self._n = 0

    def add(self, dt):
        """Record one duration in s."""
        self._buf[self._n % self._buf.shape[0]] = dt
        self._n += 1

    def percentiles(self, ps=(50, 99, 100)):
        """Percentiles in ms over the buffer (zeros if empty)."""
        n = min(self._n, self._buf.shape[0])
        if n == 0:
            return [0.0 for _ in ps]
        return [float(v) * 1e3 for v in np.percentile(self._buf[:n], ps)]


class RateWindow:
    """Input rate over the last ``span`` seconds from counts added per batch."""

    def __init__(self, span=2.0):
        self.span = float(span)
        self._events = collections.deque()
        self._total = 0      # sum of the counts in _events: rate() costs no pass over them

    def add(self, n):
        """Record n samples received now."""
        now = time.perf_counter()
        if self.since is None:
            self.since = now
        self._events.append((now, n))
        self._total += n

    since = None   #: perf_counter() of the first sample

    def measured(self, min_seconds=0.5):
        """Return the rate over the part of the window that samples have come for.

        (``rate()`` divides by the whole span from the start on.) None before
        ``min_seconds`` of samples.
        """
        if self.since is None:
            return None
        covered = min(self.span, time.perf_counter() - self.since)
        if covered < min_seconds:
            return None
        return self.rate() * self.span / covered

    def rate(self):
        """Return the samples per second over the window."""
        now = time.perf_counter()
        ev = self._events
        while ev and now - ev[0][0] > self.span:
            self._total -= ev.popleft()[1]
        return self._total / self.span


def make_executor(context=None):
    """Make the executor nodes spin in.

    rclpy's EventsExecutor (C++ event queue) when present and not disabled with
    ``ORIENTRACK_EXECUTOR=single``: it handles each message as it comes, where the
    SingleThreadedExecutor takes one message per subscription per wait cycle and falls
    behind a 200 Hz stream when a wait cycle is slow.
    """
    import os

    from rclpy.executors import SingleThreadedExecutor
    if os.environ.get('ORIENTRACK_EXECUTOR', 'events') == 'events':
        try:
            from rclpy.experimental import EventsExecutor
            return EventsExecutor(context=context)
        except ImportError:  # older rclpy
            pass
    return SingleThreadedExecutor(context=context)


FASTDDS_PROFILE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                               'data', 'fastdds_discovery.xml')


def use_discovery_profile(environ=None):
    """Point Fast DDS at our participant profile (0.5 s announcements) unless one is set.

    Call before ``rclpy.init``. Does nothing under another RMW, when the user has a Fast
    DDS profile of their own (the two environment variables or the file Fast DDS loads
    from the working directory), or with ``ORIENTRACK_FASTDDS_PROFILE=0``. Returns
    whether it set the profile.
    """
    env = os.environ if environ is None else environ
    rmw = env.get('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp') or 'rmw_fastrtps_cpp'
    if (env.get('ORIENTRACK_FASTDDS_PROFILE', '1') == '0'
            or not rmw.startswith('rmw_fastrtps')
            or env.get('FASTRTPS_DEFAULT_PROFILES_FILE')
            or env.get('FASTDDS_DEFAULT_PROFILES_FILE')
            or os.path.exists('DEFAULT_FASTRTPS_PROFILES.xml')
            or not os.path.isfile(FASTDDS_PROFILE)):
        return False
    env['FASTRTPS_DEFAULT_PROFILES_FILE'] = FASTDDS_PROFILE
    return True


def run_node(node_cls, args=None):
    """Init rclpy, spin one node, shut down cleanly on SIGINT/SIGTERM; return exit code."""
    import rclpy
    from rclpy.exceptions import (InvalidParameterTypeException, ParameterException,
                                  ParameterUninitializedException)
    from rclpy.executors import ExternalShutdownException
    use_discovery_profile()
    try:
        rclpy.init(args=args if args is not None else sys.argv)
    except Exception as e:  # RCLError for unparsable --ros-args: one line, no traceback
        name = getattr(node_cls, 'NODE_NAME', node_cls.__name__)
        print(f'[ERROR] [{name}]: bad command line: {" ".join(str(e).split())}',
              file=sys.stderr, flush=True)
        return 2
    # SIGTERM behaves like SIGINT: a clean shutdown
    signal.signal(signal.SIGTERM, lambda *_: rclpy.try_shutdown())
    node = None
    code = 0
    try:
        node = node_cls()
        # spin with a timeout: a Python signal handler (SIGTERM) runs only when the
        # main thread is back in Python, so never block in the wait forever
        executor = make_executor()
        executor.add_node(node)
        while rclpy.ok():
            try:
                executor.spin_once(timeout_sec=0.25)
            except Exception:
                if rclpy.ok():
                    raise
                break   # a callback raced the shutdown (publisher's context is gone)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ParameterException, ParameterUninitializedException,
            InvalidParameterTypeException) as e:
        # a bad --ros-args -p value: one clear line (rclpy says which and why)
        name = getattr(node_cls, 'NODE_NAME', node_cls.__name__)
        print(f'[ERROR] [{name}]: bad parameter: {e}', file=sys.stderr, flush=True)
        code = 2
    except SystemExit as e:
        # a start-up error: one clear line, no traceback
        if isinstance(e.code, str):
            name = getattr(node_cls, 'NODE_NAME', node_cls.__name__)
            print(f'[ERROR] [{name}]: {e.code}', file=sys.stderr, flush=True)
        code = e.code if isinstance(e.code, int) else 1
    finally:
        if node is not None:
            try:
                node.on_shutdown()
            except AttributeError:
                pass
            node.destroy_node()
        rclpy.try_shutdown()
    code = getattr(node, 'exit_code', code) or code
    if node is not None and getattr(node, 'workers_alive', lambda: False)():
        # a worker thread is still in a compiled kernel (a long paint or render): finalising
        # the interpreter under it aborts the process ('terminate called without an active
        # exception'); everything is saved and shut down, so leave at once
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


def steady_timer(node, period, callback):
    """Create a timer on the steady clock.

    It keeps firing with use_sim_time when /clock stops (paused or finished replay),
    which diagnostics and periodic outputs need.
    """
    from rclpy.clock import Clock, ClockType
    return node.create_timer(period, callback, clock=Clock(clock_type=ClockType.STEADY_TIME))


def stamp_key(msg):
    """Return a message's header stamp in integer nanoseconds (a message or its CDR)."""
    if isinstance(msg, (bytes, bytearray, memoryview)):
        sec, nsec = struct.unpack_from('<iI' if msg[1] == 1 else '>iI', msg, 4)
    else:
        sec, nsec = msg.header.stamp.sec, msg.header.stamp.nanosec
    return sec * 1_000_000_000 + nsec


class _Overlap:
    """The duplicates two subscriptions to one topic deliver while both are live.

    Each stamp is passed on from whichever subscription brings it first; the copy from
    the other is dropped (a stamp seen twice on the same subscription is the publisher's,
    passed on for the node to judge). Bounded memory; thread-safe.
    """

    def __init__(self, max_len=20000):
        import threading
        self._seen = collections.OrderedDict()
        self._max = int(max_len)
        self._lock = threading.Lock()
        self.duplicates = 0      #: copies dropped

    def first(self, source, key):
        """Tell whether ``key`` is new (False: the second copy, from the other source)."""
        with self._lock:
            was = self._seen.pop(key, None)
            if was is not None and was != source:
                self.duplicates += 1
                return False
            self._seen[key] = source
            while len(self._seen) > self._max:
                self._seen.popitem(last=False)
            return True


class AdaptiveSubscription:
    """A subscription whose reliability follows the publishers ('auto') or is fixed.

    With 'auto' it starts best effort, which accepts any publisher (REP-2003), and
    switches to reliable once every publisher on the topic offers reliable: large
    messages (images) and kHz streams then stop being lost in transport. If a
    best-effort publisher joins, it switches back. 'reliable' and 'best_effort' fix it.

    A switch loses nothing: the new subscription is created beside the old one, both
    deliver until the new one has matched every publisher and ``overlap`` s more have
    passed, and the copies a message then arrives in are passed on once (by header
    stamp, :class:`_Overlap`); then the old one is destroyed, and one check period later
    (its last copies' twins taken) the de-duplication ends.

    With ``depth_for`` (a callable: the queue depth the input now needs, e.g. its rate
    times the seconds the queue should hold) the subscription is re-created the same
    way, deeper, whenever that exceeds its depth by a quarter (any mode; never
    shallower, at most ``max_depth``).
    """

    MODES = ('auto', 'reliable', 'best_effort')

    def __init__(self, node, msg_type, topic, callback, depth, mode='auto', period=0.25,
                 raw=False, hidden=False, overlap=1.0, max_overlap=10.0, depth_for=None,
                 max_depth=10000):
        """Subscribe; ``hidden``: keep the subscription out of the executors.

        A hidden subscription is the node's (its graph entry, QoS events), but no executor
        waits on it or calls ``callback``: the node takes its messages itself, e.g. with
        :class:`InputThread` (which takes from :attr:`subs`). Destroy it with :meth:`destroy`.
        """
        from . import qos
        if mode not in self.MODES:
            raise SystemExit(f'reliability must be one of {self.MODES}, got {mode!r}')
        self._node, self._type, self._topic, self._cb = node, msg_type, topic, callback
        self._depth, self.mode, self._raw, self.hidden = depth, mode, raw, hidden
        self._qos = qos
        self._overlap_s, self._max_overlap_s = float(overlap), float(max_overlap)
        self._depth_for, self._max_depth = depth_for, max(int(max_depth), int(depth))
        # whether two subscriptions can ever be live (a switch or a resize)
        self._switching = mode == 'auto' or depth_for is not None
        self.resizes = 0        #: re-creations for a deeper queue so far
        self.current = 'best_effort' if mode == 'auto' else mode
        self.overlap = None     #: the de-duplication while two subscriptions are live
        self._old = None        # the subscription being replaced
        self._switch_t = self._matched_t = None
        self._duplicates = 0    # copies dropped by the switches already finished
        self.switches = 0       #: reliability switches so far
        self.sub = self._create(self.current, 0)
        #: the live subscriptions, the old one (while a switch overlaps) first
        self.subs = (self.sub,)
        self.topic_name = self.sub.topic_name
        if self._switching:
            self._timer = steady_timer(node, period, self._check)

    @property
    def depth(self):
        """The queue depth of the newest subscription."""
        return self._depth

    @property
    def duplicates(self):
        """Copies dropped over every switch so far (the one under way included)."""
        ov = self.overlap
        return self._duplicates + (ov.duplicates if ov is not None else 0)

    def _create(self, reliability, source):
        def deduplicated(msg, _cb=self._cb, _source=source):
            ov = self.overlap
            if ov is None or ov.first(_source, stamp_key(msg)):
                _cb(msg)
        # only a switching one ever has two subscriptions; a hidden one's taker
        # de-duplicates itself
        cb = deduplicated if self._switching and not self.hidden else self._cb
        sub = self._node.create_subscription(self._type, self._topic, cb,
                                             self._qos.sensor_input(reliability, self._depth),
                                             raw=self._raw)
        sub.orientrack_source = source   # which copy of a message it brings (_Overlap)
        if self.hidden:   # before any executor sees it (they look when they next wait)
            self._node._subscriptions.remove(sub)
        return sub

    def _destroy(self, sub):
        if self.hidden:   # the node destroys it with its QoS event handlers
            self._node._subscriptions.append(sub)
        self._node.destroy_subscription(sub)

    def destroy(self):
        """Destroy the subscription(s) (a reader still inside its handle finishes first)."""
        if self._switching:
            self._node.destroy_timer(self._timer)
        for sub in self.subs:
            self._destroy(sub)
        self.subs = ()

    def describe(self):
        """Describe the current QoS for logs."""
        return (f'{self._qos.describe(self._qos.sensor_input(self.current, self._depth))}'
                f'{", auto" if self.mode == "auto" else ""}')

    def _check(self):
        from rclpy.qos import ReliabilityPolicy
        infos = self._node.get_publishers_info_by_topic(self.topic_name)
        if self._switch_t is not None:
            self._finish_switch(len(infos))
            return
        want, why = self.current, None
        if self.mode == 'auto' and infos:
            want = ('reliable' if all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE
                                      for i in infos) else 'best_effort')
            if want != self.current:
                self.switches += 1
                why = f'publishers offer {want.replace("_", " ")}'
        depth = self._depth
        if self._depth_for is not None:
            need = min(self._max_depth, int(math.ceil(self._depth_for())))
            if need > 1.25 * depth:
                depth = need
                self.resizes += 1
                why = ((why + '; ') if why else '') + f'a queue of {need} holds the input now'
        if why is None:
            return
        self.overlap = _Overlap(max_len=max(20000, 8 * depth))
        self._old, self.current, self._depth = self.sub, want, depth
        self.sub = self._create(want, self.switches + self.resizes)
        self._switch_t, self._matched_t = time.monotonic(), None
        self.subs = (self._old, self.sub)
        self._node.get_logger().info(
            f'{self.topic_name}: {why}; subscription now {self.describe()} (the old one '
            'delivers until this one has matched every publisher)')

    def _finish_switch(self, publishers):
        now = time.monotonic()
        if self._old is None:
            # the old subscription is gone; its last copies had their twins on the new
            # one taken by now: stop de-duplicating
            self._duplicates += self.overlap.duplicates
            self.overlap = self._switch_t = None
            return
        if self._matched_t is None and self.sub.get_publisher_count() >= publishers:
            self._matched_t = now
        if ((self._matched_t is None or now - self._matched_t < self._overlap_s)
                and now - self._switch_t < self._max_overlap_s):
            return
        old, self._old = self._old, None
        self.subs = (self.sub,)
        self._destroy(old)
        self._node.get_logger().info(
            f'{self.topic_name}: old subscription destroyed after {now - self._switch_t:.2f} s '
            f'of overlap ({self.overlap.duplicates} messages that came on both passed on once)')


class InputThread:
    """A thread of its own that waits on a (hidden) :class:`AdaptiveSubscription`.

    Each wake-up takes every message queued (up to four times the subscription's queue
    depth, which can grow: ``AdaptiveSubscription.depth``) and hands the list to
    ``handle(messages, t_in)`` (``t_in``: ``time.perf_counter()`` at the wake-up).
    No executor is involved: an executor handles one message per wake-up and costs
    tens of microseconds each (measured in ``benchmarks/node_rate.py``), which past
    1 kHz is most of a node's time. The node's timers and services stay in its
    executor; ``handle`` runs in this thread, so what it shares with them needs a lock.

    While the input comes faster than ``batch_above_hz`` (measured over 0.5 s), the thread
    wakes at most once per ``batch_wait`` s: past a few kHz every wake-up (the wait set, the
    GIL, a numpy call per batch) costs more than the samples, and taking them a few at a
    time cuts the CPU per sample by a third (``benchmarks/node_rate.py --rate 5000``) for
    at most ``batch_wait`` more latency. It never waits so long that more than a quarter of
    the reader queue would fill meanwhile.
    """

    def __init__(self, node, adaptive, msg_type, handle, name='input', batch_wait=0.0,
                 batch_above_hz=0.0):
        import threading
        self._node, self._adaptive, self._type = node, adaptive, msg_type
        self._handle = handle
        self._batch_wait, self._batch_above = float(batch_wait), float(batch_above_hz)
        # half a second: a driver catching up after a stall (a burst of samples at 1 kHz)
        # is not taken for fast input
        self._window = RateWindow(span=0.5)
        self.rate = 0.0      #: input rate (messages/s) over the last 0.5 s, at the last wake-up
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    @property
    def batching(self):
        """Whether the thread now waits ``batch_wait`` between wake-ups (fast input)."""
        return self._batch_wait > 0.0 and self.rate > self._batch_above

    def start(self):
        """Start waiting."""
        self._thread.start()

    def stop(self, timeout=5.0):
        """Stop and join (the wait times out every 0.1 s)."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout)

    def _merge(self, batch, spans):
        """One copy of each message of a switch's two subscriptions, in stamp order.

        ``spans``: (subscription, end index in ``batch``) in the order they were taken.
        """
        ov = self._adaptive.overlap
        keep, begin = [], 0
        for sub, end in spans:
            if ov is None:    # the switch finished meanwhile: only the newest one counts
                if sub is self._adaptive.sub:
                    keep.extend((stamp_key(m), m) for m in batch[begin:end])
            else:
                src = sub.orientrack_source
                keep.extend((k, m) for k, m in ((stamp_key(m), m) for m in batch[begin:end])
                            if ov.first(src, k))
            begin = end
        keep.sort(key=lambda km: km[0])
        return [m for _, m in keep]

    def _take(self, ws, ws_subs, subs):
        """Wait (at most 0.1 s) on ``subs``; take what is queued (their handles are held)."""
        if ws_subs is not subs:
            from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
            ws = _rclpy.WaitSet(len(subs), 0, 0, 0, 0, 0, self._node.context.handle)
            ws_subs = subs
        ws.clear_entities()
        for sub in subs:
            ws.add_subscription(sub.handle)
        ws.wait(100_000_000)
        t_in = time.perf_counter()
        msg_type, limit = self._type, 4 * self._adaptive.depth
        batch, spans = [], []
        for sub in subs:
            take = sub.handle.take_message
            while len(batch) < limit:
                got = take(msg_type, True)
                if got is None:
                    break
                batch.append(got[0])
            spans.append((sub, len(batch)))
        return ws, ws_subs, batch, spans, t_in

    def _run(self):
        ctx = self._node.context
        ws, ws_subs = None, None
        stop = self._stop
        while not stop.is_set():
            subs = self._adaptive.subs     # two while the reliability switches
            try:
                # plain with-statements (an ExitStack cost ~5 % of the thread at 1 kHz)
                if len(subs) == 1:
                    with ctx.handle, subs[0].handle:
                        ws, ws_subs, batch, spans, t_in = self._take(ws, ws_subs, subs)
                else:
                    with ctx.handle, subs[0].handle, subs[1].handle:
                        ws, ws_subs, batch, spans, t_in = self._take(ws, ws_subs, subs)
            except Exception:  # noqa: BLE001 - the subscription or context is gone
                if not ctx.ok() or stop.is_set():
                    return
                time.sleep(0.01)   # a subscription being replaced: take the new one
                continue
            if batch and (len(subs) > 1 or self._adaptive.overlap is not None):
                batch = self._merge(batch, spans)
            if batch:
                self._window.add(len(batch))
                self.rate = self._window.rate()
                try:
                    self._handle(batch, t_in)
                except Exception as e:  # noqa: BLE001 - keep taking input; say why
                    if not ctx.ok() or stop.is_set():
                        return
                    self._node.get_logger().error(
                        f'input handler failed: {type(e).__name__}: {e}',
                        throttle_duration_sec=5.0)
                if self.batching:
                    # the samples of the next wait fill at most a quarter of the queue
                    wait = min(self._batch_wait, 0.25 * self._adaptive.depth / self.rate)
                    rest = wait - (time.perf_counter() - t_in)
                    if rest > 0.0:
                        stop.wait(rest)


def on_time_jump_back(node, threshold, callback):
    """Call ``callback(seconds)`` when the node's ROS clock jumps back past ``threshold``.

    That is a looping bag on ``use_sim_time``. Returns the handle to keep. Only ROS
    time can jump; with the system clock this never fires. The callback runs in the
    executor (the /clock subscription) and must be quick.
    """
    from rclpy.clock import JumpThreshold
    from rclpy.duration import Duration

    def post(jump):
        dt = jump.delta.nanoseconds * 1e-9
        if dt < 0:
            callback(-dt)
    return node.get_clock().create_jump_callback(
        JumpThreshold(min_forward=None, min_backward=Duration(nanoseconds=-int(threshold * 1e9)),
                      on_clock_change=False), post_callback=post)
