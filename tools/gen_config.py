"""Regenerate config/*.yaml from the parameters the nodes declare (defaults, ranges).

Run: ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST .venv/bin/python tools/gen_config.py
(test_package checks that the files match what the nodes declare).
"""

import os
import sys
import tempfile

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

HEADERS = {
    'bag_replay': 'bag_replay parameters with their defaults (bag has none: give it with '
                  '-p bag:=PATH).\nPass with:\n  ros2 run orientrack_ros bag_replay --ros-args '
                  '--params-file config/bag_replay.yaml -p bag:=PATH',
    'mosaic_node': 'mosaic_node parameters with their defaults. Pass with:\n  ros2 run '
                   'orientrack_ros mosaic_node --ros-args --params-file config/mosaic_node.yaml',
    'ukf_node': 'ukf_node parameters with their defaults. Pass with:\n  ros2 run '
                'orientrack_ros ukf_node --ros-args --params-file config/ukf_node.yaml',
}


def main():
    """Write the three files."""
    import rclpy
    from rclpy.parameter import Parameter

    from orientrack_ros.io.importers import write_synth
    from orientrack_ros.io.synth import SynthConfig
    from orientrack_ros.nodes.bag_replay import BagReplay
    from orientrack_ros.nodes.mosaic_node import MosaicNode
    from orientrack_ros.nodes.params import params_yaml
    from orientrack_ros.nodes.ukf_node import UkfNode
    bag = os.path.join(tempfile.mkdtemp(), 'bag')
    write_synth(bag, SynthConfig(duration=2.0, still_time=1.0))
    rclpy.init()
    for cls in (BagReplay, MosaicNode, UkfNode):
        kw = {'parameter_overrides': [Parameter('bag', value=bag)]} if cls is BagReplay else {}
        n = cls(**kw)
        text = params_yaml(n, HEADERS[n.get_name()]).replace(f"bag: '{bag}'", "bag: ''")
        with open(os.path.join(ROOT, 'config', f'{n.get_name()}.yaml'), 'w') as f:
            f.write(text)
        n.on_shutdown()
        n.destroy_node()
    rclpy.shutdown()


def markdown(path):
    """Parameter table (markdown) of one generated config file, for the README."""
    import re
    rows = ['| parameter | default | range | meaning |', '|---|---|---|---|']
    lines = open(path).read().splitlines()
    for i, line in enumerate(lines):
        m = re.match(r'\s+# (.*)$', line)
        if not m or i + 1 >= len(lines):
            continue
        nxt = lines[i + 1].strip().lstrip('# ')
        if ':' not in nxt or nxt.startswith('ros__'):
            continue
        name, value = nxt.split(':', 1)
        desc = m.group(1)
        rng = ''
        r = re.search(r' \[([-0-9.e+]+, [-0-9.e+]+)\]', desc)
        if r:
            rng = f'[{r.group(1)}]'
            desc = desc.replace(r.group(0), '')
        ro = ' (read-only)' in desc
        desc = desc.replace(' (read-only)', '')
        desc = desc.replace('|', '\\|')     # a literal bar inside a table cell
        rows.append(f'| `{name}` | `{value.strip()}` | {rng}{" read-only" if ro else ""} | '
                    f'{desc} |')
    return '\n'.join(rows)


if __name__ == '__main__':
    if sys.argv[1:2] == ['--markdown']:
        for node in sys.argv[2:]:
            print(markdown(os.path.join(ROOT, 'config', f'{node}.yaml')))
            print()
    else:
        main()
