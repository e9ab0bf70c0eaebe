# mosaic_node parameters with their defaults. Pass with:
#   ros2 run orientrack_ros mosaic_node --ros-args --params-file config/mosaic_node.yaml
mosaic_node:
  ros__parameters:
    # blending: overwrite, feather, two_band, seam
    blend: 'seam'
    # orientation history kept, s [0.1, 3600.0] (read-only)
    buffer_length: 10.0
    # fraction of each measured orientation residual applied to the correction [0.0, 1.0]
    correction_gain: 1.0
    # intrinsic cx, px (0: from camera_info or hfov_deg) [0.0, 1000000.0]
    cx: 0.0
    # intrinsic cy, px (0: from camera_info or hfov_deg) [0.0, 1000000.0]
    cy: 0.0
    # period of /diagnostics, s [0.05, 3600.0] (read-only)
    diagnostics_period: 1.0
    # R_body_optical, row-major 3x3 (default: camera looks along body +x) (read-only)
    extrinsic: [0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0]
    # intrinsic fx, px (0: from camera_info or hfov_deg) [0.0, 1000000.0]
    fx: 0.0
    # intrinsic fy, px (0: from camera_info or hfov_deg) [0.0, 1000000.0]
    fy: 0.0
    # canvas height, px [8, 16384] (read-only)
    height: 1024
    # horizontal field of view when neither camera_info nor fx/fy is available, deg [1.0, 179.0]
    hfov_deg: 60.0
    # QoS depth of camera/image_raw [1, 1000] (read-only)
    image_depth: 5
    # QoS reliability of camera/image_raw: auto (best effort until every publisher offers reliable, then reliable), best_effort or reliable (read-only)
    image_reliability: 'auto'
    # 'raw' (sensor_msgs/Image on camera/image_raw) or 'compressed' (sensor_msgs/CompressedImage, JPEG or PNG, on camera/image_raw/compressed) (read-only)
    image_transport: 'raw'
    # frames waiting for the painter at most; past it one is dropped per new frame (see shed_policy): a slow mosaic sheds frames instead of lagging [1, 1000]
    max_backlog: 3
    # largest change of the correction per frame, rad [0.0, 0.5]
    max_correction_step: 0.25
    # orientations further apart than this (s) are not interpolated between [0.0001, 10.0] (read-only)
    max_interp_gap: 0.1
    # frames waiting at most; more are dropped (oldest first) [1, 1000]
    max_pending: 10
    # longest a frame waits for its orientation, s (wall time) [0.0, 60.0]
    max_wait: 0.5
    # a waiting frame less than this (deg) from one around it (waiting or last painted) is a near duplicate [0.0, 180.0]
    near_duplicate_deg: 1.0
    # 'orientation' (QuaternionStamped on orientation) or 'imu' (sensor_msgs/Imu on imu/data) (read-only)
    orientation_source: 'orientation'
    # JPEG quality of panorama/compressed [1, 100]
    panorama_jpeg_quality: 90
    # canvas projection: equirectangular, cylindrical (read-only)
    projection: 'equirectangular'
    # panorama publication rate, Hz [0.01, 100.0] (read-only)
    publish_rate: 1.0
    # when too little canvas is register_age frames old (the camera explores), register against content first painted this many frames ago (0: never) [0, 100000] (read-only)
    recent_age: 3
    # register only against canvas pixels first painted this many frames ago or earlier [1, 100000] (read-only)
    register_age: 15
    # register each frame against the canvas and track a world-frame orientation correction: rotation (all three angles), heading (about world z only) or off
    registration: 'rotation'
    # clear the canvas too when time jumps back (bag loop)
    reset_canvas_on_time_jump: true
    # save the panorama when the node stops
    save_on_shutdown: false
    # file for ~/save and save_on_shutdown (.png with alpha = coverage, or .jpg); empty: panorama.png
    save_path: ''
    # which frame a full backlog drops: near_duplicate (the one that adds least new view: nearest in orientation to a frame around it, counted near_duplicate when nearer than near_duplicate_deg, else painter_busy) or oldest (counted painter_busy)
    shed_policy: 'near_duplicate'
    # Gaussian smoothing of the output, px (0: none) [0.0, 50.0]
    smooth_sigma: 0.0
    # a backward stamp step longer than this (s) is a time jump: reset [1e-06, 1000000000.0]
    time_jump_threshold: 0.5
    # added to image stamps before looking up the orientation, s [-10.0, 10.0]
    time_offset: 0.0
    # take intrinsics from camera/camera_info when it arrives
    use_camera_info: true
    # canvas width, px [16, 32768] (read-only)
    width: 2048
