# gimbal_vbac simulation configuration: simulated camera and simulated firmware, no hardware.
# Every key, its unit, default and range: docs/config.md. Keys left out take the default.

calibration:
  file: ../calib/sim_640x480.yaml  # the simulated camera renders through this K and distortion

camera:
  source: sim
  width: 640
  height: 480
  fps: 45

processing:
  width: 320
  height: 240

control:
  law: feedforward                 # ours; 'proportional' is the thesis's law, 'pid' a hobby tracker
  interaction: mean
  gain: {lambda0: 6.0, lambda_inf: 3.0, slope: 40.0}
  depth_m: 2.0

serial:
  port: sim://                     # in-process simulated firmware

sim:
  scene: null                      # null: built-in generated texture
  scene_distance_m: 2.0
  profile: handheld
  seed: 1
  duration_s: 10.0
  latency_frames: 1.0
  noise_sigma: 2.0
  motion_blur: false
  servo_lag_s: 0.02
  servo_quantum_us: 0.5
  realtime: false

logging:
  level: INFO
