"""slamscale.sim.perturb: only the frames of the interval change, the rest of the session is the source's."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from slamscale.errors import InvalidInputError
from slamscale.sequences import read_session
from slamscale.session_sim import simulate_session
from slamscale.sim.perturb import perturb_session, perturbation


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    out = tmp_path_factory.mktemp("perturb") / "s"
    simulate_session(out, trajectory="orbit", duration_s=1.0, seed=0)
    return out


@pytest.mark.parametrize("kind", ["blackout", "covered", "blur"])
def test_only_the_interval_changes(session, tmp_path, kind):
    dst = perturb_session(session, tmp_path / kind, kind, 0.3, 0.2)
    src, out = read_session(session), read_session(dst)
    assert len(out) == len(src) and np.array_equal(out.timestamps_s, src.timestamps_s)
    info = perturbation(dst)
    assert info["kind"] == kind and (info["first_frame"], info["last_frame"]) == (9, 14)
    for i in range(len(src)):
        a, b = src.image(i), out.image(i)
        if 9 <= i <= 14:
            assert not np.array_equal(a, b)
            if kind == "blackout":
                assert b.max() == 0
            elif kind == "covered":
                assert 2.0 < b.std() < 6.0 and b.mean() < 40  # dark and smooth, but not blank to the tracker
            else:
                assert cv2.Laplacian(b, cv2.CV_64F).var() < 0.5 * cv2.Laplacian(a, cv2.CV_64F).var()
        else:
            assert np.array_equal(a, b)
    assert (dst / "groundtruth.txt").read_bytes() == (session / "groundtruth.txt").read_bytes()


def test_refuses_an_existing_folder_and_an_empty_interval(session, tmp_path):
    (tmp_path / "there").mkdir()
    with pytest.raises(InvalidInputError):
        perturb_session(session, tmp_path / "there", "blackout", 0.1, 0.1)
    with pytest.raises(InvalidInputError):
        perturb_session(session, tmp_path / "new", "blackout", 5.0, 0.1)
    with pytest.raises(InvalidInputError):
        perturb_session(session, tmp_path / "new", "smudge", 0.1, 0.1)
    assert not (tmp_path / "new").exists() and not (tmp_path / "new.partial").exists()
