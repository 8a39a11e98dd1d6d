%YAML 1.2
---
# NOMINAL values for a 640x480 global-shutter USB camera with a ~60 deg lens. Replace with your own: gimbal-vbac calibrate-camera (see README).
image_width: 640
image_height: 480
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 540., 0., 319.5, 0., 540., 239.5, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.29999999999999999, 0.10000000000000001, 0., 0., 0. ]
