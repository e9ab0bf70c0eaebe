"""Where numba caches this package's kernels, and how a cache compiled at build time is used.

numba's own cache locators key each compiled function on its own source file and write
next to it (``__pycache__``) or under ``NUMBA_CACHE_DIR``. For this package that has two
flaws, both fixed by :class:`PackageCacheLocator`, which numba consults first for every
``cache=True`` function defined in this package (and only for those):

* **Staleness.** Our kernels inline or link functions of other files
  (``panorama._paint`` calls ``blending.blend_sample``, the smoother the UKF kernel).
  A stamp of the function's own file lets numba load a compiled ``_paint`` that still
  contains the old ``blend_sample`` after an upgrade or an edit (pip does not remove
  ``__pycache__/*.nbi``/``*.nbc``). Here the stamp is a hash of every ``core/*.py``.
* **Cold start.** A fresh install, an empty ``NUMBA_CACHE_DIR`` or a read-only install
  folder means compiling for 10-30 s. The package build compiles every kernel into
  ``orientrack_ros/_jit_cache/`` (``setup.py``'s ``build_py``, with
  ``ORIENTRACK_JIT_CACHE_BUILD`` set), and the locator copies a function's shipped
  entries into the cache folder it chose when that folder has none (or only stale ones).
  The shipped folder is only read: a read-only install works.

Cache folder, first writable of: ``$NUMBA_CACHE_DIR/orientrack_ros/<subpackage>``; the
source file's ``__pycache__``; ``${XDG_CACHE_HOME:-~/.cache}/orientrack_ros/numba/...``;
a private (0700, owned by this user) folder in the temp directory. If none is writable
:func:`njit` compiles in memory (numba alone would fail with "cannot cache function").
Compiled entries are also keyed (by numba) on the numba and Python versions, the
function's bytecode and the CPU: a cache built on another CPU model is not loaded,
numba then compiles as usual.
"""

import functools
import glob
import hashlib
import os
import shutil
import sys
import tempfile
import uuid

import numba
from numba.core import caching, config

# numba internals this module builds on (numba 0.68); without them numba caches as usual
_LOCATOR_BASE = getattr(caching, '_CacheLocator', None)
_CACHE_IMPL = getattr(caching, 'CacheImpl', None) or getattr(caching, '_CacheImpl', None)
COMPATIBLE = None not in (_LOCATOR_BASE, _CACHE_IMPL,
                          getattr(caching, 'IndexDataCacheFile', None))

#: the orientrack_ros package folder this module belongs to
PKG_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
#: folder (inside the package) of the cache compiled at build time
SHIPPED = os.path.join(PKG_ROOT, '_jit_cache')
#: set to a folder, the package's kernels are cached there only (the build uses it)
BUILD_ENV = 'ORIENTRACK_JIT_CACHE_BUILD'


class NoWritableCache(RuntimeError):
    """No cache folder for a package function is writable (:func:`njit` then skips caching)."""


def relative_dir(py_file):
    """Return the folder of ``py_file`` relative to the package ('core'), None outside."""
    try:
        rel = os.path.relpath(os.path.realpath(py_file), os.path.realpath(PKG_ROOT))
    except ValueError:   # another drive (Windows)
        return None
    if rel.startswith(os.pardir) or os.path.isabs(rel) or not rel.endswith('.py'):
        return None
    return os.path.dirname(rel) or '.'


def source_stamp(py_file=None):
    """Hash of every ``core/*.py`` (and of ``py_file`` when it lives elsewhere).

    Any edit to any kernel file changes the stamp of every kernel: a compiled function
    never outlives a change of a function it inlines or calls.
    """
    files = sorted(glob.glob(os.path.join(PKG_ROOT, 'core', '*.py')))
    if py_file is not None and os.path.realpath(py_file) not in {
            os.path.realpath(f) for f in files}:
        files.append(py_file)
    key = []
    for f in files:
        st = os.stat(f)
        key.append((f, st.st_mtime_ns, st.st_size))
    return _hash_files(tuple(key))


@functools.lru_cache(maxsize=None)
def _hash_files(key):
    # keyed on mtime and size too, so a file edited while the process runs is re-hashed
    h = hashlib.sha256()
    for f, _, _ in key:
        h.update(os.path.basename(f).encode() + b'\0')
        with open(f, 'rb') as fh:
            h.update(fh.read())
        h.update(b'\0')
    return h.hexdigest()


def user_cache_root():
    """``${XDG_CACHE_HOME:-~/.cache}/orientrack_ros/numba``."""
    base = os.environ.get('XDG_CACHE_HOME') or os.path.join(os.path.expanduser('~'), '.cache')
    return os.path.join(base, 'orientrack_ros', 'numba')


def _private_temp_root():
    """Return a folder in the temp directory only this user can write, or None."""
    try:
        root = os.path.join(tempfile.gettempdir(), f'orientrack_ros-numba-{os.getuid()}')
        os.makedirs(root, mode=0o700, exist_ok=True)
        st = os.lstat(root)
    except (OSError, AttributeError):   # AttributeError: no os.getuid (Windows)
        return None
    # cached files are machine code that gets loaded: refuse a folder others can write
    if not os.path.isdir(root) or os.path.islink(root) or st.st_uid != os.getuid() \
            or st.st_mode & 0o022:
        return None
    return root


