"""Camera model: pinhole intrinsics K plus lens distortion (paper eq. [12a], [14a]): the model
in :mod:`estimator.camera_model`, its calibration files in :mod:`estimator.camera_files`.

The filter works on *ideal pinhole pixels* (same K, no distortion): detected corners are
undistorted once with :meth:`Camera.undistort` and then the paper's model is exact.

Distortion models (OpenCV's definitions):
- ``"radtan"``: radial-tangential with OpenCV's rational terms, coefficients
  (k1, k2, p1, p2[, k3[, k4, k5, k6]]); OpenCV's 12 / 14 coefficient vectors add thin-prism
  (s1..s4) and tilt (taux, tauy) terms, accepted when those are zero, refused otherwise;
- ``"fisheye"``: equidistant (OpenCV fisheye = Kannala-Brandt with 4 terms), (k1, k2, k3, k4);
- ``"none"``: ideal pinhole.

A model is only invertible where its radial map r -> r_d increases: past that radius two
angles give the same pixel. :meth:`Camera.undistort` returns NaN for pixels outside that
field (and for pixels its iteration cannot invert to 1e-3 px) instead of a wrong point;
``np.isfinite`` is the mask.

The image size may be unknown (``width = height = None``, a calibration file without it):
the stream's first frame gives it through :meth:`Camera.for_frame`.
"""
from __future__ import annotations

from estimator.camera_files import (FORMATS, MAX_CALIBRATION_BYTES, MAX_CALIBRATION_ITEMS, MAX_FS_SEQUENCE, CameraError,
                                    load_camera, parse_camera, parse_camera_kalibr, parse_camera_opencv,
                                    parse_camera_ros)
from estimator.camera_model import DISTORTION_MODELS, FOCAL_PER_SIDE, MAX_DISTORTION, MAX_IMAGE_SIDE, Camera

__all__ = ["DISTORTION_MODELS", "FOCAL_PER_SIDE", "FORMATS", "MAX_CALIBRATION_BYTES", "MAX_CALIBRATION_ITEMS",
           "MAX_DISTORTION", "MAX_FS_SEQUENCE", "MAX_IMAGE_SIDE", "Camera", "CameraError", "load_camera",
           "parse_camera", "parse_camera_kalibr", "parse_camera_opencv", "parse_camera_ros"]
