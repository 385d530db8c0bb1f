# EuRoC MAV calibration (cam0, cam1, ADIS16448) and estimator settings.
# Every parameter is described in README.md (Configuration reference).
vio_backend:
  ros__parameters:
    backend: fixed_lag
    imu:
      gyroscope_noise_density: 0.00016968
      accelerometer_noise_density: 0.002
      gyroscope_random_walk: 1.9393e-05
      accelerometer_random_walk: 0.003
      noise_inflation: 5.0
      random_walk_inflation: 5.0
      integration_sigma: 0.0001
      gravity: 9.81
      rate_hz: 200.0
      reorder_window_s: 0.05
      max_gap_s: 0.05
      max_bridge_s: 1.5
      max_acc: 80.0
      max_platform_acc: 30.0
      max_gyro: 15.0
      gap_acc_sigma: 2.0
      gap_gyro_sigma: 0.5
    camera:
      T_BC:
      - 0.0148655429818
      - -0.999880929698
      - 0.00414029679422
      - -0.0216401454975
      - 0.999557249008
      - 0.0149672133247
      - 0.025715529948
      - -0.064676986768
      - -0.0257744366974
      - 0.00375618835797
      - 0.999660727178
      - 0.00981073058949
      - 0.0
      - 0.0
      - 0.0
      - 1.0
      intrinsics:
      - 458.654
      - 457.296
      - 367.215
      - 248.375
      distortion_model: radtan
      distortion_coefficients:
      - -0.28340811
      - 0.07395907
      - 0.00019359
      - 1.76187114e-05
      resolution:
      - 752.0
      - 480.0
      pixel_sigma: 1.0
      time_shift_s: 0.0
    cameras:
      count: 1
    camera1:
      T_BC:
      - 0.0125552670891
      - -0.999755099723
      - 0.0182237714554
      - -0.0198435579556
      - 0.999598781151
      - 0.0130119051815
      - 0.0251588363115
      - 0.0453689425024
      - -0.0253898008918
      - 0.0179005838253
      - 0.999517347078
      - 0.00786212447038
      - 0.0
      - 0.0
      - 0.0
      - 1.0
      intrinsics:
      - 457.587
      - 456.134
      - 379.999
      - 255.238
      distortion_model: radtan
      distortion_coefficients:
      - -0.28368365
      - 0.07451284
      - -0.00010473
      - -3.555907e-05
      resolution:
      - 752.0
      - 480.0
    init:
      mode: auto
      motion_retry_s: 0.5
      min_range_lever_arms: 4.0
      rest_window_s: 1.0
      acc_norm_tolerance: 0.25
      acc_mean_drift: 0.15
      gyro_mean_drift: 0.02
      gyro_mean_max: 0.25
      rest_max_flow_px: 2.0
      gyro_bias_sigma: 0.002
      acc_bias_sigma: 0.1
      velocity_sigma: 0.02
      imu_only_velocity_sigma: 0.5
      roll_pitch_sigma: 0.01
      yaw_position_sigma: 0.001
    zupt:
      enabled: true
      max_flow_px: 3.0
      velocity_sigma: 0.01
      position_sigma: 0.002
      rotation_sigma: 0.002
      confirm_s: 0.5
    keyframe:
      min_interval_s: 0.1
      max_interval_s: 0.3
      min_parallax_px: 8.0
      min_features: 10
      min_tracked_ratio: 0.6
    tracks:
      max_features: 100
      min_observations: 3
      min_parallax_deg: 1.0
      starved_below: 3
      starved_min_parallax_deg: 0.25
      starved_wait_s: 3.0
      min_range_m: 0.3
      max_observations: 30
      outlier_gate_sigma: 4.0
      solved_gate_factor: 1.0
      landmark_distance_threshold_m: 40.0
      dynamic_outlier_rejection_px: 10.0
      linearization: HESSIAN
      rank_tolerance: 1.0
    isam2:
      relinearize_threshold: 0.02
      relinearize_skip: 1
      factorization: CHOLESKY
      find_unused_factor_slots: true
    fixed_lag:
      lag_s: 2.0
      lag_keyframes: 0
      max_keyframes: 16
      fej: true
      fej_states: all
      edge_policy: landmark
      max_landmarks: 10000
      max_smart_observations: 16
      ablation_depth: 20
      max_iterations: 1
      relative_error_tol: 0.0001
    recovery:
      max_speed: 20.0
      max_acc: 40.0
      lookback_s: 0.5
      max_acc_bias: 2.0
      max_gyro_bias: 0.5
    features:
      raw_pixels: false
      use_camera_info: true
      n_cams: 1
    node:
      max_solve_s: 2.0
      queue_margin: 2.0
      max_input_lag_s: 0.5
      min_features_under_load: 40
      path_max_poses: 10000
    frames:
      imu: imu0
      odom: odom
      base_link: base_link
      publish_tf: true
