"""orientrack stitch and the mosaic/orientation row of orientrack evaluate (no ROS)."""

import cv2
import numpy as np
import pytest

from orientrack_ros import cli
from orientrack_ros.core import panorama as P
from orientrack_ros.io import importers
from orientrack_ros.io.bags import BagWriter, quaternion_stamped
from orientrack_ros.io.synth import SynthConfig


@pytest.fixture(scope='module')
def synth_bag(tmp_path_factory):
    path = tmp_path_factory.mktemp('stitch') / 'synth'
    importers.write_synth(path, SynthConfig(duration=12.0, camera_rate=10.0, seed=1),
                          scene=P.procedural_scene(1024, 512, seed=1))
    return path


def test_stitch_paints_a_bag_and_reports_coverage_and_errors(synth_bag, tmp_path, capsys):
    out = tmp_path / 'pano.png'
    assert cli.main(['stitch', str(synth_bag), '-o', str(out), '--width', '1024',
                     '--height', '512']) == 0
    text = capsys.readouterr().out
    png = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    assert png.shape == (512, 1024, 4)
    cov = (png[:, :, 3] == 255).mean()
    assert f'coverage {100 * cov:.1f} %' in text
    assert 'registered' in text and '| painted (UKF + smoother + registration) |' in text
    rows = {ln.split('|')[1].strip(): [float(x) for x in ln.split('|')[2:5]]
            for ln in text.splitlines() if ln.startswith('| painted') or ln.startswith('| UKF')}
    assert rows['painted (UKF + smoother + registration)'][0] < rows['UKF + smoother'][0]
    # --causal: the prior of the node (the causal UKF), registration still improves it
    assert cli.main(['stitch', str(synth_bag), '-o', str(tmp_path / 'causal.png'), '--width',
                     '1024', '--height', '512', '--causal']) == 0
    text = capsys.readouterr().out
    rows = {ln.split('|')[1].strip(): [float(x) for x in ln.split('|')[2:5]]
            for ln in text.splitlines() if ln.startswith('| painted') or ln.startswith('| UKF')}
    assert rows['painted (UKF + registration)'][0] < rows['UKF'][0]
    # ground truth as the orientation: no registration, still a panorama
    assert cli.main(['stitch', str(synth_bag), '-o', str(tmp_path / 'gt.jpg'), '--width',
                     '1024', '--height', '512', '--orientation', 'ground-truth']) == 0
    assert 'registration off' in capsys.readouterr().out
    # clear errors, exit 2
    assert cli.main(['stitch', str(synth_bag), '-o', str(tmp_path / 'x.gif')]) == 2
    assert cli.main(['stitch', str(tmp_path / 'nope'), '-o', str(out)]) == 2


def test_evaluate_scores_mosaic_orientation_beside_the_ukf(synth_bag, tmp_path, capsys):
    from orientrack_ros.evaluation import read_streams
    s = read_streams(synth_bag)
    est = tmp_path / 'est'
    t = s.gt_t[::5][5:-5]
    q = s.gt_q[::5][5:-5]
    with BagWriter(est) as w:
        w.add_topic('/mosaic/orientation', 'geometry_msgs/msg/QuaternionStamped')
        w.add_topic('/orientation', 'geometry_msgs/msg/QuaternionStamped')
        for tt, qq in zip(t, q):
            w.write('/mosaic/orientation', int(tt * 1e9),
                    quaternion_stamped(w.types, tt, 'odom', qq))
            # an "UKF" 1 deg off in tilt
            off = np.array([np.sin(np.radians(0.5)), 0.0, 0.0, np.cos(np.radians(0.5))])
            from orientrack_ros.core import quaternion as quat
            w.write('/orientation', int(tt * 1e9),
                    quaternion_stamped(w.types, tt, 'odom', quat.multiply(off, qq)))
    assert cli.main(['evaluate', str(synth_bag), '--estimate', str(est), '--out',
                     str(tmp_path / 'ev')]) == 0
    text = capsys.readouterr().out
    row = [ln for ln in text.splitlines() if ln.startswith('| mosaic/orientation')]
    ukf = [ln for ln in text.splitlines() if ln.startswith('| orientrack UKF at the same')]
    assert row and ukf, text
    assert float(row[0].split('|')[2]) < 0.01
    assert float(ukf[0].split('|')[2]) == pytest.approx(1.0, abs=0.01)
