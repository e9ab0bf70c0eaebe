"""Bags without ROS: reading every storage, atomic writing, importers, bad files."""

import os
import shutil

import numpy as np
import pytest
import scipy.io
from conftest import DATA

from orientrack_ros.core.errors import OrientrackError
from orientrack_ros.io import importers
from orientrack_ros.io.bags import BagError, BagSource, BagWriter, convert_bag, stamp_seconds
from orientrack_ros.io.synth import SynthConfig

ROS1_BAG = os.path.join(DATA, 'bags', 'robot_localization_test2.bag')
ESE = os.path.join(DATA, 'ese650')
BROAD = os.path.join(DATA, 'broad')
need_ros1 = pytest.mark.skipif(not os.path.isfile(ROS1_BAG), reason=f'{ROS1_BAG} not present')


def imu_tuples(path):
    with BagSource(path) as b:
        return [(stamp_seconds(m), m.header.frame_id, m.angular_velocity.x,
                 m.linear_acceleration.z, tuple(m.orientation_covariance))
                for _, m in b.read_topic('/imu/data')]


@need_ros1
@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_ros1_bag_converts_without_changing_a_message(tmp_path, storage):
    out = tmp_path / f'rl_{storage}'
    n = convert_bag(ROS1_BAG, out, storage)
    assert n == 3061 + 3060
    assert not (tmp_path / f'rl_{storage}.partial').exists()
    orig, conv = imu_tuples(ROS1_BAG), imu_tuples(out)
    assert len(orig) == 3061 and conv == orig
    assert abs(orig[0][0] - 47.58) < 0.01   # stamps kept as recorded


def test_bad_bag_paths_give_one_clear_error(tmp_path):
    with pytest.raises(BagError, match='no such bag'):
        BagSource(tmp_path / 'nothing')
    (tmp_path / 'empty').mkdir()
    with pytest.raises(BagError, match='empty folder'):
        BagSource(tmp_path / 'empty')
    (tmp_path / 'x.txt').write_text('hello')
    with pytest.raises(BagError, match='unknown storage'):
        BagSource(tmp_path / 'x.txt')


