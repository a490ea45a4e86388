"""The visual controller: red stylus markers seen by a calibrated stereo rig.

Pipeline, one stereo frame pair at a time (20 Hz):

1. :mod:`stereo.markers` finds red marker blobs in each image (HSV, the two
   hue ranges around red, morphology, contours, moment centroids).
2. :mod:`stereo.triangulate` pairs left/right blobs by the epipolar
   constraint and triangulates them (rig frame = left camera, mm).
3. :mod:`stereo.stylus` maps the rig frame to the fusion frame (ENU) and fits
   the stylus axis through the markers, extrapolating to the tip.
4. :mod:`stereo.sender` stamps the exposure instant and sends protocol
   ``pos`` datagrams through :func:`fusiond.protocol.encode`.

:mod:`stereo.calibration` holds the rig calibration (chessboard stereo
calibration, rig -> ENU rigid transform, stylus marker layout) and its JSON
file; :mod:`stereo.synthetic` renders test images with a pinhole model.
"""

from stereo.calibration import CameraModel, RigToEnu, StereoCalibration, StylusGeometry
from stereo.markers import Blob, MarkerDetectorConfig, detect_markers
from stereo.pipeline import Measurement, VisualController, VisualControllerConfig

__all__ = [
    "Blob",
    "CameraModel",
    "MarkerDetectorConfig",
    "Measurement",
    "RigToEnu",
    "StereoCalibration",
    "StylusGeometry",
    "VisualController",
    "VisualControllerConfig",
    "detect_markers",
]
