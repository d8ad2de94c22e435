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

#: Fixtures shared by the test files of one subject (imported by name from tests/helpers).
pytest_plugins = ["helpers.sparsedrive_fixtures", "helpers.navsim_fixtures"]

#: Under pytest-xdist these test files start first, longest first (one test file runs on one
#: worker with ``--dist loadfile``), so the last file to finish is a short one. CPU seconds
#: (user) of one run each, 2026-12-24, one process on this 2-core machine at load 2-4:
#: test_reproduce_torchrun 78 (its two ranks run side by side: more wall time),
#: test_perception_training 76, test_camera_training 71, test_camera_reproduce 64,
#: test_reproduce 63, test_tiny_reproduce_pinned 48; test_perception_ddp and test_ddp (two
#: ranks each) 35 s and 20 s for their slowest test in CI; test_sparsedrive_reproduce 72 s and
#: test_sparsedrive_training ~60 s wall. The other files with a slow test follow, then the rest.
LONGEST_FIRST = ("test_reproduce_torchrun.py", "test_perception_training.py",
                 "test_sparsedrive_reproduce.py", "test_camera_training.py",
                 "test_sparsedrive_training.py", "test_camera_reproduce.py", "test_reproduce.py",
                 "test_perception_ddp.py", "test_tiny_reproduce_pinned.py", "test_ddp.py")


def pytest_configure(config: pytest.Config) -> None:
    # pytest-xdist's default for --dist loadfile sends the files with the most tests first, which
    # leaves the one-test end-to-end files (the longest) for last, each on one worker while the
    # other idles; keep the order of pytest_collection_modifyitems instead.
    if getattr(config.option, "dist", "no") == "loadfile":
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """On pytest-xdist workers: the files of ``LONGEST_FIRST``, then the other files with a
    ``slow`` test, then the rest; each file's tests keep their order."""
    if not hasattr(config, "workerinput"):
        return
    slow_files = {item.path.name for item in items if item.get_closest_marker("slow")}

    def rank(item: pytest.Item) -> int:
        name = item.path.name
        if name in LONGEST_FIRST:
            return LONGEST_FIRST.index(name)
        return len(LONGEST_FIRST) + (0 if name in slow_files else 1)

    items.sort(key=rank)  # stable: collection order within each rank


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
