"""Gyro correction (scale + misalignment) fitted against ground truth on SI data."""

import json
import os

import numpy as np
import pytest

from orientrack_ros.core import OrientrackError, estimate_orientation
from orientrack_ros.core import quaternion as quat
from orientrack_ros.core.calibration import (FIT_RULES, GyroCorrection, GyroFitSet,
                                             fit_gyro_correction, heading_drift)
from orientrack_ros.core.metrics import orientation_errors
from orientrack_ros.io.synth import SynthConfig, imu_samples

#: the gyro's error: it reads D @ omega. 0.2-0.4 % too little, 0.1 % cross-coupling
D_TRUE = np.array([[0.996, 0.001, -0.0005],
                   [0.001, 0.997, 0.0008],
                   [-0.0005, 0.0008, 0.996]])
K_TRUE = np.linalg.inv(D_TRUE)
REST = 9.0    #: s of the synthetic rest used for the bias


def _recording(seed, duration=120.0, turns=4.0, distortion=D_TRUE, still_time=10.0, **kw):
    """Synthetic recording whose gyro reads ``distortion @ (omega + bias + noise)``.

    Starts with ``still_time`` s at rest (a calibration recording: the rest mean gives
    the bias; 1 s of it would leave 0.05 % of the vertical scale unknown at this noise).
    """
    cfg = SynthConfig(duration=duration, imu_rate=200.0, turns=turns, still_time=still_time,
                      tilt_amplitude_deg=35.0,
                      roll_amplitude_deg=30.0, gyro_scale_error=(0.0, 0.0, 0.0),
                      bias_walk=0.0, seed=seed, **kw)
    d = imu_samples(cfg)
    d['gyro'] = d['gyro'] @ np.asarray(distortion).T
    return d


def _tuple(d, name=None):
    out = (d['t'], d['gyro'], d['t'], d['q'])
    return out + (name,) if name else out


@pytest.fixture(scope='module')
def fitted():
    return fit_gyro_correction([_tuple(_recording(1), 'a'), _tuple(_recording(2), 'b')],
                               rest_duration=REST)


def test_fit_recovers_a_known_scale_and_misalignment(fitted):
    k = fitted.K
    # the error to remove is 0.3-0.4 %; recovered to 0.03 %
    assert np.abs(K_TRUE - np.eye(3)).max() > 3e-3
    np.testing.assert_allclose(k, K_TRUE, atol=3e-4)
    np.testing.assert_allclose(k, k.T, atol=1e-12)
    # synthetic ground truth is in the gyro frame: no frame rotation, no clock offset
    np.testing.assert_allclose(fitted.frame_rotation, np.eye(3), atol=3e-4)
    assert fitted.time_offsets == pytest.approx([0.0, 0.0], abs=1e-3)
    assert fitted.fitted_on == ['a', 'b']
    assert fitted.bias == 'rest mean of the first 9 s'


def test_fit_finds_a_constant_frame_rotation_between_gyro_and_ground_truth():
    # ground truth of a body rotated by c against the gyro: q_body = q_imu * conj(c)
    c = quat.from_rotvec(np.radians([2.0, -1.0, 3.0]))
    recs = []
    for seed in (1, 2):
        d = _recording(seed)
        recs.append((d['t'], d['gyro'], d['t'], quat.multiply(d['q'], quat.conjugate(c))))
    g = fit_gyro_correction(recs, rest_duration=REST)
    np.testing.assert_allclose(g.K, K_TRUE, atol=3e-4)
    # v_world = R_imu v_imu = R_imu R(c)^T v_body: body rates = R(c) @ gyro rates
    np.testing.assert_allclose(g.frame_rotation, quat.to_matrix(c), atol=5e-4)


