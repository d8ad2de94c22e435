"""Shared fixtures: the bundled real data (read from ../shared, never copied) and its cache.

Exact float comparisons (``torch.equal``, ``assert_array_equal``, ``rtol=0, atol=0``) in these
tests compare computations with the same ops in the same order on the same shapes: a rerun with
the same seed, a resume against the uninterrupted run, a save/load or merge-endpoint round trip,
a copy or gather, a row whose masked path skips the changed ops, or integers and booleans. Where
two sides take another op order (another batch size or sequence split, another GEMM shape, a
reference loop), a tolerance states the bound: CPU kernels (AVX2 vs AVX-512, one vendor or
another) promise no bitwise equality across op orders.
"""

from __future__ import annotations

import os
from pathlib import Path

# The models under test are small: one thread is several times faster than two on a 2-core
# machine (and subprocesses started by the tests inherit it).
os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest

from stabledrive.data.nuscenes import dataroot_from_env


@pytest.fixture(scope="session")
def dataroot() -> Path:
    root = dataroot_from_env()
    if not (root / "v1.0-mini" / "sample.json").is_file():
        pytest.skip(f"bundled nuScenes mini data not found at {root} "
                    "(set STABLEDRIVE_DATAROOT)")
    return root


@pytest.fixture(scope="session")
def mini_cache_dir(dataroot: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    from stabledrive.data.cache import build_cache

    return build_cache(dataroot, "v1.0-mini", tmp_path_factory.mktemp("cache") / "mini",
                       show_progress=False)


@pytest.fixture(scope="session")
def mini_cache(mini_cache_dir: Path):
    from stabledrive.data.cache import PlanningCache

    return PlanningCache.open(mini_cache_dir)


@pytest.fixture(scope="session")
def nusc(dataroot: Path):
    from stabledrive.data.nuscenes import load_nuscenes

    return load_nuscenes(dataroot, "v1.0-mini")
