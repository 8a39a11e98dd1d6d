%YAML 1.2
---
# Simulated camera: 60 deg horizontal field of view, mild barrel distortion. The simulator renders through exactly this model.
image_width: 640
image_height: 480
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 554.25999999999999, 0., 319.5, 0., 554.25999999999999, 239.5,
       0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.12, 0.050000000000000003, 0., 0., 0. ]
