"""The stand-in loader (tests/helpers/navsim_loader.py) against NAVSIM's own loading code, on the
mini log: the same scenes, and field for field the same ``AgentInput`` and ``Scene``; our
camera training agent inside NAVSIM's own agent, dataset and Lightning code (that test also
needs ``pytorch_lightning``); and the stream order and streaming forward on NAVSIM's own cache
(these last two need ``navsim/agents/abstract_agent.py`` and ``navsim/planning/training`` in the
source tree too).

Runs (v1.1 or v2.x; v2.x's added fields are skipped on v1.1) where NAVSIM's code is: an
installed ``navsim`` (a NAVSIM machine), or a source tree of it named by
``STABLEDRIVE_NAVSIM_SRC`` (e.g. ``git archive v2.2 navsim/common
navsim/planning/simulation/planner/pdm_planner/utils`` of autonomousvision/navsim). Without
nuplan-devkit, the few nuPlan names NAVSIM's ``dataclasses.py`` imports come from
``tests/helpers/nuplan_stand_in.py`` (``StateSE2``, ``TrajectorySampling``, ``MAP_LOCATIONS``
and empty placeholders: map factory, point cloud, detections), so NAVSIM's own loading logic is
what runs. Skipped elsewhere.
"""

from __future__ import annotations

import importlib
import os
import sys
from typing import Any

import numpy as np
import pytest

from helpers import navsim_loader as nl
from helpers import nuplan_stand_in

SIX_CAMERAS = dict(cam_f0=True, cam_l0=True, cam_l1=True, cam_l2=False, cam_r0=True,
                   cam_r1=True, cam_r2=False, cam_b0=True, lidar_pc=False)


def _nuplan_placeholders(monkeypatch: pytest.MonkeyPatch) -> None:
    for name, module in nuplan_stand_in.stand_in_modules().items():
        monkeypatch.setitem(sys.modules, name, module)


@pytest.fixture()
def navsim_code(monkeypatch):
    """NAVSIM's ``dataclasses`` and ``dataloader`` modules, or a skip."""
    source = os.environ.get("STABLEDRIVE_NAVSIM_SRC")
    if source is None:
        try:
            import navsim.common.dataloader  # noqa: F401
        except ImportError:
            pytest.skip("NAVSIM not installed and STABLEDRIVE_NAVSIM_SRC not set")
    else:
        monkeypatch.syspath_prepend(source)
        for name in [n for n in sys.modules if n == "navsim" or n.startswith("navsim.")]:
            monkeypatch.delitem(sys.modules, name)
        try:
            importlib.import_module("nuplan.common.actor_state.state_representation")
        except ImportError:
            _nuplan_placeholders(monkeypatch)
    return (importlib.import_module("navsim.common.dataclasses"),
            importlib.import_module("navsim.common.dataloader"))


#: Fields NAVSIM v2.x added to v1.1's dataclasses (the stand-in has v2.2's).
V2_FIELDS = {"camera_path", "lidar_path", "corresponding_original_scene",
             "corresponding_original_initial_token", "extended_traffic_light_data",
             "extended_detections_tracks"}


def _same(theirs, ours, path: str) -> None:
    if hasattr(theirs, "__dataclass_fields__"):
        assert type(theirs).__name__ == type(ours).__name__, path
        fields = list(theirs.__dataclass_fields__)
        assert fields == [f for f in ours.__dataclass_fields__
                          if f in fields or f not in V2_FIELDS], path
        for name in fields:
            _same(getattr(theirs, name), getattr(ours, name), f"{path}.{name}")
    elif isinstance(theirs, (list, tuple)):
        assert len(theirs) == len(ours), path
        for index, (a, b) in enumerate(zip(theirs, ours)):
            _same(a, b, f"{path}[{index}]")
    elif isinstance(theirs, np.ndarray) or isinstance(ours, np.ndarray):
        assert np.asarray(theirs).dtype == np.asarray(ours).dtype, path
        assert np.array_equal(theirs, ours), path
    else:
        assert theirs == ours, (path, theirs, ours)


