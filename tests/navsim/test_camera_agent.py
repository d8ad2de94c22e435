"""The NAVSIM camera training agent on the converted mini log (scene-0916, real images):
NAVSIM's SceneLoader -> the agent's builders -> forward -> compute_loss -> optimiser steps
through NAVSIM's Lightning module, all behind the stand-ins of ``helpers.navsim_loader`` and
``helpers.navsim_agent_api`` (NAVSIM v1.1 and v2.2 agent APIs)."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest
import torch

from helpers import navsim_agent_api as api
from helpers import navsim_loader as nl
from stabledrive.config import CameraInputConfig
from stabledrive.models.protocol import CycleInputs
from stabledrive.models.sparsedrive.planner import SparseDriveCyclePlanner
from stabledrive.navsim import builders as nb
from stabledrive.navsim import camera_agent as ca
from stabledrive.navsim.agent import lidar_plan_to_navsim
from stabledrive.types import SceneBatch

#: The mini log has no CAM_L2 / CAM_R2 (nuScenes has six cameras).
CAMERAS = tuple(name for name in nb.CAMERA_FIELDS if name not in ("cam_l2", "cam_r2"))
#: A short schedule without warm-up, so a few steps move the weights.
OVERRIDES = ("train.steps=4", "optim.warmup_steps=0")


def _agent(stage: str = "smm"):
    return ca.StableDriveCameraAgent(stage=stage, overrides=OVERRIDES, cameras=CAMERAS)


def _loader(agent, logs_folder, sensor_folder) -> nl.SceneLoader:
    return nl.SceneLoader(logs_folder, sensor_folder, nl.SceneFilter(has_route=False),
                          sensor_config=agent.get_sensor_config())


@pytest.mark.slow
def test_training_through_navsims_lightning_module_lowers_the_loss(navsim, mini_log):
    agent = _agent()
    loader = _loader(agent, mini_log.logs_folder, mini_log.sensor_folder)
    dataset = api.Dataset(loader, agent.get_feature_builders(), agent.get_target_builders())
    features, targets = dataset[0]
    assert set(features) == set(nb.FEATURE_KEYS)
    assert targets["trajectory"].shape == (8, 3)
    assert targets["box_future_increments"].shape == (nb.DEFAULT_MAX_BOXES, 12, 2)
    batches = list(torch.utils.data.DataLoader(torch.utils.data.Subset(dataset, [0]),
                                               batch_size=1))
    module = api.AgentLightningModule(agent)
    before = {name: p.detach().clone() for name, p in agent.named_parameters()}
    losses = api.fit(module, batches, max_steps=4, gradient_clip_val=agent.cfg.optim.grad_clip_norm)
    assert all(np.isfinite(losses)) and losses[-1] < 0.9 * losses[0], losses
    moved = [name for name, p in agent.named_parameters() if not torch.equal(p, before[name])]
    assert any(name.startswith("model.img_backbone.") for name in moved)
    assert any(name.startswith("model.memory.") for name in moved)  # SMM trains too


@pytest.mark.slow
def test_training_with_the_real_lightning_trainer_and_evaluating_its_checkpoint(
        navsim, mini_log, tmp_path):
    """Where pytorch_lightning is installed: its Trainer fits the agent through NAVSIM's
    Lightning module (the loss falls), and the checkpoint it writes loads into a fresh agent
    (``initialize``, as NAVSIM's evaluation does) with the trained weights."""
    pl: Any = pytest.importorskip("pytorch_lightning")
    agent = _agent()
    loader = _loader(agent, mini_log.logs_folder, mini_log.sensor_folder)
    dataset = torch.utils.data.Subset(
        api.Dataset(loader, agent.get_feature_builders(), agent.get_target_builders()), [0])
    losses: list[float] = []

    class Record(pl.Callback):
        def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx):
            losses.append(float(outputs["loss"]))

    trainer = pl.Trainer(max_steps=3, accelerator="cpu", devices=1, logger=False,
                         enable_progress_bar=False, enable_model_summary=False,
                         default_root_dir=tmp_path,
                         gradient_clip_val=agent.cfg.optim.grad_clip_norm,
                         callbacks=[Record(), *agent.get_training_callbacks()])
    trainer.fit(api.lightning_module_class()(agent),
                torch.utils.data.DataLoader(dataset, batch_size=1))
    assert len(losses) == 3 and losses[-1] < 0.9 * losses[0], losses
    assert trainer.lr_scheduler_configs[0].scheduler.last_epoch == 3  # stepped every step
    checkpoint = tmp_path / "trained.ckpt"
    trainer.save_checkpoint(checkpoint)
    evaluated = ca.StableDriveCameraAgent(overrides=OVERRIDES, cameras=CAMERAS,
                                          checkpoint_path=str(checkpoint))
    evaluated.initialize()
    trained = agent.model.state_dict()
    assert all(torch.equal(value, trained[name])
               for name, value in evaluated.model.state_dict().items())


