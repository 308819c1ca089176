"""The exact frame-camera model: intrinsics, distortion, rolling shutter, camera-to-world pose, camera sets.

Conventions (see README "Conventions"):
- pixel coordinates: the image's top-left corner is (0, 0), x right, y down, the first pixel centre is
  (0.5, 0.5) (Metashape's and COLMAP's convention; OpenCV's first pixel centre is (0, 0));
- camera frame: x right, y down, z forward;
- poses are camera-to-world 4x4 float64.

Modules: `distortion` (the one lens-distortion model), `intrinsics` (projections and pixels),
`rolling_shutter` (the readout motion and the row solve of its projection), `camera` (one image's camera),
`camera_set` (a camera file's cameras and what it says about its world frame).
"""
from core.cameras.camera import Camera, look_at
from core.cameras.camera_set import CameraSet, FileReference
from core.cameras.distortion import Distortion
from core.cameras.intrinsics import PROJECTIONS, Intrinsics
from core.cameras.rolling_shutter import RollingShutter

__all__ = ["PROJECTIONS", "Camera", "CameraSet", "Distortion", "FileReference", "Intrinsics", "RollingShutter",
           "look_at"]
