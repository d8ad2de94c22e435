"""The nuScenes names every layer of the package shares: the camera channels and the object
categories, in the order of every V (camera) axis and of every category index.

Plain constants with no imports, so ``stabledrive.data`` (which builds the arrays),
``stabledrive.camera_types`` and ``stabledrive.models`` (which read them) all stand on it.
"""

from __future__ import annotations

__all__ = ["CAMERA_CHANNELS", "CATEGORIES"]

#: The six nuScenes cameras, in the order of every V (camera) axis of the package (mmdet3d's
#: and SparseDrive's order).
CAMERA_CHANNELS: tuple[str, ...] = (
    "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
)

#: The 23 nuScenes object categories; index 23 is "unknown" (a category not in this list).
CATEGORIES: tuple[str, ...] = (
    "animal", "human.pedestrian.adult", "human.pedestrian.child",
    "human.pedestrian.construction_worker", "human.pedestrian.personal_mobility",
    "human.pedestrian.police_officer", "human.pedestrian.stroller",
    "human.pedestrian.wheelchair", "movable_object.barrier", "movable_object.debris",
    "movable_object.pushable_pullable", "movable_object.trafficcone",
    "static_object.bicycle_rack", "vehicle.bicycle", "vehicle.bus.bendy", "vehicle.bus.rigid",
    "vehicle.car", "vehicle.construction", "vehicle.emergency.ambulance",
    "vehicle.emergency.police", "vehicle.motorcycle", "vehicle.trailer", "vehicle.truck",
)
