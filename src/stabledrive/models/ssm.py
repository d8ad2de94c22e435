"""Mamba selective state-space block with a pure-PyTorch selective scan.

The block's parameter names, shapes and initialisation follow `mamba_ssm.Mamba` (v1,
`mamba_ssm/modules/mamba_simple.py`), so a state dict saved by either loads into the other with
`strict=True`. The scan is our own: it runs anywhere PyTorch runs, keeps the recurrent state in
fp32 (fp64 for fp64 inputs), accepts an initial state and returns the final one. On CUDA, when
`mamba_ssm` happens to be importable, `MambaBlock` may hand the scan to its fused kernel; the
package never requires it.

Dimensions: B batch rows, L sequence length, D model channels (`d_model`), E inner channels
(`d_inner = expand * d_model`), N state size (`d_state`), W conv width (`d_conv`), R dt rank.

Recurrence per row, channel e and state index n (ZOH-discretised, as in `selective_scan_ref`):
    delta_t = softplus(dt_t + dt_bias)                 (softplus optional)
    x_t     = exp(delta_t * A) * x_{t-1} + delta_t * B_t * u_t
    y_t     = <x_t, C_t> + D * u_t,   then y_t * silu(z_t) when a gate z is given.
Where only y_L is wanted (`last_only`, SMM reads U[-1]), it is computed from the unrolled sum
over steps without the intermediate states (`_last_output_closed_form`). Where every output of
a zero-start scan is differentiated on CPU (MSTS's horizon Mamba in training), the recurrence runs
with a hand-written backward (`stabledrive.models.ssm_grad`): the same values and gradients bit
for bit.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from stabledrive.models.ssm_grad import sequential_scan_from_zero

__all__ = ["MambaBlock", "MambaState", "selective_scan"]


def _state_dtype(*tensors: Tensor | None) -> torch.dtype:
    """fp64 when any input is fp64 (reference and gradcheck use), else fp32."""
    if any(t is not None and t.dtype == torch.float64 for t in tensors):
        return torch.float64
    return torch.float32


def _check_shape(name: str, tensor: Tensor, expected: tuple[int, ...], dims: str) -> None:
    if tuple(tensor.shape) != expected:
        raise ValueError(f"{name}: expected shape {dims} = {expected}, got {tuple(tensor.shape)}")


def selective_scan(
    u: Tensor,
    delta: Tensor,
    A: Tensor,
    B: Tensor,
    C: Tensor,
    D: Tensor | None = None,
    z: Tensor | None = None,
    delta_bias: Tensor | None = None,
    delta_softplus: bool = False,
    initial_state: Tensor | None = None,
    return_final_state: bool = False,
    last_only: bool = False,
) -> Tensor | tuple[Tensor, Tensor]:
    """Selective state-space scan with input-dependent B and C (Mamba S6).

    Same argument layout and semantics as `mamba_ssm`'s `selective_scan_fn`, plus an optional
    initial state and `last_only`. Differentiable with respect to every tensor argument, the final
    state included.

    Args:
        u: (B, E, L) input sequence.
        delta: (B, E, L) step sizes before `delta_bias` and softplus.
        A: (E, N) state matrix diagonal (negative for a stable scan).
        B: (B, N, L) input projection per step.
        C: (B, N, L) output projection per step.
        D: (E,) skip connection weight, or None for no skip.
        z: (B, E, L) gate; the output is multiplied by silu(z). None for no gate. With
            `last_only` the last step's gate alone, (B, E), is accepted too.
        delta_bias: (E,) added to `delta` before the softplus.
        delta_softplus: apply softplus to `delta + delta_bias`.
        initial_state: (B, E, N) state before the first step; zeros when None.
        return_final_state: also return the state after the last step.
        last_only: return the output of the last step only, y[..., -1]. The state still runs
            over all L steps, but no earlier output is formed; without `return_final_state` the
            last output comes from a closed form that forms no intermediate state (equal up to
            rounding; what SMM's short sequences use).

    Returns:
        y: (B, E, L), or (B, E) with `last_only`, in `u.dtype`; with `return_final_state`, also
        the final state (B, E, N) in fp32 (fp64 if any input is fp64). All arithmetic runs in
        that state dtype.
    """
    if u.dim() != 3:
        raise ValueError(f"u: expected shape (B, E, L), got {tuple(u.shape)}")
    batch, d_inner, length = u.shape
    if length < 1:
        raise ValueError(f"u: sequence length L must be >= 1, got shape {tuple(u.shape)}")
    if A.dim() != 2 or A.shape[0] != d_inner:
        raise ValueError(f"A: expected shape (E, N) with E = {d_inner}, got {tuple(A.shape)}")
    d_state = A.shape[1]
    _check_shape("delta", delta, (batch, d_inner, length), "(B, E, L)")
    _check_shape("B", B, (batch, d_state, length), "(B, N, L)")
    _check_shape("C", C, (batch, d_state, length), "(B, N, L)")
    if D is not None:
        _check_shape("D", D, (d_inner,), "(E,)")
    if z is not None:
        if last_only and z.dim() == 2:
            _check_shape("z", z, (batch, d_inner), "(B, E)")
            z = z[..., None]
        else:
            _check_shape("z", z, (batch, d_inner, length), "(B, E, L)")
    if delta_bias is not None:
        _check_shape("delta_bias", delta_bias, (d_inner,), "(E,)")
    if initial_state is not None:
        _check_shape("initial_state", initial_state, (batch, d_inner, d_state), "(B, E, N)")

    dtype = _state_dtype(u, delta, A, B, C, D, z, delta_bias, initial_state)
    u_s = u.to(dtype)
    delta_s = delta.to(dtype)
    if delta_bias is not None:
        delta_s = delta_s + delta_bias.to(dtype)[:, None]
    if delta_softplus:
        delta_s = F.softplus(delta_s)

    delta_u = delta_s * u_s  # (B, E, L)
    A_s, B_s, C_s = A.to(dtype), B.to(dtype), C.to(dtype)
    state = None if initial_state is None else initial_state.to(dtype)
    if last_only and not return_final_state:
        y = _last_output_closed_form(delta_s, delta_u, A_s, B_s, C_s, state)  # (B, E, 1)
    elif (state is None and not last_only and not return_final_state
          and delta_s.device.type == "cpu" and torch.is_grad_enabled()
          and any(t.requires_grad for t in (delta_s, delta_u, A_s, B_s, C_s))):
        # The recurrence with a hand-written backward: the same values and gradients bit for
        # bit, at about half the CPU time for MSTS's horizon scan (`models.ssm_grad`). On CPU
        # only: its equality is checked there, and on a GPU its row selection would wait for
        # the device.
        y = sequential_scan_from_zero(delta_s, delta_u, A_s, B_s, C_s)  # (B, E, L)
    else:
        y, state = _sequential_scan(delta_s, delta_u, A_s, B_s, C_s, state, last_only)

    if last_only:  # skip and gate of the last step only
        u_s = u_s[..., -1:]
        z = None if z is None else z[..., -1:]
    if D is not None:
        y = torch.addcmul(y, u_s, D.to(dtype)[:, None])
    if z is not None:
        y = y * F.silu(z.to(dtype))
    y = y.to(u.dtype)
    if last_only:
        y = y.squeeze(-1)  # (B, E)
    if not return_final_state:
        return y
    assert state is not None
    return y, state


#: Largest (B, T, N, E) decay block the closed-form last output forms at once (32 MiB in
#: fp32), measured on CPU at D = 256, batch 8: it keeps SMM's longest sequence (L = 5, 4.7 M
#: entries) in one block, 20 % faster than two; one block for all 11 earlier steps of an L = 12
#: sequence ran 2x slower than the recurrence (cache spills), hence a bound.
_DECAY_CHUNK_ELEMENTS = 2**23


def _sequential_scan(
    delta: Tensor, delta_u: Tensor, A: Tensor, B: Tensor, C: Tensor, state: Tensor | None,
    last_only: bool,
) -> tuple[Tensor, Tensor]:
    """The recurrence step by step, in the state dtype.

    Args: `delta` (B, E, L) step sizes after bias and softplus, `delta_u` (B, E, L) their product
    with u, `A` (E, N), `B` and `C` (B, N, L), `state` (B, E, N) before the first step (None:
    zeros). Returns the outputs before skip and gate, (B, E, L) or with `last_only` (B, E, 1),
    and the final (B, E, N) state.
    """
    outputs = []
    for step in range(delta.shape[-1]):
        # Discretised step by step, not for all L at once: the (B, E, N) working set then stays
        # in cache, which measured 1.3-3x faster on CPU than materialising (B, E, L, N) tensors
        # of exp(delta * A) and delta * B * u up front (benchmarks/bench_ssm.py).
        drive = delta_u[:, :, step, None] * B[:, None, :, step]  # (B, E, N)
        if state is None:
            state = drive  # zero start: the decayed term vanishes
        else:
            decay = torch.exp(delta[:, :, step, None] * A)  # (B, E, N)
            state = torch.addcmul(drive, decay, state)
        if not last_only:
            outputs.append(state @ C[:, :, step, None])  # (B, E, N) @ (B, N, 1) -> (B, E, 1)
    assert state is not None  # L >= 1 steps ran
    y = state @ C[:, :, -1, None] if last_only else torch.cat(outputs, dim=-1)
    return y, state


def _last_output_closed_form(
    delta: Tensor, delta_u: Tensor, A: Tensor, B: Tensor, C: Tensor, state: Tensor | None
) -> Tensor:
    """<x_L, C_L> without forming the states x_1 .. x_L: (B, E, 1), before skip and gate.

    With steps t = 1 .. L and S_t = delta_{t+1} + ... + delta_L the step sizes after step t
    (S_L = 0, S_0 = all of them), the recurrence unrolls to
        x_L = sum_t exp(A * S_t) * delta_t u_t B_t + exp(A * S_0) * x_0,   so
        <x_L, C_L> = sum_t delta_t u_t <exp(A * S_t), B_t * C_L> + <exp(A * S_0) * x_0, C_L>.
    Per earlier step that is one (B, E, N) exponential and one contraction, and nothing for the
    last step, where the recurrence forms a drive, a decay and a new state per step. Equal to it
    up to rounding (the exponential of a sum for a product of exponentials). Arguments as in
    `_sequential_scan`.
    """
    length = delta.shape[-1]
    c_last = C[:, :, -1]  # (B, N)
    coupling = B * c_last[..., None]  # (B, N, L) B_t * C_L
    # The last step enters undecayed: delta_L u_L <B_L, C_L>.
    y = delta_u[:, :, -1:] * coupling[:, None, :, -1].sum(-1, keepdim=True)  # (B, E, 1)
    # S_{L-1} = delta_L, then S_{L-2}, .. S_1 (and S_0 with an initial state), each (B, E).
    suffix = [delta[:, :, -1]]
    for step in range(length - 2, -1 if state is not None else 0, -1):
        suffix.append(suffix[-1] + delta[:, :, step])  # S_step = S_{step+1} + delta_{step+1}
    if length > 1:
        exponent = torch.stack(suffix[length - 2::-1], dim=1)  # (B, L-1, E) S_1 .. S_{L-1}
        steps = max(1, _DECAY_CHUNK_ELEMENTS // (delta.shape[0] * delta.shape[1] * A.shape[1]))
        for first in range(0, length - 1, steps):
            chunk = slice(first, min(first + steps, length - 1))
            # (B, T, N, E), E innermost: the contraction over N is then a row-vector product,
            # measured faster than an (E, N) @ (N, 1) one. In place: one buffer less.
            decay = (exponent[:, chunk, None, :] * A.t()).exp_()
            past = coupling[:, :, chunk].transpose(1, 2)[:, :, None, :] @ decay  # (B, T, 1, E)
            y = y + (past.squeeze(2) * delta_u[:, :, chunk].transpose(1, 2)).sum(1)[..., None]
    if state is not None:
        decayed = torch.exp(suffix[-1][..., None] * A) * state  # (B, E, N), S_0 = all steps
        y = y + decayed @ c_last[..., None]
    return y


@dataclass(frozen=True)
class MambaState:
    """Recurrent state of one `MambaBlock` per batch row, carried between calls.

    Attributes:
        conv_state: (B, E, W) the last W inputs of the depthwise causal conv (pre-conv
            activations, newest last), fp32 (fp64 for fp64 blocks).
        ssm_state: (B, E, N) the selective-scan state after the last token, fp32 (fp64 for fp64
            blocks).
    """

    conv_state: Tensor
    ssm_state: Tensor

    @classmethod
    def zeros(
        cls,
        batch_size: int,
        d_inner: int,
        d_conv: int,
        d_state: int,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> MambaState:
        """The state before any token: both buffers zero (what an unconditioned forward uses)."""
        return cls(
            conv_state=torch.zeros(batch_size, d_inner, d_conv, device=device, dtype=dtype),
            ssm_state=torch.zeros(batch_size, d_inner, d_state, device=device, dtype=dtype),
        )

    def validate(self) -> None:
        """Raise ValueError unless both buffers are 3-D floats sharing batch size and E."""
        for name in ("conv_state", "ssm_state"):
            tensor = getattr(self, name)
            if tensor.dim() != 3 or not tensor.is_floating_point():
                raise ValueError(
                    f"MambaState.{name}: expected a 3-D float tensor, got shape "
                    f"{tuple(tensor.shape)} dtype {tensor.dtype}"
                )
        if self.conv_state.shape[:2] != self.ssm_state.shape[:2]:
            raise ValueError(
                "MambaState: conv_state (B, E, W) and ssm_state (B, E, N) disagree on (B, E): "
                f"{tuple(self.conv_state.shape)} vs {tuple(self.ssm_state.shape)}"
            )


@functools.lru_cache(maxsize=1)
def _fused_selective_scan() -> Callable[..., Tensor] | None:
    """`mamba_ssm`'s CUDA scan if it imports, else None; tried once per process."""
    try:
        from mamba_ssm.ops.selective_scan_interface import selective_scan_fn
    except (ImportError, OSError):  # absent, or present without loadable CUDA extensions
        return None
    return selective_scan_fn


class MambaBlock(nn.Module):
    """Mamba selective state-space block, weight-compatible with `mamba_ssm.Mamba`.

    Parameters (names and shapes as upstream): in_proj (2E, D), conv1d (E, 1, W) + bias (E,),
    x_proj (R + 2N, E), dt_proj (E, R) + bias (E,), A_log (E, N), D (E,), out_proj (D, E).
    Initialisation as upstream with dt_init "random" and dt_scale 1: the dt_proj weight is
    uniform in +-R**-0.5, softplus(dt_proj.bias) is log-uniform in [dt_min, dt_max] (floored at
    dt_init_floor), A_log = log(1..N) for every channel, D = 1, the rest PyTorch's defaults. The
    parameters are created in upstream's order, so one seed gives both blocks the same weights.

    Args:
        d_model: D, channels of the input and output tokens.
        d_state: N, state size per inner channel.
        d_conv: W, width of the depthwise causal convolution.
        expand: E = expand * D inner channels.
        dt_rank: R, rank of the step-size projection; ceil(D / 16) when None.
        dt_min, dt_max: range of the initial step sizes.
        dt_init_floor: lower clamp of the initial step sizes.
        bias: bias on in_proj and out_proj.
        conv_bias: bias on conv1d.
        use_fast_path: allow `mamba_ssm`'s fused scan for CUDA inputs without an initial or
            returned state and without `last_only`, when that package imports; otherwise the
            pure-PyTorch scan runs.
    """

    def __init__(
        self,
        d_model: int,
        d_state: int = 16,
        d_conv: int = 4,
        expand: int = 2,
        dt_rank: int | None = None,
        dt_min: float = 1e-3,
        dt_max: float = 0.1,
        dt_init_floor: float = 1e-4,
        bias: bool = False,
        conv_bias: bool = True,
        use_fast_path: bool = True,
    ) -> None:
        super().__init__()
        for name, value in (("d_model", d_model), ("d_state", d_state), ("d_conv", d_conv),
                            ("expand", expand)):
            if value < 1:
                raise ValueError(f"MambaBlock: {name} must be >= 1, got {value}")
        if dt_rank is not None and dt_rank < 1:
            raise ValueError(f"MambaBlock: dt_rank must be >= 1 or None, got {dt_rank}")
        if not 0.0 < dt_min <= dt_max:
            raise ValueError(
                f"MambaBlock: need 0 < dt_min <= dt_max, got dt_min={dt_min}, dt_max={dt_max}"
            )
        if dt_init_floor < 0.0:
            raise ValueError(f"MambaBlock: dt_init_floor must be >= 0, got {dt_init_floor}")

        self.d_model = d_model
        self.d_state = d_state
        self.d_conv = d_conv
        self.expand = expand
        self.d_inner = expand * d_model
        self.dt_rank = math.ceil(d_model / 16) if dt_rank is None else dt_rank
        self.use_fast_path = use_fast_path

        self.in_proj = nn.Linear(d_model, 2 * self.d_inner, bias=bias)
        # Built like upstream's module (padding included) for identical init and state dicts;
        # forward() calls F.conv1d on its weights with the left context supplied explicitly.
        self.conv1d = nn.Conv1d(
            self.d_inner,
            self.d_inner,
            kernel_size=d_conv,
            groups=self.d_inner,
            padding=d_conv - 1,
            bias=conv_bias,
        )
        self.x_proj = nn.Linear(self.d_inner, self.dt_rank + 2 * d_state, bias=False)
        self.dt_proj = nn.Linear(self.dt_rank, self.d_inner, bias=True)
        with torch.no_grad():
            # Keeps the variance of dt_proj's output independent of the rank at initialisation.
            bound = self.dt_rank**-0.5
            self.dt_proj.weight.uniform_(-bound, bound)
            log_dt = torch.rand(self.d_inner) * (math.log(dt_max) - math.log(dt_min))
            dt = torch.exp(log_dt + math.log(dt_min)).clamp(min=dt_init_floor)
            # softplus^-1(dt) = dt + log(1 - exp(-dt)), written with expm1 for small dt.
            self.dt_proj.bias.copy_(dt + torch.log(-torch.expm1(-dt)))
        # S4D-real initialisation; A = -exp(A_log) is kept in fp32 like upstream.
        a_init = torch.arange(1, d_state + 1, dtype=torch.float32).repeat(self.d_inner, 1)
        self.A_log = nn.Parameter(torch.log(a_init))  # (E, N)
        self.D = nn.Parameter(torch.ones(self.d_inner))  # (E,)
        # Upstream's marker for optimiser grouping (decay-free parameters); harmless otherwise.
        self.A_log._no_weight_decay = True  # type: ignore[attr-defined]
        self.D._no_weight_decay = True  # type: ignore[attr-defined]
        self.out_proj = nn.Linear(self.d_inner, d_model, bias=bias)

    def initial_state(self, batch_size: int, dtype: torch.dtype = torch.float32) -> MambaState:
        """Zero state for `batch_size` rows on this block's device (fp32 unless fp64 asked)."""
        return MambaState.zeros(
            batch_size, self.d_inner, self.d_conv, self.d_state,
            device=self.A_log.device, dtype=dtype,
        )

    def _check_state(self, state: MambaState, batch_size: int) -> None:
        state.validate()
        _check_shape("MambaState.conv_state", state.conv_state,
                     (batch_size, self.d_inner, self.d_conv), "(B, E, W)")
        _check_shape("MambaState.ssm_state", state.ssm_state,
                     (batch_size, self.d_inner, self.d_state), "(B, E, N)")

    def _ssm_inputs(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Step sizes (before bias), B and C from conv output x: (..., E) -> (..., E),
        2 x (..., N)."""
        x_dbl = self.x_proj(x)  # (..., R + 2N)
        dt, b, c = torch.split(x_dbl, [self.dt_rank, self.d_state, self.d_state], dim=-1)
        # dt_proj's bias enters the scan in the state dtype as delta_bias, like upstream.
        return F.linear(dt, self.dt_proj.weight), b, c

    def _causal_conv(self, x_in: Tensor, context: Tensor | None) -> Tensor:
        """Depthwise causal conv1d before its activation: (B, L, E) -> (B, L, E).

        Output t is bias + sum_k weight[:, k] * input[t - (W - 1) + k]; inputs before the
        sequence are the last W - 1 entries of `context` (B, E, W), zeros when it is None.
        Written as one multiply-add per tap rather than an F.conv1d call: at SMM's few tokens
        the conv call's fixed cost was the largest single item of the module (about a sixth of
        it at batch 1, D = 64, profiled on CPU). With zero context the taps that would read
        padding only are skipped.
        """
        length = x_in.shape[1]
        # (W, E): each tap's weights contiguous, so the multiply-adds vectorise over E (measured
        # 2x faster than strided (E, W) columns at batch 8, D = 256). Tap W - 1 reads the
        # current token.
        taps = self.conv1d.weight[:, 0].t().contiguous()
        prefix = 0 if context is None else self.d_conv - 1
        if context is not None:
            x_in = torch.cat([context[..., 1:].transpose(1, 2), x_in], dim=1)  # (B, W-1+L, E)
        current = x_in[:, prefix:]
        if self.conv1d.bias is None:
            out = current * taps[-1]
        else:
            out = torch.addcmul(self.conv1d.bias, current, taps[-1])  # (B, L, E)
        for back in range(1, self.d_conv):
            start = max(0, back - prefix)  # the first output with an input `back` steps earlier
            if start >= length:
                break
            earlier = x_in[:, prefix + start - back:prefix + length - back]
            out[:, start:].addcmul_(earlier, taps[-1 - back])
        return out

    def forward(
        self,
        x: Tensor,
        initial_state: MambaState | None = None,
        return_state: bool = False,
        last_only: bool = False,
    ) -> Tensor | tuple[Tensor, MambaState]:
        """Run the block over whole sequences.

        Args:
            x: (B, L, D) tokens.
            initial_state: state after earlier tokens; its conv_state is the convolution's left
                context, so forward(x[:, :k]) then forward(x[:, k:], that state) equals
                forward(x). Zeros when None (identical to `mamba_ssm.Mamba.forward`).
            return_state: also return the state after the last token.
            last_only: return the last token's output only, forward(x)[:, -1] up to rounding:
                the conv and the scan's state still run over all L tokens, but the gate, the
                scan's output and out_proj are formed for the last token alone (what SMM reads).

        Returns:
            (B, L, D) outputs, or (B, D) with `last_only`, in x's dtype; plus the final
            `MambaState` with `return_state`.
        """
        if x.dim() != 3 or x.shape[-1] != self.d_model:
            raise ValueError(f"x: expected shape (B, L, D={self.d_model}), got {tuple(x.shape)}")
        batch, length, _ = x.shape
        if length < 1:
            raise ValueError(f"x: sequence length L must be >= 1, got shape {tuple(x.shape)}")
        if initial_state is not None:
            self._check_state(initial_state, batch)
        state_dtype = _state_dtype(x)

        if last_only:
            # in_proj's two halves: the conv input for every token, the gate z for the last.
            weight = self.in_proj.weight.chunk(2)
            biases: tuple[Tensor | None, ...] = ((None, None) if self.in_proj.bias is None
                                                 else self.in_proj.bias.chunk(2))
            x_in = F.linear(x, weight[0], biases[0])  # (B, L, E)
            z = F.linear(x[:, -1], weight[1], biases[1])  # (B, E)
        else:
            x_in, z = self.in_proj(x).chunk(2, dim=-1)  # (B, L, E) each
            z = z.transpose(1, 2)  # (B, E, L)
        context = None if initial_state is None else initial_state.conv_state.to(x_in.dtype)
        u = F.silu(self._causal_conv(x_in, context))  # (B, L, E)

        dt, b, c = self._ssm_inputs(u)  # (B, L, E), (B, L, N), (B, L, N)
        # The scan's (B, E, L) / (B, N, L) layout as transposed views, no copies.
        u, dt, b, c = u.transpose(1, 2), dt.transpose(1, 2), b.transpose(1, 2), c.transpose(1, 2)
        A = -torch.exp(self.A_log.to(state_dtype))  # (E, N)
        scan_args: dict[str, Any] = {
            "D": self.D.to(state_dtype),
            "z": z,
            "delta_bias": self.dt_proj.bias.to(state_dtype),
            "delta_softplus": True,
        }

        fused = self._fused_scan(u, initial_state, return_state, last_only)
        final_ssm = None
        if fused is not None:
            y = fused(u.contiguous(), dt.contiguous(), A, b.contiguous(), c.contiguous(),
                      **scan_args)
        else:
            scanned = selective_scan(
                u, dt, A, b, c,
                initial_state=None if initial_state is None else initial_state.ssm_state,
                return_final_state=return_state, last_only=last_only, **scan_args,
            )
            if isinstance(scanned, tuple):
                y, final_ssm = scanned
            else:
                y = scanned
        out = self.out_proj(y if last_only else y.transpose(1, 2))  # (B, D) or (B, L, D)
        if not return_state:
            return out
        previous = (x_in.new_zeros((batch, self.d_inner, self.d_conv)) if context is None
                    else context)
        history = torch.cat([previous, x_in.transpose(1, 2)], dim=-1)  # (B, E, W + L)
        conv_state = history[..., -self.d_conv:].to(state_dtype)  # (B, E, W)
        assert final_ssm is not None  # the fused path is not taken when the state is asked for
        return out, MambaState(conv_state=conv_state, ssm_state=final_ssm)

    def _fused_scan(
        self, u: Tensor, initial_state: MambaState | None, return_state: bool, last_only: bool
    ) -> Callable[..., Tensor] | None:
        # The fused kernel takes no initial state and does not backpropagate its final state;
        # last_only keeps the pure-PyTorch closed form, which forms no per-token outputs.
        if not (self.use_fast_path and u.is_cuda and initial_state is None and not return_state
                and not last_only):
            return None
        if u.dtype not in (torch.float32, torch.float16, torch.bfloat16):
            return None
        return _fused_selective_scan()

    def step(self, x_t: Tensor, state: MambaState) -> tuple[Tensor, MambaState]:
        """Advance by one token; unrolling this over a sequence equals `forward`.

        Args:
            x_t: (B, D) the next token.
            state: state after the previous tokens (`initial_state(B)` at a sequence start).

        Returns:
            y_t: (B, D) output in x_t's dtype, and the new state (the input is not modified).
        """
        if x_t.dim() != 2 or x_t.shape[-1] != self.d_model:
            raise ValueError(f"x_t: expected shape (B, D={self.d_model}), got {tuple(x_t.shape)}")
        batch = x_t.shape[0]
        self._check_state(state, batch)
        state_dtype = _state_dtype(x_t)

        x_in, z = self.in_proj(x_t).chunk(2, dim=-1)  # (B, E) each
        window = torch.cat([state.conv_state[..., 1:].to(x_in.dtype), x_in[..., None]], dim=-1)
        conv = (window * self.conv1d.weight[:, 0, :]).sum(-1)  # (B, E, W) -> (B, E)
        if self.conv1d.bias is not None:
            conv = conv + self.conv1d.bias
        u = F.silu(conv)  # (B, E)

        dt, b, c = self._ssm_inputs(u)
        u_s, b_s, c_s = u.to(state_dtype), b.to(state_dtype), c.to(state_dtype)
        delta = F.softplus(dt.to(state_dtype) + self.dt_proj.bias.to(state_dtype))  # (B, E)
        A = -torch.exp(self.A_log.to(state_dtype))  # (E, N)
        ssm = (torch.exp(delta[..., None] * A) * state.ssm_state.to(state_dtype)
               + (delta * u_s)[..., None] * b_s[:, None, :])  # (B, E, N)
        y = (ssm @ c_s[..., None]).squeeze(-1) + self.D.to(state_dtype) * u_s  # (B, E)
        y = (y * F.silu(z.to(state_dtype))).to(x_t.dtype)
        new_state = MambaState(conv_state=window.to(state_dtype), ssm_state=ssm)
        return self.out_proj(y), new_state
