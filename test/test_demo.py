"""The demo path: bag_replay -> ukf_node -> mosaic_node as processes, then evaluation."""

import os

import cv2
import numpy as np
import pytest

from orientrack_ros.demo import run_demo


@pytest.fixture(scope='module')
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp('demo')
    return run_demo(str(out / 'multi'), duration=8.0, rate=1.0, seed=2, log=lambda *a: None)


def test_demo_writes_its_outputs_and_they_make_sense(demo):
    for f in demo['files']:
        assert os.path.getsize(f) > 1000, f
    names = {os.path.basename(f) for f in demo['files']}
    assert names == {'orientation.png', 'panorama.png', 'report.md'}
    ev = demo['evaluation']
    assert ev.ukf.total < 2.0 and ev.ukf.inclination < 1.0
    assert ev.gyro_only.total > ev.ukf.total            # the filter beats raw integration
    assert ev.n >= 0.95 * (demo['inputs'] - 200)        # every input after the 1 s init
    m = demo['mosaic']
    assert int(m['frames_painted']) >= 80, demo['text']   # 15 fps, ~7 s with orientation
    assert int(m['frames_received']) == 120, demo['text']
    assert 0.15 < demo['coverage'] < 0.8
    png = cv2.imread([f for f in demo['files'] if f.endswith('panorama.png')][0],
                     cv2.IMREAD_UNCHANGED)
    assert png.shape == (1024, 2048, 4)
    assert np.mean(png[:, :, 3] == 255) == pytest.approx(demo['coverage'], abs=0.01)
    text = open([f for f in demo['files'] if f.endswith('report.md')][0]).read()
    assert 'orientrack UKF' in text and 'stitching time per frame' in text


def test_one_process_gives_the_same_results(demo, tmp_path):
    single = run_demo(str(tmp_path / 'single'), duration=8.0, rate=1.0, seed=2,
                      single_process=True, log=lambda *a: None)
    a, b = demo['evaluation'].ukf, single['evaluation'].ukf
    assert abs(a.total - b.total) < 0.2 and abs(a.inclination - b.inclination) < 0.1, (a, b)
    assert abs(single['estimates'] - demo['estimates']) <= 2, single['text']
    assert abs(single['coverage'] - demo['coverage']) < 0.02, (single['text'], demo['text'])