def test_the_stand_in_loads_the_mini_log_as_navsim_does(navsim_code, mini_log, monkeypatch):
    dataclasses, dataloader = navsim_code
    assert len(dataloader.SceneLoader(mini_log.logs_folder, mini_log.sensor_folder,
                                      dataclasses.SceneFilter())) == 0  # no route
    theirs = dataloader.SceneLoader(mini_log.logs_folder, mini_log.sensor_folder,
                                    dataclasses.SceneFilter(has_route=False),
                                    sensor_config=dataclasses.SensorConfig(**SIX_CAMERAS))
    ours = nl.SceneLoader(mini_log.logs_folder, mini_log.sensor_folder,
                          nl.SceneFilter(has_route=False),
                          sensor_config=nl.SensorConfig(**SIX_CAMERAS))
    assert theirs.tokens == ours.tokens and len(ours.tokens) == 2
    with pytest.raises(AssertionError, match="singapore-queenstown is invalid"):
        theirs.get_scene_from_token(theirs.tokens[0])
    for scene_class in (dataclasses.Scene, nl.Scene):
        monkeypatch.setattr(scene_class, "_build_map_api", classmethod(nl.no_nuplan_map))
    for token in ours.tokens:
        _same(theirs.get_agent_input_from_token(token), ours.get_agent_input_from_token(token),
              "agent_input")
        scene, stand_in = theirs.get_scene_from_token(token), ours.get_scene_from_token(token)
        _same(scene, stand_in, "scene")
        _same(scene.get_future_trajectory(8), stand_in.get_future_trajectory(8), "future")
        _same(scene.get_agent_input(), stand_in.get_agent_input(), "scene.get_agent_input()")
    with_l2 = dataloader.SceneLoader(mini_log.logs_folder, mini_log.sensor_folder,
                                     dataclasses.SceneFilter(has_route=False),
                                     sensor_config=dataclasses.SensorConfig(
                                         **{**SIX_CAMERAS, "cam_l2": True}))
    with pytest.raises(KeyError, match="data_path"):
        with_l2.get_agent_input_from_token(with_l2.tokens[0])


def test_the_feature_builder_runs_on_navsims_own_agent_input(navsim_code, mini_log):
    """NAVSIM's AgentInput (its code) -> our builder as NAVSIM's AbstractFeatureBuilder: the
    features of the stand-in's AgentInput."""
    import torch

    from stabledrive.config import CameraInputConfig
    from stabledrive.navsim import builders

    dataclasses, dataloader = navsim_code
    fields = builders.sensor_config_fields(4, [c for c in builders.CAMERA_FIELDS
                                               if c not in ("cam_l2", "cam_r2")])
    theirs = dataloader.SceneLoader(mini_log.logs_folder, mini_log.sensor_folder,
                                    dataclasses.SceneFilter(has_route=False),
                                    sensor_config=dataclasses.SensorConfig(**fields))
    ours = nl.SceneLoader(mini_log.logs_folder, mini_log.sensor_folder,
                          nl.SceneFilter(has_route=False),
                          sensor_config=nl.SensorConfig(**fields))
    token = ours.tokens[0]
    cfg = CameraInputConfig()
    expected = builders.agent_input_features(ours.get_agent_input_from_token(token), cfg)
    base = importlib.import_module("navsim.planning.training.abstract_feature_target_builder")
    builders._builder_classes.cache_clear()
    try:
        feature_builder = builders.StableDriveFeatureBuilder(cfg)
        assert isinstance(feature_builder, base.AbstractFeatureBuilder)
        got = feature_builder.compute_features(theirs.get_agent_input_from_token(token))
    finally:
        builders._builder_classes.cache_clear()
    assert all(torch.equal(got[key], expected[key]) for key in builders.FEATURE_KEYS)


