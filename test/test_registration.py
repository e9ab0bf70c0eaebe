"""Registration of frames against the canvas in all three angles (numpy, no ROS)."""

import numpy as np
import pytest

from orientrack_ros.core import panorama as P
from orientrack_ros.core import quaternion as quat
from orientrack_ros.core import registration as R
from orientrack_ros.core.metrics import error_angles

W, H = 1024, 512
CAM = P.Camera.from_hfov(160, 120, 60.0)
SCENE = P.procedural_scene(2048, 1024, seed=3)
VIEW = P.ViewRenderer(SCENE, CAM, supersample=2)


def pan(n, start=0.0, step=0.02, pitch=0.15):
    """n orientations of a camera panning about world z (rad per frame), tilted."""
    return [quat.from_euler(np.array([0.0, pitch, start + step * k])) for k in range(n)]


def rot(v):
    return quat.from_rotvec(np.asarray(v, dtype=float))


def deg_between(a, b):
    return float(np.degrees(error_angles(np.atleast_2d(a), np.atleast_2d(b))[0, 0]))


def test_a_prior_error_in_all_three_angles_is_measured_to_a_hundredth_of_a_degree():
    m = P.Mosaic(W, H, blend='feather', registration='rotation', register_age=5)
    qs = pan(12, step=0.01)
    for q in qs:
        m.registration = 'off'
        m.add(VIEW.render(q), q, CAM)
    m.registration = 'rotation'
    true = quat.from_euler(np.array([0.0, 0.15, 0.04]))
    err = np.radians([0.4, -0.6, 0.5])          # world-frame error of the prior
    prior = quat.multiply(rot(err), true)
    m.max_correction_step, m.correction_gain = 1.0, 1.0
    m.add(VIEW.render(true), prior, CAM)
    res = m.last_registration
    assert res.ok, res
    assert np.degrees(np.abs(res.rotvec + err)).max() < 0.03      # measured -err
    assert deg_between(m.orientation, true) < 0.03                  # painted right


def test_drifting_imu_orientation_is_pulled_onto_the_canvas():
    """A prior whose tilt and heading drift 0.03 deg per frame: the painted one does not."""
    qs = pan(160, step=0.012)
    drift = np.radians([0.03, -0.02, 0.03])
    m = P.Mosaic(W, H, blend='two_band', registration='rotation', register_age=10,
                 recent_age=3)
    prior_err, painted_err = [], []
    for k, q in enumerate(qs):
        qp = quat.multiply(rot(drift * k), q)
        m.add(VIEW.render(q), qp, CAM)
        prior_err.append(deg_between(qp, q))
        painted_err.append(deg_between(m.orientation, q))
    # registered against what it painted: the mosaic keeps the frame of its first
    # (unregistered) frames, whose prior had drifted by up to 3 x 0.047 deg
    assert m.registered > 150
    assert np.max(painted_err) < 0.3 and np.max(prior_err) > 7.0


def test_blank_wall_and_rest_do_not_move_the_correction():
    blank = np.full((CAM.height, CAM.width, 3), 128, np.uint8)
    m = P.Mosaic(W, H, blend='two_band', registration='rotation', register_age=3)
    q = quat.from_euler(np.array([0.0, 0.1, 0.3]))
    for _ in range(40):
        m.add(blank, q, CAM)
    assert m.registered == 0 and m.registrar.counts['low_texture'] > 30
    assert np.all(m.correction == 0.0)
    # textured and at rest: the correction stays put (no drift by chained noise)
    m = P.Mosaic(W, H, blend='two_band', registration='rotation', register_age=3)
    frame = VIEW.render(q)
    noise = np.random.default_rng(0)
    corr = []
    for _ in range(60):
        f = np.clip(frame.astype(int) + noise.integers(-3, 4, frame.shape), 0, 255)
        m.add(f.astype(np.uint8), q, CAM)
        corr.append(np.degrees(np.linalg.norm(m.correction)))
    assert m.registered > 50
    assert max(corr) < 0.03 and abs(corr[-1] - corr[30]) < 0.01


