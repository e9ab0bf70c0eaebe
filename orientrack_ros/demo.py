"""The built-in demo: bag_replay -> ukf_node -> mosaic_node over DDS, then evaluation.

Each node runs in its own process (or all three in one, ``single_process``), the
consumers on ``use_sim_time`` from the replay's ``/clock``; a recorder process writes
what the graph publishes to ``<out>/output_bag``; then the orientation is scored against
the ground truth of the input bag and ``panorama.png``, ``orientation.png`` and
``report.md`` are written.
"""

import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np

from .core.errors import OrientrackError

NODES = ('ukf_node', 'mosaic_node', 'bag_replay', 'recorder', 'orientrack_graph')


def ros_env(domain_id=None):
    """Environment for a child rclpy process: localhost discovery (the network rule)."""
    env = dict(os.environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    if domain_id is not None:
        env['ROS_DOMAIN_ID'] = str(domain_id)
    env.setdefault('PYTHONUNBUFFERED', '1')
    env.setdefault('RCUTILS_COLORIZED_OUTPUT', '0')
    return env


def executable(name):
    """Find an installed console script: beside this Python, beside the running script.

    The second is colcon's ``lib/orientrack_ros`` (``ros2 run orientrack_ros orientrack
    demo``), which is not on PATH; then PATH.
    """
    for d in (os.path.dirname(sys.executable), os.path.dirname(os.path.abspath(sys.argv[0]))):
        p = os.path.join(d, name)
        if os.path.exists(p):
            return p
    found = shutil.which(name)
    if not found:
        raise OrientrackError(f'{name} is not installed (pip install . or colcon build)')
    return found


def config_file(name):
    """Find the installed ``share/orientrack_ros/config/<name>``, or the source tree's."""
    here = os.path.dirname(os.path.abspath(__file__))
    for c in (os.path.join(sys.prefix, 'share', 'orientrack_ros', 'config', name),
              os.path.join(here, '..', 'config', name)):
        if os.path.isfile(c):
            return os.path.abspath(c)
    return None


class Proc:
    """A node in its own process group, output kept in a log file.

    Stopped with SIGINT (or another signal) to the whole group, SIGKILL if it hangs.
    The tests use the same class to run nodes for real.
    """

    def __init__(self, name, args=(), log_dir=None, env=None, argv=None):
        """Start the installed executable ``name`` with ``args``, or ``argv`` as given."""
        import tempfile
        self.name = name
        self.log_path = os.path.join(log_dir or tempfile.mkdtemp(), f'{name}.log')
        self._log = open(self.log_path, 'w')
        self.proc = subprocess.Popen(list(argv) if argv is not None else
                                     [executable(name), *args], stdout=self._log,
                                     stderr=subprocess.STDOUT, start_new_session=True,
                                     env=env if env is not None else dict(os.environ))

    def output(self):
        """All output so far."""
        if not self._log.closed:
            self._log.flush()
        with open(self.log_path) as f:
            return f.read()

    def wait_for_output(self, text, timeout=20.0):
        """Wait for ``text`` (or any of a tuple of texts) in the output; True if it came."""
        texts = (text,) if isinstance(text, str) else tuple(text)
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if any(t in self.output() for t in texts):
                return True
            if self.proc.poll() is not None:
                return any(t in self.output() for t in texts)
            time.sleep(0.05)
        return False

    def alive(self):
        """Return True while the process runs."""
        return self.proc.poll() is None

    def stop(self, sig=signal.SIGINT, timeout=15.0):
        """Send ``sig`` to the process group and wait; return the exit code."""
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, sig)
                self.proc.wait(timeout)
            except ProcessLookupError:
                pass
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        self._log.close()
        return self.proc.returncode


def _params(name):
    c = config_file(f'{name}.yaml')
    return ['--params-file', c] if c else []


