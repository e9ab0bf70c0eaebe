"""Compressed images (issue 11): decoding, mosaic_node over DDS, bags, replay."""

import functools
import time

import cv2
import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import QuaternionStamped
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosutil import NodeProcess, Spinner, diagnostics_values, stamp_of
from sensor_msgs.msg import CompressedImage, Image
from test_mosaic_node import CAM, q_msg, set_stamp, trajectory

from orientrack_ros.core import panorama as P
from orientrack_ros.io import importers
from orientrack_ros.io.bags import BagSource
from orientrack_ros.io.synth import SynthConfig
from orientrack_ros.nodes import conversions as conv

W, H = 512, 256
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
RELIABLE = QoSProfile(depth=500, reliability=ReliabilityPolicy.RELIABLE)


@functools.lru_cache(maxsize=4)
def _scene_view(seed, w, h):
    v = cv2.resize(P.procedural_scene(256, 128, seed=seed)[:64, :96], (w, h))
    v.setflags(write=False)
    return v


def scene_view(seed=1, w=64, h=48):
    return _scene_view(seed, w, h)


@functools.lru_cache(maxsize=1)
def _encoded():
    good = bytes(compressed(scene_view(), 'jpeg', 'jpeg').data)
    png = bytes(compressed(scene_view(), 'png', 'png').data)
    deep = cv2.imencode('.png', np.full((8, 8), 40000, np.uint16))[1].tobytes()
    return good, png, deep


def compressed(rgb, codec, fmt, t=100.0):
    ok, enc = cv2.imencode('.jpg' if codec == 'jpeg' else '.png',
                           np.ascontiguousarray(rgb[:, :, ::-1]))
    assert ok
    m = CompressedImage()
    set_stamp(m, t)
    m.header.frame_id = 'camera_optical'
    m.format, m.data = fmt, enc.tobytes()
    return m


@pytest.mark.parametrize('codec, fmt', [
    ('jpeg', 'jpeg'), ('jpeg', 'rgb8; jpeg compressed bgr8'), ('jpeg', 'JPG'),
    ('png', 'png'), ('png', 'bgr8; png compressed bgr8'), ('png', '')])
def test_decodes_image_transport_formats_to_rgb(codec, fmt):
    rgb = scene_view()
    out = conv.compressed_to_rgb(compressed(rgb, codec, fmt))
    assert out.shape == rgb.shape and out.dtype == np.uint8
    err = np.abs(out.astype(int) - rgb.astype(int)).mean()
    assert err == 0 if codec == 'png' else err < 8.0   # and not channel-swapped
    assert np.abs(out[:, :, ::-1].astype(int) - rgb.astype(int)).mean() > 5 * max(err, 1)


def test_mono_jpeg_becomes_grey_rgb():
    grey = cv2.cvtColor(scene_view(), cv2.COLOR_RGB2GRAY)
    ok, enc = cv2.imencode('.jpg', grey)
    m = CompressedImage()
    m.format, m.data = 'mono8; jpeg compressed mono8', enc.tobytes()
    out = conv.compressed_to_rgb(m)
    assert out.shape == grey.shape + (3,)
    assert np.abs(out[:, :, 1].astype(int) - grey).mean() < 4.0


