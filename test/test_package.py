"""The package as ROS users get it: colcon build, ament index, executables, linters, and a
core that imports without ROS."""

import os
import subprocess
import sys

from conftest import ROOT
from rosutil import VENV_BIN

PKG = 'orientrack_ros'


def test_colcon_build_installs_what_ros2_run_needs(colcon_install):
    inst = colcon_install
    for exe in EXECUTABLES:
        p = inst / 'lib' / PKG / exe
        assert p.is_file() and os.access(p, os.X_OK), p
    assert (inst / 'share' / 'ament_index' / 'resource_index' / 'packages' / PKG).is_file()
    assert (inst / 'share' / PKG / 'package.xml').is_file()
    for node in ('ukf_node', 'bag_replay', 'mosaic_node'):
        assert (inst / 'share' / PKG / 'config' / f'{node}.yaml').is_file()
    for f in ('robot.yaml', 'station.yaml', 'fastdds_robot.xml'):
        assert (inst / 'share' / PKG / 'config' / 'multihost' / f).is_file(), f
    assert (inst / 'share' / PKG / 'launch' / 'orientrack.launch.py').is_file()


def test_ament_index_finds_the_colcon_install(colcon_install):
    prefix = str(colcon_install)
    env = dict(os.environ, AMENT_PREFIX_PATH=prefix)
    code = ('from ament_index_python.packages import get_package_share_directory, '
            'get_package_prefix; import os;'
            f'print(get_package_share_directory("{PKG}")); print(get_package_prefix("{PKG}"))')
    r = subprocess.run([sys.executable, '-c', code], env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split()[0] == os.path.join(prefix, 'share', PKG)


def test_colcon_installed_node_starts_and_stops(colcon_install, tmp_path):
    import signal
    site = next((colcon_install / 'lib').glob('python3*/site-packages'))
    # an empty numba cache, as after installing: the kernels come from the shipped cache
    env = dict(os.environ, PYTHONPATH=str(site), AMENT_PREFIX_PATH=str(colcon_install),
               NUMBA_CACHE_DIR=str(tmp_path / 'numba'))
    exe = colcon_install / 'lib' / PKG / 'ukf_node'
    params = colcon_install / 'share' / PKG / 'config' / 'ukf_node.yaml'
    log = open(tmp_path / 'out.txt', 'w')
    p = subprocess.Popen([str(exe), '--ros-args', '--params-file', str(params)], env=env,
                         stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    import time
    t0 = time.time()
    end = t0 + 150   # generous for a loaded machine; here about 3 s (see README)
    text = ''
    while time.time() < end and 'subscribed' not in text:
        time.sleep(0.1)
        text = (tmp_path / 'out.txt').read_text()
    print(f'colcon-installed ukf_node subscribed after {time.time() - t0:.2f} s')
    os.killpg(p.pid, signal.SIGINT)
    assert p.wait(15) == 0
    assert 'subscribed /imu/data_raw' in text, text
    assert str(site) in subprocess.run(
        [sys.executable, '-c', 'import orientrack_ros, os; print(orientrack_ros.__file__)'],
        env=env, capture_output=True, text=True, cwd=tmp_path).stdout


def test_colcon_installed_tool_runs_as_ros2_run_would(colcon_install, tmp_path):
    """`ros2 run orientrack_ros orientrack synth ...` runs lib/orientrack_ros/orientrack."""
    site = next((colcon_install / 'lib').glob('python3*/site-packages'))
    env = dict(os.environ, PYTHONPATH=str(site), AMENT_PREFIX_PATH=str(colcon_install))
    exe = colcon_install / 'lib' / PKG / 'orientrack'
    r = subprocess.run([str(exe), 'synth', '-o', str(tmp_path / 'bag'), '--duration', '3',
                        '--image-format', 'jpeg'], env=env, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert '/camera/image_raw/compressed: 45' in r.stdout, r.stdout


EXECUTABLES = ('ukf_node', 'bag_replay', 'mosaic_node', 'orientrack', 'recorder',
               'orientrack_graph')


def test_pip_install_puts_every_executable_in_the_venv():
    for exe in EXECUTABLES:
        assert os.access(os.path.join(VENV_BIN, exe), os.X_OK), exe


def test_launch_file_parses_and_names_what_exists():
    import ast
    import re
    path = os.path.join(ROOT, 'launch', 'orientrack.launch.py')
    tree = ast.parse(open(path).read())
    nodes = [c for c in ast.walk(tree) if isinstance(c, ast.Call)
             and getattr(c.func, 'id', '') == 'Node']
    exes = {k.value.value for c in nodes for k in c.keywords if k.arg == 'executable'}
    assert exes == {'ukf_node', 'mosaic_node', 'bag_replay'}
    setup = open(os.path.join(ROOT, 'setup.py')).read()
    for e in exes:
        assert re.search(rf"'{e} = orientrack_ros\.", setup), e
    yamls = {c.value for c in ast.walk(tree) if isinstance(c, ast.Constant)
             and isinstance(c.value, str) and c.value.endswith('.yaml')}
    multihost = {'robot.yaml', 'station.yaml'}   # profile:=multihost_robot|_station
    assert yamls == {f'{e}.yaml' for e in exes} | multihost
    for y in yamls:
        sub = ['multihost'] if y in multihost else []
        assert os.path.isfile(os.path.join(ROOT, 'config', *sub, y))
    fn = [f for f in tree.body if isinstance(f, ast.FunctionDef)]
    assert [f.name for f in fn] == ['generate_launch_description']


def test_config_files_hold_every_declared_parameter_with_its_default(tmp_path):
    code = '''
import os, sys, yaml, rclpy
from rclpy.parameter import Parameter
from orientrack_ros.nodes.bag_replay import BagReplay
from orientrack_ros.nodes.mosaic_node import MosaicNode
from orientrack_ros.nodes.ukf_node import UkfNode
from orientrack_ros.io.importers import write_synth
from orientrack_ros.io.synth import SynthConfig
write_synth(sys.argv[2], SynthConfig(duration=2.0, still_time=1.0))
rclpy.init()
bad = []
for cls in (BagReplay, MosaicNode, UkfNode):
    kw = {'parameter_overrides': [Parameter('bag', value=sys.argv[2])]} \\
        if cls is BagReplay else {}
    n = cls(**kw)
    cfg = yaml.safe_load(open(os.path.join(sys.argv[1], n.get_name() + '.yaml')))
    vals = cfg[n.get_name()]['ros__parameters']
    for name in n._parameters:
        if name in ('use_sim_time', 'start_type_description_service', 'bag'):
            continue
        v = n.get_parameter_or(name, None)
        v = v.value if v is not None else None
        if v in (None, []):
            continue
        if name not in vals:
            bad.append(f'{n.get_name()}.{name} missing')
        elif list(v) != list(vals[name]) if isinstance(v, (list, tuple)) else v != vals[name]:
            bad.append(f'{n.get_name()}.{name}: yaml {vals[name]!r} != default {v!r}')
    extra = set(vals) - set(n._parameters)
    bad += [f'{n.get_name()}.{e} not declared' for e in extra]
    if hasattr(n, 'on_shutdown'):
        n.on_shutdown()
    n.destroy_node()
rclpy.shutdown()
print(bad)
'''
    r = subprocess.run([sys.executable, '-c', code, os.path.join(ROOT, 'config'),
                        str(tmp_path / 'bag')], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == '[]', r.stdout


def test_core_and_io_import_without_ros():
    code = ('import sys; sys.modules["rclpy"] = None\n'
            'import orientrack_ros.core, orientrack_ros.core.calibration, '
            'orientrack_ros.core.metrics, orientrack_ros.io.datasets, orientrack_ros.io.synth, '
            'orientrack_ros.core.panorama, orientrack_ros.core.sync, orientrack_ros.io.bags, '
            'orientrack_ros.io.importers, orientrack_ros.evaluation\n'
            'from orientrack_ros.core import estimate_orientation\n'
            'assert not any(m.startswith("rclpy") for m in sys.modules if sys.modules[m])\n'
            'print("ok")')
    r = subprocess.run([sys.executable, '-c', code], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.strip() == 'ok', r.stderr


def test_flake8_99_columns():
    r = subprocess.run([sys.executable, '-m', 'flake8', '--max-line-length', '99',
                        'orientrack_ros', 'test', 'benchmarks', 'setup.py'],
                       cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_pep257_docstrings():
    # the ament_pep257 defaults
    ignore = 'D100,D101,D102,D103,D104,D105,D106,D107'
    r = subprocess.run([sys.executable, '-m', 'pydocstyle', '--convention=pep257',
                        f'--add-ignore={ignore}', 'orientrack_ros'],
                       cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_multihost_parameter_files_name_only_declared_parameters(tmp_path):
    # config/multihost/*.yaml override a few parameters: each must exist, with the type
    # the node declares (rclpy ignores an unknown name in a params file silently)
    code = '''
import glob, os, sys, yaml, rclpy
from rclpy.parameter import Parameter
from orientrack_ros.nodes.bag_replay import BagReplay
from orientrack_ros.nodes.mosaic_node import MosaicNode
from orientrack_ros.nodes.ukf_node import UkfNode
from orientrack_ros.io.importers import write_synth
from orientrack_ros.io.synth import SynthConfig
write_synth(sys.argv[2], SynthConfig(duration=2.0, still_time=1.0))
rclpy.init()
sections = {}
for path in sorted(glob.glob(os.path.join(sys.argv[1], 'multihost', '*.yaml'))):
    for name, section in yaml.safe_load(open(path)).items():
        sections.setdefault(name, []).append((path, section['ros__parameters']))
bad, seen = [], 0
for cls in (BagReplay, MosaicNode, UkfNode):
    kw = {'parameter_overrides': [Parameter('bag', value=sys.argv[2])]} \\
        if cls is BagReplay else {}
    n = cls(**kw)
    for path, params in sections.pop(n.get_name(), []):
        for k, v in params.items():
            seen += 1
            p = n.get_parameter_or(k, None)
            if k not in n._parameters:
                bad.append(f'{path}: {n.get_name()}.{k} not declared')
            elif p.value is not None and type(p.value) is not type(v) and not (
                    isinstance(p.value, list) and isinstance(v, list)):
                bad.append(f'{path}: {n.get_name()}.{k} is {type(p.value).__name__}, '
                           f'not {v!r}')
    if hasattr(n, 'on_shutdown'):
        n.on_shutdown()
    n.destroy_node()
bad += [f'no node {name}' for name in sections]
rclpy.shutdown()
print(seen, bad)
'''
    r = subprocess.run([sys.executable, '-c', code, os.path.join(ROOT, 'config'),
                        str(tmp_path / 'bag')], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    seen, bad = r.stdout.strip().splitlines()[-1].split(' ', 1)
    assert int(seen) >= 5 and bad == '[]', r.stdout


def test_nodes_load_the_discovery_profile_only_when_the_user_has_none(tmp_path, monkeypatch):
    import xml.etree.ElementTree as ET

    from orientrack_ros.nodes.common import FASTDDS_PROFILE, use_discovery_profile
    ns = {'f': 'http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles'}
    root = ET.parse(FASTDDS_PROFILE).getroot()
    period = root.find('.//f:discovery_config/f:leaseAnnouncement', ns)
    assert float(period.find('f:sec', ns).text) + \
        float(period.find('f:nanosec', ns).text) * 1e-9 == 0.5
    assert root.find('f:participant', ns).get('is_default_profile') == 'true'
    monkeypatch.chdir(tmp_path)
    env = {}
    assert use_discovery_profile(env) and env['FASTRTPS_DEFAULT_PROFILES_FILE'] == \
        FASTDDS_PROFILE
    for theirs in ({'FASTRTPS_DEFAULT_PROFILES_FILE': '/theirs.xml'},
                   {'FASTDDS_DEFAULT_PROFILES_FILE': '/theirs.xml'},
                   {'RMW_IMPLEMENTATION': 'rmw_cyclonedds_cpp'},
                   {'ORIENTRACK_FASTDDS_PROFILE': '0'}):
        env = dict(theirs)
        assert not use_discovery_profile(env) and env == theirs
    (tmp_path / 'DEFAULT_FASTRTPS_PROFILES.xml').write_text('<profiles/>')
    env = {}
    assert not use_discovery_profile(env) and env == {}