def run_graph(bag, out, rate=1.0, single_process=False, domain_id=None, timeout=None,
              blend=None, log=print):
    """Replay ``bag`` through the graph, recording its outputs to ``out/output_bag``.

    :returns: dict with the recorded bag path, per-node exit codes and log paths.
    """
    from .io.bags import BagSource
    env = ros_env(domain_id)
    logs = os.path.join(out, 'logs')
    os.makedirs(logs, exist_ok=True)
    rec_bag = os.path.join(out, 'output_bag')
    if os.path.exists(rec_bag):
        shutil.rmtree(rec_bag)
    with BagSource(bag) as b:
        span = b.duration
        # a bag with CompressedImage frames only: the mosaic reads those
        compressed = ('/camera/image_raw' not in b.topics
                      and '/camera/image_raw/compressed' in b.topics)
    img_topic = '/camera/image_raw/compressed' if compressed else '/camera/image_raw'
    timeout = timeout or span / rate + 120.0
    sim = ['-p', 'use_sim_time:=true']
    consumers = ['--ros-args', '-p', 'input_reliability:=reliable', '-p', 'input_depth:=1000']
    mosaic_args = ['-p', 'image_reliability:=reliable',
                   '-p', 'image_depth:=50', '-p', 'publish_rate:=1.0',
                   '-p', f'image_transport:={"compressed" if compressed else "raw"}']
    if blend:   # else the node's default
        mosaic_args += ['-p', f'blend:={blend}']
    from .io.importers import GT_TOPIC
    from .nodes.recorder import DEFAULT_TOPICS
    # the recorder also takes the ground truth from the replay, and the replay waits for
    # that subscription too: once it is matched, the recorder's participant and the
    # graph's know each other, and the recorder subscribed to the consumers' outputs in
    # the same discovery pass (it subscribes to every requested topic it sees), so their
    # first outputs are recorded (else a late discovery loses up to 3 s of them)
    replay_args = ['-p', f'bag:={os.path.abspath(bag)}', '-p', f'rate:={rate}',
                   '-p', f"wait_for_subscribers:=['/imu/data_raw', '{img_topic}', "
                   f"'{GT_TOPIC}']", '-p', 'wait_timeout:=60.0']
    rec_topics = "['" + "', '".join([*DEFAULT_TOPICS, GT_TOPIC]) + "']"

    procs = []
    codes = {}
    t0 = time.monotonic()
    try:
        procs.append(Proc('recorder', ['--ros-args', '-p', f'output:={rec_bag}',
                                       '-p', f'topics:={rec_topics}'], logs, env))
        if single_process:
            graph = Proc('orientrack_graph', ['--sim-time', '--ros-args', *_params('ukf_node'),
                                              *_params('mosaic_node'), *_params('bag_replay'),
                                              *consumers[1:], *mosaic_args, *replay_args],
                         logs, env)
            procs.append(graph)
            player = graph
        else:
            ukf = Proc('ukf_node', [*consumers[:1], *_params('ukf_node'), *consumers[1:], *sim],
                       logs, env)
            mosaic = Proc('mosaic_node', ['--ros-args', *_params('mosaic_node'), *mosaic_args,
                                          *sim], logs, env)
            procs += [ukf, mosaic]
            for p, text in ((ukf, 'subscribed'), (mosaic, 'subscribed')):
                if not p.wait_for_output(text, 90):
                    raise OrientrackError(f'{p.name} did not start: {p.output()[-2000:]}')
            player = Proc('bag_replay', ['--ros-args', *_params('bag_replay'), *replay_args],
                          logs, env)
            procs.append(player)
        log(f'replaying {bag} ({span:.1f} s at rate {rate:g}) through '
            f'{"one process" if single_process else "separate processes"}; logs in {logs}')
        try:
            player.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            raise OrientrackError(f'replay did not finish in {timeout:.0f} s') from None
        codes[player.name] = player.proc.returncode
        if player.proc.returncode != 0:
            raise OrientrackError(f'{player.name} failed ({player.proc.returncode}): '
                                  f'{player.output()[-2000:]}')
        time.sleep(2.5)   # the last panorama (published at 1 Hz) and diagnostics
    finally:
        for p in reversed(procs):
            if p.name != 'recorder':
                codes[p.name] = p.stop()
        for p in procs:
            if p.name == 'recorder':
                codes[p.name] = p.stop()
    return {'bag': rec_bag, 'codes': codes, 'logs': logs, 'wall': time.monotonic() - t0}


def _last_diagnostics(bag):
    """{status name: {key: value}} of the newest /diagnostics of each node."""
    from .io.bags import BagSource
    out = {}
    with BagSource(bag) as b:
        if '/diagnostics' not in b.topics:
            return out
        for _, arr in b.read_topic('/diagnostics'):
            for st in arr.status:
                out[st.name] = {kv.key: kv.value for kv in st.values}
    return out


def _last_image(bag, topic):
    """Return the newest image on ``topic`` as (H, W, 3) uint8 RGB, or None."""
    from .io.bags import BagSource
    from .nodes.conversions import image_to_rgb
    with BagSource(bag) as b:
        if topic not in b.topics:
            return None
        msgs = b.read_topic(topic)
    return image_to_rgb(msgs[-1][1]) if msgs else None


def _diag(diags, suffix):
    for name, vals in diags.items():
        if name.endswith(suffix):
            return vals
    return {}


