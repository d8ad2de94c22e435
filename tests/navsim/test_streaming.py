"""The camera agent's streaming training forward on the converted mini log (real images): memory
and head instances carried across a log's frames equal a replay of the same frames, a reset is
a fresh memory, rows never read another row's or log's stream, nothing is kept attached to a
step's graph or in the state_dict, and no future frame reaches the features. NAVSIM behind the
stand-ins of ``helpers.navsim_loader`` / ``helpers.navsim_agent_api``."""

from __future__ import annotations

from typing import Any, Dict, List, Sequence

import pytest
import torch

from helpers import navsim_agent_api as api
from helpers import navsim_loader as nl
from stabledrive.navsim import builders as nb
from stabledrive.navsim import camera_agent as ca
from stabledrive.navsim import stream_order as so
from stabledrive.navsim import streaming as st

#: The mini log has no CAM_L2 / CAM_R2.
CAMERAS = tuple(name for name in nb.CAMERA_FIELDS if name not in ("cam_l2", "cam_r2"))
OVERRIDES = ("train.steps=4", "optim.warmup_steps=0")


@pytest.fixture()
def agent(navsim):
    agent = ca.StableDriveCameraAgent(overrides=OVERRIDES, cameras=CAMERAS)
    with torch.no_grad():  # anchors of their own per mode (upstream's zeros tie the modes)
        anchor = agent.model.head.motion_plan_head.plan_anchor
        anchor.copy_(torch.randn(anchor.shape, generator=torch.Generator().manual_seed(0)))
    return agent


class Samples:
    """The log's samples one cycle apart (``frame_interval=1``), through the agent's builders
    and `stream_order.StreamDataset`; samples are built once and kept."""

    def __init__(self, agent: Any, logs_folder, sensor_folder) -> None:
        self.loader = nl.SceneLoader(logs_folder, sensor_folder,
                                     nl.SceneFilter(has_route=False, frame_interval=1),
                                     sensor_config=agent.get_sensor_config())
        self.dataset = so.StreamDataset(
            api.Dataset(self.loader, agent.get_feature_builders(), agent.get_target_builders()),
            so.scene_loader_identities(self.loader.scene_frames_dicts, self.loader.tokens, 4))
        self.kept: Dict[tuple, Dict[str, torch.Tensor]] = {}

    def features(self, keys: Sequence[tuple]) -> Dict[str, torch.Tensor]:
        """Batched features of ``(index, reset)`` keys (one row each)."""
        for key in keys:
            if key not in self.kept:
                self.kept[key] = self.dataset[key][0]
        rows = [self.kept[key] for key in keys]
        return {name: torch.stack([row[name] for row in rows]) for name in rows[0]}


@pytest.fixture(scope="module")
def samples_cache():
    return {}


@pytest.fixture()
def samples(agent, mini_log, samples_cache):
    if "samples" not in samples_cache:
        samples_cache["samples"] = Samples(agent, mini_log.logs_folder, mini_log.sensor_folder)
    return samples_cache["samples"]


def _stream(agent, samples: Samples, keys_per_step: Sequence[Sequence[tuple]], streams=None
            ) -> tuple[List[List[Any]], List[st.RowStream]]:
    """Play batches of keys through the streaming forward (eval mode, no gradients): each
    step's rows' outputs and the last streams."""
    streams = streams if streams is not None else [None] * len(keys_per_step[0])
    outputs = []
    with torch.no_grad():
        for keys in keys_per_step:
            cycles, streams = st.stream_cycles(agent.model.eval(), None, samples.features(keys),
                                               ca.camera_rows(CAMERAS), streams)
            outputs.append([output for output, _ in cycles])
    return outputs, streams


def _rebuilt(agent, samples: Samples, index: int, frames: int):
    """The rebuild from history (test time) of sample ``index``'s last ``frames`` frames."""
    features = {key: value[:, -frames:] if value.dim() >= 2 and key in nb.FEATURE_KEYS
                else value for key, value in samples.features([(index, False)]).items()}
    with torch.no_grad():
        (row,) = ca.plan_rows(agent.model.eval(), None, features, ca.camera_rows(CAMERAS))
    return row.output


def _parts(output) -> Dict[str, torch.Tensor]:
    plan, det = output.plan, output.sparsedrive.det
    return {"queries": plan.queries, "positions": plan.positions, "logits": plan.logits,
            "selected": plan.selected, "history_valid": plan.history_valid,
            "det_boxes": det.prediction[-1], "det_scores": det.classification[-1]}


def _assert_same(a, b, exact: bool) -> None:
    for name, value in _parts(a).items():
        other = _parts(b)[name]
        if exact:
            assert torch.equal(value, other), name
        else:
            torch.testing.assert_close(value, other, rtol=1e-5, atol=1e-5, msg=name)


