"""Transitional alias of :mod:`slamscale.validate` for tracker/pnp.py and tracker/mapping.py (issue 14's files), until
they import ``slamscale.validate``; then this module goes."""

from slamscale.validate import finite_array, finite_float, positive_float, positive_int  # noqa: F401