def run_demo(out='out/demo', duration=40.0, rate=1.0, seed=0, bag=None, single_process=False,
             domain_id=None, log=print):
    """Run the demo end to end; return the report dict (errors, counts, times, paths)."""
    from .evaluation import evaluate, read_streams, score_mosaic
    from .io.importers import write_synth
    from .io.synth import SynthConfig
    from .io.images import save_panorama
    t_start = time.monotonic()
    os.makedirs(out, exist_ok=True)
    if bag is None:
        bag = os.path.join(out, 'input_bag')
        s = write_synth(bag, SynthConfig(duration=duration, seed=seed), overwrite=True)
        log(s.text())
    g = run_graph(bag, out, rate=rate, single_process=single_process, domain_id=domain_id,
                  log=log)
    bad = {k: v for k, v in g['codes'].items() if v != 0}
    if bad:
        raise OrientrackError(f'nodes exited with errors {bad}; see {g["logs"]}')
    inp = read_streams(bag)
    res = read_streams(g['bag'])
    if res.est_t is None:
        raise OrientrackError(f'no orientation was recorded; see {g["logs"]}')
    report = {'bag': bag, 'output_bag': g['bag'], 'wall_s': g['wall']}
    files = []
    if inp.gt_t is not None:
        ev = evaluate(res.est_t, res.est_q, inp.gt_t, inp.gt_q, inp.imu_t, inp.gyro, inp.accel,
                      plot=os.path.join(out, 'orientation.png'),
                      title=f'{os.path.basename(os.path.abspath(bag))}: orientation from '
                      f'ukf_node ({res.est_topic}) against ground truth')
        if res.mosaic_t is not None and res.mosaic_t.shape[0] >= 2:
            ev.extra = score_mosaic(res.mosaic_t, res.mosaic_q, res.est_t, res.est_q,
                                    inp.gt_t, inp.gt_q)
        report['evaluation'] = ev
        files.append('orientation.png')
    pano = _last_image(g['bag'], '/panorama')
    cov = _last_image(g['bag'], '/panorama/coverage')
    if pano is not None:
        covm = cov[:, :, 0] > 0 if cov is not None else np.any(pano > 0, axis=2)
        save_panorama(os.path.join(out, 'panorama.png'), pano, covm)
        report['coverage'] = float(covm.mean())
        files.append('panorama.png')
    diags = _last_diagnostics(g['bag'])
    report['ukf'] = _diag(diags, 'orientation filter')
    report['mosaic'] = _diag(diags, 'panorama')
    report['inputs'] = int(inp.imu_t.shape[0]) if inp.imu_t is not None else 0
    report['estimates'] = int(res.est_t.shape[0])
    report['est_topic'] = res.est_topic
    report['total_s'] = time.monotonic() - t_start
    text = demo_report(report, single_process, rate)
    with open(os.path.join(out, 'report.md'), 'w') as f:
        f.write(text)
    files.append('report.md')
    report['files'] = [os.path.join(out, f) for f in files]
    report['text'] = text
    return report


def demo_report(r, single_process, rate):
    """report.md of a demo run."""
    u, m = r.get('ukf', {}), r.get('mosaic', {})
    reasons = ', '.join(f'{k[6:]}: {v}' for k, v in m.items() if k.startswith('drops.'))
    lines = ['# orientrack demo', '',
             f'Input `{r["bag"]}` replayed at rate {rate:g} through bag_replay -> ukf_node -> '
             f'mosaic_node ({"one process" if single_process else "three processes"} over '
             f'DDS, consumers on /clock); outputs recorded in `{r["output_bag"]}`.', '']
    ev = r.get('evaluation')
    if ev is not None:
        lines += ['## Orientation error against ground truth (deg RMS)', '',
                  f'{ev.n} published orientations over {ev.span:.1f} s, scored at their '
                  f'stamps after removing the constant heading offset between the frames.',
                  '', ev.table(), '']
    lines += ['## Nodes (their last /diagnostics)', '',
              '| | value |', '|---|---|',
              f'| IMU samples in the bag | {r["inputs"]} |',
              f'| orientations recorded ({r.get("est_topic", "?")}) | {r["estimates"]} |',
              f'| ukf_node inputs dropped | {u.get("dropped", "?")} |',
              f'| ukf_node latency receive->publish p50 / p99 | {u.get("latency_p50_ms", "?")} / '
              f'{u.get("latency_p99_ms", "?")} ms |',
              f'| camera frames received / stitched / dropped | {m.get("frames_received", "?")} '
              f'/ {m.get("frames_painted", "?")} / {m.get("dropped", "?")} |',
              f'| frame drops by reason | {reasons or "none"} |',
              f'| stitching time per frame p50 / p99 | {m.get("paint_ms_p50", "?")} / '
              f'{m.get("paint_ms_p99", "?")} ms |',
              f'| panorama coverage | {100 * r.get("coverage", 0):.1f} % of the sphere |',
              f'| frames registered / final correction (heading) | '
              f'{m.get("frames_registered", "?")} / {m.get("correction_deg", "?")} '
              f'({m.get("heading_correction_deg", "?")}) deg |',
              f'| wall time (graph / whole demo) | {r["wall_s"]:.1f} / {r["total_s"]:.1f} s |',
              '']
    return '\n'.join(lines) + '\n'
