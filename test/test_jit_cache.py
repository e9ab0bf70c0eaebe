"""Compiled kernels shipped in the install: instant first start, never a stale kernel.

The installed package (``make install``) carries ``orientrack_ros/_jit_cache``, compiled
by setup.py's build step; ``core/_jitcache.py`` decides where numba caches and copies
the shipped entries there.
"""

import ast
import filecmp
import os
import shutil
import subprocess
import sys
import textwrap

import pytest
import startup_probe
from rosutil import VENV_BIN

PKG = 'orientrack_ros'
SITE = subprocess.run([os.path.join(VENV_BIN, 'python'), '-c',
                       'import sysconfig; print(sysconfig.get_paths()["purelib"])'],
                      capture_output=True, text=True, cwd='/').stdout.strip()
INSTALLED = os.path.join(SITE, PKG)


def shipped(pkg_dir):
    return os.path.join(pkg_dir, '_jit_cache', 'core')


def assert_nothing_compiled(cache_dir, pkg_dir):
    """Every cache file in ``cache_dir`` is a shipped one, byte for byte: numba compiled
    nothing (it would have written a new data file or rewritten an index)."""
    names = sorted(f for f in os.listdir(cache_dir) if f.endswith(('.nbi', '.nbc')))
    assert names, f'nothing was loaded into {cache_dir}'
    for f in names:
        src = os.path.join(shipped(pkg_dir), f)
        assert os.path.exists(src) and filecmp.cmp(src, os.path.join(cache_dir, f),
                                                   shallow=False), f'{f} was compiled'


def copy_package(dst):
    """A copy of the installed package (no __pycache__) at ``dst/orientrack_ros``."""
    shutil.copytree(INSTALLED, os.path.join(dst, PKG),
                    ignore=shutil.ignore_patterns('__pycache__'))
    return os.path.join(dst, PKG)


STATS = '''
import json, sys
from numba.core.registry import CPUDispatcher
from orientrack_ros.core import _kernel, _smoother, blending, panorama, warmup
getattr(warmup, sys.argv[1])()
out = {}
for m in (_kernel, _smoother, blending, panorama):
    for n, d in vars(m).items():
        if isinstance(d, CPUDispatcher) and d.signatures:
            s = d.stats
            out[m.__name__.rsplit('.', 1)[1] + '.' + n] = [
                sum(s.cache_hits.values()), sum(s.cache_misses.values()), s.cache_path]
print(json.dumps(out))
'''


def kernel_stats(env, which='ukf', cwd='/'):
    """Cache hits, misses and folder of every kernel after ``warmup.<which>()``."""
    import json
    r = subprocess.run([os.path.join(VENV_BIN, 'python'), '-c', STATS, which], env=env,
                       capture_output=True, text=True, cwd=cwd, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def clean_env(**kw):
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(('NUMBA_', 'ORIENTRACK_JIT')) and k != 'PYTHONPATH'}
    env.update({k: str(v) for k, v in kw.items()})
    return env


def test_install_ships_a_compiled_cache_of_every_node_kernel():
    d = shipped(INSTALLED)
    names = os.listdir(d)
    for kernel in ('_kernel.ukf_step', '_kernel.run_batch', 'panorama._paint',
                   'registration._gn_accumulate', '_smoother.forward', '_smoother.backward',
                   'blending._compose'):
        assert any(n.startswith(kernel + '-') and n.endswith('.nbi') for n in names), kernel
    assert any(n.endswith('.nbc') for n in names)


@pytest.mark.parametrize('node', ['ukf_node', 'mosaic_node'])
def test_node_with_an_empty_cache_dir_outputs_without_compiling(node, tmp_path):
    cache = tmp_path / 'numba'
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache))
    r = startup_probe.PROBES[node](os.path.join(VENV_BIN, node), env)
    print(r)
    assert r.first is not None, r.log[-3000:]
    assert_nothing_compiled(cache / PKG / 'core', INSTALLED)