def test_the_camera_agent_trains_and_plans_on_navsims_own_code(navsim_code, mini_log,
                                                               tmp_path, monkeypatch):
    """NAVSIM's own AbstractAgent, training Dataset (with its feature cache), Lightning module
    and SceneLoader around our camera agent, with the real pytorch_lightning Trainer: the loss
    falls in 3 steps and ``compute_trajectory`` gives NAVSIM's 8-pose Trajectory."""
    pl: Any = pytest.importorskip("pytorch_lightning")
    import torch

    from stabledrive.navsim import builders, camera_agent

    dataclasses, dataloader = navsim_code
    from navsim.agents.abstract_agent import AbstractAgent
    from navsim.planning.training.agent_lightning_module import AgentLightningModule
    from navsim.planning.training.dataset import Dataset

    builders._builder_classes.cache_clear()
    camera_agent._agent_class.cache_clear()
    try:
        cameras = [name for name, on in SIX_CAMERAS.items() if on is True]
        agent = camera_agent.StableDriveCameraAgent(
            cameras=cameras, overrides=["train.steps=3", "optim.warmup_steps=0"])
        assert isinstance(agent, AbstractAgent)
        monkeypatch.setattr(dataclasses.Scene, "_build_map_api",
                            classmethod(nl.no_nuplan_map))
        loader = dataloader.SceneLoader(mini_log.logs_folder, mini_log.sensor_folder,
                                        dataclasses.SceneFilter(has_route=False, max_scenes=1),
                                        sensor_config=agent.get_sensor_config())
        dataset = Dataset(loader, agent.get_feature_builders(), agent.get_target_builders(),
                          cache_path=str(tmp_path / "cache"), force_cache_computation=True)
        losses: list = []

        class Record(pl.Callback):
            def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx):
                losses.append(float(outputs["loss"]))

        trainer = pl.Trainer(max_steps=3, accelerator="cpu", devices=1, logger=False,
                             enable_progress_bar=False, enable_model_summary=False,
                             enable_checkpointing=False, default_root_dir=tmp_path,
                             callbacks=[Record(), *agent.get_training_callbacks()])
        trainer.fit(AgentLightningModule(agent), torch.utils.data.DataLoader(dataset,
                                                                             batch_size=1))
        assert len(losses) == 3 and losses[-1] < 0.9 * losses[0], losses
        trajectory = agent.compute_trajectory(loader.get_agent_input_from_token(loader.tokens[0]))
        assert isinstance(trajectory, dataclasses.Trajectory)
        assert trajectory.poses.shape == (8, 3) and np.isfinite(trajectory.poses).all()
    finally:
        builders._builder_classes.cache_clear()
        camera_agent._agent_class.cache_clear()


def test_the_stream_order_and_forward_run_on_navsims_own_cache(navsim_code, mini_log,
                                                                tmp_path, monkeypatch):
    """NAVSIM's own SceneLoader (``frame_interval=1``), training Dataset (caching our
    identity builder's file) and CacheOnlyDataset feed the stream order; the streaming forward
    over the first 4 samples of the log equals, step by step, the rebuild of the same frames
    from the first one (as `test_streaming.py` shows on the stand-ins)."""
    import torch

    from stabledrive.navsim import builders, camera_agent, stream_order, streaming

    dataclasses, dataloader = navsim_code
    from navsim.planning.training.dataset import CacheOnlyDataset, Dataset

    builders._builder_classes.cache_clear()
    camera_agent._agent_class.cache_clear()
    try:
        cameras = [name for name, on in SIX_CAMERAS.items() if on is True]
        agent = camera_agent.StableDriveCameraAgent(cameras=cameras)
        monkeypatch.setattr(dataclasses.Scene, "_build_map_api",
                            classmethod(nl.no_nuplan_map))
        loader = dataloader.SceneLoader(mini_log.logs_folder, mini_log.sensor_folder,
                                        dataclasses.SceneFilter(has_route=False,
                                                                frame_interval=1, max_scenes=6),
                                        sensor_config=agent.get_sensor_config())
        cache = tmp_path / "cache"
        Dataset(loader, agent.get_feature_builders(), agent.get_target_builders(),
                cache_path=str(cache), force_cache_computation=True)
        samples = CacheOnlyDataset(str(cache), agent.get_feature_builders(),
                                   agent.get_target_builders(), log_names=[mini_log.log_name])
        identities = stream_order.cached_identities(cache, samples.tokens)
        (segment,) = stream_order.stream_segments(identities, segment_length=6)
        stream = stream_order.StreamDataset(samples, identities)
        rows = camera_agent.camera_rows(cameras)
        streams: list = [None]
        with torch.no_grad():
            for step, index in enumerate(segment[:4].tolist()):
                features = {k: v[None] for k, v in stream[(index, step == 0)][0].items()}
                ((streamed, _),), streams = streaming.stream_cycles(agent.model.eval(), None,
                                                                    features, rows, streams)
                replay = {k: v[:, -(step + 1):] if k in builders.FEATURE_KEYS else v
                          for k, v in features.items()}
                (rebuilt,) = camera_agent.plan_rows(agent.model, None, replay, rows)
                torch.testing.assert_close(streamed.plan.queries, rebuilt.output.plan.queries,
                                           rtol=1e-5, atol=1e-5)
                torch.testing.assert_close(streamed.plan.selected,
                                           rebuilt.output.plan.selected, rtol=1e-5, atol=1e-5)
        assert bool(streamed.plan.history_valid.all())
    finally:
        builders._builder_classes.cache_clear()
        camera_agent._agent_class.cache_clear()
