"""A pycolmap Reconstruction (up to scale) plus focus readings per image -> a metric Reconstruction.

Run: python docs/examples/pycolmap_metric.py [SPARSE_MODEL_DIR]   (without a model: a small synthetic one)
"""

import sys

import numpy as np
import pycolmap

from slamscale.api import metric_reconstruction
from slamscale.camera import PinholeCamera
from slamscale.camera_api import FocusReading
from slamscale.calibration import LinearDioptreModel
from slamscale.lens import ThinLens


def synthetic_reconstruction(units_m: float = 0.25) -> pycolmap.Reconstruction:
    """One PINHOLE image looking at a plane 0.2 m away, stored in map units of ``units_m`` metres."""
    cam = PinholeCamera(640, 480, 600.0, 600.0, 319.5, 239.5)
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=640, height=480,
                                                    params=[600.0, 600.0, 319.5, 239.5], camera_id=1))
    rng = np.random.default_rng(2)
    pixels = np.column_stack([rng.uniform(0, 639, 150), rng.uniform(0, 479, 150)])
    points = cam.unproject(pixels, 0.2) / units_m
    ids = [rec.add_point3D(p, pycolmap.Track(), np.zeros(3, dtype=np.uint8)) for p in points]
    rec.add_image_with_trivial_frame(pycolmap.Image(name="focused.png", keypoints=pixels, camera_id=1, image_id=1),
                                     pycolmap.Rigid3d())
    for idx, pid in enumerate(ids):
        rec.add_observation(pid, pycolmap.TrackElement(1, idx))
    return rec


reconstruction = pycolmap.Reconstruction(sys.argv[1]) if len(sys.argv) > 1 else synthetic_reconstruction()
readings = {"focused.png": FocusReading.from_v4l2_focus_absolute(386)}  # image name -> its AF-lock reading
metric, estimate = metric_reconstruction(reconstruction, readings, lens=ThinLens(5.2, 2.8),
                                         model=LinearDioptreModel.fcam_n900(), position_sigma=1.0)
print(f"{estimate.status.name}: scale {estimate.scale:.4f} m per unit +- {100 * estimate.relative_sigma:.1f} %")
print(f"median point depth now {1000 * np.median([p.xyz[2] for p in metric.points3D.values()]):.1f} mm")
