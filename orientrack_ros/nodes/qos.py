"""QoS profiles of every publisher and subscription (REP-2003)."""

from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy,
                       qos_profile_sensor_data)

#: first consumers of driver data: best effort, keep last 5 (accepts reliable publishers)
SENSOR_IN = qos_profile_sensor_data


def sensor_input(reliability='best_effort', depth=5):
    """Subscription profile for driver data: sensor data by default, reliable on request."""
    return QoSProfile(depth=depth, history=HistoryPolicy.KEEP_LAST,
                      durability=DurabilityPolicy.VOLATILE,
                      reliability=(ReliabilityPolicy.BEST_EFFORT if reliability == 'best_effort'
                                   else ReliabilityPolicy.RELIABLE))


#: our processed outputs: reliable, keep last 100 (0.1 s at 1 kHz: room for a subscriber
#: that stalls briefly, e.g. while rendering a panorama, before samples are overwritten)
OUTPUT = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                    durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST)

#: environmental models (the panorama): latched for late joiners
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL, history=HistoryPolicy.KEEP_LAST)

#: replayed driver data when the bag records no QoS: reliable depth 10
REPLAY_DEFAULT = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                            durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST)

#: /clock, as rclcpp's ClockQoS and what rclpy's TimeSource subscribes with
CLOCK = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)

#: /diagnostics
DIAGNOSTICS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)


def describe(qos):
    """Short text of a profile for start-up logs."""
    return (f'{qos.reliability.name.lower()}/{qos.durability.name.lower()}'
            f'/depth {qos.depth}')
