"""orientrack_graph: bag_replay, ukf_node and mosaic_node in one process, one executor.

For users who want no inter-process hops. Parameters come as usual (``--ros-args
--params-file f.yaml`` with ``bag_replay:``, ``ukf_node:``, ``mosaic_node:`` sections,
or the demo's ``config/*.yaml``); ``--bag PATH`` before ``--ros-args`` is a shortcut
for the replay's ``bag`` parameter and ``--sim-time`` puts the consumers on
``use_sim_time``. The process exits when the replay ends (unless it loops).
"""

import argparse
import signal
import sys
import time

from rclpy.parameter import Parameter


def main(args=None):
    """Entry point of ``orientrack_graph``."""
    import rclpy
    from rclpy.executors import ExternalShutdownException

    from .common import make_executor, use_discovery_profile

    from .bag_replay import BagReplay
    from .mosaic_node import MosaicNode
    from .ukf_node import UkfNode
    argv = list(sys.argv if args is None else args)
    ros_args = argv[argv.index('--ros-args'):] if '--ros-args' in argv else []
    own = argv[1:len(argv) - len(ros_args)]
    ap = argparse.ArgumentParser(prog='orientrack_graph', description=__doc__.splitlines()[0])
    ap.add_argument('--bag', help='bag to replay (the replay parameter bag)')
    ap.add_argument('--sim-time', action='store_true', help='consumers use /clock')
    ap.add_argument('--linger', type=float, default=2.0,
                    help='seconds to keep the consumers running after the replay ends, so '
                    'they finish their queues and publish their last outputs (default 2)')
    a = ap.parse_args(own)
    use_discovery_profile()
    rclpy.init(args=[argv[0]] + ros_args)
    signal.signal(signal.SIGTERM, lambda *_: rclpy.try_shutdown())
    sim = [Parameter('use_sim_time', value=True)] if a.sim_time else []
    nodes = []
    code = 0
    done = {'deadline': None}

    def finished(node):   # called from the playback thread: only set a deadline
        done['deadline'] = time.monotonic() + a.linger

    try:
        nodes.append(UkfNode(parameter_overrides=sim))
        nodes.append(MosaicNode(parameter_overrides=sim))
        nodes.append(BagReplay(on_finished=finished, parameter_overrides=(
            [Parameter('bag', value=a.bag)] if a.bag else [])))
        ex = make_executor()
        for n in nodes:
            ex.add_node(n)
        while rclpy.ok() and (done['deadline'] is None or time.monotonic() < done['deadline']):
            try:
                ex.spin_once(timeout_sec=0.1)   # returns to Python: SIGTERM handled
            except Exception:
                if rclpy.ok():
                    raise
                break   # a callback raced the shutdown
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except SystemExit as e:
        if isinstance(e.code, str):
            print(f'[ERROR] [orientrack_graph]: {e.code}', file=sys.stderr, flush=True)
        code = e.code if isinstance(e.code, int) else 1
    finally:
        for n in reversed(nodes):
            n.on_shutdown()
            n.destroy_node()
        rclpy.try_shutdown()
    raise SystemExit(code)


if __name__ == '__main__':
    main()
