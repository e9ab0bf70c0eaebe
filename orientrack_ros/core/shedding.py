"""Which frame a painter that cannot keep up sheds: the one that adds least new view.

A mosaic that paints slower than frames arrive keeps a short queue (``max_backlog``) and
drops one frame per arrival past it. Dropping the oldest sheds frames regardless of what
they show: when the camera rests or turns slowly most frames repeat what was just
painted, while a frame of a new view (a quick turn) may be the one lost, and its region
stays a hole. :func:`choose_shed` looks at the orientations instead (plain numpy).
"""

import numpy as np

from . import quaternion as quat

#: ``near_duplicate``: the frame that adds least new view (see :func:`choose_shed`);
#: ``oldest``: the oldest waiting frame (the policy before, kept for comparison)
SHED_POLICIES = ('near_duplicate', 'oldest')


#: each frame is compared with this many frames on either side of it (and the last one
#: painted): a camera turning away and back shows a view the queue already holds
WINDOW = 8


def novelty(prev, queue, window=WINDOW):
    """(n,) angle (rad) from each frame of ``queue`` to the nearest frame around it.

    ``queue`` is the (n, 4) orientations (x, y, z, w) of the frames waiting to be painted
    plus the one just arrived (last), in order; ``prev`` that of the last frame handed to
    the painter (None before the first). A frame is compared with the ``window`` frames
    before and after it in that chain; inf where it has none.
    """
    q = np.asarray(queue, dtype=float).reshape(-1, 4)
    chain = q if prev is None else np.vstack([np.asarray(prev, float).reshape(1, 4), q])
    m = chain.shape[0]
    out = np.full(m, np.inf)
    for d in range(1, min(int(window), m - 1) + 1):
        a = quat.angle_between(chain[:-d], chain[d:])     # chain[c] to chain[c + d]
        out[:-d] = np.minimum(out[:-d], a)
        out[d:] = np.minimum(out[d:], a)
    return out[m - q.shape[0]:]


def choose_shed(prev, queue, near_rad, policy='near_duplicate', window=WINDOW):
    """``(index, near)``: which frame of ``queue`` to drop, and whether it is a near duplicate.

    ``prev`` and ``queue`` as in :func:`novelty`. The frame nearest in orientation to
    another one around it adds the least new view: it is dropped (ties: the oldest), a
    near duplicate (``near`` True) when that angle is under ``near_rad`` (rad); when every
    frame shows a new view the one most overlapped still goes first (``near`` False).
    ``policy='oldest'`` returns ``(0, False)``: the oldest, whatever it shows.
    """
    if policy not in SHED_POLICIES:
        raise ValueError(f'policy must be one of {", ".join(SHED_POLICIES)}, got {policy!r}')
    if len(queue) == 0:
        raise ValueError('queue is empty')
    if policy == 'oldest':
        return 0, False
    a = novelty(prev, queue, window)
    i = int(np.argmin(a))
    return i, bool(a[i] < near_rad)
