"""Simulator adapters: convert a simulator's plan convention at the edge, refine, convert back."""

from .alpasim import AlpasimAdapter as AlpasimAdapter
from .alpasim import Trajectory as Trajectory
from .alpasim import quaternion_from_yaw as quaternion_from_yaw
from .alpasim import yaw_from_quaternion as yaw_from_quaternion
from .hugsim import HugsimAdapter as HugsimAdapter
from .hugsim import ground_pose as ground_pose

__all__ = [
    "AlpasimAdapter",
    "HugsimAdapter",
    "Trajectory",
    "ground_pose",
    "quaternion_from_yaw",
    "yaw_from_quaternion",
]