def _lightning_checkpoint(agent, path, step: int) -> None:
    """What Lightning's ``save_checkpoint`` writes of NAVSIM's module (the parts read here):
    the module's state dict (the agent under ``agent.``) and the step count."""
    torch.save({"state_dict": {f"agent.{k}": v for k, v in agent.state_dict().items()},
                "global_step": step, "epoch": 0}, path)


def test_endpoints_trained_through_the_agent_retire_and_merge_as_on_nuscenes(navsim, tmp_path):
    from stabledrive.checkpoint import load_checkpoint, merge_checkpoints, retire, save_checkpoint
    from stabledrive.models.loading import load_planner

    t0_agent = _agent("smm")
    t1_agent = ca.StableDriveCameraAgent(stage="msts", cameras=CAMERAS,
                                         overrides=(*OVERRIDES, "train.seed=1"))
    _lightning_checkpoint(t0_agent, tmp_path / "t0.ckpt", 4)
    _lightning_checkpoint(t1_agent, tmp_path / "t1.ckpt", 4)
    t0 = t0_agent.export_checkpoint(tmp_path / "t0.ckpt", tmp_path / "t0.pt")
    t1 = t1_agent.export_checkpoint(tmp_path / "t1.ckpt", tmp_path / "t1.pt")
    exported = load_checkpoint(t1)
    assert exported["stage"] == "msts" and exported["step"] == 4 and exported["scaffold"]
    assert exported["extra"]["navsim"]["cameras"] == list(CAMERAS)
    save_checkpoint(tmp_path / "t1_off.pt", retire(exported))
    merge_checkpoints(t0, tmp_path / "t1_off.pt", 0.5, tmp_path / "midpoint.pt")
    midpoint = load_checkpoint(tmp_path / "midpoint.pt")
    a, b = t0_agent.model.state_dict(), t1_agent.model.state_dict()
    assert set(midpoint["planner"]) == set(a)
    differ = 0
    for name, value in midpoint["planner"].items():
        if value.is_floating_point():
            torch.testing.assert_close(value, 0.5 * a[name] + 0.5 * b[name])
            differ += int(not torch.equal(a[name], b[name]))
    assert differ > 10  # the endpoints differ (other seeds), so the merge did something
    # The midpoint evaluates in NAVSIM (strict load) and in our own runner.
    evaluated = ca.StableDriveCameraAgent(cameras=CAMERAS, overrides=OVERRIDES,
                                          checkpoint_path=str(tmp_path / "midpoint.pt"))
    evaluated.initialize()
    assert all(torch.equal(v, midpoint["planner"][k])
               for k, v in evaluated.model.state_dict().items())
    planner, cfg, _ = load_planner(tmp_path / "midpoint.pt")
    assert isinstance(planner, SparseDriveCyclePlanner) and cfg.sparsedrive.num_cams == 6


def test_msts_adds_the_scaffold_terms_and_trains_the_scaffold(navsim, mini_log):
    agent = _agent("msts")
    assert agent.scaffold is not None
    loader = _loader(agent, mini_log.logs_folder, mini_log.sensor_folder)
    features, targets = api.Dataset(loader, agent.get_feature_builders(),
                                    agent.get_target_builders())[0]
    features = {k: v[None] for k, v in features.items()}
    targets = {k: v[None] for k, v in targets.items()}
    with torch.no_grad():  # anchors of their own per command (fitted ones differ; zeros not)
        anchor = agent.model.head.motion_plan_head.plan_anchor
        anchor.copy_(torch.randn(anchor.shape, generator=torch.Generator().manual_seed(0)))
    agent.train()
    predictions = agent.forward(features)
    (row,) = predictions[ca.OUTPUTS_KEY]
    assert row.refined is not None
    loss = agent.compute_loss(features, targets, predictions)
    # The loss's command is the current frame's (an input in NAVSIM), not an older frame's.
    for frame, same in ((0, True), (-1, False)):
        other = {**features, "command": features["command"].clone()}
        other["command"][:, frame] = (other["command"][:, frame] + 1) % 3
        assert torch.equal(agent.compute_loss(other, targets, predictions), loss) == same
    loss.backward()
    assert all(p.grad is not None for p in agent.scaffold.parameters() if p.requires_grad)