def test_fallbacks_are_counted_by_reason_and_reset_clears_the_correction():
    m = P.Mosaic(W, H, blend='feather', registration='rotation', register_age=3)
    for q in pan(6, step=0.6):          # 34 deg per frame: never old content in view
        m.add(VIEW.render(q), q, CAM)
    assert m.registrar.counts['little_overlap'] == 2 and m.registered == 0
    # a wrong prior far outside the search range: refused as a measurement of the IMU's
    # prior; the frame is then registered from the last registered orientation (a gyro
    # fault or a jump of the prior), and painted where its content belongs
    m = P.Mosaic(W, H, blend='feather', registration='rotation', register_age=3)
    qs = pan(8, step=0.005)
    for q in qs:
        m.add(VIEW.render(q), q, CAM)
    m.add(VIEW.render(qs[-1]), quat.multiply(rot([0.0, 0.0, 0.6]), qs[-1]), CAM)
    assert m.last_registration.ok and m.registrar.alternative == 1
    assert deg_between(m.orientation, qs[-1]) < 0.05
    # content that matches nothing on the canvas (noise): refused, not applied, and the
    # frame is held: it paints only where nothing was painted, never over the canvas
    before = m.correction.copy()
    acc0, wsum0 = m.acc.copy(), m.wsum.copy()
    noise = np.random.default_rng(1).integers(0, 256, (CAM.height, CAM.width, 3), np.uint8)
    m.add(noise, qs[-1], CAM)
    assert not m.last_registration.ok
    assert m.last_registration.reason in ('diverged', 'large_residual')
    assert np.allclose(m.correction, before) and m.held == 1
    old = wsum0 > 0
    assert np.array_equal(m.acc[old], acc0[old]) and np.array_equal(m.wsum[old], wsum0[old])
    m._correction = rot([0.01, 0.0, 0.0])
    m.reset_correction()
    assert np.all(m.correction == 0.0) and m.orientation is None


def test_heading_mode_corrects_only_about_world_z():
    m = P.Mosaic(W, H, blend='feather', registration='heading', register_age=3,
                 correction_gain=1.0, max_correction_step=1.0)
    qs = pan(8, step=0.005)
    for q in qs:
        m.add(VIEW.render(q), q, CAM)
    m.add(VIEW.render(qs[-1]), quat.multiply(rot(np.radians([0.5, 0.0, 0.5])), qs[-1]), CAM)
    c = np.degrees(m.correction)
    assert c[:2] == pytest.approx([0.0, 0.0]) and c[2] == pytest.approx(-0.5, abs=0.05)


def test_cylindrical_canvas_registers_too():
    m = P.Mosaic(W, H, projection='cylindrical', blend='feather', registration='rotation',
                 register_age=3, correction_gain=1.0, max_correction_step=1.0)
    qs = pan(8, step=0.005, pitch=0.05)
    for q in qs:
        m.add(VIEW.render(q), q, CAM)
    err = np.radians([0.0, 0.3, -0.3])
    m.add(VIEW.render(qs[-1]), quat.multiply(rot(err), qs[-1]), CAM)
    assert m.last_registration.ok
    assert deg_between(m.orientation, qs[-1]) < 0.03


