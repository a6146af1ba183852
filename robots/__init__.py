"""Robot descriptions as data: one MJCF per arm model and its link-sphere model (LMS).

An arm model is known by name (``hp3j``, ``upj``, ``ur3``, ``ur5``).  Each description gives
the same kinematic tree to Pinocchio (planner kinematics) and to MuJoCo (simulator and ground
truth), the arm's collision geometry summarised as capsules, and the link-sphere model (paper
§4.2.1) generated from those capsules.

Frames: every description is rooted at its base frame B (z up, x forward); the cell file places
it in the workspace frame W with ``X_WB``.  The tool frame is the frame named ``tool``; its z axis
is the approach direction.  Units: metres and radians.
"""

from cospace.robots.description import (
    Capsule,
    LinkSphereModel,
    RobotDescription,
    UnknownRobotModel,
    known_models,
    load_robot,
)

__all__ = [
    "Capsule",
    "LinkSphereModel",
    "RobotDescription",
    "UnknownRobotModel",
    "known_models",
    "load_robot",
]