def test_correction_cuts_the_heading_error_of_estimate_orientation(fitted):
    d = _recording(7)          # not a recording the correction was fitted on
    raw = orientation_errors(estimate_orientation(d['t'], d['gyro'], d['accel']), d['q'])
    cor = orientation_errors(estimate_orientation(d['t'], fitted.apply(d['gyro']), d['accel']),
                             d['q'])
    assert raw.heading > 1.5, raw
    assert cor.heading < 0.3 * raw.heading, (raw, cor)
    assert cor.total < raw.total
    # the quick score without a filter tells the same
    none = GyroCorrection(frame_rotation=fitted.frame_rotation)
    rec = _tuple(d)
    assert heading_drift(fitted, rec) < 0.3 * heading_drift(none, rec)


def test_apply_is_k_times_omega_and_identity_is_a_no_op(fitted):
    g = np.random.default_rng(0).normal(size=(50, 3))
    np.testing.assert_allclose(fitted.apply(g), (fitted.K @ g.T).T)
    np.testing.assert_allclose(fitted.apply(g[3]), fitted.K @ g[3])
    ident = GyroCorrection.identity()
    assert ident.is_identity() and not fitted.is_identity()
    np.testing.assert_array_equal(ident.apply(g), g)


def test_json_round_trip(tmp_path, fitted):
    p = tmp_path / 'gyro.json'
    fitted.to_json(p)
    back = GyroCorrection.from_json(p)
    assert back == fitted
    np.testing.assert_array_equal(back.K, fitted.K)
    with open(p) as f:
        assert len(json.load(f)['matrix']) == 3


def test_bad_json_gives_a_clear_error(tmp_path):
    with pytest.raises(OrientrackError, match='cannot read gyro correction'):
        GyroCorrection.from_json(tmp_path / 'missing.json')
    p = tmp_path / 'other.json'
    p.write_text(json.dumps({'gyro_matrix': np.eye(3).tolist()}))
    with pytest.raises(OrientrackError, match='cannot read gyro correction'):
        GyroCorrection.from_json(p)
    p.write_text(json.dumps({'matrix': [[1, 0], [0, 1]]}))
    with pytest.raises(OrientrackError, match='3x3'):
        GyroCorrection.from_json(p)


def test_bad_shapes_give_a_clear_error():
    d = _recording(3, duration=30.0, turns=1.0)
    t, g, q = d['t'], d['gyro'], d['q']
    with pytest.raises(OrientrackError, match='gyro'):
        fit_gyro_correction([(t, g[:, :2], t, q)])
    with pytest.raises(OrientrackError, match='gyro'):
        fit_gyro_correction([(t[:-1], g, t, q)])
    with pytest.raises(OrientrackError, match='q_gt'):
        fit_gyro_correction([(t, g, t, q[:, :3])])
    with pytest.raises(OrientrackError, match='expected'):
        fit_gyro_correction([(t, g, t)])
    with pytest.raises(OrientrackError, match='empty'):
        fit_gyro_correction([])
    with pytest.raises(OrientrackError, match='bias'):
        fit_gyro_correction([(t, g, t, q)], bias='median')
    with pytest.raises(OrientrackError, match='components'):
        fit_gyro_correction([(t, g, t, q)], components='z')
    with pytest.raises(OrientrackError, match='window'):
        fit_gyro_correction([(t, g, t, q)], window=0.0)
    with pytest.raises(OrientrackError, match='shape'):
        GyroCorrection.identity().apply(g[:, :2])
    with pytest.raises(OrientrackError, match='NaN'):
        GyroCorrection.identity().apply(np.full((4, 3), np.nan))


def test_too_little_motion_is_refused():
    # a level pan without tilt or roll: nothing about x and y
    d = _recording(4, duration=60.0, turns=2.0)
    flat = imu_samples(SynthConfig(duration=60.0, turns=2.0, tilt_amplitude_deg=0.0,
                                   roll_amplitude_deg=0.0, seed=4))
    with pytest.raises(OrientrackError, match='too little rotation'):
        fit_gyro_correction([(flat['t'], flat['gyro'], flat['t'], flat['q'])])
    # at rest: no motion at all
    still = imu_samples(SynthConfig(duration=30.0, still_time=29.9, seed=4))
    with pytest.raises(OrientrackError, match='too little rotation'):
        fit_gyro_correction([(still['t'], still['gyro'], still['t'], still['q'])])
    # ground truth missing nearly everywhere: too few windows
    q = d['q'].copy()
    q[::50] = np.nan
    with pytest.raises(OrientrackError, match='windows'):
        fit_gyro_correction([(d['t'], d['gyro'], d['t'], q)])


