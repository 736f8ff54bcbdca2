"""tracker: a PTAM-style monocular tracker and its GTSAM mapping back end (the host slamscale plugs into)."""

import logging

logging.getLogger(__name__).addHandler(logging.NullHandler())
