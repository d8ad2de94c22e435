"""Tests of the Mamba block and its selective scan against independent fp64 references."""

from __future__ import annotations

import ast
import inspect
import math

import pytest
import torch
import torch.nn.functional as F

from stabledrive.models import ssm
from stabledrive.models.ssm import MambaBlock, MambaState, selective_scan


def _scan_inputs(batch: int, d_inner: int, length: int, d_state: int, seed: int,
                 dtype: torch.dtype = torch.float64) -> dict[str, torch.Tensor]:
    """Random scan arguments in the scan's layout (u, delta, z: (B, E, L); B, C: (B, N, L))."""
    gen = torch.Generator().manual_seed(seed)

    def randn(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=gen, dtype=torch.float64).to(dtype)

    return {
        "u": randn(batch, d_inner, length),
        "delta": randn(batch, d_inner, length) * 0.5,
        "A": -torch.rand(d_inner, d_state, generator=gen, dtype=torch.float64).to(dtype) * 2 - 0.1,
        "B": randn(batch, d_state, length),
        "C": randn(batch, d_state, length),
        "D": randn(d_inner),
        "z": randn(batch, d_inner, length),
        "delta_bias": randn(d_inner) * 0.1,
        "initial_state": randn(batch, d_inner, d_state),
    }


def _reference_scan(u, delta, A, B, C, D=None, z=None, delta_bias=None, delta_softplus=False,
                    initial_state=None):
    """Sequential fp64 scan written from the recurrence, one step at a time, nothing precomputed."""
    u, delta, A, B, C = (t.double() for t in (u, delta, A, B, C))
    batch, d_inner, length = u.shape
    if delta_bias is not None:
        delta = delta + delta_bias.double().view(1, d_inner, 1)
    if delta_softplus:
        delta = torch.log1p(torch.exp(delta))
    x = (torch.zeros(batch, d_inner, A.shape[1], dtype=torch.float64)
         if initial_state is None else initial_state.double())
    ys = []
    for t in range(length):
        d_t = delta[:, :, t].unsqueeze(-1)  # (B, E, 1)
        x = torch.exp(d_t * A) * x + d_t * u[:, :, t].unsqueeze(-1) * B[:, :, t].unsqueeze(1)
        y_t = (x * C[:, :, t].unsqueeze(1)).sum(-1)  # (B, E)
        if D is not None:
            y_t = y_t + D.double() * u[:, :, t]
        if z is not None:
            y_t = y_t * z[:, :, t].double() * torch.sigmoid(z[:, :, t].double())
        ys.append(y_t)
    return torch.stack(ys, dim=-1), x


SCAN_SHAPES = [(1, 3, 1, 2), (2, 4, 2, 3), (3, 8, 5, 16), (2, 6, 12, 4)]
SCAN_OPTIONS = [
    {},
    {"D": True, "z": True},
    {"D": True, "z": True, "delta_bias": True, "delta_softplus": True},
    {"delta_bias": True, "delta_softplus": True, "initial_state": True},
    {"D": True, "z": True, "delta_bias": True, "delta_softplus": True, "initial_state": True},
]


def _select(inputs: dict[str, torch.Tensor], options: dict) -> dict:
    args = {k: inputs[k] for k in ("u", "delta", "A", "B", "C")}
    for name in ("D", "z", "delta_bias", "initial_state"):
        if options.get(name):
            args[name] = inputs[name]
    args["delta_softplus"] = options.get("delta_softplus", False)
    return args