@pytest.mark.parametrize("navsim", api.VERSIONS, indirect=True)
def test_compute_trajectory_returns_eight_poses(navsim, mini_log):
    agent = _agent()
    agent.initialize()
    loader = _loader(agent, mini_log.logs_folder, mini_log.sensor_folder)
    trajectory = agent.compute_trajectory(loader.get_agent_input_from_token(loader.tokens[0]))
    assert isinstance(trajectory, nl.Trajectory)
    assert trajectory.poses.shape == (8, 3) and np.isfinite(trajectory.poses).all()
    sampling = trajectory.trajectory_sampling
    assert (sampling.num_poses, sampling.interval_length) == (8, 0.5)
    assert not agent.training  # compute_trajectory evaluates


def _scene_batch(token: str, reset: bool) -> SceneBatch:
    """A planner batch of one row that carries only what the camera planner reads from it
    (its sample token and reset flag)."""
    zeros = torch.zeros
    return SceneBatch(
        sample_tokens=(token,), scene_ids=torch.tensor([0]), timestamps_us=torch.tensor([0]),
        lidar2global=torch.eye(4, dtype=torch.float64)[None], reset=torch.tensor([reset]),
        ego_history_xy=zeros(1, 1, 2), ego_history_mask=zeros(1, 1, dtype=torch.bool),
        agent_xy=zeros(1, 1, 2), agent_yaw=zeros(1, 1), agent_size=zeros(1, 1, 3),
        agent_velocity=zeros(1, 1, 2), agent_velocity_mask=zeros(1, 1, dtype=torch.bool),
        agent_category=zeros(1, 1, dtype=torch.int64), agent_history_xy=zeros(1, 1, 1, 2),
        agent_history_mask=zeros(1, 1, 1, dtype=torch.bool),
        agent_mask=zeros(1, 1, dtype=torch.bool), map_points=zeros(1, 1, 2, 2),
        map_kind=zeros(1, 1, dtype=torch.int64), map_mask=zeros(1, 1, dtype=torch.bool))


def test_agent_plans_equal_our_cycle_runner_on_the_same_frames(navsim, mini_log):
    """The agent's trajectory is our planning-cycle runner's plan over the history frames
    (oldest first, memory and head instances carried, the frame's command), converted."""
    agent = _agent()
    agent.eval()
    loader = _loader(agent, mini_log.logs_folder, mini_log.sensor_folder)
    token = loader.tokens[1]
    features = agent.get_feature_builders()[0].compute_features(
        loader.get_agent_input_from_token(token))
    batched = {k: v[None] for k, v in features.items()}
    with torch.no_grad():
        predictions = agent.forward(batched)
    present = torch.nonzero(features["camera_mask"][0]).flatten()
    runner = SparseDriveCyclePlanner(agent.model, CameraInputConfig())
    state = runner.initial_state(1)
    for frame in range(features["camera_images"].shape[0]):
        camera = nb.camera_batch(batched, frame, (f"frame{frame}",), torch.tensor([5]))
        camera = dataclasses.replace(camera, images=camera.images[:, present],
                                     lidar2img=camera.lidar2img[:, present],
                                     camera_mask=camera.camera_mask[:, present])
        command = torch.nn.functional.one_hot(features["command"][frame:frame + 1], 3).float()
        with torch.no_grad():
            output, state = runner.step(CycleInputs(_scene_batch(f"frame{frame}", frame == 0),
                                                    command, camera), state)
    (row,) = predictions[ca.OUTPUTS_KEY]
    torch.testing.assert_close(row.output.plan.positions, output.plan.positions, rtol=0,
                               atol=1e-5)
    expected = lidar_plan_to_navsim(output.plan.selected[0].double().numpy())
    np.testing.assert_allclose(predictions["trajectory"][0].numpy(), expected, rtol=0,
                               atol=1e-5)
    assert bool(output.plan.history_valid[0])  # the memory read the previous frame


class _FutureFrame:
    """A frame after the current one; the features must never read it."""

    def __init__(self, index: int) -> None:
        self.index = index

    def __getattr__(self, name: str):
        raise AssertionError(f"the features read {name!r} of future frame {self.index}")


