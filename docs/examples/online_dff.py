"""A host SLAM with live autofocus: slamscale.online_dff turns the per-frame focus readings into a DFF reading, ties
it to the map points on the focused plane of a keyframe, and gives the host one GTSAM factor for it.

Run: python docs/examples/online_dff.py

The host here is a toy: one keyframe at the lock frame seeing a textured plane 200 mm away, its map in units of
0.5 m (up to scale, as a monocular map is). A real host calls the same four functions: LockReadings.feed per frame,
attach_reading when the lock frame's keyframe is in its map, DffReadingGate.judge once its map is metric, and
reading_depth_factor into its graph (the reference pipeline, tracker/, does exactly this).
"""

import gtsam
import numpy as np

from slamscale.calibration import LinearDioptreModel
from slamscale.camera import PinholeCamera
from slamscale.camera_api import AfState, FocusReading
from slamscale.factors import pose3_from_cam_from_world, reading_depth_factor
from slamscale.focus import Roi
from slamscale.lens import ThinLens
from slamscale.online_dff import DffReadingStatus, LockReadings, attach_reading

camera = PinholeCamera(640, 480, 600.0, 600.0, 319.5, 239.5)
model = LinearDioptreModel.fcam_n900()  # the N900's published lens-driver map: 1/u = gain * (position - offset)
true_position = model.lens_position(200.0)  # where the lens is sharp on a plane 200 mm away

# 1. the focus readings of a contrast-AF hunt (coarse steps up, fine steps back down), then the lock
readings = LockReadings(model)
hunt = [300, 332, 364, 396, 428, 420, 412, 404, 396, 388, 380, 372]
reading = None
for frame, position in enumerate(hunt + [388]):
    state = AfState.SCANNING if frame < len(hunt) else AfState.LOCKED
    fom = float(np.exp(-0.5 * ((position - true_position) / 20.0) ** 2))  # the AF window's sharpness
    got = readings.feed(frame, frame / 30.0, FocusReading.from_v4l2_focus_absolute(position, af_state=state), fom)
    reading = got or reading
assert reading is not None and reading.status is DffReadingStatus.PENDING, reading
print(f"DFF reading at frame {reading.frame_index}: {reading.observation.distance_mm:.1f} "
      f"+- {reading.observation.sigma_mm:.1f} mm ({reading.how})")

# 2. the host's keyframe at the lock frame and the map points it sees (map units: 0.5 m)
rng = np.random.default_rng(3)
pixels = np.column_stack([rng.uniform(40, 600, 150), rng.uniform(40, 440, 150)])
points_map = camera.unproject(pixels, 0.2) / 0.5
attached = attach_reading(reading, keyframe_id=7, cam_from_world=np.eye(4), point_ids=np.arange(len(points_map)),
                          points_world=points_map, camera=camera, roi_px=Roi(240, 180, 160, 120),
                          lens=ThinLens(5.2, 2.8), coc_mm=0.005)
obs = attached.observation
print(f"tied to {len(obs.point_ids)} map points on the focused plane ({attached.reading.status.value})")

# 3. the host's graph: its own projection factors, and the one DFF factor of the reading
X, L = (lambda k: gtsam.symbol("x", k)), (lambda p: gtsam.symbol("l", p))
graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
pose = pose3_from_cam_from_world(np.eye(4))
graph.add(gtsam.PriorFactorPose3(X(7), pose, gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
values.insert(X(7), pose)
K = gtsam.Cal3_S2(camera.fx_px, camera.fy_px, 0.0, camera.cx_px, camera.cy_px)
pixel_noise = gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
for pid in obs.point_ids:
    graph.add(gtsam.GenericProjectionFactorCal3_S2(pixels[pid], pixel_noise, X(7), L(pid), K))
    values.insert(L(pid), gtsam.Point3(*points_map[pid]))
graph.add(reading_depth_factor(X(7), [L(p) for p in obs.point_ids], obs.distance_mm / 1000.0,
                               obs.factor_sigma_mm / 1000.0))
result = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
depth_mm = 1000.0 * np.median([result.atPoint3(L(p))[2] for p in obs.point_ids])
print(f"after the solve the focused points lie at {depth_mm:.1f} mm (metric): OK")
