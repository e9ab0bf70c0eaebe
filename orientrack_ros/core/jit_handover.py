"""Run on a pure-Python/numpy path until the compiled (numba) kernels are ready.

numba compiles on first use, or loads its cache. With a cold cache (a fresh install,
an upgrade, a read-only install folder, an empty ``NUMBA_CACHE_DIR``) compiling the UKF
kernel takes 8-30 s, and compiling holds the GIL, so it cannot run in a thread of a node
that must answer its callbacks. :class:`KernelHandover` instead

1. starts a **subprocess** that imports a warm-up function and calls it: numba compiles
   and writes its cache (the same ``NUMBA_CACHE_DIR`` or in-tree/user cache the node
   uses: the environment is inherited);
2. when that process has succeeded, loads the now cached kernels in a **thread** of
   this process (calling the same warm-up function: a cache load, about 0.3-0.6 s, in
   short GIL slices: callbacks see stalls of at most ~0.1 s instead of seconds);
3. reports ``ready``; the owner switches from its fallback (numpy reference) to the
   compiled kernels at a point of its choosing, handing over its state.

Meanwhile the owner computes with the fallback: same numbers, slower. A fallback
written for numba (a jitted function) runs as plain Python with :func:`pure_python`,
which also swaps the jitted functions it calls for their Python versions, so the
fallback never triggers a compilation itself.

Use (any node with numba kernels)::

    handover = KernelHandover('orientrack_ros.core.ukf:warm_up_kernels', 'UKF kernel')
    handover.start()
    ...                       # in a timer or before each batch:
    if handover.poll() == 'ready' and not switched:
        switch_to_compiled()  # hand the state over; no compile happens here any more
"""

import os
import subprocess
import sys
import threading
import time
import types

#: states of :meth:`KernelHandover.poll`
STATES = ('not started', 'compiling', 'loading', 'ready', 'failed')


def pure_python(fn, _done=None):
    """Plain-Python version of a numba-jitted function (and of the jitted functions it calls).

    A function that is not jitted is returned unchanged. Without numba everything is
    already plain Python.
    """
    py = getattr(fn, 'py_func', None)
    if py is None:
        return fn
    done = {} if _done is None else _done
    if fn in done:
        return done[fn]
    g = dict(py.__globals__)
    new = types.FunctionType(py.__code__, g, py.__name__, py.__defaults__, py.__closure__)
    new.__doc__, new.__module__ = py.__doc__, py.__module__
    done[fn] = new
    for name in py.__code__.co_names:
        v = g.get(name)
        if v is not None and hasattr(v, 'py_func'):
            g[name] = pure_python(v, done)
    return new


def is_cached(dispatcher):
    """Tell whether numba's cache holds a current entry (source unchanged) for ``dispatcher``."""
    try:
        return bool(dispatcher._cache._cache_file._load_index())
    except Exception:  # noqa: BLE001 - no numba, no cache, another numba version
        return False


def _warm_up_code(target):
    module, func = target.split(':')
    return (f'import importlib, sys\n'
            f'importlib.import_module({module!r}).{func}()\n'
            f'print("compiled", flush=True)\n')


class KernelHandover:
    """Compile numba kernels in a subprocess, then load them here; see the module doc.

    :param target: ``'package.module:function'``: a function without arguments that
        calls every kernel the owner will use with the argument types it will use
        (so the cache holds exactly those). It runs in the subprocess, then here.
    :param name: for messages.
    :param dispatchers: the jitted functions ``target`` compiles: when numba's cache
        already holds each of them (a valid index), the subprocess is skipped and
        :meth:`start` loads the cache itself (``ready`` when it returns).
    :param env: environment of the subprocess (default: this process's).
    """

    def __init__(self, target, name='kernel', dispatchers=(), env=None):
        self.target = target
        self.name = name
        self._dispatchers = tuple(dispatchers)
        self._env = env
        self._proc = None
        self._thread = None
        self._t0 = None
        self.state = 'not started'
        self.error = ''
        self.compile_seconds = None   #: subprocess start to exit
        self.load_seconds = None      #: in-process cache load
        self.ready_after = None       #: start() to ready, s

    def start(self):
        """Start compiling in the background (returns at once)."""
        if self.state != 'not started':
            return
        self._t0 = time.perf_counter()
        if self._dispatchers and all(is_cached(d) for d in self._dispatchers):
            # a warm cache: load it now (a fraction of a second), the owner starts compiled
            self.compile_seconds = 0.0
            self.state = 'loading'
            self._load()
            return
        self._proc = subprocess.Popen(
            [sys.executable, '-c', _warm_up_code(self.target)], env=self._env,
            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True)
        self.state = 'compiling'

    def poll(self):
        """Advance and return the state: 'compiling', 'loading', 'ready' or 'failed'."""
        if self.state == 'compiling' and self._proc.poll() is not None:
            out = self._proc.stdout.read()
            self._proc.stdout.close()
            self.compile_seconds = time.perf_counter() - self._t0
            if self._proc.returncode != 0 or 'compiled' not in out:
                self.state = 'failed'
                lines = [ln for ln in out.strip().splitlines() if ln.strip()]
                self.error = (f'{self.name}: background compilation failed (exit '
                              f'{self._proc.returncode}): {lines[-1] if lines else "no output"}')
            else:
                self._start_loading()
        return self.state

    def _start_loading(self):
        self.state = 'loading'
        self._thread = threading.Thread(target=self._load, daemon=True,
                                        name=f'{self.name} loader')
        self._thread.start()

    def _load(self):
        t = time.perf_counter()
        try:
            module, func = self.target.split(':')
            import importlib
            getattr(importlib.import_module(module), func)()
        except Exception as e:  # noqa: BLE001 - reported through the state
            self.error = f'{self.name}: loading the compiled kernel failed: {e}'
            self.state = 'failed'
            return
        self.load_seconds = time.perf_counter() - t
        self.ready_after = time.perf_counter() - self._t0
        self.state = 'ready'

    def stop(self):
        """End the compiling subprocess if it still runs (shutdown)."""
        if self._proc is not None and self._proc.poll() is None:
            self._proc.kill()
            self._proc.wait(5)
            self._proc.stdout.close()

    def describe(self):
        """One line for logs and diagnostics."""
        if self.state == 'ready':
            if not self.compile_seconds:
                return f'compiled ({self.name} loaded from the numba cache in ' \
                       f'{self.load_seconds:.2f} s)'
            return (f'compiled ({self.name} compiled in {self.compile_seconds:.2f} s in a '
                    f'subprocess, loaded in {self.load_seconds:.2f} s)')
        if self.state == 'failed':
            return f'numpy reference ({self.error})'
        return f'numpy reference ({self.name} {self.state})'


def cache_dir_note():
    """Where numba's cache goes, for logs: NUMBA_CACHE_DIR or the default."""
    d = os.environ.get('NUMBA_CACHE_DIR')
    return f'NUMBA_CACHE_DIR={d}' if d else 'numba default cache location'
