"""What a benchmark result records about where it was measured (benchmarks.long_session.machine)."""

from __future__ import annotations

import re

import cv2
import numpy as np

from benchmarks.long_session import machine


def test_machine_records_the_installed_packages_and_the_commit():
    m = machine()
    assert m["packages"]["numpy"] == np.__version__
    assert m["packages"]["opencv-contrib-python-headless"].startswith(cv2.__version__)
    assert m["cpus"] >= 1 and len(m["load_average_at_end"]) == 3
    assert m["commit"] is None or re.fullmatch(r"[0-9a-f]{40}(\+dirty)?", m["commit"])
