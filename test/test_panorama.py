"""Panorama geometry and the mosaic canvas (numpy, no ROS)."""

import os

import numpy as np
import pytest
from conftest import DATA

from orientrack_ros.core import image_quality as IQ
from orientrack_ros.core import panorama as P
from orientrack_ros.core import quaternion as quat
from orientrack_ros.core.errors import OrientrackError
from orientrack_ros.core.sync import GapCounter, OrientationBuffer

W, H = 512, 256
CAM = P.Camera.from_hfov(160, 120, 60.0)


def psnr(a, b, mask):
    err = a[mask].astype(float) - b[mask].astype(float)
    return 10 * np.log10(255.0 ** 2 / np.mean(err ** 2))


def test_projection_conventions():
    # east (+x) at the centre column, north (+y) half-way to the left edge, up at the top
    u, v = P.world_to_canvas(np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [-1.0, 0, 0]]),
                             W, H)
    assert u[0] == pytest.approx(W / 2) and v[0] == pytest.approx(H / 2)
    assert u[1] == pytest.approx(W / 4)
    assert v[2] == pytest.approx(0.0)
    assert u[3] % W == pytest.approx(0.0)
    az, el = P.canvas_angles(W, H)
    assert az[W // 2] == pytest.approx(-np.pi / W)
    assert el[0] == pytest.approx(np.pi / 2 - np.pi / H / 2)
    # the camera looks along body +x: the image centre sees the body x axis
    m = P.camera_matrix(quat.from_euler([0.0, 0.0, 0.0]))
    assert np.allclose(m @ np.array([1.0, 0, 0]), [0, 0, 1])      # optical z
    assert np.allclose(m @ np.array([0, -1.0, 0]), [1, 0, 0])     # optical x = body -y
    assert np.allclose(m @ np.array([0, 0, -1.0]), [0, 1, 0])     # optical y = body -z


def test_yawed_camera_paints_where_the_convention_says():
    mosaic = P.Mosaic(W, H, blend='overwrite')
    frame = np.full((CAM.height, CAM.width, 3), 200, np.uint8)
    mosaic.add(frame, quat.from_euler([0, 0, np.pi / 2]), CAM)   # looking north
    cols = np.nonzero(mosaic.coverage().any(axis=0))[0]
    assert abs(np.mean(cols) - W / 4) < 2                         # centred on u = W/4
    assert np.ptp(cols) == pytest.approx(W * 60 / 360, abs=3)     # 60 degrees wide


def test_footprint_finds_every_pixel_a_frame_paints():
    scene = P.procedural_scene(W, H, seed=1)
    rng = np.random.default_rng(0)
    for _ in range(12):
        q = quat.from_euler(rng.uniform([-0.5, -1.5, -np.pi], [0.5, 1.5, np.pi]))
        frame = P.render_view(scene, q, CAM, supersample=1)
        fast = P.Mosaic(W, H, blend='feather')
        fast.add(frame, q, CAM)
        full = P.Mosaic(W, H, blend='feather')
        full.footprint = lambda q, cam: (np.arange(H), np.arange(W))   # brute force
        full.add(frame, q, CAM)
        assert np.array_equal(fast.coverage(), full.coverage())
        assert np.allclose(fast.acc, full.acc)


def test_frames_across_the_seam_and_over_the_pole():
    mosaic = P.Mosaic(W, H, blend='feather')
    frame = np.full((CAM.height, CAM.width, 3), 90, np.uint8)
    mosaic.add(frame, quat.from_euler([0, 0, np.pi]), CAM)        # looking west: wraps
    cov = mosaic.coverage()
    assert cov[:, :5].any() and cov[:, -5:].any()
    mosaic.reset()
    mosaic.add(frame, quat.from_euler([0, -np.pi / 2, 0]), CAM)   # looking straight up
    cov = mosaic.coverage()
    assert cov[0].all()                                           # the whole top row
    assert not cov[H // 2:].any()


@pytest.mark.parametrize('blend', P.BLENDS)
def test_stitching_known_rotations_reproduces_the_scene(blend):
    scene = P.procedural_scene(1024, 512, seed=2)
    cam = P.Camera.from_hfov(320, 240, 60.0)
    mosaic = P.Mosaic(1024, 512, blend=blend)
    for yaw in np.arange(0, 360, 30):
        for pitch in (-25, 25):
            q = quat.from_euler(np.radians([5.0, pitch, yaw]))
            mosaic.add(P.render_view(scene, q, cam), q, cam)
    img, cov = mosaic.render()
    assert cov.mean() > 0.45
    assert psnr(img, scene, cov) > 30.0


@pytest.mark.skipif(not os.path.isfile(os.path.join(DATA, 'panoramas', 'examplepano.jpg')),
                    reason='examplepano.jpg not present')
def test_real_panorama_psnr_above_30db():
    import cv2
    src = cv2.cvtColor(cv2.imread(os.path.join(DATA, 'panoramas', 'examplepano.jpg')),
                       cv2.COLOR_BGR2RGB)
    ref = cv2.resize(src, (2048, 1024), interpolation=cv2.INTER_AREA)
    cam = P.Camera.from_hfov(320, 240, 60.0)
    mosaic = P.Mosaic(blend='two_band')
    for yaw in np.arange(0, 360, 24):
        for pitch in (-30, 0, 30):
            q = quat.from_euler(np.radians([3.0, pitch, yaw]))
            mosaic.add(P.render_view(src, q, cam, supersample=3), q, cam)
    img, cov = mosaic.render()
    assert cov.mean() > 0.5
    assert psnr(img, ref, cov) > 30.0


def test_wrong_orientation_is_visible_as_error():
    scene = P.procedural_scene(1024, 512, seed=2)
    cam = P.Camera.from_hfov(320, 240, 60.0)
    mosaic = P.Mosaic(1024, 512)
    for yaw in np.arange(0, 360, 30):
        q = quat.from_euler(np.radians([0.0, 0.0, yaw]))
        bad = quat.from_euler(np.radians([0.0, 0.0, yaw + 2.0]))   # 2 degrees off
        mosaic.add(P.render_view(scene, q, cam), bad, cam)
    img, cov = mosaic.render()
    assert psnr(img, scene, cov) < 22.0


def misregistered_pan(scene, cam, n, px_error, seed=0):
    """A slow pan (n frames over 360 deg, pitch swaying); every other frame's orientation
    rotated by px_error frame pixels about a random axis. Yields (frame, true q, used q)."""
    rng = np.random.default_rng(seed)
    view = P.ViewRenderer(scene, cam)
    err = px_error * 2 * np.arctan(cam.width / 2 / cam.fx) / cam.width
    for k in range(n):
        q = quat.from_euler(np.radians([2 * np.sin(k / 5.0), 15 * np.sin(4 * np.pi * k / n),
                                        360.0 * k / n]))
        ax = rng.normal(size=3)
        ax *= np.sin(err / 2) / np.linalg.norm(ax)
        yield view.render(q), q, quat.multiply(np.r_[ax, np.cos(err / 2)], q) if k % 2 else q


def paint_both(views, blend, cam):
    """The panorama painted with the true and with the misregistered orientations."""
    good, bad = P.Mosaic(1024, 512, blend=blend), P.Mosaic(1024, 512, blend=blend)
    for frame, q, q_bad in views:
        good.add(frame, q, cam)
        bad.add(frame, q_bad, cam)
    (img_good, cov_good), (img_bad, cov_bad) = good.render(), bad.render()
    return img_good, img_bad, cov_good & cov_bad


def test_two_pixel_misregistration_leaves_no_stripes_with_the_seam_blend():
    # 6 canvas px between frames (a 10 frames/s camera turning 22 deg/s): with 'two_band'
    # the most central frame changes every few pixels, so alternately misregistered
    # frames make saw-tooth edges; 'seam' takes the sharp band from key frames in large
    # regions and cross-fades it at their seams. Scene blurred by 1 px: the residual
    # then measures edges, not the resampling of pixel noise.
    import cv2
    scene = cv2.GaussianBlur(P.procedural_scene(1024, 512, seed=3), (0, 0), 1.0)
    cam = P.Camera.from_hfov(160, 120, 60.0)
    views = list(misregistered_pan(scene, cam, 160, 2.0))
    found = {}
    for blend in ('two_band', 'feather', 'seam'):
        good, bad, cov = paint_both(views, blend, cam)
        # what a misregistration cannot explain by a local shift: stripes, saw-teeth
        found[blend] = (IQ.unexplained_residual(bad, good, cov).mean(),
                        IQ.sharpness_ratio(bad, good, cov))
    assert found['two_band'][0] > 3.0, found      # the measure sees two_band's stripes
    assert found['feather'][1] < 0.8, found       # and the feather's ghosting
    assert found['seam'][0] < 3.0, found          # seam: neither stripes...
    assert found['seam'][1] > 0.8, found          # ...nor ghosting


def test_seam_blend_key_frames_follow_coverage_not_frame_rate():
    scene = P.procedural_scene(1024, 512, seed=3)
    cam = P.Camera.from_hfov(160, 120, 60.0)
    view = P.ViewRenderer(scene, cam)
    keys = []
    for n in (60, 240):                          # the same pan at 4x the frame rate
        m = P.Mosaic(1024, 512, blend='seam')
        for k in range(n):
            q = quat.from_euler(np.radians([0.0, 0.0, 180.0 * k / n]))
            m.add(view.render(q), q, cam)
        keys.append(m.key_frames)
    assert 6 <= keys[0] <= 20 and abs(keys[1] - keys[0]) <= 0.3 * keys[0], keys
    # a resting camera adds no key frame
    q = quat.from_euler([0.0, 0.0, 0.0])
    before = m.key_frames
    for _ in range(30):
        m.add(view.render(q), q, cam)
    assert m.key_frames == before
    m.reset()
    assert m.key_frames == 0


def test_bad_arguments_raise_clear_errors():
    with pytest.raises(OrientrackError, match='blend'):
        P.Mosaic(W, H, blend='magic')
    with pytest.raises(OrientrackError, match='projection'):
        P.Mosaic(W, H, projection='fisheye')
    with pytest.raises(OrientrackError, match='rotation'):
        P.Mosaic(W, H, extrinsic=np.ones((3, 3)))
    m = P.Mosaic(W, H)
    with pytest.raises(OrientrackError, match='camera is'):
        m.add(np.zeros((10, 10, 3), np.uint8), [0, 0, 0, 1], CAM)
    with pytest.raises(OrientrackError, match='uint8'):
        m.add(np.zeros((120, 160, 3), np.float32), [0, 0, 0, 1], CAM)


def test_cylindrical_canvas_keeps_the_horizon_straight():
    m = P.Mosaic(W, H, projection='cylindrical', blend='overwrite')
    frame = np.full((CAM.height, CAM.width, 3), 120, np.uint8)
    m.add(frame, quat.from_euler([0, 0, 0.3]), CAM)
    rows = np.nonzero(m.coverage().any(axis=1))[0]
    assert rows.min() < H / 2 < rows.max()


def test_orientation_buffer_slerps_and_refuses_gaps():
    b = OrientationBuffer(span=1.0, max_gap=0.05)
    q0 = quat.from_euler([0, 0, 0.0])
    q1 = quat.from_euler([0, 0, 0.1])
    assert b.at(1.0) == (None, 'empty')
    b.add(1.00, q0)
    b.add(1.02, q1)
    q, why = b.at(1.005)
    assert why == '' and quat.to_euler(q)[2] == pytest.approx(0.025)
    assert b.at(1.03)[1] == 'not_yet'
    assert b.at(0.99)[1] == 'too_old'
    assert not b.add(1.01, q0)             # not newer
    b.add(1.2, q0)
    assert b.at(1.1)[1] == 'gap'
    for k in range(200):
        b.add(1.3 + 0.01 * k, q0)
    assert b.oldest >= b.newest - 1.0      # bounded by span


def count_gaps(stamps, **kw):
    g = GapCounter(**kw)
    for dt in np.diff(stamps):
        g.add(dt)
    for _ in range(g.delay + 1):           # the stream goes on regularly afterwards
        g.add(g.period)
    assert g.pending == 0 and g.missing == g.confirmed
    return g.missing


def runs_lost(rng, n, runs, longest, lo, hi):
    """Keep-mask of ``n`` samples: ``runs`` runs of 5..longest-1 lost, starting in [lo, hi)."""
    keep = np.ones(n, bool)
    for s0 in rng.choice(np.arange(lo, hi), runs, replace=False):
        keep[s0:s0 + rng.integers(5, longest)] = False
    return keep


def test_gap_counter_counts_lost_samples_not_late_ones():
    rng = np.random.default_rng(0)
    t = np.arange(20000) * 1e-3
    lost = np.sort(rng.choice(np.arange(100, 19900), 300, replace=False))
    assert count_gaps(np.delete(t, lost)) == 300
    # a publisher stamping at publish time: 2 % of the samples come 1-4 ms late and
    # the next ones catch up at once (stamps a few us apart); none is lost
    late = t + rng.normal(0, 2e-5, t.size)
    for k in rng.choice(np.arange(100, 19900), 400, replace=False):
        d = rng.uniform(1e-3, 4e-3)
        late[k:k + int(d / 1e-3) + 1] = np.maximum(late[k:k + int(d / 1e-3) + 1], t[k] + d)
        late[k:k + 6] += np.arange(6) * 1e-6
    late = np.maximum.accumulate(late) + np.arange(t.size) * 1e-9
    assert count_gaps(late) <= 10
    # ... and losses among late samples are still counted (2 % of the real loss)
    assert abs(count_gaps(np.delete(late, lost)) - 300) <= 6
    # heavy loss from a reader that falls behind: runs of 5-80 samples missing
    keep = runs_lost(rng, t.size, 60, 80, 100, 19000)
    real = int((~keep).sum())
    assert abs(count_gaps(t[keep]) - real) <= 0.02 * real
    assert abs(count_gaps(late[keep]) - real) <= 0.02 * real
    # losing most frames (a slow best-effort reader): a low quantile finds the period
    frames = np.arange(3000) / 30.0
    keep = np.sort(rng.choice(frames.size, 900, replace=False))
    missing = count_gaps(frames[keep], quantile=0.1, hold=3, window=100)
    assert abs(missing - (keep[-1] - keep[0] + 1 - keep.size)) <= 0.05 * 2100


def test_gap_counter_gives_back_long_late_runs_at_5_khz():
    # a 5 kHz driver stamping at publish time on a busy machine: every 0.04-0.6 s it
    # stalls 5-50 ms (up to 250 samples, longer than the two blocks a loss is confirmed
    # over), then catches up publishing every 15 us; none is lost, so whatever such a
    # run added while it looked like a loss must be given back
    rng = np.random.default_rng(3)
    p, n = 2e-4, 100000
    sched = np.arange(n) * p
    st = sched + np.abs(rng.normal(0, 5e-6, n))
    k = 0
    while True:
        k += int(rng.integers(200, 3000))
        if k >= n:
            break
        late = sched[k] + rng.uniform(5e-3, 5e-2)
        while k < n and late > sched[k]:
            st[k], late, k = late, late + 1.5e-5, k + 1
    assert count_gaps(st) == 0
    # the same with runs of 5-150 samples lost: within 2 % of the real loss
    keep = np.ones(n, bool)
    k = 0
    while True:
        k += int(rng.integers(100, 500))
        if k >= n - 200:
            break
        m = int(rng.integers(5, 150))
        keep[k:k + m] = False
        k += m
    real = int((~keep).sum())
    assert abs(count_gaps(st[keep]) - real) <= 0.02 * real


def test_gap_counter_keeps_its_period_through_a_slow_catch_up():
    # a 5 kHz publisher starved for 0.3 s, then catching up at its own top speed, one
    # sample every 0.9 periods, for seconds: those steps are not the period
    rng = np.random.default_rng(5)
    p, n = 2e-4, 100000
    st = np.arange(n) * p + np.abs(rng.normal(0, 3e-6, n))
    late, k = st[20000] + 0.3, 20000
    while late > st[k]:
        st[k], late, k = late, late + 0.9 * p, k + 1
    assert k > 30000                       # over 2 s of catch-up
    keep = runs_lost(rng, n, 300, 80, 100, n - 200)
    real = int((~keep).sum())
    assert count_gaps(st) == 0
    assert abs(count_gaps(st[keep]) - real) <= 0.02 * real


def stalled_1_khz(seed, longest):
    """1 kHz stamps taken at publish time by a driver that stalls up to ``longest`` s.

    Each stall (one in 0.2-3 s, the first within 0.3 s of the start) is followed by a
    catch-up at the driver's top speed (10-300 us a sample); none is lost.
    """
    rng = np.random.default_rng(seed)
    p, n = 1e-3, 20000
    sched = np.arange(n) * p
    st = sched + np.abs(rng.normal(0, 2e-5, n))
    k = int(rng.integers(0, 300))
    while k < n - 3000:
        late = sched[k] + rng.uniform(0.005, longest)
        step = rng.uniform(1e-5, 3e-4)
        while late > sched[k]:
            st[k], late, k = late, late + step, k + 1
        k += int(rng.integers(200, 3000))
    return st


@pytest.mark.parametrize('seed', range(8))
def test_gap_counter_keeps_its_period_through_long_stalls_at_1_khz(seed):
    # stalls of up to 0.5-1 s: the catch-up bursts fill the period window for several
    # estimates; taking their steps for a faster source counted 459-12772 samples lost
    # of none (the samples never run ahead of the schedule they had)
    st = stalled_1_khz(seed, [0.5, 1.0][seed % 2])
    assert count_gaps(st, quantile=0.1, hold=20) <= 5   # of 20 000 (0 to 4 seen)
    # the same with runs of 5-60 samples lost: within 2 % of the real loss
    rng = np.random.default_rng(100 + seed)
    keep = runs_lost(rng, st.size, 60, 60, 100, st.size - 3000)
    real = int((~keep).sum())
    assert abs(count_gaps(st[keep], quantile=0.1, hold=20) - real) <= 0.02 * real


def starved_5_khz(seed):
    """5 kHz stamped at publish time by a driver that is starved now and then.

    Every 1-4 s it can only publish every 1.5-1.7 periods (its own top speed, +-5 %)
    for 0.5-1.5 s, falling behind, then catches up at 15 us a sample; none is lost.
    """
    rng = np.random.default_rng(seed)
    p, n = 2e-4, 100000
    sched = np.arange(n) * p
    st = sched + np.abs(rng.normal(0, 5e-6, n))
    k = int(rng.integers(2000, 5000))
    while k < n - 20000:
        late, speed = sched[k], rng.uniform(1.5, 1.7) * p
        end = sched[k] + rng.uniform(0.5, 1.5)
        while late < end:
            st[k], late, k = late, late + speed * rng.uniform(0.95, 1.05), k + 1
        while late > sched[k]:
            st[k], late, k = late, late + 1.5e-5, k + 1
        k += int(rng.integers(5000, 20000))
    return st


@pytest.mark.parametrize('seed', range(4))
def test_gap_counter_keeps_its_period_while_a_starved_driver_falls_behind(seed):
    # the steps of a driver publishing at its own top speed are 1.5-1.7 periods for
    # seconds: three estimates agreed on that longer 'period' (node_rate at 5 kHz:
    # inferred -15 % of the real loss); the samples come back on schedule afterwards
    st = starved_5_khz(seed)
    assert count_gaps(st) <= 20   # of 100 000 (5 to 17 seen)
    rng = np.random.default_rng(200 + seed)
    keep = runs_lost(rng, st.size, 400, 100, 100, st.size - 20000)
    real = int((~keep).sum())
    assert abs(count_gaps(st[keep]) - real) <= 0.02 * real


def test_gap_counter_finds_the_period_of_a_driver_that_sleeps_and_catches_up():
    # stamps a ukf_node received in benchmarks/node_rate.py --rate 5000 (session 10): the
    # driver stamps at publish time and sleeps between sends, so it wakes late by the
    # timer slack, is descheduled for up to 88 ms and catches up 5-10 us a sample; no
    # step is typically one period. 1100 of the first 50 526 samples were lost (the
    # node's reader queue overflowed). The floor fits had slid to a period 0.9 % short
    # and confirmed it, counting 43 % too many lost (1572)
    trace = np.load(os.path.join(os.path.dirname(__file__), 'data',
                                 'stamps_5khz_sleeping_driver.npz'))
    ns = int(trace['first_ns']) + np.concatenate(
        [[0], np.cumsum(trace['steps_ns'].astype(np.int64))])
    stamps = (ns // 1_000_000_000).astype(float) + (ns % 1_000_000_000) * 1e-9  # as the node
    real = int(trace['lost'])
    assert abs(count_gaps(stamps) - real) <= 0.02 * real