@pytest.mark.parametrize("shape", SCAN_SHAPES)
@pytest.mark.parametrize("options", SCAN_OPTIONS)
def test_scan_matches_fp64_sequential_reference(shape, options):
    args = _select(_scan_inputs(*shape, seed=1), options)
    y, final = selective_scan(**args, return_final_state=True)
    y_ref, final_ref = _reference_scan(**args)
    assert y.dtype == torch.float64 and final.dtype == torch.float64
    torch.testing.assert_close(y, y_ref, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(final, final_ref, rtol=1e-12, atol=1e-12)


def test_scan_fp32_close_to_fp64_reference_and_keeps_fp32_state():
    inputs = _scan_inputs(4, 16, 12, 16, seed=2, dtype=torch.float32)
    args = _select(inputs, SCAN_OPTIONS[-1])
    y, final = selective_scan(**args, return_final_state=True)
    y_ref, final_ref = _reference_scan(**args)
    assert y.dtype == torch.float32 and final.dtype == torch.float32
    torch.testing.assert_close(y.double(), y_ref, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(final.double(), final_ref, rtol=1e-4, atol=1e-5)


def test_scan_low_precision_input_returns_input_dtype_with_fp32_state():
    args = _select(_scan_inputs(2, 4, 3, 2, seed=3, dtype=torch.float32), SCAN_OPTIONS[2])
    args["u"] = args["u"].to(torch.bfloat16)
    y, final = selective_scan(**args, return_final_state=True)
    assert y.dtype == torch.bfloat16
    assert final.dtype == torch.float32


@pytest.mark.parametrize("shape", SCAN_SHAPES[1:])
def test_scan_gradients_match_fp64_reference(shape):
    inputs = _scan_inputs(*shape, seed=4)
    args = _select(inputs, SCAN_OPTIONS[-1])
    leaves = {k: v.clone().requires_grad_(True) for k, v in args.items() if torch.is_tensor(v)}
    gen = torch.Generator().manual_seed(5)
    y_weight = torch.randn(shape[0], shape[1], shape[2], generator=gen, dtype=torch.float64)
    s_weight = torch.randn(shape[0], shape[1], shape[3], generator=gen, dtype=torch.float64)

    def grads(fn):
        y, final = fn({**args, **leaves})
        loss = (y * y_weight).sum() + (final * s_weight).sum()
        return torch.autograd.grad(loss, list(leaves.values()))

    ours = grads(lambda a: selective_scan(**a, return_final_state=True))
    reference = grads(lambda a: _reference_scan(**a))
    for name, g, g_ref in zip(leaves, ours, reference):
        torch.testing.assert_close(g, g_ref, rtol=1e-10, atol=1e-10, msg=f"grad of {name}")


@pytest.mark.parametrize("with_initial_state", [False, True])
def test_scan_gradcheck(with_initial_state):
    inputs = _scan_inputs(2, 3, 4, 2, seed=6)
    names = ["u", "delta", "A", "B", "C", "D", "z", "delta_bias"]
    if with_initial_state:
        names.append("initial_state")
    leaves = tuple(inputs[k].clone().requires_grad_(True) for k in names)

    def fn(*tensors):
        return selective_scan(**dict(zip(names, tensors)), delta_softplus=True,
                              return_final_state=True)

    assert torch.autograd.gradcheck(fn, leaves, eps=1e-6, atol=1e-7)


def test_scan_split_with_initial_state_equals_whole_sequence():
    inputs = _scan_inputs(2, 5, 7, 3, seed=7)
    args = _select(inputs, SCAN_OPTIONS[2])
    y_full, final_full = selective_scan(**args, return_final_state=True)

    def part(sl: slice, state=None):
        sub = {k: (v[..., sl] if k in ("u", "delta", "B", "C", "z") else v)
               for k, v in args.items()}
        return selective_scan(**sub, initial_state=state, return_final_state=True)

    y_head, state = part(slice(0, 3))
    y_tail, final = part(slice(3, None), state)
    torch.testing.assert_close(torch.cat([y_head, y_tail], dim=-1), y_full, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(final, final_full, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("shape", SCAN_SHAPES)
@pytest.mark.parametrize("options", SCAN_OPTIONS)
@pytest.mark.parametrize("return_final_state", [False, True])
def test_scan_last_only_is_the_reference_last_step(shape, options, return_final_state):
    args = _select(_scan_inputs(*shape, seed=18), options)
    y_ref, final_ref = _reference_scan(**args)
    result = selective_scan(**args, return_final_state=return_final_state, last_only=True)
    y = result[0] if return_final_state else result
    assert y.shape == y_ref.shape[:2]
    torch.testing.assert_close(y, y_ref[..., -1], rtol=1e-12, atol=1e-12)
    if return_final_state:
        torch.testing.assert_close(result[1], final_ref, rtol=1e-12, atol=1e-12)
    if "z" in args:  # the last step's gate alone gives the same output
        only_last_gate = selective_scan(**{**args, "z": args["z"][..., -1]}, last_only=True)
        torch.testing.assert_close(only_last_gate, y_ref[..., -1], rtol=1e-12, atol=1e-12)


def test_scan_last_only_in_one_step_chunks_is_the_reference(monkeypatch):
    """The closed form's earlier steps split into chunks (long or wide sequences): same output."""
    monkeypatch.setattr(ssm, "_DECAY_CHUNK_ELEMENTS", 1)
    args = _select(_scan_inputs(2, 6, 12, 4, seed=28), SCAN_OPTIONS[-1])
    y_ref, _ = _reference_scan(**args)
    torch.testing.assert_close(selective_scan(**args, last_only=True), y_ref[..., -1],
                               rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("shape", SCAN_SHAPES)
@pytest.mark.parametrize("with_initial_state", [False, True])
def test_scan_last_only_gradients_match_fp64_reference(shape, with_initial_state):
    options = {**SCAN_OPTIONS[-1], "initial_state": with_initial_state}
    args = _select(_scan_inputs(*shape, seed=19), options)
    leaves = {k: v.clone().requires_grad_(True) for k, v in args.items() if torch.is_tensor(v)}
    weight = torch.randn(shape[0], shape[1], generator=torch.Generator().manual_seed(20),
                         dtype=torch.float64)

    def grads(fn):
        loss = (fn({**args, **leaves}) * weight).sum()
        # With L = 1 from zero, A has no effect on the output (ours leaves it out of the graph).
        found = torch.autograd.grad(loss, list(leaves.values()), allow_unused=True)
        return [torch.zeros_like(v) if g is None else g for g, v in zip(found, leaves.values())]

    ours = grads(lambda a: selective_scan(**a, last_only=True))
    reference = grads(lambda a: _reference_scan(**a)[0][..., -1])
    for name, g, g_ref in zip(leaves, ours, reference):
        torch.testing.assert_close(g, g_ref, rtol=1e-10, atol=1e-10, msg=f"grad of {name}")


@pytest.mark.parametrize("with_initial_state", [False, True])
def test_scan_last_only_gradcheck(with_initial_state):
    inputs = _scan_inputs(2, 3, 4, 2, seed=21)
    names = ["u", "delta", "A", "B", "C", "D", "z", "delta_bias"]
    if with_initial_state:
        names.append("initial_state")
    leaves = tuple(inputs[k].clone().requires_grad_(True) for k in names)

    def fn(*tensors):
        return selective_scan(**dict(zip(names, tensors)), delta_softplus=True, last_only=True)

    assert torch.autograd.gradcheck(fn, leaves, eps=1e-6, atol=1e-7)


def test_scan_last_only_rejects_a_misshapen_gate():
    args = _select(_scan_inputs(2, 4, 3, 2, seed=22), SCAN_OPTIONS[1])
    with pytest.raises(ValueError, match=r"z: expected shape \(B, E\)"):
        selective_scan(**{**args, "z": args["z"][:1, :, -1]}, last_only=True)
    with pytest.raises(ValueError, match=r"z: expected shape \(B, E, L\)"):
        selective_scan(**{**args, "z": args["z"][..., -1]})  # (B, E) only with last_only


def test_scan_does_not_mutate_inputs():
    args = _select(_scan_inputs(2, 4, 3, 2, seed=8), SCAN_OPTIONS[-1])
    before = {k: v.clone() for k, v in args.items() if torch.is_tensor(v)}
    selective_scan(**args, return_final_state=True)
    for name, value in before.items():
        assert torch.equal(args[name], value), name


@pytest.mark.parametrize(
    ("name", "bad_shape", "message"),
    [("B", (2, 3, 4), "B: expected shape"), ("A", (5, 2), "A: expected shape"),
     ("delta", (2, 4, 2), "delta: expected shape"), ("D", (3,), "D: expected shape"),
     ("initial_state", (2, 4, 3), "initial_state: expected shape")],
)
def test_scan_rejects_mismatched_shapes(name, bad_shape, message):
    args = _select(_scan_inputs(2, 4, 3, 2, seed=9), SCAN_OPTIONS[-1])
    args[name] = torch.zeros(bad_shape, dtype=torch.float64)
    with pytest.raises(ValueError, match=message):
        selective_scan(**args)


def test_scan_rejects_empty_sequence():
    args = _select(_scan_inputs(2, 4, 1, 2, seed=10), {})
    args = {k: (v[..., :0] if k in ("u", "delta", "B", "C") else v) for k, v in args.items()}
    with pytest.raises(ValueError, match="sequence length"):
        selective_scan(**args)


# ---------------------------------------------------------------------------------------------
# The block.

MAMBA_KEYS_128 = {
    "in_proj.weight": (512, 128),
    "conv1d.weight": (256, 1, 4),
    "conv1d.bias": (256,),
    "x_proj.weight": (8 + 2 * 16, 256),
    "dt_proj.weight": (256, 8),
    "dt_proj.bias": (256,),
    "A_log": (256, 16),
    "D": (256,),
    "out_proj.weight": (128, 256),
}


def test_block_parameter_names_and_shapes_match_mamba_ssm():
    block = MambaBlock(d_model=128)
    shapes = {name: tuple(t.shape) for name, t in block.state_dict().items()}
    assert shapes == MAMBA_KEYS_128
    assert block.d_inner == 256 and block.dt_rank == math.ceil(128 / 16)
    with_bias = MambaBlock(d_model=20, bias=True, conv_bias=False)
    names = set(with_bias.state_dict())
    assert {"in_proj.bias", "out_proj.bias"} <= names and "conv1d.bias" not in names
    assert with_bias.dt_rank == 2


def test_block_initialisation_follows_mamba_ssm():
    torch.manual_seed(0)
    block = MambaBlock(d_model=64)
    expected_a = torch.log(torch.arange(1, 17, dtype=torch.float32)).expand(128, 16)
    assert torch.equal(block.A_log.detach(), expected_a)
    assert block.A_log.dtype == torch.float32
    assert torch.equal(block.D.detach(), torch.ones(128))
    bound = block.dt_rank**-0.5
    assert block.dt_proj.weight.abs().max() <= bound
    assert block.dt_proj.weight.abs().max() > 0.8 * bound  # uniform, not the default init
    dt = F.softplus(block.dt_proj.bias.detach().double())
    assert dt.min() >= 1e-3 * (1 - 1e-5) and dt.max() <= 0.1 * (1 + 1e-5)
    # Log-uniform: the log of dt spreads over the whole range, centred near its middle.
    assert abs(dt.log().mean() - 0.5 * (math.log(1e-3) + math.log(0.1))) < 0.5
    assert block.in_proj.bias is None and block.out_proj.bias is None
    assert block.conv1d.bias is not None and block.conv1d.groups == 128
    floored = MambaBlock(d_model=16, dt_min=1e-6, dt_max=1e-5, dt_init_floor=1e-4)
    torch.testing.assert_close(F.softplus(floored.dt_proj.bias.detach()),
                               torch.full((32,), 1e-4), rtol=1e-4, atol=0)


def _fp64_block(d_model: int = 8, seed: int = 0, **kwargs) -> MambaBlock:
    torch.manual_seed(seed)
    block = MambaBlock(d_model, **kwargs).double()
    with torch.no_grad():  # de-symmetrise A and D so the checks see every channel and state
        block.A_log.add_(torch.rand_like(block.A_log) * 0.5)
        block.D.mul_(torch.rand_like(block.D) + 0.5)
    return block


def _random_state(block: MambaBlock, batch: int, seed: int) -> MambaState:
    gen = torch.Generator().manual_seed(seed)
    return MambaState(
        conv_state=torch.randn(batch, block.d_inner, block.d_conv, generator=gen,
                               dtype=torch.float64),
        ssm_state=torch.randn(batch, block.d_inner, block.d_state, generator=gen,
                              dtype=torch.float64),
    )


@pytest.mark.parametrize("start", ["zeros", "random"])
def test_step_unrolled_equals_forward(start):
    block = _fp64_block(d_model=8, d_state=4, d_conv=3)
    x = torch.randn(3, 6, 8, generator=torch.Generator().manual_seed(11), dtype=torch.float64)
    state = (block.initial_state(3, dtype=torch.float64) if start == "zeros"
             else _random_state(block, 3, seed=12))
    y_full, final_full = block(x, initial_state=None if start == "zeros" else state,
                               return_state=True)
    outputs = []
    for t in range(x.shape[1]):
        y_t, state = block.step(x[:, t], state)
        outputs.append(y_t)
    torch.testing.assert_close(torch.stack(outputs, dim=1), y_full, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(state.conv_state, final_full.conv_state, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(state.ssm_state, final_full.ssm_state, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("split", [1, 2, 3, 5])
def test_chunked_forward_equals_full_forward(split):
    block = _fp64_block(d_model=8, d_state=4)  # d_conv 4: splits shorter than the conv window
    x = torch.randn(2, 7, 8, generator=torch.Generator().manual_seed(13), dtype=torch.float64)
    y_full, state_full = block(x, return_state=True)
    y_head, state = block(x[:, :split], return_state=True)
    y_tail, state = block(x[:, split:], initial_state=state, return_state=True)
    torch.testing.assert_close(torch.cat([y_head, y_tail], dim=1), y_full, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(state.ssm_state, state_full.ssm_state, rtol=1e-12, atol=1e-12)
    # conv_state holds in_proj(x) rows; the GEMM over L = split and over L = 7 may block its
    # 8-term dot products differently (2.2e-16 apart on an AMD EPYC): float64 reassociation
    # (~1e-15 relative), not bitwise equality.
    torch.testing.assert_close(state.conv_state, state_full.conv_state, rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("length", [1, 2, 3, 5, 6])
@pytest.mark.parametrize("start", ["zeros", "random"])
def test_block_last_only_equals_last_token_of_forward(length, start):
    block = _fp64_block(d_model=8, d_state=4, bias=True)  # d_conv 4: shorter and longer L
    x = torch.randn(3, length, 8, generator=torch.Generator().manual_seed(23),
                    dtype=torch.float64, requires_grad=True)
    state = None if start == "zeros" else _random_state(block, 3, seed=24)
    y_full, final_full = block(x, initial_state=state, return_state=True)
    y_last = block(x, initial_state=state, last_only=True)
    assert y_last.shape == (3, 8)
    torch.testing.assert_close(y_last, y_full[:, -1], rtol=1e-12, atol=1e-12)
    y_last_state, final = block(x, initial_state=state, return_state=True, last_only=True)
    torch.testing.assert_close(y_last_state, y_full[:, -1], rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(final.ssm_state, final_full.ssm_state, rtol=1e-12, atol=1e-12)
    # last_only projects with in_proj's first half (E outputs) where forward uses all of it
    # (2E): another GEMM shape, so float64 reassociation (~1e-15 relative), not bitwise.
    torch.testing.assert_close(final.conv_state, final_full.conv_state, rtol=1e-13, atol=1e-13)
    weight = torch.randn(3, 8, generator=torch.Generator().manual_seed(25), dtype=torch.float64)
    params = [x, *block.parameters()]
    # allow_unused: from zeros with L = 1, A_log has no effect on either output.
    grads = torch.autograd.grad((y_last * weight).sum(), params, allow_unused=True)
    grads_ref = torch.autograd.grad((y_full[:, -1] * weight).sum(), params, allow_unused=True)
    for g, g_ref in zip(grads, grads_ref):
        assert (g is None) == (g_ref is None)
        if g is not None:
            torch.testing.assert_close(g, g_ref, rtol=1e-10, atol=1e-12)


def test_block_without_conv_bias_equals_a_zero_conv_bias():
    with_bias = _fp64_block(d_model=8, d_state=4)
    without = MambaBlock(8, d_state=4, conv_bias=False).double()
    with torch.no_grad():
        with_bias.conv1d.bias.zero_()
    without.load_state_dict({k: v for k, v in with_bias.state_dict().items()
                             if k != "conv1d.bias"}, strict=True)
    x = torch.randn(2, 5, 8, generator=torch.Generator().manual_seed(26), dtype=torch.float64)
    state = _random_state(with_bias, 2, seed=27)
    for kwargs in ({}, {"initial_state": state}, {"last_only": True}):
        torch.testing.assert_close(without(x, **kwargs), with_bias(x, **kwargs), rtol=1e-12,
                                   atol=1e-12)


def test_step_does_not_modify_the_given_state():
    block = _fp64_block()
    state = _random_state(block, 2, seed=14)
    copies = (state.conv_state.clone(), state.ssm_state.clone())
    block.step(torch.randn(2, 8, dtype=torch.float64), state)
    assert torch.equal(state.conv_state, copies[0]) and torch.equal(state.ssm_state, copies[1])


def _mamba_state_dict(d_model: int, d_state: int, d_conv: int, expand: int, seed: int
                      ) -> dict[str, torch.Tensor]:
    """Weights under `mamba_ssm.Mamba`'s key names, drawn independently of our block's init."""
    gen = torch.Generator().manual_seed(seed)
    d_inner, dt_rank = expand * d_model, math.ceil(d_model / 16)

    def randn(*shape: int, scale: float) -> torch.Tensor:
        return torch.randn(*shape, generator=gen, dtype=torch.float64) * scale

    return {
        "in_proj.weight": randn(2 * d_inner, d_model, scale=d_model**-0.5),
        "conv1d.weight": randn(d_inner, 1, d_conv, scale=0.5),
        "conv1d.bias": randn(d_inner, scale=0.1),
        "x_proj.weight": randn(dt_rank + 2 * d_state, d_inner, scale=d_inner**-0.5),
        "dt_proj.weight": randn(d_inner, dt_rank, scale=dt_rank**-0.5),
        "dt_proj.bias": randn(d_inner, scale=0.5) - 3.0,
        "A_log": torch.log(torch.arange(1, d_state + 1, dtype=torch.float64)).repeat(d_inner, 1)
        + randn(d_inner, d_state, scale=0.1),
        "D": 1.0 + randn(d_inner, scale=0.2),
        "out_proj.weight": randn(d_model, d_inner, scale=d_inner**-0.5),
    }


def _upstream_reference_forward(weights: dict[str, torch.Tensor], x: torch.Tensor, d_state: int,
                                d_conv: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """fp64 re-derivation of `mamba_ssm.Mamba.forward` (non-fused path, `selective_scan_ref`).

    Returns the output (B, L, D) and the states upstream writes into its inference cache: the conv
    state (the last d_conv pre-conv inputs, zero-padded on the left) and the last scan state.
    """
    w = {k: v.double() for k, v in weights.items()}
    x = x.double()
    batch, length, _ = x.shape
    d_inner = w["D"].shape[0]
    dt_rank = w["dt_proj.weight"].shape[1]
    xz = torch.einsum("ed,bld->bel", w["in_proj.weight"], x)  # (B, 2E, L)
    x_in, z = xz[:, :d_inner], xz[:, d_inner:]
    conv_state = F.pad(x_in, (d_conv - length, 0))  # pads or truncates to the last d_conv
    conv = F.conv1d(x_in, w["conv1d.weight"], w["conv1d.bias"], padding=d_conv - 1,
                    groups=d_inner)[..., :length]
    u = conv * torch.sigmoid(conv)  # (B, E, L)
    x_dbl = torch.einsum("re,bel->blr", w["x_proj.weight"], u)
    dt = torch.einsum("er,blr->bel", w["dt_proj.weight"], x_dbl[..., :dt_rank])
    b_sel = x_dbl[..., dt_rank:dt_rank + d_state].transpose(1, 2)  # (B, N, L)
    c_sel = x_dbl[..., dt_rank + d_state:].transpose(1, 2)  # (B, N, L)
    A = -torch.exp(w["A_log"])
    delta = F.softplus(dt + w["dt_proj.bias"][:, None])
    delta_a = torch.exp(torch.einsum("bel,en->beln", delta, A))
    delta_b_u = torch.einsum("bel,bnl,bel->beln", delta, b_sel, u)
    state = torch.zeros(batch, d_inner, d_state, dtype=torch.float64)
    ys = []
    for t in range(length):
        state = delta_a[:, :, t] * state + delta_b_u[:, :, t]
        ys.append(torch.einsum("ben,bn->be", state, c_sel[:, :, t]))
    y = (torch.stack(ys, dim=2) + u * w["D"][:, None]) * F.silu(z)
    return torch.einsum("de,bel->bld", w["out_proj.weight"], y), conv_state, state


@pytest.mark.parametrize(("d_model", "length"), [(16, 2), (24, 5), (32, 12)])
def test_block_with_mamba_weights_reproduces_upstream_reference(d_model, length):
    weights = _mamba_state_dict(d_model, d_state=16, d_conv=4, expand=2, seed=d_model)
    block = MambaBlock(d_model).double()
    block.load_state_dict(weights, strict=True)
    x = torch.randn(3, length, d_model, generator=torch.Generator().manual_seed(15),
                    dtype=torch.float64, requires_grad=True)
    y, state = block(x, return_state=True)
    y_ref, conv_ref, ssm_ref = _upstream_reference_forward(weights, x, d_state=16, d_conv=4)
    torch.testing.assert_close(y, y_ref, rtol=1e-11, atol=1e-12)
    torch.testing.assert_close(state.conv_state, conv_ref, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(state.ssm_state, ssm_ref, rtol=1e-11, atol=1e-12)
    grad, = torch.autograd.grad(y.square().sum(), x)
    grad_ref, = torch.autograd.grad(y_ref.square().sum(), x)
    torch.testing.assert_close(grad, grad_ref, rtol=1e-10, atol=1e-11)


def test_fp32_block_matches_upstream_reference_and_returns_fp32_state():
    weights = {k: v.float() for k, v in _mamba_state_dict(16, 16, 4, 2, seed=3).items()}
    block = MambaBlock(16)
    block.load_state_dict(weights, strict=True)
    x = torch.randn(4, 5, 16, generator=torch.Generator().manual_seed(16))
    y, state = block(x, return_state=True)
    y_ref, _, _ = _upstream_reference_forward(weights, x, d_state=16, d_conv=4)
    assert y.dtype == torch.float32
    assert state.conv_state.dtype == torch.float32 and state.ssm_state.dtype == torch.float32
    torch.testing.assert_close(y.double(), y_ref, rtol=1e-4, atol=1e-5)


def test_block_state_dict_round_trip():
    source = MambaBlock(32)
    target = MambaBlock(32)
    target.load_state_dict(source.state_dict(), strict=True)
    x = torch.randn(2, 3, 32)
    torch.testing.assert_close(target(x), source(x), rtol=0, atol=0)


def test_block_rejects_bad_inputs():
    block = MambaBlock(8, d_state=4)
    with pytest.raises(ValueError, match="x: expected shape"):
        block(torch.zeros(2, 3, 7))
    with pytest.raises(ValueError, match="x: expected shape"):
        block(torch.zeros(3, 8))
    with pytest.raises(ValueError, match="sequence length"):
        block(torch.zeros(2, 0, 8))
    with pytest.raises(ValueError, match="x_t: expected shape"):
        block.step(torch.zeros(2, 1, 8), block.initial_state(2))
    with pytest.raises(ValueError, match=r"MambaState.ssm_state: expected shape"):
        block(torch.zeros(2, 3, 8), initial_state=MambaState.zeros(2, 16, 4, 5))
    with pytest.raises(ValueError, match=r"MambaState.conv_state: expected shape"):
        block.step(torch.zeros(3, 8), block.initial_state(2))
    with pytest.raises(ValueError, match="disagree"):
        MambaState(torch.zeros(2, 16, 4), torch.zeros(3, 16, 4)).validate()
    with pytest.raises(ValueError, match="dt_min <= dt_max"):
        MambaBlock(8, dt_min=0.2, dt_max=0.1)
    with pytest.raises(ValueError, match="d_state must be >= 1"):
        MambaBlock(8, d_state=0)


def test_mamba_ssm_is_imported_lazily_only():
    tree = ast.parse(inspect.getsource(ssm))
    top_level = [node for node in tree.body if isinstance(node, (ast.Import, ast.ImportFrom))]
    names = [alias.name for node in top_level for alias in node.names]
    names += [node.module or "" for node in top_level if isinstance(node, ast.ImportFrom)]
    assert not any(name.startswith("mamba_ssm") for name in names)


def test_cpu_forward_ignores_fast_path_flag():
    block = MambaBlock(16)
    x = torch.randn(2, 4, 16)
    slow = MambaBlock(16, use_fast_path=False)
    slow.load_state_dict(block.state_dict())
    torch.testing.assert_close(block(x), slow(x), rtol=0, atol=0)


# ---------------------------------------------------------------------------------------------
# Against the real package, where it is installed (CUDA only).

@pytest.mark.skipif(not torch.cuda.is_available(), reason="mamba_ssm needs CUDA")
def test_against_real_mamba_ssm():
    mamba_simple = pytest.importorskip("mamba_ssm.modules.mamba_simple")
    torch.manual_seed(0)
    reference = mamba_simple.Mamba(d_model=32)
    torch.manual_seed(0)
    ours = MambaBlock(d_model=32)
    # Same construction order, so the same seed gives identical initial weights.
    for name, value in reference.state_dict().items():
        torch.testing.assert_close(ours.state_dict()[name], value, rtol=0, atol=0, msg=name)
    reference = reference.cuda()
    pure = MambaBlock(d_model=32, use_fast_path=False).cuda()
    fast = MambaBlock(d_model=32, use_fast_path=True).cuda()
    pure.load_state_dict(reference.state_dict(), strict=True)
    fast.load_state_dict(reference.state_dict(), strict=True)
    x = torch.randn(4, 12, 32, device="cuda")
    with torch.no_grad():
        y_ref = reference(x)
        torch.testing.assert_close(pure(x), y_ref, rtol=1e-3, atol=1e-4)
        torch.testing.assert_close(fast(x), y_ref, rtol=1e-3, atol=1e-4)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    block = MambaBlock(d_model=32)
    x = torch.randn(4, 12, 32, generator=torch.Generator().manual_seed(17))
    y_cpu, state_cpu = block(x, return_state=True)
    step_cpu, _ = block.step(x[:, 0], block.initial_state(4))
    block = block.cuda()
    y, state = block(x.cuda(), return_state=True)  # state requested: always the pure path
    step, _ = block.step(x[:, 0].cuda(), block.initial_state(4))
    torch.testing.assert_close(y.cpu(), y_cpu, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(state.ssm_state.cpu(), state_cpu.ssm_state, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(step.cpu(), step_cpu, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(block(x.cuda()).cpu(), y_cpu, rtol=1e-3, atol=1e-4)