def bad_payloads(rng):
    """(kind, message, drop reason) of deterministic corrupt payloads."""
    j, p, deep = _encoded()
    huge = bytearray(p)
    huge[16:24] = (100000).to_bytes(4, 'big') * 2          # IHDR claims 100000 x 100000
    cases = {
        'empty': (b'', 'jpeg', 'empty_payload'),
        'random': (rng.bytes(int(rng.integers(20, 400))), 'jpeg', 'not_an_image'),
        'truncated_jpeg': (j[:int(rng.integers(4, len(j) // 2))], 'jpeg', 'undecodable'),
        'truncated_png': (p[:int(rng.integers(40, len(p) - 20))], 'png', 'undecodable'),
        'codec_mismatch': (p, 'rgb8; jpeg compressed bgr8', 'codec_mismatch'),
        'depth_format': (p, '16UC1; compressedDepth png', 'unsupported_format'),
        'huge': (bytes(huge), 'png', 'image_too_large'),
        'sixteen_bit': (deep, 'png', 'unsupported_depth'),
    }
    return cases


def test_every_corrupt_payload_has_its_reason():
    rng = np.random.default_rng(0)
    for kind, (data, fmt, reason) in bad_payloads(rng).items():
        m = CompressedImage()
        m.format, m.data = fmt, data
        with pytest.raises(conv.BadImage) as e:
            conv.compressed_to_rgb(m)
        assert e.value.reason == reason, (kind, str(e.value))


@pytest.fixture
def compressed_mosaic(tmp_path):
    node = NodeProcess('mosaic_node', [
        '--ros-args', '-p', f'width:={W}', '-p', f'height:={H}', '-p', 'publish_rate:=5.0',
        '-p', 'diagnostics_period:=0.2', '-p', 'image_reliability:=reliable',
        '-p', 'image_depth:=100', '-p', 'hfov_deg:=60.0', '-p', 'image_transport:=compressed',
        '-p', 'panorama_jpeg_quality:=85',
        # a slow or loaded machine lags instead of shedding frames (painter_busy), so
        # every frame sent must be painted and nothing dropped
        '-p', 'max_backlog:=100'], log_dir=str(tmp_path))
    peer = Spinner()
    g = {'node': node, 'peer': peer,
         'pano': peer.collect(Image, 'panorama', LATCHED),
         'jpeg': peer.collect(CompressedImage, 'panorama/compressed', LATCHED),
         'diag': peer.collect(DiagnosticArray, '/diagnostics'),
         'q': peer.node.create_publisher(QuaternionStamped, 'orientation', RELIABLE),
         'img': peer.node.create_publisher(CompressedImage, 'camera/image_raw/compressed',
                                           RELIABLE)}
    assert peer.wait_for_subscriber(g['img'], 60) and peer.wait_for_subscriber(g['q']), \
        node.output()
    yield g
    peer.close()
    node.stop()


@pytest.mark.parametrize('codec, fmt', [('jpeg', 'rgb8; jpeg compressed bgr8'),
                                        ('png', 'png')])
def test_mosaic_paints_compressed_frames_from_another_process(compressed_mosaic, codec, fmt):
    g = compressed_mosaic
    scene = P.procedural_scene(W, H, seed=3)
    ts = np.arange(100.0, 104.0, 0.01)
    qs = trajectory(ts)
    frames = 0
    for k, t in enumerate(ts):
        g['q'].publish(q_msg(t, qs[k]))
        if k % 10 == 5:
            f = t - 0.003
            view = P.render_view(scene, trajectory(np.array([f]))[0], CAM, supersample=1)
            g['img'].publish(compressed(view, codec, fmt, f))
            frames += 1
        time.sleep(0.002)

    def diag():
        return diagnostics_values(g['diag'], 'panorama')
    assert g['peer'].wait_for(lambda: int(diag().get('frames_painted', 0)) == frames, 60), \
        (diag(), frames, g['node'].output())
    assert diag()['dropped'] == '0'
    assert g['peer'].wait_for(lambda: g['jpeg'] and g['pano'] and
                              g['jpeg'][-1].header.stamp == g['pano'][-1].header.stamp, 10)
    raw = np.frombuffer(bytes(g['pano'][-1].data), np.uint8).reshape(H, W, 3)
    cov = np.any(raw > 0, axis=2)
    err = raw[cov].astype(float) - scene[cov].astype(float)
    assert cov.mean() > 0.2 and 10 * np.log10(255 ** 2 / np.mean(err ** 2)) > 24.0
    j = g['jpeg'][-1]
    assert j.format == 'rgb8; jpeg compressed bgr8' and j.header.frame_id == 'odom'
    dec = conv.compressed_to_rgb(j)
    assert dec.shape == (H, W, 3) and np.abs(dec.astype(int) - raw).mean() < 8.0   # q 85
    assert len(j.data) < raw.nbytes / 3
    late = g['peer'].collect(CompressedImage, 'panorama/compressed', LATCHED)
    assert g['peer'].wait_for(lambda: late, 60)     # transient local: a late viewer gets it


def test_jpeg_synth_bag_replays_compressed_images(tmp_path):
    bag = tmp_path / 'synth_jpeg'
    importers.write_synth(bag, SynthConfig(duration=2.0, still_time=1.0, camera_rate=10.0,
                                           seed=2), image_format='jpeg')
    with BagSource(bag) as b:
        assert b.topics['/camera/image_raw/compressed'].msgtype == \
            'sensor_msgs/msg/CompressedImage'
        assert '/camera/image_raw' not in b.topics
        want = [(round(t * 1e-9, 6), bytes(np.asarray(m.data)), m.format)
                for t, m in b.read_topic('/camera/image_raw/compressed')]
    assert len(want) == 20 and all(w[1][:2] == b'\xff\xd8' for w in want)
    peer = Spinner()
    try:
        got = peer.collect(CompressedImage, '/camera/image_raw/compressed', RELIABLE)
        node = NodeProcess('bag_replay', ['--ros-args', '-p', f'bag:={bag}', '-p', 'rate:=4.0',
                                          '-p', "wait_for_subscribers:=['/camera/image_raw/"
                                          "compressed']"], log_dir=str(tmp_path))
        assert node.proc.wait(30) == 0, node.output()
        assert peer.wait_for(lambda: len(got) == len(want), 60), node.output()
        assert [(round(stamp_of(m), 6), bytes(m.data), m.format) for m in got] == want
        rgb = conv.compressed_to_rgb(got[0])
        assert rgb.shape == (240, 320, 3)
    finally:
        peer.close()
