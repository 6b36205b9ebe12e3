"""Conventions that readers of segxfer's output rely on, as text, with no imports, so
the service's API schemas (and its client, which needs only httpx and pydantic) can
state them without loading the geometry stack.
"""

from __future__ import annotations

__all__ = ["POSE_CONVENTION"]

#: Frame convention of :meth:`segxfer.grasp.Grasp.pose` and ``Grasp.from_pose``, of the
#: service's grasp ``pose`` and of every export that writes a pose (with this string).
POSE_CONVENTION = (
    "segxfer grasp pose v1: 4x4 homogeneous transform from the gripper frame to the "
    "mesh frame, metres, acting on column vectors (p_mesh = T @ [p_grip, 1]). "
    "Origin at the grasp center (c1 + c2) / 2. x axis = grasp axis, the unit vector "
    "from contact c1 to contact c2; the jaws close along +-x. z axis = approach "
    "direction, the direction in which the gripper moves towards the object, "
    "orthogonal to x; default: the component of world -z orthogonal to x, or of "
    "world +y when x is vertical (orthogonal component of -z shorter than 1e-6). "
    "y axis = z cross x (right-handed, det +1). The finger pads, of length "
    "GripperSpec.finger_depth along z, are centred on the grasp center: they span "
    "z in [-finger_depth/2, +finger_depth/2], fingertips at +finger_depth/2."
)