def test_leave_one_out_rule_selection_returns_one_of_the_rules():
    fs = GyroFitSet([_tuple(_recording(s)) for s in (1, 2, 3)], rest_duration=REST)
    rules = [r for r in FIT_RULES if r['components'] == 'all'][1:3]
    rule, scores = fs.select(rules=rules)
    assert rule in [dict(r) for r in rules]
    assert sorted(scores) == [0, 1] and all(len(v) == 3 for v in scores.values())
    with pytest.raises(OrientrackError, match='at least 3'):
        fs.select([0, 1])


def _broad_mat(path, d, rate=200.0):
    """Write a synthetic recording as a BROAD trial .mat (opt_quat w, x, y, z)."""
    import scipy.io
    scipy.io.savemat(path, {'imu_gyr': d['gyro'], 'imu_acc': d['accel'],
                            'opt_quat': d['q'][:, [3, 0, 1, 2]], 'sampling_rate': rate,
                            'imu_mag': np.tile([20.0, 0.0, -40.0], (d['t'].shape[0], 1)),
                            'movement': (d['t'] >= 10.0).astype(np.uint8)})


def test_cli_calibrate_gyro_fits_reports_leave_one_out_and_evaluate_applies_it(
        tmp_path, capsys):
    from orientrack_ros.cli import main
    paths = []
    for seed in (1, 2, 3):
        p = str(tmp_path / f'{seed:02d}_synthetic.mat')
        _broad_mat(p, _recording(seed))
        paths.append(p)
    out = str(tmp_path / 'gyro.json')
    assert main(['calibrate-gyro', *paths, '-o', out, '--rest-duration', '9', '--loo']) == 0
    text = capsys.readouterr().out
    c = GyroCorrection.from_json(out)
    np.testing.assert_allclose(c.K, K_TRUE, atol=3e-4)
    assert c.fitted_on == [os.path.basename(p) for p in paths]
    rows = [ln for ln in text.splitlines() if ln.startswith('| 0')]
    assert len(rows) == 3
    raw, cor = (float(x.split('/')[2]) for x in
                [ln for ln in text.splitlines() if ln.startswith('| mean')][0].split('|')[2:4])
    assert raw > 1.0 and cor < 0.3 * raw, text
    # evaluate runs the filter on the corrected gyro of a bag
    from orientrack_ros.io.importers import import_broad
    bag = str(tmp_path / 'bag')
    import_broad(paths[2], bag)
    heading = {}
    for extra in ([], ['--gyro-correction', out]):
        assert main(['evaluate', bag, '--run', '--out', str(tmp_path / 'ev'), *extra]) == 0
        text = capsys.readouterr().out
        assert ('gyro corrected by gyro.json' in text) == bool(extra)
        row = [ln for ln in text.splitlines() if ln.startswith('| orientrack UKF')][0]
        heading[bool(extra)] = float(row.split('|')[4])
    assert heading[False] > 1.0 and heading[True] < 0.3 * heading[False], heading
    # bags with ground truth fit as the .mat files do
    out2 = str(tmp_path / 'gyro_bag.json')
    assert main(['calibrate-gyro', bag, paths[0], paths[1], '-o', out2,
                 '--rest-duration', '9']) == 0
    capsys.readouterr()
    c2 = GyroCorrection.from_json(out2)
    assert c2.fitted_on[0] == 'bag'
    np.testing.assert_allclose(c2.K, c.K, atol=1e-4)
    # a bad file is a clear error, not a traceback
    bad = tmp_path / 'bad.json'
    bad.write_text('{}')
    assert main(['evaluate', paths[0], '--gyro-correction', str(bad)]) == 2
    assert main(['calibrate-gyro', paths[0], '-o', out, '--loo']) == 2
    assert 'error' in capsys.readouterr().err
