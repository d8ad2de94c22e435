"""Stand-ins for the few nuplan-devkit names NAVSIM's loading, training and dataset-caching code
imports (nuplan-devkit is not on PyPI), so NAVSIM's own code runs without it.

Only names are stood in, never NAVSIM's logic:

* real behaviour (the stand-in of `navsim_loader`, as strict as nuPlan's): ``StateSE2``,
  ``TrajectorySampling``, ``MAP_LOCATIONS``;
* the sequential worker of ``run_dataset_caching.py`` (``worker=sequential``): ``WorkerPool``,
  ``Sequential`` and ``worker_map``, which runs the task over all inputs in this process, in
  order (one chunk; nuPlan's splits the inputs among its threads, which a sequential worker
  does not have);
* empty placeholders for names that are only imported or annotated on these paths: the map
  factory (``get_maps_api``; NAVSIM calls it for every ``Scene``, see `replace_map_api`),
  ``AbstractMap``, ``TrafficLightStatuses``, ``LidarPointCloud``, ``DetectionsTracks`` and
  NAVSIM's own ``MetricCache`` module (it imports nuPlan's planner code).
"""

from __future__ import annotations

import types
from typing import Any, Callable, Dict, List, Sequence

from helpers import navsim_loader as nl


class WorkerPool:
    """nuPlan's worker-pool interface (``run_dataset_caching.py`` annotates its worker with it)."""


class Sequential(WorkerPool):
    """nuPlan's ``worker_sequential.Sequential``: every task runs in this process, in order."""


def worker_map(worker: WorkerPool, fn: Callable[[List[Any]], List[Any]],
               input_objects: Sequence[Any]) -> List[Any]:
    """nuPlan's ``worker_map`` for the sequential worker: ``fn`` over all inputs at once, its
    results as a list."""
    if not isinstance(worker, Sequential):
        raise TypeError(f"worker: the stand-in runs only worker=sequential, got {worker!r}")
    return list(fn(list(input_objects)))


#: Package modules created empty, so that the leaf modules below import.
PACKAGES = ("nuplan", "nuplan.common", "nuplan.common.actor_state", "nuplan.common.maps",
            "nuplan.common.maps.nuplan_map", "nuplan.database", "nuplan.database.maps_db",
            "nuplan.database.utils", "nuplan.database.utils.pointclouds", "nuplan.planning",
            "nuplan.planning.simulation", "nuplan.planning.simulation.observation",
            "nuplan.planning.simulation.trajectory", "nuplan.planning.utils",
            "nuplan.planning.utils.multithreading", "navsim.planning.metric_caching")


def stand_in_modules() -> Dict[str, types.ModuleType]:
    """Module name -> stand-in module, for ``sys.modules`` (before NAVSIM is imported)."""
    leaves: Dict[str, Dict[str, Any]] = {
        "nuplan.common.actor_state.state_representation": {"StateSE2": nl.StateSE2},
        "nuplan.common.maps.abstract_map": {"AbstractMap": object},
        "nuplan.common.maps.maps_datatypes": {"TrafficLightStatuses": object},
        "nuplan.common.maps.nuplan_map.map_factory": {"get_maps_api": None},
        "nuplan.database.maps_db.gpkg_mapsdb": {"MAP_LOCATIONS": nl.MAP_LOCATIONS},
        "nuplan.database.utils.pointclouds.lidar": {"LidarPointCloud": object},
        "nuplan.planning.simulation.observation.observation_type": {"DetectionsTracks": object},
        "nuplan.planning.simulation.trajectory.trajectory_sampling":
            {"TrajectorySampling": nl.TrajectorySampling},
        "nuplan.planning.utils.multithreading.worker_pool": {"WorkerPool": WorkerPool},
        "nuplan.planning.utils.multithreading.worker_sequential": {"Sequential": Sequential},
        "nuplan.planning.utils.multithreading.worker_utils": {"worker_map": worker_map},
        "navsim.planning.metric_caching.metric_cache": {"MetricCache": object},
    }
    modules = {name: types.ModuleType(name) for name in PACKAGES}
    for name, attributes in leaves.items():
        modules[name] = types.ModuleType(name)
        modules[name].__dict__.update(attributes)
    return modules


def replace_map_api(scene_class: type) -> None:
    """Make NAVSIM's ``Scene`` build no map API (``map_api`` None).

    NAVSIM's ``Scene.from_scene_dict_list`` calls ``_build_map_api(map_name)`` for every scene
    it loads: it asserts a nuPlan map name and opens that map under ``NUPLAN_MAPS_ROOT``. The mini
    log is a nuScenes scene (``singapore-queenstown``) and no nuPlan map is here; no scene
    filter or config override skips the call. Our target builders read no map.
    """
    scene_class._build_map_api = classmethod(lambda cls, map_name: None)  # type: ignore[attr-defined]
