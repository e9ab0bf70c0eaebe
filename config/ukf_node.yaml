# ukf_node parameters with their defaults. Pass with:
#   ros2 run orientrack_ros ukf_node --ros-args --params-file config/ukf_node.yaml
ukf_node:
  ros__parameters:
    # accel noise added per g of rms linear acceleration (the accel minus its low-pass, averaged over 0.1 s, rms over accel_tau), rad; 0: off [0.0, 100.0]
    accel_activity: 1.0
    # ||a_lp|-g|/g at which the accel noise doubles [0.001, 10.0]
    accel_adapt: 0.2
    # skip the accel update when ||a_lp|-g|/g exceeds this (a_lp: the low-passed accel) [0.001, 10.0]
    accel_gate: 0.5
    # noise of the measured gravity direction, rad [0.0001, 3.0]
    accel_noise: 0.1
    # factor applied to the incoming linear_acceleration (9.80665 for a driver that publishes g) [1e-06, 1000000.0]
    accel_scale: 1.0
    # accel low-pass time constant in the gyro-strapdown frame, s [0.001, 100.0]
    accel_tau: 3.0
    # gyro bias random walk, rad/s/sqrt(s) [1e-09, 1.0]
    bias_noise: 5.0e-05
    # period of /diagnostics, s [0.05, 3600.0] (read-only)
    diagnostics_period: 1.0
    # keep the gyro bias in the filter state
    estimate_bias: true
    # frozen gyro: min accel range over 10 samples, m/s^2 [1e-06, 100.0]
    frozen_accel_range: 0.5
    # frozen gyro: accel range / range the gyro rate explains [0.001, 1000.0]
    frozen_accel_ratio: 2.5
    # frozen gyro: min |gyro - bias|, rad/s [1e-06, 100.0]
    frozen_gyro_offset: 0.08
    # frozen gyro: max per-axis std over 10 samples, rad/s [1e-06, 10.0]
    frozen_gyro_std: 0.012
    # gravity, m/s^2 [1.0, 20.0]
    gravity: 9.80665
    # process noise while the gyro is frozen, rad/sqrt(s) [1e-06, 100.0]
    gyro_fault_noise: 1.0
    # gyro scale/misalignment correction K (row-major 3x3, applied as K @ omega after gyro_scale; orientrack calibrate-gyro fits it against motion capture) (read-only)
    gyro_matrix: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    # process noise, rad/sqrt(s) (angle random walk) [1e-06, 10.0]
    gyro_noise: 0.01
    # process noise per rad/s of rotation rate, sqrt(s) (gyro scale and misalignment errors; 0: off) [0.0, 1.0]
    gyro_rate_noise: 0.01
    # factor applied to the incoming angular_velocity (0.0174533 for a driver that publishes deg/s) [1e-06, 1000000.0]
    gyro_scale: 1.0
    # initial bias std after a rest start, rad/s [1e-06, 10.0]
    init_bias_std: 0.01
    # seconds of input used to initialise (not published) [0.0, 60.0]
    init_duration: 1.0
    # initial roll/pitch std at rest, rad [1e-06, 3.2]
    init_tilt_std: 0.05
    # initial yaw std, rad [1e-06, 3.2]
    init_yaw_std: 0.01
    # input rate above which input_batch_wait applies [0.0, 1000000.0] (read-only)
    input_batch_above_hz: 2000.0
    # while the input comes faster than input_batch_above_hz, the input thread wakes at most once per this many s and takes every sample waiting (less CPU per sample, up to this much more latency; 0: wake for every sample) [0.0, 0.1] (read-only)
    input_batch_wait: 0.001
    # QoS depth of imu/data_raw (200 ms at 1 kHz) [1, 10000] (read-only)
    input_depth: 200
    # the imu/data_raw queue holds at least this many s of input at its measured rate: faster input re-creates the subscription deeper (losslessly, up to 10000; 0: input_depth only) [0.0, 10.0] (read-only)
    input_queue_time: 0.2
    # QoS reliability of imu/data_raw: auto (best effort until every publisher offers reliable, then reliable), best_effort (REP-2003 sensor data) or reliable (read-only)
    input_reliability: 'auto'
    # |a| above this (m/s^2) is absurd: dropped [1.0, 10000.0]
    max_accel: 160.0
    # larger stamp steps are clamped to this, s [0.0001, 10.0]
    max_dt: 0.1
    # a stamp gap longer than this (s) re-initialises [0.001, 3600.0]
    max_gap: 1.0
    # |gyro| above this (rad/s) is absurd: dropped [1.0, 10000.0]
    max_gyro: 70.0
    # cap of the quaternion-mean iterations [1, 100]
    max_iterations: 20
    # when more samples than this are waiting at once (the node fell behind), publish this many of them, evenly spaced, the newest included; all are filtered (0: publish all) [0, 100000]
    max_outputs_per_batch: 0
    # quaternion-mean convergence threshold, rad [1e-15, 0.01]
    mean_tolerance: 1.0e-09
    # |a| below this (m/s^2) is a zero vector: dropped [0.0, 100.0]
    min_accel: 0.1
    # initial bias std when the start is not at rest, rad/s [1e-06, 10.0]
    moving_bias_std: 0.01
    # publish imu/data and orientation for every n-th sample (every sample is filtered) [1, 100000]
    publish_every: 1
    # also publish roll, pitch, yaw on "rpy" (read-only)
    publish_rpy: false
    # rest detection: accel deviation threshold, m/s^2 [0.0001, 50.0]
    rest_accel: 0.3
    # rest detection: gyro deviation threshold, rad/s [1e-05, 10.0]
    rest_gyro: 0.03
    # noise of the zero-rate bias measurement, rad/s [1e-06, 10.0]
    rest_noise: 0.02
    # low-pass time constant of the rest detector, s [0.001, 100.0]
    rest_tau: 0.1
    # time at rest before zero-rate bias updates, s [0.001, 1000000.0]
    rest_time: 0.5
    # a backward stamp step longer than this (s) is a time jump: reset; shorter ones are dropped [1e-06, 1000000000.0]
    time_jump_threshold: 0.5
    # frame_id of the orientation (ENU, z up)
    world_frame: 'odom'
