"""The simulator: camera modules with real actuator units, a VCM actuator model, a procedural poster, defocus
rendering of a planar target, and a contrast-detect autofocus emulation (depth-from-focus truth for tests and
benchmarks). The 3D scene/session simulator lives in the ``scene*`` modules of this package.
"""

from slamscale.sim.actuator import Actuator, ActuatorImperfections, ActuatorUnit, make_units
from slamscale.sim.autofocus import AfStatus, AutofocusResult, HillClimbConfig, hill_climb_autofocus
from slamscale.sim.cameras import CAMERA_MODULES, ActuatorSpec, CameraModule, nokia_n900, rpi_camera_module_3
from slamscale.sim.defocus import SensorNoise, planar_focus_probe, render_planar_irradiance, render_planar_target
from slamscale.sim.textures import PosterTexture, poster_texture

__all__ = [
    "Actuator",
    "ActuatorImperfections",
    "ActuatorSpec",
    "ActuatorUnit",
    "AfStatus",
    "AutofocusResult",
    "CAMERA_MODULES",
    "CameraModule",
    "HillClimbConfig",
    "PosterTexture",
    "SensorNoise",
    "hill_climb_autofocus",
    "make_units",
    "nokia_n900",
    "planar_focus_probe",
    "poster_texture",
    "render_planar_irradiance",
    "render_planar_target",
    "rpi_camera_module_3",
]
