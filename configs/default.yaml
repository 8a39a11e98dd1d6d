# gimbal_vbac hardware configuration (ODROID-C2 + USB camera + Arduino Micro).
# Every key, its unit, default and range: docs/config.md. Keys left out take the default.
# Relative paths are resolved against this file's directory.

calibration:
  file: ../calib/camera_640x480.yaml

camera:
  source: v4l2
  device: /dev/gimbal-camera       # udev symlink from systemd/99-gimbal-vbac.rules
  width: 640
  height: 480
  fps: 45
  pixel_format: GREY
  auto_exposure: keep              # keep: the driver's setting (v4l2-ctl); manual needs exposure_us
  exposure_us: null                # us, with auto_exposure: manual

processing:
  width: 320                       # half the capture size: one pyrDown, K scaled to match
  height: 240

detector:
  method: shi-tomasi
  max_corners: 100
  quality_level: 0.01
  min_distance_px: 8
  block_size: 7
  region: 0.6
  subpix: true
  grid: [4, 4]
  min_acquire: 8

tracker:
  window_px: 9                     # processing px (18 capture px); see docs/vision.md
  pyramid_levels: 3
  fb_threshold_px: 1.0
  ransac_threshold_px: 2.0
  min_features: 6
  redetect_below: 40

control:
  law: feedforward                 # ours; 'proportional' is the thesis's law, 'pid' a hobby tracker
  interaction: mean
  gain: {lambda0: 6.0, lambda_inf: 3.0, slope: 40.0}
  depth_m: 2.0
  damping: 0.01
  feedforward: {filter_hz: 5.0, latency_compensation: true, camera_latency_s: 0.022, actuation_delay_s: 0.010, servo_lag_s: 0.02, correction_gain: 40.0}
  pid: {kp: 6.0, ki: 4.0, kd: 0.05}

kinematics:
  wrist_offset_m: 0.03
  camera_mount: {rpy_deg: [90, 0, 0], translation_m: [0, 0, 0]}   # image upright at home
  joint_lower_deg: [-90, 15, -90]
  joint_upper_deg: [90, 165, 90]
  home_deg: [0, 90, 0]

servos:
  - {name: yaw,   min_pulse_us: 600, max_pulse_us: 2400, center_pulse_us: 1500, us_per_deg: 10, direction: 1, zero_offset_deg: 0,  max_speed_deg_s: 600}
  - {name: pitch, min_pulse_us: 600, max_pulse_us: 2400, center_pulse_us: 1500, us_per_deg: 10, direction: 1, zero_offset_deg: 90, max_speed_deg_s: 600}
  - {name: roll,  min_pulse_us: 600, max_pulse_us: 2400, center_pulse_us: 1500, us_per_deg: 10, direction: 1, zero_offset_deg: 0,  max_speed_deg_s: 600}

serial:
  port: /dev/gimbal-arduino        # udev symlink; socket://host:port and pty paths work too
  baud: 115200                     # ignored by USB CDC; never 1200 (bootloader reset)
  handshake_timeout_s: 2.0
  heartbeat_interval_s: 0.1
  status_interval_s: 0.5
  hold_ms: 250                     # silence -> failsafe: hold position, flag latched
  release_ms: 3000                 # silence -> failsafe_action (hold / home / release)
  failsafe_action: hold

telemetry:
  socket_path: /run/gimbal-vbac/control.sock
  socket_mode: "0660"
  group: null
  max_rate_hz: 30
  max_clients: 4
  tcp_port: 0

logging:
  level: INFO
