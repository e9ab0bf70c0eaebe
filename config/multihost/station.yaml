# The base station's half of the graph split over two machines (README "Across
# machines"): mosaic_node (and a viewer / recorder). Pass with
#   ros2 run orientrack_ros mosaic_node --ros-args --params-file config/multihost/station.yaml
# or `ros2 launch orientrack_ros orientrack.launch.py profile:=multihost_station`, with
# ROS_STATIC_PEERS=<robot address>. The station does not use /clock (it would cross the
# link for nothing): frames are placed by their header stamps, waits use the wall clock.
mosaic_node:
  ros__parameters:
    use_sim_time: false
    # orientation is read best effort depth 200 (fixed in the node): samples lost on the
    # link are interpolated over and counted (missing_orientations)
    # camera frames: reliable once the driver offers it; depth 5
    # frames cross the link as image_transport's compressed (JPEG) topic,
    # camera/image_raw/compressed: 640x480 rgb8 at 30 frames/s is ~220 Mbit/s raw, more
    # than any Wi-Fi carries, ~10 Mbit/s as JPEG. Camera drivers built on image_transport
    # publish both; for a raw-only source set image_transport:=raw (and expect drops).
    image_transport: 'compressed'
    image_reliability: 'auto'
    image_depth: 5
    # frames reach the station later than their orientation over a slow link: they find
    # it in the 10 s buffer; a frame older than that is dropped and counted
    buffer_length: 10.0
