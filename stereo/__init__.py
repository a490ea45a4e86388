"""The visual controller: red stylus markers seen by a calibrated stereo rig.

Pipeline, one stereo frame pair at a time (20 Hz):

1. :mod:`stereo.markers` finds red marker blobs in each image (HSV, the two
   hue ranges around red, morphology, contours, moment centroids).
2. :mod:`stereo.triangulate` pairs left/right blobs by the epipolar
   constraint and triangulates them (rig frame = left camera, mm).
3. :mod:`stereo.stylus` maps the rig frame to the fusion frame (ENU) and fits
   the stylus axis through the markers, extrapolating to the tip;
   :mod:`stereo.pipeline` keeps the track that rejects fixes the stylus cannot
   have made (two red objects spaced like two markers) and searches a window
   around it.
4. :mod:`stereo.sender` stamps each frame's capture time, drops pairs whose
   two frames are too far apart, and sends protocol ``pos`` datagrams through
   :func:`fusiond.protocol.codec.encode`.

:mod:`stereo.calibration` holds the rig calibration (cameras, stereo extrinsics,
rig -> ENU rigid transform, stylus marker layout) and its JSON file;
:mod:`stereo.board` the chessboard and ChArUco boards and their detection;
:mod:`stereo.calibrate` the chessboard or ChArUco stereo calibration and the
rig -> ENU fit; :mod:`stereo.synthetic` renders test images with a pinhole
model and lens distortion (markers, distractors, skewed pairs, boards).
"""

from stereo.calibration import CameraModel, RigToEnu, StereoCalibration, StylusGeometry
from stereo.markers import Blob, MarkerDetectorConfig, detect_markers
from stereo.pipeline import Measurement, TrackingConfig, VisualController, VisualControllerConfig

__all__ = [
    "Blob",
    "CameraModel",
    "MarkerDetectorConfig",
    "Measurement",
    "RigToEnu",
    "StereoCalibration",
    "StylusGeometry",
    "TrackingConfig",
    "VisualController",
    "VisualControllerConfig",
    "detect_markers",
]
