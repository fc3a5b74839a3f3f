"""Simulator: robot arms (Pinocchio), a marker plate, a stereo rig and trial motions.

This is the only part of projkin that imports Pinocchio; the estimation and servo code sees
only what the simulator writes (joint readings and marker pixels), as a real robot's logs.
"""

from projkin.sim.markers import MarkerPlate, default_plate
from projkin.sim.rig import StereoRig, default_rig, random_rig
from projkin.sim.robot import ROBOT_NAMES, SimRobot, load_robot
from projkin.sim.scene import SimScene, make_scene
from projkin.sim.trials import make_trials, random_configurations

__all__ = [
    "ROBOT_NAMES",
    "MarkerPlate",
    "SimRobot",
    "SimScene",
    "StereoRig",
    "default_plate",
    "default_rig",
    "load_robot",
    "make_scene",
    "make_trials",
    "random_configurations",
    "random_rig",
]
