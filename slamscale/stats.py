"""Statistical constants of robust estimation, named once (normal-distribution values)."""

from __future__ import annotations

MAD_TO_STD = 1.4826  # std = MAD_TO_STD * median absolute deviation, for a normal sample
MEDIAN_EFFICIENCY = 1.2533  # std of the median / (std / sqrt(n)), sqrt(pi / 2), for a normal sample
HUBER_K = 1.345  # Huber threshold in sigmas with 95 % efficiency at the normal distribution
