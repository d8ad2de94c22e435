"""Fixtures shared by the NAVSIM tests (a plugin of tests/conftest.py): the converted mini log
and NAVSIM's camera-agent API behind the stand-ins of ``helpers.navsim_loader`` /
``helpers.navsim_agent_api``."""

from __future__ import annotations

import pytest

from helpers import navsim_agent_api as api
from helpers import navsim_loader as nl
from stabledrive.navsim import builders as nb
from stabledrive.navsim import camera_agent as ca
from stabledrive.navsim.mini_log import build_mini_log


@pytest.fixture(scope="module")
def mini_log(dataroot, nusc, tmp_path_factory):
    """scene-0916 in OpenScene's layout (`stabledrive.navsim.mini_log.build_mini_log`)."""
    return build_mini_log(dataroot, tmp_path_factory.mktemp("navsim"), nusc=nusc)


@pytest.fixture()
def navsim(monkeypatch, request):
    """NAVSIM's agent API of the version ``request.param`` (default v2.2), the builder and agent
    classes rebuilt on it; scenes load without a map (the log's map is nuScenes', not a nuPlan
    map: test_mini_log.py)."""
    api.install(monkeypatch, getattr(request, "param", "v2.2"))
    monkeypatch.setattr(nl.Scene, "_build_map_api", classmethod(nl.no_nuplan_map))
    nb._builder_classes.cache_clear()
    ca._agent_class.cache_clear()
    yield
    nb._builder_classes.cache_clear()
    ca._agent_class.cache_clear()