def test_features_and_plans_read_no_future_frame(navsim, mini_log, tmp_path):
    agent = _agent()
    loader = _loader(agent, mini_log.logs_folder, mini_log.sensor_folder)
    token = loader.tokens[1]
    builder = agent.get_feature_builders()[0]
    scene = loader.get_scene_from_token(token)
    history = scene.scene_metadata.num_history_frames
    # 1. Future frames that raise when read: the Scene's own AgentInput builds the same features.
    frames_read: list[Any] = scene.frames[:history]
    poisoned = dataclasses.replace(scene, frames=frames_read + [
        _FutureFrame(k) for k in range(history, len(scene.frames))])
    reference = builder.compute_features(scene.get_agent_input())
    again = builder.compute_features(poisoned.get_agent_input())
    assert all(torch.equal(again[key], reference[key]) for key in nb.FEATURE_KEYS)
    # 2. A log whose future frames have other images, poses and commands: the same features
    # (forward reads nothing else), other targets (the poisoning bites).
    logs = nl.poisoned_future_log(mini_log.log_path, token, tmp_path, command=0)
    changed = _loader(agent, logs, mini_log.sensor_folder)
    after = builder.compute_features(changed.get_agent_input_from_token(token))
    before = builder.compute_features(loader.get_agent_input_from_token(token))
    assert all(torch.equal(after[key], before[key]) for key in nb.FEATURE_KEYS)
    target_builder = agent.get_target_builders()[0]
    old = target_builder.compute_targets(scene)
    new = target_builder.compute_targets(changed.get_scene_from_token(token))
    assert not torch.equal(old["trajectory"], new["trajectory"])


def test_row_targets_hold_the_trajectory_and_boxes():
    """The loss's GT of one row: the 8 trajectory poses as the first 8 of 12 plan steps, the
    boxes in SparseDrive's [x, y, z, l, w, h, yaw, vx, vy], an empty map."""
    G = 3
    future = torch.cumsum(torch.tensor([[0.1, 1.0]]).expand(8, 2), dim=0)
    targets = {
        "ego_future_xy": future[None],
        "box_center": torch.arange(G * 3.0).reshape(1, G, 3),
        "box_size": torch.tensor([[[2.0, 4.5, 1.5], [0.7, 0.8, 1.8], [0.0, 0.0, 0.0]]]),
        "box_yaw": torch.tensor([[0.1, 0.2, 0.0]]),
        "box_velocity": torch.tensor([[[1.0, 2.0], [0.0, 0.5], [0.0, 0.0]]]),
        "box_label": torch.tensor([[0, 8, 0]]), "box_mask": torch.tensor([[True, True, False]]),
        "box_future_increments": torch.ones(1, G, 12, 2),
        "box_future_mask": torch.ones(1, G, 12, dtype=torch.bool)}
    sparsedrive, plan = ca.row_targets(targets, torch.tensor([2]), 0, 12, 20)
    assert sparsedrive.ego_mask.tolist() == [True] * 8 + [False] * 4
    torch.testing.assert_close(torch.cumsum(sparsedrive.ego_increments, 0)[:8], future)
    assert not sparsedrive.ego_increments[8:].any()
    torch.testing.assert_close(plan.ego_future_xy[0, 8:], future[-1:].expand(4, 2))
    assert sparsedrive.command.tolist() == [0.0, 0.0, 1.0]  # straight
    assert sparsedrive.boxes.shape == (2, 9)
    assert sparsedrive.boxes[0].tolist() == pytest.approx(
        [0, 1, 2, 4.5, 2.0, 1.5, 0.1, 1.0, 2.0])
    assert sparsedrive.labels.tolist() == [0, 8]
    assert sparsedrive.map_orderings.shape == (0, 38, 20, 2)
    sparsedrive.validate()
    plan.validate()


def test_the_model_reads_as_many_cameras_as_the_agent_loads(navsim):
    assert ca.agent_config(num_cameras=8).sparsedrive.num_cams == 8  # NAVSIM's full set
    assert _agent().cfg.sparsedrive.num_cams == len(CAMERAS) == 6
    with pytest.raises(ValueError, match="the agent loads 6 cameras"):
        ca.agent_config(overrides=["sparsedrive.num_cams=8"], num_cameras=6)
    with pytest.raises(ValueError, match="cameras: expected a non-empty subset"):
        ca.camera_rows(["CAM_F0"])
    features = {"camera_images": torch.zeros(1, 4, 8, 3, 2, 2),
                "camera_mask": torch.ones(1, 4, 8, dtype=torch.bool)}
    features["camera_mask"][0, 2, nb.CAMERA_FIELDS.index("cam_b0")] = False
    with pytest.raises(ValueError, match=r"cameras \['cam_b0'\] have no image"):
        ca.plan_rows(None, None, features, ca.camera_rows(CAMERAS))  # type: ignore[arg-type]


def test_without_navsim_the_agent_class_names_what_to_install(monkeypatch):
    import sys

    ca._agent_class.cache_clear()
    monkeypatch.setitem(sys.modules, "navsim", None)
    with pytest.raises(ImportError, match="NAVSIM devkit"):
        ca.StableDriveCameraAgent  # noqa: B018 - the attribute access is the import
    ca._agent_class.cache_clear()
