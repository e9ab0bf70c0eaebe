"""Two test hosts on one machine: network namespaces joined by a shaped veth pair.

Needs root and ``ip`` (iproute2) with ``ip netns``; :func:`unavailable` says why not.
Each :class:`Link` makes two namespaces (names unique per run: pid + random) whose only
interfaces are their loopback and one end of a veth pair, addressed in 198.18.0.0/30
(the RFC 2544 benchmarking range, which exists only inside them). Shaping uses ``tc``
on both veth ends (egress shapes each direction); ``netem`` is used only where the
kernel has it (:func:`netem_available`). Every link is removed in every outcome:
:meth:`Link.close` (also a context manager), an ``atexit`` hook, SIGINT/SIGTERM/SIGHUP
handlers that clean up before the default action, and at creation a sweep of
namespaces left by runs of this module whose process no longer exists (SIGKILL).
"""

import atexit
import os
import re
import secrets
import shutil
import signal
import subprocess
import threading

from .core.errors import OrientrackError

PREFIX = 'ortk'                        #: namespace names: ortk<pid>-<hex>-<role>
ADDRESSES = ('198.18.0.1', '198.18.0.2')   #: robot, station (prefix /30)

#: link conditions: tc qdisc arguments after ``root`` (None: no shaping)
CONDITIONS = {
    'unshaped': None,
    # a good Wi-Fi: 50 Mbit/s bottleneck, 100 ms of queue
    'good': 'tbf rate 50mbit burst 256kbit latency 100ms',
    # a congested one: 10 Mbit/s, a short queue (50 ms): delay under load, tail drops
    'bad': 'tbf rate 10mbit burst 32kbit latency 50ms',
    # with netem (only where the kernel has it): delay, jitter and random loss on top of
    # a 10 Mbit/s rate
    'lossy_netem': 'netem delay 20ms 5ms loss 1% rate 10mbit limit 100',
}
NETEM_CONDITIONS = ('lossy_netem',)

_LIVE = []
_LOCK = threading.Lock()
_HANDLERS_INSTALLED = False


def _ip(*args, check=True):
    r = subprocess.run(['ip', *args], capture_output=True, text=True)
    if check and r.returncode != 0:
        raise OrientrackError(f'ip {" ".join(args)} failed: {r.stderr.strip()}')
    return r


def _tc(ns, *args, check=True):
    r = subprocess.run(['ip', 'netns', 'exec', ns, 'tc', *args], capture_output=True,
                       text=True)
    if check and r.returncode != 0:
        raise OrientrackError(f'tc {" ".join(args)} in {ns} failed: {r.stderr.strip()}')
    return r


def unavailable():
    """Why two namespaces cannot be made here (None if they can)."""
    if os.geteuid() != 0:
        return 'network namespaces need root (ip netns add)'
    if shutil.which('ip') is None:
        return 'iproute2 (ip) is not installed'
    if shutil.which('tc') is None:
        return 'tc (iproute2) is not installed'
    name = f'{PREFIX}{os.getpid()}-probe{secrets.token_hex(2)}'
    r = _ip('netns', 'add', name, check=False)
    if r.returncode != 0:
        return f'ip netns add failed: {r.stderr.strip()}'
    _ip('netns', 'del', name, check=False)
    return None


def netem_available():
    """Tell whether ``tc qdisc add ... netem`` works here (tried on a scratch veth)."""
    with Link() as link:
        r = _tc(link.robot, 'qdisc', 'add', 'dev', link.robot_if, 'root', 'netem',
                'delay', '1ms', check=False)
        return r.returncode == 0


def available_conditions():
    """Return the :data:`CONDITIONS` this kernel can run, and why the others not."""
    ok, skipped = [], {}
    has_netem = netem_available()
    for name in CONDITIONS:
        if name in NETEM_CONDITIONS and not has_netem:
            skipped[name] = 'no netem in this kernel (Specified qdisc kind is unknown)'
        else:
            ok.append(name)
    return ok, skipped


def _pid_alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def sweep_stale():
    """Delete namespaces of this module whose creating process is gone; return them."""
    r = _ip('netns', 'list', check=False)
    gone = []
    for line in r.stdout.splitlines():
        name = line.split()[0] if line.split() else ''
        m = re.fullmatch(PREFIX + r'(\d+)-[\w-]+', name)
        if m and not _pid_alive(int(m.group(1))):
            _ip('netns', 'del', name, check=False)
            gone.append(name)
    return gone


def _cleanup_all():
    with _LOCK:
        links = list(_LIVE)
    for link in links:
        link.close()


def _install_handlers():
    global _HANDLERS_INSTALLED
    if _HANDLERS_INSTALLED:
        return
    _HANDLERS_INSTALLED = True
    atexit.register(_cleanup_all)
    if threading.current_thread() is not threading.main_thread():
        return
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        previous = signal.getsignal(sig)

        def handler(signum, frame, previous=previous):
            _cleanup_all()
            if callable(previous):
                previous(signum, frame)
            elif previous == signal.SIG_DFL:
                signal.signal(signum, signal.SIG_DFL)
                os.kill(os.getpid(), signum)
        signal.signal(sig, handler)