@pytest.mark.parametrize('node', ['ukf_node', 'mosaic_node'])
def test_colcon_installed_node_with_an_empty_cache_outputs_without_compiling(
        node, colcon_install, tmp_path):
    site = next((colcon_install / 'lib').glob('python3*/site-packages'))
    pkg = site / PKG
    assert os.path.isdir(shipped(pkg)), 'colcon build shipped no compiled kernels'
    cache = tmp_path / 'numba'
    env = dict(os.environ, PYTHONPATH=str(site), AMENT_PREFIX_PATH=str(colcon_install),
               NUMBA_CACHE_DIR=str(cache))
    r = startup_probe.PROBES[node](str(colcon_install / 'lib' / PKG / node), env)
    print(r)
    assert r.first is not None, r.log[-3000:]
    assert_nothing_compiled(cache / PKG / 'core', pkg)


def test_stamp_covers_every_core_file_and_only_those(tmp_path):
    pkg = copy_package(tmp_path)
    code = 'from orientrack_ros.core import _jitcache as J; print(J.source_stamp())'
    env = clean_env(PYTHONPATH=tmp_path)

    def stamp():
        r = subprocess.run([sys.executable, '-c', code], env=env, capture_output=True,
                           text=True, cwd='/')
        assert r.returncode == 0, r.stderr
        return r.stdout.strip()
    s0 = stamp()
    with open(os.path.join(pkg, 'nodes', 'qos.py'), 'a') as f:
        f.write('\n# not a kernel file\n')
    assert stamp() == s0
    seen = {s0}
    for name in ('blending.py', '_kernel.py', 'quaternion.py'):
        with open(os.path.join(pkg, 'core', name), 'a') as f:
            f.write('\n# edited\n')
        s = stamp()
        assert s not in seen, name
        seen.add(s)


def _disable_blend_sample(path):
    """Append a blend_sample that paints nothing, same parameters (panorama imports the
    last definition): a compiled _paint from before would still paint."""
    src = open(path).read()
    fn = next(n for n in ast.walk(ast.parse(src))
              if isinstance(n, ast.FunctionDef) and n.name == 'blend_sample')
    args = ', '.join(a.arg for a in fn.args.args)
    with open(path, 'a') as f:
        f.write(textwrap.dedent(f'''

            @njit(cache=True, nogil=True, inline='always')
            def blend_sample({args}):
                """Paint nothing (test edit)."""
                return 0
            '''))


PAINT = '''
import numpy as np
from orientrack_ros.core import panorama as P
m = P.Mosaic(128, 64, blend='overwrite')
cam = P.Camera.from_hfov(32, 24, 60.0)
m.add(np.full((24, 32, 3), 200, np.uint8), [0.0, 0.0, 0.0, 1.0], cam)
s = P._paint.stats
print(int(m.coverage().sum()), sum(s.cache_hits.values()), sum(s.cache_misses.values()))
'''