@need_ros1
def test_truncated_mcap_and_corrupt_sqlite_are_refused(tmp_path):
    convert_bag(ROS1_BAG, tmp_path / 'm', 'mcap')
    convert_bag(ROS1_BAG, tmp_path / 's', 'sqlite3')
    mcap = tmp_path / 'm' / 'm.mcap'
    data = mcap.read_bytes()
    mcap.write_bytes(data[:len(data) // 3])
    with pytest.raises(BagError, match='cannot read bag'):
        with BagSource(tmp_path / 'm') as b:
            list(b.messages(b.select()))
    db = tmp_path / 's' / 's.db3'
    raw = bytearray(db.read_bytes())
    raw[:100] = b'\xff' * 100
    db.write_bytes(bytes(raw))
    with pytest.raises(BagError, match='cannot read bag'):
        BagSource(tmp_path / 's')


@need_ros1
def test_requested_topic_missing_from_the_bag(tmp_path):
    with BagSource(ROS1_BAG) as b, pytest.raises(BagError, match="'/not/there'.* not in"):
        b.select(['/not/there'])


def test_writer_leaves_nothing_behind_on_failure(tmp_path):
    out = tmp_path / 'bag'
    with pytest.raises(RuntimeError):
        with BagWriter(out) as w:
            w.add_topic('/q', 'geometry_msgs/msg/QuaternionStamped')
            raise RuntimeError('import failed half-way')
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(BagError, match='exists'):
        out.mkdir()
        BagWriter(out)


def test_synth_bag_is_deterministic_and_complete(tmp_path):
    cfg = SynthConfig(duration=3.0, imu_rate=200.0, camera_rate=10.0, seed=3)
    s1 = importers.write_synth(tmp_path / 'a', cfg)
    importers.write_synth(tmp_path / 'b', cfg)
    assert s1.counts == {'/imu/data_raw': 600, '/ground_truth/orientation': 300,
                         '/camera/image_raw': 30, '/camera/camera_info': 30}
    with BagSource(tmp_path / 'a') as a, BagSource(tmp_path / 'b') as b:
        ra = [(t, bytes(d)) for _, _, t, d, _ in a.messages(a.select())]
        rb = [(t, bytes(d)) for _, _, t, d, _ in b.messages(b.select())]
        assert ra == rb
        img = a.read_topic('/camera/image_raw')[5][1]
        info = a.read_topic('/camera/camera_info')[0][1]
        imu = a.read_topic('/imu/data_raw')[0][1]
    assert (img.width, img.height, img.encoding, img.step) == (320, 240, 'rgb8', 960)
    assert np.asarray(img.data).std() > 10           # a rendered scene, not a blank frame
    assert info.k[0] == pytest.approx(160 / np.tan(np.radians(30)))
    assert imu.orientation_covariance[0] == -1.0      # REP-145: no orientation
    assert imu.linear_acceleration.z == pytest.approx(9.81, abs=0.2)   # at rest, z up
    other = importers.write_synth(tmp_path / 'c', SynthConfig(duration=3.0, seed=4,
                                                              camera_rate=10.0))
    assert other.counts['/imu/data_raw'] == 600


@pytest.mark.skipif(not os.path.isdir(ESE), reason='ESE 650 data not present')
def test_ese650_import_has_si_imu_and_vicon_on_the_imu_clock(tmp_path):
    s = importers.import_ese650(os.path.join(ESE, 'imu', 'imuRaw1.mat'), tmp_path / 'e')
    assert s.counts['/imu/data_raw'] > 5000 and s.counts['/ground_truth/orientation'] > 5000
    assert any('clock offset' in n for n in s.notes)
    with BagSource(tmp_path / 'e') as b:
        imu = [m for _, m in b.read_topic('/imu/data_raw')[:50]]
        gt = b.read_topic('/ground_truth/orientation')
    az = np.mean([m.linear_acceleration.z for m in imu])
    assert az == pytest.approx(9.81, abs=0.5)
    assert gt[0][1].header.frame_id == 'world'
    assert all(t1 > t0 for (t0, _), (t1, _) in zip(gt, gt[1:]))


@pytest.mark.skipif(not os.path.isdir(ESE), reason='ESE 650 data not present')
def test_ese650_camera_file_becomes_images(tmp_path):
    src = os.path.join(ESE, 'imu', 'imuRaw3.mat')
    d = tmp_path / 'set'
    (d / 'imu').mkdir(parents=True)
    (d / 'cam').mkdir()
    shutil.copy(src, d / 'imu' / 'imuRaw3.mat')
    ts = scipy.io.loadmat(src)['ts'].ravel()
    cam = np.random.default_rng(0).integers(0, 255, (240, 320, 3, 4), dtype=np.uint8)
    scipy.io.savemat(d / 'cam' / 'cam3.mat', {'cam': cam, 'ts': ts[100:104][None, :]})
    s = importers.import_ese650(str(d / 'imu' / 'imuRaw3.mat'), tmp_path / 'bag')
    assert s.counts['/camera/image_raw'] == 4 and s.counts['/camera/camera_info'] == 4
    with BagSource(tmp_path / 'bag') as b:
        img = b.read_topic('/camera/image_raw')[2][1]
    assert np.array_equal(np.asarray(img.data).reshape(240, 320, 3), cam[..., 2])


def test_mat_file_with_the_wrong_variables_is_refused_and_leaves_nothing(tmp_path):
    bad = tmp_path / 'imuRaw9.mat'
    scipy.io.savemat(bad, {'values': np.zeros((6, 10))})
    with pytest.raises(OrientrackError, match="lacks variable"):
        importers.import_ese650(str(bad), tmp_path / 'out')
    with pytest.raises(OrientrackError, match='lacks variable'):
        importers.import_broad(str(bad), tmp_path / 'out2')
    assert sorted(p.name for p in tmp_path.iterdir()) == ['imuRaw9.mat']


@pytest.mark.skipif(not os.path.isdir(BROAD), reason='BROAD data not present')
def test_broad_import(tmp_path):
    trial = sorted(p for p in os.listdir(BROAD) if p.endswith('.mat'))[0]
    s = importers.import_broad(os.path.join(BROAD, trial), tmp_path / 'b')
    assert s.counts['/imu/data_raw'] == s.counts['/imu/mag'] > 10000
    with BagSource(tmp_path / 'b') as b:
        first = b.read_topic('/imu/data_raw')[0]
        mag = b.read_topic('/imu/mag')[0][1]
    assert stamp_seconds(first[1]) == pytest.approx(1000.0)
    assert first[0] == 1000 * 10 ** 9                      # record time = stamp
    assert 1e-6 < np.linalg.norm([mag.magnetic_field.x, mag.magnetic_field.y,
                                  mag.magnetic_field.z]) < 1e-4   # tesla


@pytest.mark.skipif(not os.path.isdir(ESE), reason='ESE 650 data not present')
def test_ese650_scene_renders_frames_along_vicon(tmp_path):
    from orientrack_ros.core import panorama as P
    from orientrack_ros.core.calibration import interpolate_quat
    from orientrack_ros.stitching import read_recording
    scene = P.procedural_scene(1024, 512, seed=2)
    s = importers.import_ese650(os.path.join(ESE, 'imu', 'imuRaw3.mat'), tmp_path / 'b',
                                scene=scene, scene_rate=2.0, scene_noise=0)
    rec = read_recording(tmp_path / 'b')
    n = rec.frame_t.shape[0]
    assert s.counts['/camera/image_raw'] == n == s.counts['/camera/camera_info'] > 50
    assert np.allclose(np.diff(rec.frame_t), 0.5)                 # 2 Hz
    assert rec.frames[0].shape == (240, 320, 3)
    assert rec.cam.fx == pytest.approx(160 / np.tan(np.radians(30)))
    # a frame is the view of the scene at the Vicon orientation at its stamp
    k = n // 2
    q = interpolate_quat(rec.gt_t, rec.gt_q, rec.frame_t[k:k + 1])[0]
    ref = P.ViewRenderer(scene, rec.cam, supersample=2).render(q)
    assert np.abs(ref.astype(int) - rec.frames[k]).mean() < 1.0
    with pytest.raises(importers.OrientrackError, match='Vicon'):
        d = tmp_path / 'novicon' / 'imu'
        d.mkdir(parents=True)
        shutil.copy(os.path.join(ESE, 'imu', 'imuRaw3.mat'), d / 'imuRaw3.mat')
        importers.import_ese650(str(d / 'imuRaw3.mat'), tmp_path / 'c', scene=scene)