class Link:
    """Namespaces ``robot`` and ``station`` joined by one veth pair.

    ``exec_argv(ns, argv)`` runs a command inside one; ``shape(condition)`` sets the
    qdisc of both ends; ``cut()`` / ``restore()`` take the link down and up;
    ``counters()`` reads bytes and tc drops. Close it (or use ``with``) to remove it all.
    """

    def __init__(self):
        _install_handlers()
        sweep_stale()
        tag = f'{os.getpid()}-{secrets.token_hex(3)}'
        self.robot, self.station = f'{PREFIX}{tag}-r', f'{PREFIX}{tag}-s'
        short = f'{os.getpid() % 100000}{secrets.token_hex(2)}'
        self.robot_if, self.station_if = f'ok{short}r', f'ok{short}s'   # <= 15 chars
        self.robot_addr, self.station_addr = ADDRESSES
        self.condition = 'unshaped'
        self._closed = False
        with _LOCK:
            _LIVE.append(self)
        try:
            self._create()
        except BaseException:
            self.close()
            raise

    def _create(self):
        _ip('netns', 'add', self.robot)
        _ip('netns', 'add', self.station)
        _ip('link', 'add', self.robot_if, 'netns', self.robot, 'type', 'veth', 'peer', 'name',
            self.station_if, 'netns', self.station)
        for ns, dev, addr in ((self.robot, self.robot_if, self.robot_addr),
                              (self.station, self.station_if, self.station_addr)):
            # no IPv6 at all: nothing but the IPv4 /30 and loopback exists in there
            subprocess.run(['ip', 'netns', 'exec', ns, 'sysctl', '-q', '-w',
                            'net.ipv6.conf.all.disable_ipv6=1'], capture_output=True)
            _ip('-n', ns, 'addr', 'add', f'{addr}/30', 'dev', dev)
            _ip('-n', ns, 'link', 'set', 'lo', 'up')
            _ip('-n', ns, 'link', 'set', dev, 'up')

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def namespaces(self):
        """(robot, station) namespace names."""
        return self.robot, self.station

    def peer_of(self, ns):
        """Return the other host's address: ROS_STATIC_PEERS for processes in ``ns``."""
        return self.station_addr if ns == self.robot else self.robot_addr

    def exec_argv(self, ns, argv, env=None):
        """Command line running ``argv`` in namespace ``ns`` with ``env`` set (dict)."""
        pre = ['ip', 'netns', 'exec', ns]
        if env:
            pre += ['env', *[f'{k}={v}' for k, v in env.items()]]
        return pre + list(argv)

    def shape(self, condition):
        """Apply a :data:`CONDITIONS` entry (or a raw qdisc string) to both ends."""
        spec = CONDITIONS.get(condition, condition)
        for ns, dev in ((self.robot, self.robot_if), (self.station, self.station_if)):
            _tc(ns, 'qdisc', 'del', 'dev', dev, 'root', check=False)
            if spec:
                _tc(ns, 'qdisc', 'add', 'dev', dev, 'root', *spec.split())
        self.condition = condition

    def cut(self):
        """Take the link down (the peer end loses carrier: nothing crosses either way)."""
        _ip('-n', self.robot, 'link', 'set', self.robot_if, 'down')

    def restore(self):
        """Bring the link up again (addresses and the /30 route come back with it)."""
        _ip('-n', self.robot, 'link', 'set', self.robot_if, 'up')

    def counters(self):
        """{'robot'|'station': {'tx_bytes', 'rx_bytes', 'tx_packets', 'qdisc_drops'}}."""
        out = {}
        for role, ns, dev in (('robot', self.robot, self.robot_if),
                              ('station', self.station, self.station_if)):
            c = {}
            for k in ('tx_bytes', 'rx_bytes', 'tx_packets', 'rx_packets'):
                r = subprocess.run(['ip', 'netns', 'exec', ns, 'cat',
                                    f'/sys/class/net/{dev}/statistics/{k}'],
                                   capture_output=True, text=True)
                c[k] = int(r.stdout.strip() or 0)
            r = _tc(ns, '-s', 'qdisc', 'show', 'dev', dev, check=False)
            m = re.search(r'dropped (\d+)', r.stdout)
            c['qdisc_drops'] = int(m.group(1)) if m else 0
            out[role] = c
        return out

    def close(self):
        """Delete both namespaces (and with them the veth pair). Idempotent."""
        if self._closed:
            return
        self._closed = True
        for ns in (self.robot, self.station):
            _ip('netns', 'del', ns, check=False)
        with _LOCK:
            if self in _LIVE:
                _LIVE.remove(self)
