"""pdm-lite: an unofficial, local re-implementation of NAVSIM's PDM score on a planning cache.

* `scene`: agents at the scored steps and the ego states of a plan;
* `map`: lane geometry (centerlines, drivable area) for the progress and drivable-area terms;
* `comfort`: NAVSIM v1 / v2 comfort checks and the extended comfort of consecutive plans;
* `score`: the per-trajectory terms (`score_trajectory`);
* `aggregate`: combining terms into PDMS / EPDMS-style scores.

Official numbers come only from the NAVSIM devkit (docs/navsim.md).
"""
