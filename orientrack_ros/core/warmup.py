"""Compile (or load from the cache) every numba kernel the nodes and tools use.

The nodes call :func:`ukf` and :func:`mosaic` before they create their topics; the
package build calls :func:`build_cache` (``setup.py``) so that an install ships the
compiled kernels (see :mod:`._jitcache`). Tiny inputs with the types real data has:
numba compiles one entry per argument type signature.
"""

import importlib
import os
import pkgutil
import sys
import time

import numpy as np


def ukf(params=None):
    """Compile the causal filter's kernels (``OrientationUKF.warm_up``)."""
    from .ukf import OrientationUKF
    OrientationUKF(params).warm_up()


def offline():
    """Compile the batch filter and smoother kernels (``estimate_orientation``, tools)."""
    from .ukf import estimate_orientation
    n = 300
    t = np.arange(n) * 0.01
    gyro = np.zeros((n, 3))
    gyro[150:, 2] = 0.5
    accel = np.tile([0.0, 0.0, 9.81], (n, 1))
    for smooth in (False, True):
        for bias in (False, True):
            estimate_orientation(t, gyro, accel, smooth=smooth, estimate_bias=bias)


def mosaic(projection='equirectangular', extrinsic=None):
    """Compile every kernel the mosaic uses (paint, register, render) on a small canvas.

    Then the first frames are not stalled by numba: compiling the registration kernels
    alone takes over a second with a cold cache. Registration is compiled whatever
    ``registration`` says, since it can be switched on at run time.
    """
    from . import registration
    from .panorama import BLENDS, Camera, Mosaic
    registration.warm_up()
    cam = Camera.from_hfov(64, 48, 60.0)
    frame = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    for blend in BLENDS:
        m = Mosaic(256, 128, projection, blend, extrinsic, registration='rotation',
                   register_age=1)
        for yaw in (0.0, 0.002, 0.004, 0.006):
            m.add(frame, [0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)], cam)
        m.render()


def compile_all():
    """Compile every kernel of the package; also call any core module's ``warm_up()``.

    :returns: list of (name, seconds).
    """
    from .panorama import PROJECTIONS
    steps = [('ukf', ukf), ('offline', offline)]
    steps += [(f'mosaic {p}', lambda p=p: mosaic(p)) for p in PROJECTIONS]
    for info in pkgutil.iter_modules(sys.modules[__package__].__path__):
        if info.name == 'warmup':
            continue
        mod = importlib.import_module(f'{__package__}.{info.name}')
        fn = getattr(mod, 'warm_up', None)
        if callable(fn) and getattr(fn, '__module__', None) == mod.__name__:
            steps.append((f'{info.name}.warm_up', fn))
    times = []
    for name, fn in steps:
        t0 = time.perf_counter()
        fn()
        times.append((name, time.perf_counter() - t0))
    return times


def build_cache():
    """Compile every kernel into ``$ORIENTRACK_JIT_CACHE_BUILD`` (called by setup.py).

    Prints the time of each step and the number of cache files written.
    """
    from . import _jitcache
    out = os.environ.get(_jitcache.BUILD_ENV)
    if not out:
        raise SystemExit(f'{_jitcache.BUILD_ENV} is not set')
    t0 = time.perf_counter()
    times = compile_all()
    files = [f for _, _, fs in os.walk(out) for f in fs if f.endswith(('.nbi', '.nbc'))]
    steps = ', '.join(f'{n} {s:.1f} s' for n, s in times)
    print(f'orientrack_ros: compiled kernels into {out}: {len(files)} files in '
          f'{time.perf_counter() - t0:.1f} s ({steps})')
    if not files:
        raise SystemExit('no cache files were written')


if __name__ == '__main__':
    build_cache()
