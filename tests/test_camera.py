"""PinholeCamera: projection conventions, unprojection, scaling, validation."""

from __future__ import annotations

import numpy as np
import pytest

from slamscale.camera import PinholeCamera
from slamscale.errors import InvalidInputError

CAM = PinholeCamera(640, 480, 500.0, 490.0, 319.5, 239.5, (0.1, -0.2, 0.0, 0.0, 0.0))


def test_project_unproject_round_trip(rng):
    pts = np.column_stack([rng.uniform(-1, 1, 50), rng.uniform(-1, 1, 50), rng.uniform(0.5, 3, 50)])
    px = CAM.project(pts)
    assert np.allclose(CAM.unproject(px, pts[:, 2]), pts, atol=1e-12)


def test_axis_conventions():
    # x right, y down, z forward: a point right of and below the axis lands right of and below the principal point
    px = CAM.project(np.array([[0.1, 0.2, 1.0]]))[0]
    assert px[0] == pytest.approx(319.5 + 50.0) and px[1] == pytest.approx(239.5 + 98.0)
    with pytest.raises(InvalidInputError):
        CAM.project(np.array([[0.0, 0.0, -1.0]]))


def test_K_distortion_and_scaling():
    assert CAM.K[0, 0] == 500.0 and CAM.K[1, 2] == 239.5
    assert CAM.has_distortion and not CAM.without_distortion().has_distortion
    half = CAM.scaled(0.5)
    assert half.size == (320, 240) and half.fx_px == 250.0
    # the centre of the top-left pixel maps consistently: (cx + 0.5) * s - 0.5
    assert half.cx_px == pytest.approx(159.5)


def test_contains_and_validation():
    assert CAM.contains(np.array([[0, 0], [639, 479], [640, 10]])).tolist() == [True, True, False]
    with pytest.raises(InvalidInputError):
        PinholeCamera(0, 480, 500, 500, 320, 240)
    with pytest.raises(InvalidInputError):
        PinholeCamera(640, 480, 500, 500, 320, 240, (0.1, 0.2, 0.3))
    with pytest.raises(InvalidInputError):
        CAM.unproject(np.array([[np.nan, 1.0]]))
