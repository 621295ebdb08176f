"""Metrics: finite-difference kinematics, limits and deficit, HUGSIM COM, ADE/FDE, collisions."""

from .collision import EGO_LENGTH as EGO_LENGTH
from .collision import EGO_WIDTH as EGO_WIDTH
from .collision import AgentBoxes as AgentBoxes
from .collision import agent_boxes_at as agent_boxes_at
from .collision import agent_boxes_from_log as agent_boxes_from_log
from .collision import box_corners as box_corners
from .collision import boxes_overlap as boxes_overlap
from .collision import ego_boxes as ego_boxes
from .collision import waypoint_collisions as waypoint_collisions
from .deficit import LIMITS as LIMITS
from .deficit import Limits as Limits
from .deficit import Violations as Violations
from .deficit import deficit as deficit
from .deficit import limit_violations as limit_violations
from .deficit import limits_preset as limits_preset
from .deficit import mean_plan as mean_plan
from .deficit import violation_profile as violation_profile
from .deficit import violations as violations
from .evaluate import summary as summary
from .hugsim import hugsim_comfort as hugsim_comfort
from .hugsim import scored_poses as scored_poses
from .kinematics import Kinematics as Kinematics
from .kinematics import kinematics as kinematics
from .openloop import ade as ade
from .openloop import delta_ade as delta_ade
from .openloop import delta_fde as delta_fde
from .openloop import displacement as displacement
from .openloop import fde as fde

__all__ = [
    "EGO_LENGTH",
    "EGO_WIDTH",
    "LIMITS",
    "AgentBoxes",
    "Kinematics",
    "Limits",
    "Violations",
    "ade",
    "agent_boxes_at",
    "agent_boxes_from_log",
    "box_corners",
    "boxes_overlap",
    "deficit",
    "delta_ade",
    "delta_fde",
    "displacement",
    "ego_boxes",
    "fde",
    "hugsim_comfort",
    "kinematics",
    "limit_violations",
    "limits_preset",
    "mean_plan",
    "scored_poses",
    "summary",
    "violation_profile",
    "violations",
]
