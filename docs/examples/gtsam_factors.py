"""A host with a GTSAM graph: add DFF depth factors; the gauge is the first pose, the scale comes from DFF.

Run: python docs/examples/gtsam_factors.py
"""

import gtsam
import numpy as np

from slamscale.api import FocusedKeyframe, dff_factors
from slamscale.camera import PinholeCamera
from slamscale.camera_api import FocusReading
from slamscale.calibration import LinearDioptreModel
from slamscale.factors import pose3_from_cam_from_world
from slamscale.focus import Roi
from slamscale.lens import ThinLens

camera = PinholeCamera(640, 480, 600.0, 600.0, 319.5, 239.5)
rng = np.random.default_rng(1)
pixels = np.column_stack([rng.uniform(0, 639, 200), rng.uniform(0, 479, 200)])
points_world = {i: p / 0.5 for i, p in enumerate(camera.unproject(pixels, 0.2))}  # map units of 0.5 m
keyframe = FocusedKeyframe(0, np.eye(4), points_world, FocusReading.from_v4l2_focus_absolute(386))

X = lambda k: gtsam.symbol("x", k)  # noqa: E731  the host's own keys
L = lambda p: gtsam.symbol("l", p)  # noqa: E731
factors = dff_factors(keyframe, camera=camera, lens=ThinLens(5.2, 2.8), roi_px=Roi(240, 180, 160, 120),
                      pose_key=X, point_key=L, model=LinearDioptreModel.fcam_n900(), position_sigma=1.0)

graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
first_pose = pose3_from_cam_from_world(np.eye(4))  # gtsam Pose3 are world_from_cam
graph.add(gtsam.PriorFactorPose3(X(0), first_pose, gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
values.insert(X(0), first_pose)
for factor in factors:
    graph.add(factor)
    point_key = factor.keys()[1]
    if not values.exists(point_key):
        values.insert(point_key, gtsam.Point3(*points_world[gtsam.Symbol(point_key).index()]))
result = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
depths = [result.atPoint3(L(gtsam.Symbol(f.keys()[1]).index()))[2] for f in factors]
print(f"{len(factors)} DFF factors; focused points now at a median depth of {1000 * np.median(depths):.1f} mm")
