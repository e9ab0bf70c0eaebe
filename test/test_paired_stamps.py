"""Frames lost upstream, counted against camera_info's stamps (core.sync.PairedStamps)."""

import numpy as np

from orientrack_ros.core.sync import PairedStamps


def run(keep, info_first=True, jitter=None, period=1 / 15):
    """Frames at ``period``; ``keep`` says which images arrive; every camera_info does."""
    c = PairedStamps()
    for k, kept in enumerate(keep):
        t = 100.0 + k * period
        if info_first:
            c.info(t)
        if kept:
            c.image(t)
        if not info_first:
            c.info(t)
    return c


def test_nearly_every_frame_lost_is_counted_exactly():
    rng = np.random.default_rng(1)
    keep = rng.random(600) < 0.08          # a link that carries 8 % of the images
    keep[-1] = True                        # the last one closes the count
    c = run(keep)
    assert c.trusted
    assert c.missing == int(np.count_nonzero(~keep))


def test_an_image_before_its_camera_info_is_not_lost():
    keep = np.ones(200, bool)
    keep[50:60] = False
    c = run(keep, info_first=False)
    assert c.trusted and c.missing == 10


def test_frames_lost_at_the_end_are_counted_once_older_than_the_horizon():
    c = PairedStamps(horizon=2.0)
    for k in range(300):
        t = 10.0 + k / 30
        c.info(t)
        if k < 100:
            c.image(t)
    # 200 infos without images; those more than 2 s (60 frames) older than the newest
    # are closed as lost, the rest may still come
    assert 200 - 61 <= c.missing <= 200 - 60


def test_a_late_image_is_taken_back_off_the_count():
    c = PairedStamps(horizon=0.5)
    for k in range(20):
        c.info(k * 0.1)
        if k < 3:
            c.image(k * 0.1)
    # no image after the third yet: those older than the horizon are closed as lost
    lost = c.lost
    assert lost > 0
    c.image(0.4)        # image 4 turns up late: it is paired, and 3 stays lost
    assert c.lost == lost - 1


def test_camera_info_at_its_own_rate_is_not_counted_against():
    c = PairedStamps()
    for k in range(300):
        t = 5.0 + k / 30
        if k % 30 == 0:
            c.info(t + 0.0123)      # a driver publishing camera_info at 1 Hz, own stamps
        c.image(t)
    assert not c.trusted and c.missing is None


def test_memory_stays_bounded_when_no_image_ever_comes():
    c = PairedStamps(max_len=100)
    for k in range(10000):
        c.info(k * 0.01)
    assert len(c._open) <= 100 + 200 and len(c._lost) <= 100


def test_the_last_frames_of_a_stream_are_closed_by_the_clock():
    c = PairedStamps(horizon=2.0)
    for k in range(100):
        c.info(k / 30, now=k / 30)
        if k < 90:
            c.image(k / 30)
    assert c.lost == 0          # the last ten may still come ...
    c.expire(now=99 / 30 + 1.0)
    assert c.lost == 0
    c.expire(now=99 / 30 + 2.5)
    assert c.lost == 10         # ... until they waited longer than the horizon


def lossy(n, p_image, p_info, seed, period=1 / 15):
    """n frames over a link that delivers each image and each camera_info at random."""
    rng = np.random.default_rng(seed)
    img, inf = rng.random(n) < p_image, rng.random(n) < p_info
    c = PairedStamps()
    for k in range(n):
        t = 50.0 + k * period
        if inf[k]:
            c.info(t, now=t)
        if img[k]:
            c.image(t)
    c.expire(now=50.0 + n * period + 10.0)
    return c, int(np.count_nonzero(~img))


def test_frames_lost_with_their_camera_info_are_counted_from_its_stamp_gaps():
    """A congested link: 6 % of the images and 83 % of the camera_info get through.
    camera_info without image alone would leave out the frames lost with theirs (17 %)."""
    for seed in range(3):
        c, lost = lossy(450, 0.06, 0.83, seed)
        assert c.trusted
        assert abs(c.missing - lost) <= 0.02 * lost, (c.missing, lost, c.lost)
        assert c.lost < 0.9 * lost          # what pairing alone counts


def test_no_image_at_all_counts_every_frame_camera_info_announced():
    c, lost = lossy(450, 0.0, 0.8, 4)
    assert lost == 450 and c.trusted
    assert abs(c.missing - lost) <= 0.02 * lost, c.missing


def test_a_link_that_carries_one_image_in_two_hundred_counts_the_other_199():
    """The multihost bad link, unpaced: one image of 200 got through, camera_info did."""
    for got in ([120], [3, 150], [0, 40, 80, 199]):
        c = PairedStamps()
        for k in range(200):
            c.info(k * 0.1, now=k * 0.1)
            if k in got:
                c.image(k * 0.1)
        c.expire(now=1e9)       # the stream's end: its last frames waited long enough
        assert c.trusted and c.missing == 200 - len(got), (got, c.missing)


def test_a_handful_of_images_beside_camera_info_at_its_own_rate_is_not_counted_against():
    c = PairedStamps()
    for k in range(200):
        t = 5.0 + k / 30
        c.info(t + 0.0123, now=t)       # own stamps, 30 Hz
        if k in (50, 150):
            c.image(t)
    c.expire(now=1e9)
    assert not c.trusted and c.missing is None