def candidate_dirs(py_file):
    """Yield the cache folders for a package function, in order of preference."""
    rel = relative_dir(py_file)
    build = os.environ.get(BUILD_ENV)
    if build:
        yield os.path.join(build, rel)
        return
    if config.CACHE_DIR:
        yield os.path.join(config.CACHE_DIR, 'orientrack_ros', rel)
    yield os.path.join(os.path.dirname(py_file), '__pycache__')
    yield os.path.join(user_cache_root(), rel)
    tmp = _private_temp_root()   # only when the others failed: it creates a folder
    if tmp is not None:
        yield os.path.join(tmp, rel)


def filename_base(py_func, py_file):
    """Return numba's file name base of a function's cache entries (as ``CacheImpl``)."""
    modname = os.path.splitext(os.path.basename(py_file))[0]
    qualname = getattr(py_func, '__qualname__', py_func.__name__)
    fullname = f'{modname}.{qualname}'.replace('<', '').replace('>', '')
    return '%s-%s.py%d%d%s' % (fullname, py_func.__code__.co_firstlineno,
                               sys.version_info[0], sys.version_info[1],
                               getattr(sys, 'abiflags', ''))


def _copy_atomic(src, dst):
    tmp = f'{dst}.tmp.{uuid.uuid4().hex[:16]}'
    try:
        shutil.copyfile(src, tmp)
        os.replace(tmp, dst)
    except OSError:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def seed_from_shipped(py_func, py_file, cache_path, stamp):
    """Copy the shipped entries of one function into ``cache_path`` where it lacks them.

    :returns: number of compiled entries copied (0: nothing shipped, shipped stale, or
        the cache already holds them).
    """
    rel = relative_dir(py_file)
    shipped = os.path.join(SHIPPED, rel)
    if not os.path.isdir(shipped) or os.path.realpath(shipped) == os.path.realpath(cache_path):
        return 0
    base = filename_base(py_func, py_file)
    copied = 0
    # numba's plain functions use `base`; library caches (cfunc, ufuncs) prefix it
    for index in glob.glob(os.path.join(glob.escape(shipped), f'*{glob.escape(base)}.nbi')):
        name = os.path.basename(index)[:-len('.nbi')]
        if name != base and not name.endswith('-' + base):
            continue
        src = caching.IndexDataCacheFile(shipped, name, stamp)
        have = src._load_index()   # {} when stale (other stamp or numba version)
        if not have:
            continue
        dst = caching.IndexDataCacheFile(cache_path, name, stamp)
        present = dst._load_index()
        missing = [k for k in have if k not in present]
        if not missing:
            continue
        if not present:   # the usual case: copy the files, the index last
            for data_name in set(have.values()):
                _copy_atomic(os.path.join(shipped, data_name),
                             os.path.join(cache_path, data_name))
            _copy_atomic(index, os.path.join(cache_path, name + '.nbi'))
        else:             # a fresh local cache with other signatures: add the shipped ones
            for k in missing:
                data = src.load(k)
                if data is not None:
                    dst.save(k, data)
        copied += len(missing)
    return copied


class PackageCacheLocator(_LOCATOR_BASE or object):
    """numba cache locator for the functions of this package (see the module docstring)."""

    _orientrack = True

    def __init__(self, py_func, py_file, cache_path):
        self._py_file = py_file
        self._lineno = py_func.__code__.co_firstlineno
        self._cache_path = cache_path

    def get_cache_path(self):
        """Folder of this function's cache entries."""
        return self._cache_path

    def get_source_stamp(self):
        """Hash of every kernel source file (:func:`source_stamp`)."""
        return source_stamp(self._py_file)

    def get_disambiguator(self):
        """First line number, as numba's own locators."""
        return str(self._lineno)

    @classmethod
    def from_function(cls, py_func, py_file):
        """Locator for a function of this package; None for any other (numba's decide)."""
        if relative_dir(py_file) is None or not os.path.exists(py_file):
            return None
        for path in candidate_dirs(py_file):
            self = cls(py_func, py_file, path)
            try:
                self.ensure_cache_path()
            except OSError:
                continue
            if not os.environ.get(BUILD_ENV):
                try:
                    seed_from_shipped(py_func, py_file, path, self.get_source_stamp())
                except Exception:   # noqa: BLE001 - a damaged shipped cache: just compile
                    pass
            return self
        raise NoWritableCache(f'no writable numba cache folder for {py_file}')


def install():
    """Put :class:`PackageCacheLocator` first in numba's locator list (idempotent)."""
    if not COMPATIBLE:
        import warnings
        warnings.warn(f'orientrack_ros: numba {numba.__version__} lacks the cache internals '
                      'the shipped kernel cache needs: kernels compile on first use')
        return
    impl = _CACHE_IMPL
    classes = [c for c in impl._locator_classes if not getattr(c, '_orientrack', False)]
    impl._locator_classes = [PackageCacheLocator] + classes


def njit(*args, **kwargs):
    """``numba.njit``; with ``cache=True`` and no writable cache folder, compile in memory."""
    if len(args) == 1 and callable(args[0]) and not kwargs:
        return njit()(args[0])

    def decorate(fn):
        try:
            return numba.njit(*args, **kwargs)(fn)
        except NoWritableCache:
            return numba.njit(*args, **dict(kwargs, cache=False))(fn)
    return decorate


install()
