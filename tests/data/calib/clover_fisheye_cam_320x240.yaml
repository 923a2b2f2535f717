# Generated from fisheye_cam.yaml by rescale_camera_info.py
camera_matrix:
  cols: 3
  data:
  - 166.23942373073172
  - 0.0
  - 160.0
  - 0.0
  - 166.5880923974026
  - 120.0
  - 0.0
  - 0.0
  - 1.0
  rows: 3
camera_name: main_camera_optical
distortion_coefficients:
  cols: 8
  data:
  - 0.215356885
  - -0.117472846
  - -0.000306197672
  - -0.000109444025
  - -0.00453657258
  - 0.573090623
  - -0.127574577
  - -0.0286125589
  - 0.0
  - 0.0
  - 0.0
  - 0.0
  - 0.0
  - 0.0
  rows: 1
distortion_model: plumb_bob
image_height: 240
image_width: 320
projection_matrix:
  cols: 4
  data:
  - 166.23942373073172
  - 0.0
  - 162.19011246829268
  - 0.0
  - 0.0
  - 166.5880923974026
  - 109.82227735714285
  - 0.0
  - 0.0
  - 0.0
  - 1.0
  - 0.0
  rows: 3
rectification_matrix:
  cols: 3
  data:
  - 1
  - 0
  - 0
  - 0
  - 1
  - 0
  - 0
  - 0
  - 1
  rows: 3
