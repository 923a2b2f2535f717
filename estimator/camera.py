"""The camera: the model (pinhole K plus lens distortion, paper eq. [12a], [14a]) is
:mod:`estimator.camera_model`, its calibration files :mod:`estimator.camera_files`; this module
holds both names for their callers."""
from __future__ import annotations

from estimator.camera_files import (FORMATS, MAX_CALIBRATION_BYTES, MAX_CALIBRATION_ITEMS, MAX_FS_SEQUENCE, CameraError,
                                    load_camera, parse_camera, parse_camera_kalibr, parse_camera_opencv,
                                    parse_camera_ros)
from estimator.camera_model import DISTORTION_MODELS, FOCAL_PER_SIDE, MAX_DISTORTION, MAX_IMAGE_SIDE, Camera

__all__ = ["DISTORTION_MODELS", "FOCAL_PER_SIDE", "FORMATS", "MAX_CALIBRATION_BYTES", "MAX_CALIBRATION_ITEMS",
           "MAX_DISTORTION", "MAX_FS_SEQUENCE", "MAX_IMAGE_SIDE", "Camera", "CameraError", "load_camera",
           "parse_camera", "parse_camera_kalibr", "parse_camera_opencv", "parse_camera_ros"]
