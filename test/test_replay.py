"""bag_replay in its own process; a subscriber in the test process checks what arrives."""

import os
import signal
import time

import numpy as np
import pytest
from conftest import DATA
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rosgraph_msgs.msg import Clock
from rosutil import NodeProcess, Spinner, stamp_of
from sensor_msgs.msg import CameraInfo, Image, Imu
from std_srvs.srv import Trigger

from orientrack_ros.io import importers
from orientrack_ros.io.bags import BagSource, convert_bag, stamp_seconds
from orientrack_ros.io.synth import SynthConfig

ROS1_BAG = os.path.join(DATA, 'bags', 'robot_localization_test2.bag')
need_ros1 = pytest.mark.skipif(not os.path.isfile(ROS1_BAG), reason=f'{ROS1_BAG} not present')
DEEP = QoSProfile(depth=10000, reliability=ReliabilityPolicy.RELIABLE)


@pytest.fixture(scope='module')
def bags(tmp_path_factory):
    if not os.path.isfile(ROS1_BAG):
        pytest.skip(f'{ROS1_BAG} not present')
    d = tmp_path_factory.mktemp('bags')
    out = {'ros1': ROS1_BAG}
    for storage in ('mcap', 'sqlite3'):
        out[storage] = str(d / f'rl_{storage}')
        convert_bag(ROS1_BAG, out[storage], storage)
    with BagSource(ROS1_BAG) as b:
        out['imu'] = [(stamp_seconds(m), m.angular_velocity.x, m.angular_velocity.y,
                       m.angular_velocity.z, m.linear_acceleration.x, m.orientation.w,
                       m.header.frame_id) for _, m in b.read_topic('/imu/data')]
    return out


@pytest.fixture
def peer():
    p = Spinner()
    yield p
    p.close()


def replay(tmp_path, bag, *params, wait=('/imu/data',)):
    args = ['--ros-args', '-p', f'bag:={bag}', '-p', 'progress_period:=1.0']
    if wait:
        args += ['-p', 'wait_for_subscribers:=[' + ', '.join(f"'{w}'" for w in wait) + ']']
    for p in params:
        args += ['-p', p]
    return NodeProcess('bag_replay', args, log_dir=str(tmp_path))


def as_tuple(m):
    return (stamp_of(m), m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z,
            m.linear_acceleration.x, m.orientation.w, m.header.frame_id)


@need_ros1
@pytest.mark.parametrize('kind', ['ros1', 'mcap', 'sqlite3'])
def test_every_imu_message_arrives_in_order_unchanged(tmp_path, bags, peer, kind):
    got = peer.collect(Imu, '/imu/data', DEEP)
    node = replay(tmp_path, bags[kind], 'rate:=12.0', "topics:=['/imu/data']")
    assert node.proc.wait(40) == 0, node.output()
    assert peer.wait_for(lambda: len(got) >= len(bags['imu']), 60)
    assert [as_tuple(m) for m in got] == bags['imu']
    out = node.output()
    assert 'finished: 3061 messages' in out and 'Traceback' not in out


@need_ros1
def test_rate_two_takes_half_the_wall_time(tmp_path, bags, peer):
    spans = {}
    for rate in (1.0, 2.0):
        got = []
        sub = peer.node.create_subscription(Imu, '/imu/data',
                                            lambda m, g=got: g.append(time.monotonic()), DEEP)
        node = replay(tmp_path, bags['mcap'], f'rate:={rate}', 'duration:=4.0',
                      "topics:=['/imu/data']")
        assert node.proc.wait(30) == 0, node.output()
        peer.wait_for(lambda: len(got) >= 200, 3)
        peer.node.destroy_subscription(sub)
        spans[rate] = got[-1] - got[0]
        assert len(got) == 200, len(got)   # 4 s at 50 Hz
    ratio = spans[2.0] / spans[1.0]
    assert 0.45 <= ratio <= 0.55, spans


@need_ros1
def test_loop_restarts_time_and_says_so(tmp_path, bags, peer):
    got = peer.collect(Imu, '/imu/data', DEEP)
    clock = peer.collect(Clock, '/clock', qos_profile_sensor_data)   # /clock is best effort
    node = replay(tmp_path, bags['sqlite3'], 'loop:=true', 'duration:=1.0', 'rate:=2.0')
    assert node.wait_for_output('loop 2', 20), node.output()
    assert node.stop() == 0
    stamps = np.array([stamp_of(m) for m in got])
    back = np.nonzero(np.diff(stamps) < 0)[0]
    assert len(back) >= 2                                  # time went back at each loop
    assert stamps[back[0] + 1] == pytest.approx(stamps[0])  # ... to the start
    assert 'time jumps back by' in node.output()
    c = [m.clock.sec + m.clock.nanosec * 1e-9 for m in clock]
    assert len(c) > 10 and min(c) >= 47.0 and max(c) <= 49.0


@need_ros1
def test_pause_play_next_resume(tmp_path, bags, peer):
    got = peer.collect(Imu, '/imu/data', DEEP)
    node = replay(tmp_path, bags['mcap'], 'start_paused:=true', "topics:=['/imu/data']",
                  wait=())
    cli = {n: peer.node.create_client(Trigger, f'/bag_replay/{n}')
           for n in ('pause', 'resume', 'play_next', 'is_paused')}

    def call(name):
        assert cli[name].wait_for_service(20), node.output()
        fut = cli[name].call_async(Trigger.Request())
        assert peer.wait_for(fut.done, 60)
        return fut.result()

    assert call('is_paused').success
    time.sleep(1.5)
    assert got == []                                       # paused: nothing published
    assert call('play_next').success
    assert peer.wait_for(lambda: len(got) == 1, 60)
    assert stamp_of(got[0]) == pytest.approx(bags['imu'][0][0])
    call('resume')
    assert peer.wait_for(lambda: len(got) > 20, 60)
    call('pause')
    time.sleep(0.3)
    n = len(got)
    time.sleep(1.0)
    assert len(got) == n                                   # stopped again
    assert [as_tuple(m) for m in got] == bags['imu'][:n]   # nothing skipped
    assert node.stop(signal.SIGTERM) == 0