def _paint(env):
    r = subprocess.run([os.path.join(VENV_BIN, 'python'), '-c', PAINT], env=env,
                       capture_output=True, text=True, cwd='/', timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    return [int(v) for v in r.stdout.split()]


@pytest.mark.parametrize('locators', ['ours', 'numba'])
def test_editing_an_inlined_function_recompiles_its_callers(locators, tmp_path):
    """After an edit (or upgrade) of blending.py, _paint runs the new blend_sample.

    With numba's own locators (NUMBA_CACHE_LOCATOR_CLASSES) the stale _paint is loaded:
    the bug this guards against, shown so the check is known to catch it.
    """
    pkg = copy_package(tmp_path / 'pkg')
    shutil.rmtree(os.path.join(pkg, '_jit_cache'))
    env = clean_env(PYTHONPATH=tmp_path / 'pkg', NUMBA_CACHE_DIR=tmp_path / 'cache')
    if locators == 'numba':
        env['NUMBA_CACHE_LOCATOR_CLASSES'] = 'UserProvidedCacheLocator'
    painted, hits, misses = _paint(env)
    assert painted > 0 and misses == 1
    assert _paint(env) == [painted, 1, 0]          # cached
    _disable_blend_sample(os.path.join(pkg, 'core', 'blending.py'))
    painted_after, hits, misses = _paint(env)
    if locators == 'ours':
        assert (painted_after, hits, misses) == (0, 0, 1)
        assert _paint(env) == [0, 1, 0]            # the new one is cached in turn
    else:
        assert (painted_after, hits) == (painted, 1)   # stale: numba's stamp is per file


def test_stale_cache_left_by_an_upgrade_is_replaced_by_the_shipped_one(tmp_path):
    """pip leaves __pycache__/*.nbi behind; an index of another version is not used."""
    from numba.core.caching import IndexDataCacheFile
    pkg = copy_package(tmp_path / 'pkg')
    cache = tmp_path / 'cache' / PKG / 'core'
    cache.mkdir(parents=True)
    for f in os.listdir(shipped(pkg)):   # "the previous version": same entries, old stamp
        shutil.copy(os.path.join(shipped(pkg), f), cache / f)
        if f.endswith('.nbi'):
            idx = IndexDataCacheFile(str(cache), f[:-4], None)
            with open(cache / f, 'rb') as fh:
                import pickle
                pickle.load(fh)
                stamp, overloads = pickle.loads(fh.read())
            idx._save_index(overloads)   # the same entries under another stamp
            assert not IndexDataCacheFile(str(cache), f[:-4], stamp)._load_index()
    env = clean_env(PYTHONPATH=tmp_path / 'pkg', NUMBA_CACHE_DIR=tmp_path / 'cache')
    stats = kernel_stats(env)
    assert stats['_kernel.ukf_step'][:2] == [1, 0]
    assert_nothing_compiled(cache, pkg)


def _ro_run(tmp_path, script_env, mounts):
    """Run kernel_stats in a private mount namespace with ``mounts`` read-only."""
    if os.geteuid() != 0 or not shutil.which('unshare'):
        pytest.skip('needs root and unshare for a read-only bind mount')
    binds = ' && '.join(f'mount --bind -o ro {m} {m}' for m in mounts)
    py = os.path.join(VENV_BIN, 'python')
    cmd = ['unshare', '--mount', '--propagation', 'private', 'sh', '-c',
           f'{binds} && exec {py} -c "$0" ukf', STATS]
    # cwd read-only too: tempfile falls back to the working folder
    r = subprocess.run(cmd, env=script_env, capture_output=True, text=True, cwd=mounts[0],
                       timeout=600)
    if r.returncode != 0 and 'Traceback' not in r.stderr and (
            'unshare' in r.stderr or 'mount' in r.stderr):
        pytest.skip(f'cannot bind-mount here: {r.stderr.strip()}')   # no CAP_SYS_ADMIN
    assert r.returncode == 0, r.stderr[-3000:]
    import json
    return json.loads(r.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize('where', ['numba_cache_dir', 'user_cache', 'temp', 'nowhere'])
def test_read_only_install_loads_the_shipped_cache(where, tmp_path):
    """Install folder read-only (a system install, a container image): the kernels are
    loaded from the shipped cache into the first writable cache folder, or compiled in
    memory when nothing at all is writable (numba alone would refuse to import)."""
    ro = tmp_path / 'ro'
    copy_package(ro)
    home = ro / 'home'
    home.mkdir()
    env = clean_env(PYTHONPATH=ro, HOME=home, XDG_CACHE_HOME=ro / 'xdg', TMPDIR=ro / 'tmp')
    mounts = [str(ro)]
    if where == 'numba_cache_dir':
        env['NUMBA_CACHE_DIR'] = str(tmp_path / 'nc')
        expect = tmp_path / 'nc' / PKG / 'core'
    elif where == 'user_cache':
        env['XDG_CACHE_HOME'] = str(tmp_path / 'xdg')
        expect = tmp_path / 'xdg' / PKG / 'numba' / 'core'
    elif where == 'temp':
        env['TMPDIR'] = str(tmp_path / 'tmp')
        (tmp_path / 'tmp').mkdir()
        expect = tmp_path / 'tmp' / f'{PKG}-numba-{os.getuid()}' / 'core'
    else:
        mounts += ['/tmp', '/var/tmp']   # tempfile's fallbacks
        expect = None
    stats = _ro_run(tmp_path, env, mounts)
    hits, misses, path = stats['_kernel.ukf_step']
    if expect is None:
        assert (hits, misses, path) == (0, 1, None)   # compiled, not cached: still runs
    else:
        assert (hits, misses, path) == (1, 0, str(expect))
        assert_nothing_compiled(expect, str(ro / PKG))
