%YAML:1.0
---
# Parrot Bebop 2 front camera, 856x480 video stream (OpenCV FileStorage, radtan k1 k2 p1 p2 k3).
camera_name: bebop2
image_width: 856
image_height: 480
distortion_model: radtan
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 537.29, 0., 427.33, 0., 537.29, 240.18, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ 0.0030, -0.0095, 0., 0., 0. ]