def test_content_that_fixes_only_some_angles_corrects_those_and_keeps_the_prior_in_the_rest():
    # horizontal stripes (random, not periodic): elevation and roll are visible,
    # azimuth (world z) is not
    import cv2
    rows = np.random.default_rng(2).normal(0.0, 1.0, (1024, 1)).astype(np.float32)
    rows = cv2.GaussianBlur(rows, (1, 0), 3.0)[:, 0]
    band = np.clip(128 + 60 * rows / rows.std(), 0, 255).astype(np.uint8)
    scene = np.repeat(np.repeat(band[:, None, None], 2048, axis=1), 3, axis=2)
    view = P.ViewRenderer(scene, CAM, supersample=2)
    m = P.Mosaic(W, H, blend='feather', registration='rotation', register_age=3,
                 correction_gain=1.0, max_correction_step=1.0)
    q = quat.from_euler(np.array([0.0, 0.0, 0.3]))
    for _ in range(8):
        m.add(view.render(q), q, CAM)
    err = np.radians([0.0, 0.4, 0.4])     # world frame: elevation (about y) and azimuth
    m.add(view.render(q), quat.multiply(rot(err), q), CAM)
    assert m.last_registration.ok
    c = np.degrees(m.correction)
    # camera along world x: rotating about world y tilts it; corrected to 0.02 deg
    assert c[1] == pytest.approx(-0.4, abs=0.02) and abs(c[0]) < 0.02
    assert abs(c[2]) < 0.05          # the unseen angle: the prior kept, nothing invented


def test_gn_kernel_helpers_match_numpy():
    """The compiled 4x4 solve and exp/log maps of _gn_level agree with numpy's."""
    rng = np.random.default_rng(3)
    for _ in range(20):
        a = rng.normal(size=(4, 4))
        m = a @ a.T + 0.1 * np.eye(4)
        b = rng.normal(size=4)
        x = np.empty(4)
        assert R._solve4(m, b, x)
        np.testing.assert_allclose(x, np.linalg.solve(m, b), rtol=1e-9, atol=1e-12)
        w = rng.normal(size=3) * rng.uniform(1e-6, 2.0)
        ex = np.empty((3, 3))
        R._expm_into(w[0], w[1], w[2], ex)
        np.testing.assert_allclose(ex, R._expm(w), atol=1e-12)
        lg = np.empty(3)
        R._logm_t(ex, lg)
        np.testing.assert_allclose(lg, R._logm(ex.T), atol=1e-9)
    assert not R._solve4(np.zeros((4, 4)), np.ones(4), np.empty(4))


def _stripes(period):
    """A scene periodic in azimuth and elevation: every `period` rad looks the same."""
    az, el = P.canvas_angles(2048, 1024)
    a, e = np.meshgrid(az, el)
    g = 128 + 60 * np.sin(2 * np.pi * a / period) + 40 * np.sin(2 * np.pi * e / period)
    return np.repeat(np.clip(g, 0, 255).astype(np.uint8)[..., None], 3, axis=2)


@pytest.mark.parametrize('scene, prior_deg, period_deg', [('stripes', 6.0, 10.0),
                                                          ('procedural', 5.0, None)])
def test_a_large_correction_stands_only_when_a_fit_from_another_start_agrees(
        scene, prior_deg, period_deg):
    """A prior 6 deg off over content that repeats every 10 deg ends in the false minimum
    4 deg further on; a fit from the last registered frame finds the true one: the
    measurement is refused (``unconfirmed``), the frame held, the correction unchanged.
    Over content that fixes the orientation, the same jump of the prior is corrected."""
    view = VIEW if scene == 'procedural' else P.ViewRenderer(
        _stripes(np.radians(period_deg)), CAM, supersample=2)
    m = P.Mosaic(W, H, blend='seam', registration='rotation', register_age=5)
    qs = pan(30)
    for q in qs[:-1]:
        m.add(view.render(q), q, CAM)
    assert m.last_registration.ok
    before = m.correction.copy()
    prior = quat.multiply(rot([0.0, 0.0, np.radians(prior_deg)]), qs[-1])
    m.add(view.render(qs[-1]), prior, CAM)
    res = m.last_registration
    if scene == 'stripes':
        assert not res.ok and res.reason == 'unconfirmed', res
        assert m.registrar.counts['unconfirmed'] == 1 and m.held == 1
        assert np.allclose(m.correction, before)
        assert deg_between(m.orientation, prior) < 0.01       # painted (fill-only) at the prior
    else:
        assert res.ok, res
        assert m.registrar.verified == 1
        assert deg_between(m.orientation, qs[-1]) < 0.05