def test_bad_bags_exit_nonzero_with_one_line(tmp_path):
    (tmp_path / 'empty').mkdir()
    (tmp_path / 'notes.txt').write_text('x')
    cases = [("''", 'no bag given'), ('', 'bad command line'),
             (str(tmp_path / 'missing'), 'no such bag'),
             (str(tmp_path / 'empty'), 'empty folder'),
             (str(tmp_path / 'notes.txt'), 'unknown storage')]
    if os.path.isfile(ROS1_BAG):
        trunc = tmp_path / 'trunc.bag'
        trunc.write_bytes(open(ROS1_BAG, 'rb').read()[:5000])
        cases.append((str(trunc), 'cannot read bag'))
    for path, text in cases:
        node = NodeProcess('bag_replay', ['--ros-args', '-p', f'bag:={path}'],
                           log_dir=str(tmp_path))
        code = node.proc.wait(30)
        out = node.output()
        assert code != 0 and text in out and 'Traceback' not in out, out


@need_ros1
def test_unknown_topic_is_an_error(tmp_path, bags):
    node = NodeProcess('bag_replay', ['--ros-args', '-p', f'bag:={bags["mcap"]}', '-p',
                                      "topics:=['/imu/data', '/nope']"], log_dir=str(tmp_path))
    assert node.proc.wait(30) != 0
    assert "['/nope'] not in" in node.output() and 'Traceback' not in node.output()


def test_round_trip_synthetic_bag(tmp_path, peer):
    bag = tmp_path / 'synth'
    importers.write_synth(bag, SynthConfig(duration=3.0, still_time=1.0, camera_rate=10.0, seed=5))
    with BagSource(bag) as b:
        want_img = [(stamp_seconds(m), bytes(np.asarray(m.data))) for _, m in
                    b.read_topic('/camera/image_raw')]
        want_imu = [stamp_seconds(m) for _, m in b.read_topic('/imu/data_raw')]
    imgs = peer.collect(Image, '/camera/image_raw', DEEP)
    infos = peer.collect(CameraInfo, '/camera/camera_info', DEEP)
    imu = peer.collect(Imu, '/imu/data_raw', DEEP)
    node = replay(tmp_path, bag, 'rate:=4.0', wait=('/imu/data_raw', '/camera/image_raw',
                                                    '/camera/camera_info'))
    assert node.proc.wait(30) == 0, node.output()
    assert peer.wait_for(lambda: len(imgs) == len(want_img) and len(imu) == len(want_imu), 60)
    assert [(stamp_of(m), bytes(m.data)) for m in imgs] == want_img
    assert [stamp_of(m) for m in imu] == want_imu
    assert len(infos) == len(want_img) and infos[0].k[2] == pytest.approx(159.5)
    assert imgs[0].header.frame_id == 'camera_optical' and imgs[0].encoding == 'rgb8'


def test_discovery_watch_settles_only_when_everything_known_is_matched():
    from orientrack_ros.nodes.bag_replay import DiscoveryWatch
    w = DiscoveryWatch(settle=0.25)
    assert not w.update(0.0, {'/a': (0, 0)})
    assert not w.update(1.0, {'/a': (0, 0)})          # nobody seen: never settled
    assert not w.update(1.1, {'/a': (0, 1)})          # graph knows one, not matched yet
    assert not w.update(1.5, {'/a': (0, 1)})
    assert not w.update(1.6, {'/a': (1, 1)})          # matched: the clock starts again
    assert not w.update(1.8, {'/a': (1, 1)})
    assert w.update(1.86, {'/a': (1, 1)})
    assert not w.update(1.9, {'/a': (1, 2)})          # a second one appears


def test_subscriber_present_before_the_replay_gets_every_message(tmp_path, peer):
    """Issue 11: the replay must not publish before discovery matched it.

    10 players (two waves of 5 at once, each on a topic of its own), each started after
    its subscriber exists; every one must deliver all of its messages.
    """
    n = 250                                 # 1 s at 250 Hz, played at rate 4: 1 kHz
    t = 100.0 + np.arange(n) / 250.0
    bag = tmp_path / 'imu250'
    importers.write_bag(bag, t, np.zeros((n, 3)), np.tile([0.0, 0.0, 9.81], (n, 1)))
    want = [round(float(x), 6) for x in t]
    for wave in range(2):
        runs = []
        for k in range(5):
            topic = f'/imu/run{wave}{k}'
            logs = tmp_path / topic[5:]
            logs.mkdir()
            got = []
            sub = peer.node.create_subscription(Imu, topic, got.append, DEEP)
            node = NodeProcess('bag_replay', [
                '--ros-args', '-p', f'bag:={bag}', '-p', 'rate:=4.0', '-p', 'clock:=false',
                '-r', f'/imu/data_raw:={topic}'], log_dir=str(logs))
            runs.append((topic, got, sub, node))
            time.sleep(0.2)     # started one after another, as a user would
        for topic, got, sub, node in runs:
            assert node.proc.wait(60) == 0, node.output()
            peer.wait_for(lambda: len(got) >= n, 30)   # 5 kHz into one Python executor
            peer.node.destroy_subscription(sub)
            assert [round(stamp_of(m), 6) for m in got] == want, (
                f'{topic}: {n - len(got)} of {n} lost\n{node.output()}')
            assert 'discovery settled' in node.output(), node.output()
