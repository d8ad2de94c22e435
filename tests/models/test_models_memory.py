"""The MomAD-style momentum memory against a hand-written formula (random weights)."""

from __future__ import annotations

import dataclasses
import math

import torch

from stabledrive.config import MemoryKind, ModelConfig
from stabledrive.models.memory import MomentumMemory
from stabledrive.types import MemoryState

B, C, K, D = 2, 3, 2, 8


def _reference(module: MomentumMemory, q: torch.Tensor, cached: torch.Tensor,
               logits: torch.Tensor) -> torch.Tensor:
    """One row, one cached cycle: q~ = q + W_o softmax(q W_q (LSTM(sigma(s) MLP(q^)) W_k)^T /
    sqrt(D)) (LSTM(...) W_v) + b_o, with the LSTM written out step by step (gates i, f, g, o)."""
    p = {name: value.double() for name, value in module.state_dict().items()}

    def linear(x, prefix):
        return x @ p[f"{prefix}.weight"].T + p[f"{prefix}.bias"]

    slots = cached.reshape(C * K, D).double()  # slot order (c, k)
    weights = torch.sigmoid(logits.reshape(C * K).double())
    tokens = [weights[j] * linear(torch.relu(linear(slots[j], "encoder.0")), "encoder.2")
              for j in range(C * K)]
    h, c = torch.zeros(D, dtype=torch.float64), torch.zeros(D, dtype=torch.float64)
    history = []
    for x in tokens:
        gates = (p["lstm.weight_ih_l0"] @ x + p["lstm.bias_ih_l0"] + p["lstm.weight_hh_l0"] @ h
                 + p["lstm.bias_hh_l0"])
        i, f, g, o = gates.split(D)
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        h = torch.sigmoid(o) * torch.tanh(c)
        history.append(h)
    memory = torch.stack(history)  # (C*K, D)
    key_value = linear(memory, "attention.key_value")
    keys, values = key_value[:, :D], key_value[:, D:]
    out = []
    for query in q.reshape(C * K, D).double():
        scores = linear(query, "attention.query") @ keys.T / math.sqrt(D)
        attended = torch.softmax(scores, dim=0) @ values
        out.append(query + linear(attended, "attention.out"))
    return torch.stack(out).reshape(C, K, D)


def test_momentum_memory_matches_the_formula() -> None:
    torch.manual_seed(0)
    cfg = ModelConfig(d_model=D, num_heads=2, num_modes=K, memory=MemoryKind.MOMENTUM)
    module = MomentumMemory(cfg).eval()
    with torch.no_grad():
        for parameter in module.parameters():  # the output projection starts at zero: randomise
            parameter.normal_(0.0, 0.5)
    queries = torch.randn(B, C, K, D)
    memory = MemoryState.initial(B, 1, C, K, D)
    memory = dataclasses.replace(memory, queries=torch.randn(B, 1, C, K, D),
                                 logits=torch.randn(B, 1, C, K),
                                 valid=torch.tensor([[True], [False]]))
    history_valid = torch.tensor([True, False])
    with torch.no_grad():
        readout = module(queries, memory, history_valid)
    expected = _reference(module, queries[0], memory.queries[0, 0], memory.logits[0, 0])
    torch.testing.assert_close(readout.queries[0].double(), expected, atol=1e-5, rtol=1e-5)
    assert (readout.queries[0] - queries[0]).abs().max() > 0.1  # the memory does something
    assert torch.equal(readout.queries[1], queries[1])  # r_t = 0: q~ = q exactly
    torch.testing.assert_close(readout.history_weights[0, 0], torch.sigmoid(memory.logits[0, 0]))
    assert not readout.history_weights[1].any()
