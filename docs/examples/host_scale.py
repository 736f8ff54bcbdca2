"""A host with its own SLAM: keyframe pose + map points + the camera's focus reading -> metric scale.

Run: python docs/examples/host_scale.py
"""

import numpy as np

from slamscale.api import FocusedKeyframe, estimate_metric_scale
from slamscale.camera import PinholeCamera
from slamscale.camera_api import AfState, FocusReading
from slamscale.calibration import LinearDioptreModel
from slamscale.focus import Roi
from slamscale.lens import ThinLens

# The host's camera (undistorted pixels) and lens; the AF window: Roi(x, y, width, height) in whole pixels.
camera = PinholeCamera(width_px=640, height_px=480, fx_px=600.0, fy_px=600.0, cx_px=319.5, cy_px=239.5)
lens = ThinLens(focal_length_mm=5.2, f_number=2.8)
af_window = Roi(240, 180, 160, 120)

# The host's map is up to scale: here a table top 0.2 m in front of the keyframe, in map units of 0.37 m.
rng = np.random.default_rng(0)
pixels = np.column_stack([rng.uniform(0, 639, 300), rng.uniform(0, 479, 300)])
points_world = {i: p / 0.37 for i, p in enumerate(camera.unproject(pixels, 0.2))}

# The camera API reported V4L2 focus_absolute = 386 after an AF lock (Nokia N900 ticks).
reading = FocusReading.from_v4l2_focus_absolute(386, af_state=AfState.LOCKED)
calibration = LinearDioptreModel.fcam_n900()  # or slamscale.calibration.load_calibration("cal.json")

keyframe = FocusedKeyframe(keyframe_id=7, cam_from_world=np.eye(4), points_world=points_world, reading=reading)
# position_sigma: the reading's sigma in ticks (None: the library's one policy, slamscale.camera_api.SigmaPolicy)
estimate = estimate_metric_scale([keyframe], camera=camera, lens=lens, roi_px=af_window, model=calibration,
                                 position_sigma=1.0)
# a keyframe that cannot be used (a reading at infinity, too few points on its focused plane) is listed, not fatal
for keyframe_id, why in estimate.rejection_reasons.items():
    print(f"keyframe {keyframe_id} rejected: {why}")
print(f"{estimate.status.name}: {estimate.scale:.4f} m per map unit +- {100 * estimate.relative_sigma:.1f} % "
      f"from {estimate.n_points} points")
