"""Scene, rendering (geometry, defocus, noise) and trajectories of the scene simulator."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import shared_path
from slamscale.camera import PinholeCamera
from slamscale.errors import DataFormatError, InvalidInputError
from slamscale.focus import Roi, focus_measure
from slamscale.lens import ThinLens
from slamscale.sim.scene import Scene, SceneConfig, TexturedPlane, build_scene, procedural_texture
from slamscale.sim.scene_render import (
    DefocusConfig, NoiseConfig, add_sensor_noise, apply_layered_defocus, blur_diameter_px, render_view,
)
from slamscale.sim.trajectories import (
    look_at_world_from_cam, make_trajectory, place_trajectory, planar_trajectory,
    resample, rotation_trajectory,
)
from slamscale.trajectory import Trajectory

CAM = PinholeCamera(640, 480, 600.0, 600.0, 319.5, 239.5)
LENS = ThinLens(5.2, 2.8)
PITCH_MM = 5.53 / 640


@pytest.fixture(scope="module")
def scene():
    return build_scene(SceneConfig(), seed=3)


def _ray_plane_depth(camera, world_from_cam, px, plane_point, plane_normal):
    """Analytic camera-z depth of the plane along the ray of pixel px (x, y)."""
    r, c = world_from_cam[:3, :3], world_from_cam[:3, 3]
    ray_cam = np.array([(px[0] - camera.cx_px) / camera.fx_px, (px[1] - camera.cy_px) / camera.fy_px, 1.0])
    ray_w = r @ ray_cam
    return float(plane_normal @ (plane_point - c) / (plane_normal @ ray_w))


def test_rendered_depth_is_the_analytic_plane_depth(scene):
    wfc = look_at_world_from_cam(np.array([0.02, -0.15, 0.17]), np.array([0.0, 0.02, 0.0]))
    view = render_view(scene, CAM, wfc)
    for px in [(320, 240), (100, 400), (600, 60), (33, 17)]:
        expected = _ray_plane_depth(CAM, wfc, px, np.zeros(3), np.array([0.0, 0.0, 1.0]))
        assert view.depth_m[px[1], px[0]] == pytest.approx(expected, rel=2e-6)


def test_box_top_occludes_the_table(scene):
    top = scene.box_tops()[0]
    centre = top.corners_m().mean(axis=0)
    wfc = look_at_world_from_cam(centre + np.array([0.0, -0.12, 0.18]), centre)
    view = render_view(scene, CAM, wfc)
    cam_from_world = np.linalg.inv(wfc)
    px = CAM.project((cam_from_world[:3, :3] @ centre + cam_from_world[:3, 3])[None])[0]
    ij = np.round(px).astype(int)
    expected = _ray_plane_depth(CAM, wfc, ij, top.origin_m, top.normal)
    assert view.depth_m[ij[1], ij[0]] == pytest.approx(expected, rel=2e-6)
    table_depth = _ray_plane_depth(CAM, wfc, ij, np.zeros(3), np.array([0.0, 0.0, 1.0]))
    assert table_depth > expected + 0.03


def _dot_scene(col: float, row: float) -> Scene:
    tex = np.zeros((200, 300), np.float32)
    yy, xx = np.mgrid[:200, :300]
    tex += 250.0 * np.exp(-((xx - col) ** 2 + (yy - row) ** 2) / (2 * 2.0**2))
    plane = TexturedPlane("dot", np.array([-0.15, -0.1, 0.0]), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]),
                          (0.3, 0.2), tex.astype(np.uint8))
    return Scene((plane,), SceneConfig(n_boxes=0, walls=False, floor=False))


def test_projection_of_a_texture_point_matches_pinhole_camera():
    col, row = 170.0, 80.0
    scene = _dot_scene(col, row)
    point_w = scene.planes[0].point_at_texel(col, row)
    wfc = look_at_world_from_cam(np.array([0.03, -0.2, 0.25]), np.array([0.0, 0.0, 0.0]))
    view = render_view(scene, CAM, wfc)
    cam_from_world = np.linalg.inv(wfc)
    expected = CAM.project((cam_from_world[:3, :3] @ point_w + cam_from_world[:3, 3])[None])[0]
    img = view.image.astype(np.float64)
    x0, y0 = np.round(expected).astype(int)
    win = img[y0 - 8:y0 + 9, x0 - 8:x0 + 9]
    win = np.clip(win - np.median(img), 0, None)
    yy, xx = np.mgrid[y0 - 8:y0 + 9, x0 - 8:x0 + 9]
    centroid = np.array([(win * xx).sum(), (win * yy).sum()]) / win.sum()
    np.testing.assert_allclose(centroid, expected, atol=0.15)


def test_render_rejects_bad_input(scene):
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(InvalidInputError, match="rigid"):
        render_view(scene, CAM, bad)
    with pytest.raises(InvalidInputError, match="undistorted"):
        render_view(scene, PinholeCamera(640, 480, 600, 600, 320, 240, (0.1, 0, 0, 0)), np.eye(4))
    with pytest.raises(InvalidInputError):
        render_view(scene, CAM, np.full((4, 4), np.nan))


def test_scene_config_and_photo_textures(tmp_path):
    with pytest.raises(InvalidInputError, match="box_size_range_m"):
        SceneConfig(box_size_range_m=(0.2, 0.1))
    with pytest.raises(DataFormatError, match="not found"):
        build_scene(SceneConfig(photo_paths=(str(tmp_path / "missing.png"),)))
    (tmp_path / "junk.png").write_bytes(b"not a png")
    with pytest.raises(DataFormatError, match="decode"):
        build_scene(SceneConfig(photo_paths=(str(tmp_path / "junk.png"),)))
    photo = np.tile(np.arange(256, dtype=np.uint8), (64, 1))
    cv2.imwrite(str(tmp_path / "ramp.png"), photo)
    scene = build_scene(SceneConfig(photo_paths=(str(tmp_path / "ramp.png"),), n_boxes=1, walls=False,
                                    floor=False, table_texel_mm=2.0))
    table = scene.plane("table").texture
    assert table.shape == (400, 600)
    assert table[:, 0].mean() < 5 and table[:, -1].mean() > 250  # the photograph's ramp, resized


def test_box_faces_point_outwards(scene):
    for top in scene.box_tops():
        prefix = top.name[: -len("_top")]
        faces = [p for p in scene.planes if p.name.startswith(prefix + "_")]
        assert len(faces) == 5
        centre = np.mean([p.corners_m().mean(axis=0) for p in faces], axis=0)
        for face in faces:
            assert face.normal @ (face.corners_m().mean(axis=0) - centre) > 0, face.name


def test_procedural_texture_is_seeded_and_has_corners():
    a = procedural_texture(400, 300, 0.5, np.random.default_rng(1))
    b = procedural_texture(400, 300, 0.5, np.random.default_rng(1))
    c = procedural_texture(400, 300, 0.5, np.random.default_rng(2))
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    corners = cv2.goodFeaturesToTrack(a, maxCorners=500, qualityLevel=0.01, minDistance=7)
    assert corners is not None and len(corners) > 100


def test_blur_diameter_matches_thin_lens():
    focus_mm = 200.0
    v_s = LENS.image_distance_mm(focus_mm)
    depths_m = np.array([[0.1, 0.2, 0.35, 2.0, np.inf]], np.float32)
    got = blur_diameter_px(depths_m, LENS, v_s, PITCH_MM)
    for d, c in zip(depths_m[0], got[0]):
        expected = LENS.blur_diameter_at_sensor_mm(v_s, float(d) * 1000.0) / PITCH_MM
        assert c == pytest.approx(expected, rel=1e-4, abs=1e-4)
    assert got[0, 1] < 1e-3


def test_layered_defocus_levels_are_exact_and_in_focus_is_sharpest(scene):
    wfc = look_at_world_from_cam(np.array([0.0, -0.12, 0.17]), np.array([0.0, 0.02, 0.0]))
    view = render_view(scene, CAM, wfc)
    cfg = DefocusConfig()
    sharp = apply_layered_defocus(view.image, np.zeros(view.image.shape, np.float32), cfg)
    np.testing.assert_array_equal(sharp, view.image.astype(np.float32))
    d = float(cfg.level_diameters_px()[3])
    uniform = apply_layered_defocus(view.image, np.full(view.image.shape, d, np.float32), cfg)
    expected = cv2.GaussianBlur(view.image.astype(np.float32), (0, 0), d / 4.0, borderType=cv2.BORDER_REFLECT)
    np.testing.assert_allclose(uniform, expected, atol=1e-3)
    roi = Roi.centered(view.image.shape, 0.25)
    centre_mm = float(np.median(roi.crop(view.depth_m))) * 1000.0
    values = {}
    for focus_mm in (centre_mm, centre_mm * 0.6, centre_mm * 1.8, math.inf):
        v_s = LENS.image_distance_mm(focus_mm)
        img = apply_layered_defocus(view.image, blur_diameter_px(view.depth_m, LENS, v_s, PITCH_MM), cfg)
        values[focus_mm] = focus_measure(img, roi)
    assert values[centre_mm] == max(values.values())
    assert values[math.inf] < 0.5 * values[centre_mm]


def test_sensor_noise_statistics(rng):
    flat = np.full((200, 200), 128.0, np.float32)
    cfg = NoiseConfig(full_well_e=4000.0, read_noise_e=4.0)
    noisy = add_sensor_noise(flat, rng, cfg).astype(np.float64)
    gain = 255.0 / 4000.0
    expected_sd = math.sqrt(128.0 * gain + (4.0 * gain) ** 2)
    assert noisy.mean() == pytest.approx(128.0, abs=0.05)
    assert noisy.std() == pytest.approx(math.sqrt(expected_sd**2 + 1 / 12), rel=0.05)
    clean = add_sensor_noise(flat + 0.3, rng, NoiseConfig(enabled=False))
    assert clean.dtype == np.uint8 and np.all(clean == 128)


# --- trajectories -------------------------------------------------------------------------------------------


def test_rotation_trajectory_is_pure_rotation():
    traj = rotation_trajectory(3.0, 30.0, seed=4)
    assert len(traj) == 91
    np.testing.assert_array_equal(traj.positions_m, np.broadcast_to(traj.positions_m[0], traj.positions_m.shape))
    angles = (Rotation.from_quat(traj.quaternions_xyzw[1:]) * Rotation.from_quat(traj.quaternions_xyzw[0]).inv())
    assert np.degrees(angles.magnitude()).max() > 2.0  # it does rotate


def test_resample_interpolates_at_fps():
    q0 = Rotation.identity().as_quat()
    q1 = Rotation.from_euler("z", 30, degrees=True).as_quat()
    traj = Trajectory(np.array([100.0, 101.0]), np.array([[0, 0, 0], [1.0, 0, 0]]), np.array([q0, q1]))
    out = resample(traj, fps=30.0)
    assert len(out) == 31 and out.timestamps_s[0] == 0.0
    np.testing.assert_allclose(np.diff(out.timestamps_s), 1 / 30, atol=1e-12)
    np.testing.assert_allclose(out.positions_m[15], [0.5, 0, 0], atol=1e-12)
    assert Rotation.from_quat(out.quaternions_xyzw[15]).as_euler("xyz", degrees=True)[2] == pytest.approx(15.0)
    with pytest.raises(InvalidInputError, match="start_s"):
        resample(traj, 30.0, start_s=5.0)


def test_planar_trajectory_sees_only_the_table(scene):
    traj = planar_trajectory(2.0, 30.0, seed=5)
    for wfc in traj.world_from_cam()[::15]:
        view = render_view(scene, CAM, wfc)
        for px in [(0, 0), (639, 479), (320, 240), (639, 0)]:
            expected = _ray_plane_depth(CAM, wfc, px, np.zeros(3), np.array([0.0, 0.0, 1.0]))
            assert view.depth_m[px[1], px[0]] == pytest.approx(expected, rel=2e-6)


def test_real_trajectory_is_placed_looking_at_the_table(scene):
    path = shared_path("trajectories", "freiburg1_xyz-groundtruth.txt")
    placed = place_trajectory(Trajectory.read_tum(path))
    # the documented similarity maps the source poses exactly
    src = Trajectory.read_tum(path)
    i = 500
    expected = placed.target_m + placed.scale * placed.rotation_world_from_source @ (src.positions_m[i] - placed.source_focus_point_m)
    np.testing.assert_allclose(placed.trajectory.positions_m[i], expected, atol=1e-12)
    traj = make_trajectory(path, 30.0)
    assert len(traj) == 901
    depths = []
    for wfc in traj.world_from_cam()[::100]:
        view = render_view(scene, CAM, wfc)
        depths.append(np.median(view.depth_m[200:280, 280:360]))
    assert 0.12 < min(depths) and max(depths) < 0.40


def test_fr2_desk_duplicates_are_dropped():
    path = shared_path("trajectories", "fr2_desk_groundtruth.txt")
    with pytest.raises(DataFormatError, match="duplicate"):
        Trajectory.read_tum(path, duplicates="error")
    traj = Trajectory.read_tum(path)
    assert len(traj) > 20000 and np.all(np.diff(traj.timestamps_s) > 0)


def test_make_trajectory_rejects_unknown_names():
    with pytest.raises(InvalidInputError, match="neither"):
        make_trajectory("spiral", 2.0)


def test_disc_kernel_level_matches_filter2d():
    img = procedural_texture(160, 120, 1.0, np.random.default_rng(7))
    cfg = DefocusConfig(kernel="disc")
    d = float(cfg.level_diameters_px()[4])
    got = apply_layered_defocus(img, np.full(img.shape, d, np.float32), cfg)
    r = d / 2
    n = int(math.ceil(r)) * 2 + 1
    yy, xx = np.mgrid[:n, :n] - n // 2
    kern = np.clip(r + 0.5 - np.hypot(xx, yy), 0, 1).astype(np.float32)
    expected = cv2.filter2D(img.astype(np.float32), -1, kern / kern.sum(), borderType=cv2.BORDER_REFLECT)
    np.testing.assert_allclose(got, expected, atol=1e-3)
    with pytest.raises(InvalidInputError, match="kernel"):
        DefocusConfig(kernel="box")
