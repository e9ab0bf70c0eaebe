"""choose_shed: which frame a painter that cannot keep up drops (plain numpy, no ROS)."""

import numpy as np
import pytest

from orientrack_ros.core import panorama as P
from orientrack_ros.core import quaternion as quat
from orientrack_ros.core.shedding import choose_shed, novelty

NEAR = np.radians(1.0)


def yaw(*deg):
    d = np.radians(np.asarray(deg, dtype=float))
    return quat.from_euler(np.stack([np.zeros_like(d), np.zeros_like(d), d], -1))


def test_a_resting_camera_sheds_a_repeat_and_keeps_the_new_view():
    # the painter took a frame at 0 deg; waiting: more at rest and a quick look at 40 deg
    prev = yaw(0.0)[0]
    for queue, new_view in ((yaw(0.0, 0.01, 40.0, 40.02), 2), (yaw(0.0, 40.0, 0.0, 0.01), 1),
                            (yaw(40.0, 0.01, 0.02, 0.0), 0), (yaw(0.01, 40.0, 0.02), 1)):
        k, near = choose_shed(prev, queue, NEAR)
        assert near and k != new_view, (queue, k)
        # shed on and on: one 40 deg frame stays (the rest view is painted already)
        q = list(queue)
        while len(q) > 1:
            k, near = choose_shed(prev, q, NEAR)
            assert near, (q, k)
            del q[k]
        assert abs(np.degrees(quat.to_euler(np.array(q))[0, 2]) - 40.0) < 0.1, q


def test_exact_repeats_shed_the_oldest_of_them():
    queue = yaw(10.0, 10.0, 10.0, 10.0)
    assert choose_shed(yaw(0.0)[0], queue, NEAR) == (0, True)
    # the first has only the frames after it to compare with before anything was painted
    assert choose_shed(None, queue, NEAR) == (0, True)


def test_when_every_frame_is_a_new_view_the_most_overlapped_one_goes():
    # a fast turn in 10 deg steps with one 4 deg step: the oldest of the two 4 deg apart
    assert choose_shed(yaw(0.0)[0], yaw(10.0, 20.0, 24.0, 34.0, 44.0), NEAR) == (1, False)
    # a look away and back: the frame next to where the camera is back goes, not the view
    # away (3 deg from the resting view at 0; the view away is 40 deg from all others)
    assert choose_shed(yaw(0.0)[0], yaw(10.0, 50.0, 3.0), NEAR) == (2, False)
    # with nothing painted yet and two frames, the oldest goes (the old policy)
    assert choose_shed(None, yaw(0.0, 30.0), NEAR) == (0, False)


def test_novelty_compares_with_a_window_of_frames_around_each():
    deg = [0.0, 20.0, 40.0, 60.0, 80.0, 1.5]
    a = np.degrees(novelty(None, yaw(*deg), window=8))
    assert np.allclose(a, [1.5, 18.5, 20.0, 20.0, 20.0, 1.5])
    a = np.degrees(novelty(None, yaw(*deg), window=2))
    assert np.allclose(a, [20.0, 20.0, 20.0, 20.0, 20.0, 58.5])
    a = np.degrees(novelty(yaw(61.0)[0], yaw(*deg), window=1))
    assert np.allclose(a, [20.0, 20.0, 20.0, 20.0, 20.0, 78.5])


def test_oldest_policy_is_the_old_one_whatever_the_frames_show():
    for queue in (yaw(0.0, 0.0, 40.0, 40.0), yaw(0.0, 10.0, 20.0, 30.0)):
        assert choose_shed(yaw(0.0)[0], queue, NEAR, 'oldest') == (0, False)
    with pytest.raises(ValueError):
        choose_shed(None, queue, NEAR, 'newest')


def test_near_duplicate_threshold_is_an_angle_of_any_axis():
    # 0.5 deg of roll or pitch is as near as 0.5 deg of yaw; 2 deg is not
    base = quat.from_euler(np.array([0.0, 0.2, 1.0]))
    for axis in np.eye(3):
        q = np.stack([base, quat.multiply(base, quat.from_rotvec(np.radians(0.5) * axis)),
                      quat.multiply(base, quat.from_rotvec(np.radians(20.0) * axis))])
        assert choose_shed(None, q, NEAR) == (0, True)
        assert choose_shed(None, q, np.radians(0.4))[1] is False


def test_shedding_near_duplicates_keeps_the_panorama_of_a_rest_turn_rest_sequence_whole():
    """Shed until a quarter of the frames remain: the coverage of all of them is kept."""
    cam = P.Camera.from_hfov(64, 48, 60.0)
    rng = np.random.default_rng(1)
    # rest at 0, a quick turn 0 -> 120 (two frames), rest at 120: small jitter at rest
    deg = np.concatenate([rng.normal(0.0, 0.05, 12), [40.0, 80.0],
                          120.0 + rng.normal(0.0, 0.05, 12)])
    qs = yaw(*deg)

    def coverage(frames, keep=None):
        m = P.Mosaic(360, 180, blend='overwrite', registration='off')
        for q in frames:
            m.add(np.full((48, 64, 3), 200, np.uint8), q, cam)
        return m.wsum > 0

    def run(policy, backlog=3, paint_every=3):
        # a painter that takes one frame while three arrive
        painted, queue, prev = [], [], None
        for k, q in enumerate(qs):
            queue.append(q)
            while len(queue) > backlog:
                i, _ = choose_shed(prev, queue, NEAR, policy)
                del queue[i]
            if k % paint_every == 0:
                prev = queue.pop(0)
                painted.append(prev)
        return painted + queue

    full = coverage(qs)
    for policy, complete in (('near_duplicate', True), ('oldest', False)):
        cov = coverage(run(policy))
        assert not np.any(cov & ~full)
        assert (np.count_nonzero(full & ~cov) == 0) == complete, policy
