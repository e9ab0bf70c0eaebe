# bag_replay parameters with their defaults (bag has none: give it with -p bag:=PATH).
# Pass with:
#   ros2 run orientrack_ros bag_replay --ros-args --params-file config/bag_replay.yaml -p bag:=PATH
bag_replay:
  ros__parameters:
    # bag to play: rosbag2 folder, .mcap, .db3 or ROS 1 .bag (read-only)
    bag: ''
    # publish /clock from the bag time (read-only)
    clock: true
    # /clock publication rate, Hz [0.1, 10000.0] (read-only)
    clock_rate: 40.0
    # wait this long before playing, s [0.0, 3600.0] (read-only)
    delay: 0.0
    # play at most this much, s (0: all) [0.0, 1000000000.0] (read-only)
    duration: 0.0
    # topics not to play (default: []) (read-only)
    # exclude_topics: []
    # play again from the start at the end
    loop: false
    # progress log period, s [0.1, 3600.0] (read-only)
    progress_period: 5.0
    # override of the QoS depth (0 = recorded, else 10) [0, 100000] (read-only)
    qos_depth: 0
    # override: 'reliable' or 'best_effort' ('' = recorded, else reliable) (read-only)
    qos_reliability: ''
    # playback rate factor (dynamic) [0.01, 1000.0]
    rate: 1.0
    # skip this much of the bag, s [0.0, 1000000000.0] (read-only)
    start_offset: 0.0
    # start paused (see ~/resume, ~/play_next) (read-only)
    start_paused: false
    # topics to play (empty: all) (default: []) (read-only)
    # topics: []
    # longest wait before playing for discovery to settle (every subscriber the graph knows matched, no change for 0.6 s), s (0: play at once) [0.0, 60.0] (read-only)
    wait_for_discovery: 3.5
    # topics that must have a subscriber before playing (default: []) (read-only)
    # wait_for_subscribers: []
    # longest wait for those subscribers, s [0.0, 3600.0] (read-only)
    wait_timeout: 10.0