@pytest.mark.slow
def test_a_carried_stream_equals_a_replay_of_the_same_frames(agent, samples):
    """Samples k..k+3 streamed (one cycle each, memory and instances carried) give at every
    step the outputs of a rebuild that plays the same frames from frame k: the history frames
    k..k+j of sample k+j from an empty memory (to float tolerance: the stream chains the poses
    sample to sample, the rebuild reads them relative to the current frame)."""
    k = 5
    outputs, _ = _stream(agent, samples, [[(k + j, j == 0)] for j in range(4)])
    for j in range(4):
        (streamed,) = outputs[j]
        _assert_same(streamed, _rebuilt(agent, samples, k + j, j + 1), exact=False)
    assert bool(outputs[3][0].plan.history_valid.all())  # the memory was read


def test_a_reset_is_a_fresh_memory_and_a_new_log_or_a_gap_resets_too(agent, samples):
    k = 5
    _, streams = _stream(agent, samples, [[(k + j, j == 0)] for j in range(3)])
    fresh = _rebuilt(agent, samples, k + 3, 1)  # the current frame alone, empty memory
    (reset,), = _stream(agent, samples, [[(k + 3, True)]], streams)[0]
    _assert_same(reset, fresh, exact=True)
    (carried,), = _stream(agent, samples, [[(k + 3, False)]], streams)[0]
    assert not torch.equal(carried.plan.queries, fresh.plan.queries)  # the stream matters
    # Without the sampler's reset: a sample of another log, or two cycles later, starts anew.
    features = samples.features([(k + 3, False)])
    for key, change in ((st.STREAM_LOG_KEY, 1), (st.STREAM_TIMESTAMP_KEY, st.CYCLE_US)):
        other = {**features, key: features[key] + change}
        with torch.no_grad():
            ((output, _),), _ = st.stream_cycles(agent.model.eval(), None, other,
                                                 ca.camera_rows(CAMERAS), streams)
        _assert_same(output, fresh, exact=True)


@pytest.mark.slow
def test_rows_never_read_another_rows_stream(agent, samples):
    """Two rows walking two segments side by side give each row exactly its single-row
    stream, whichever row it is."""
    first, second = [(3 + j, j == 0) for j in range(3)], [(12 + j, j == 0) for j in range(3)]
    alone_first, _ = _stream(agent, samples, [[key] for key in first])
    alone_second, _ = _stream(agent, samples, [[key] for key in second])
    together, _ = _stream(agent, samples, [[a, b] for a, b in zip(first, second)])
    swapped, _ = _stream(agent, samples, [[b, a] for a, b in zip(first, second)])
    for step in range(3):
        _assert_same(together[step][0], alone_first[step][0], exact=True)
        _assert_same(together[step][1], alone_second[step][0], exact=True)
        _assert_same(swapped[step][1], alone_first[step][0], exact=True)


@pytest.mark.slow
def test_training_steps_carry_detached_streams_off_the_state_dict(agent, samples):
    """Two optimiser steps of the agent's own forward (train mode, stream keys) on one row:
    the second step's backward must not reach the first's graph, the carried memory has no
    graph, the state_dict holds no stream, and eval mode rebuilds from the history."""
    keys = list(agent.state_dict())
    optimizer = torch.optim.SGD(agent.parameters(), lr=1e-4)
    agent.train()
    for step in range(2):
        features = samples.features([(7 + step, step == 0)])
        targets = {name: value[None] for name, value in
                   samples.dataset.dataset[7 + step][1].items()}
        loss = agent.compute_loss(features, targets, agent.forward(features))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    (stream,) = agent.streams
    assert stream.time_us == st.CYCLE_US  # the second step continued the first
    carried = [value for value in (stream.memory.queries, stream.memory.logits)]
    assert not any(value.requires_grad for value in carried)
    assert list(agent.state_dict()) == keys
    agent.eval()
    features = samples.features([(9, False)])
    with torch.no_grad():
        rebuilt = agent.forward(features)[ca.OUTPUTS_KEY][0].output
    _assert_same(rebuilt, _rebuilt(agent, samples, 9, 4), exact=True)
    assert agent.streams[0] is stream  # evaluation leaves the training streams alone


def test_no_future_frame_reaches_the_streamed_samples(agent, samples, mini_log, tmp_path):
    """The stream over samples k..k+2 is the same when the log's frames after k+2's current
    frame get other images, poses and commands."""
    k = 4
    token = samples.loader.tokens[k + 2]
    logs = nl.poisoned_future_log(mini_log.log_path, token, tmp_path)
    poisoned = Samples(agent, logs, mini_log.sensor_folder)
    assert poisoned.loader.tokens[:k + 3] == samples.loader.tokens[:k + 3]
    keys = [[(k + j, j == 0)] for j in range(3)]
    clean, _ = _stream(agent, samples, keys)
    other, _ = _stream(agent, poisoned, keys)
    for step in range(3):
        _assert_same(other[step][0], clean[step][0], exact=True)
    # ...while the poisoned frames do change a later sample's features (the poison bites).
    later = (k + 3, False)
    assert not torch.equal(poisoned.features([later])["camera_images"],
                           samples.features([later])["camera_images"])
