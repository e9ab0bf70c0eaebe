# The robot's half of the graph split over two machines (README "Across machines"):
# the drivers (here bag_replay standing in for them) and ukf_node. Pass with
#   ros2 run orientrack_ros ukf_node --ros-args --params-file config/multihost/robot.yaml
# or `ros2 launch orientrack_ros orientrack.launch.py profile:=multihost_robot`, with
# ROS_STATIC_PEERS=<station address> (see the README). QoS across the link, per topic:
#   orientation (ukf_node -> mosaic_node): reliable depth 100 offered, read best effort
#     depth 200 on the station: a lost sample is never resent (the mosaic interpolates
#     over it and counts it in missing_orientations), so a lossy link adds no latency.
#   camera/image_raw/compressed (the station's default; camera/image_raw if it is set
#   to raw): reliable depth 10 offered (the driver's, or the replay's default);
#     the station reads it 'auto' (reliable) with depth 5: at most 10 frames are kept for
#     resending, so a cut or a slow link costs memory of 10 frames, never more.
#   imu/data_raw, /clock: robot-local (nothing on the station subscribes to them).
ukf_node:
  ros__parameters:
    # the replay's /clock; set false with live drivers
    use_sim_time: true
    input_reliability: 'auto'
    input_depth: 200
bag_replay:
  ros__parameters:
    # start when ukf_node and the station's mosaic_node are matched across the link
    # (whichever of the two camera topics the bag holds)
    wait_for_subscribers: ['/imu/data_raw', '/camera/image_raw', '/camera/image_raw/compressed']
    wait_timeout: 60.0
