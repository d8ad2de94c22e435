"""Time `selective_scan` against a naive per-step scan at the project's two sequence shapes.

Shapes: the SMM memory sequence (rows = 18 plan slots x batch 8, E = 2 x 128, L = 2) and the
horizon sequence (same rows, L = 12), N = 16, fp32. Two baselines, measured in the same run:
"naive", a straightforward per-time-step scan, and "precomputed", which first materialises
exp(delta * A) and delta * B * u for all L as (B, E, L, N) tensors (the layout of mamba_ssm's
reference scan). "ours" forms every output; "last" is ours with `last_only=True`, the one
output SMM reads (the baselines have no such mode, so its ratio is against their full scan).
Each ratio is baseline time / our time (above 1 means ours is faster). Then the whole
`MambaBlock` on SMM's token sequences: forward(x)[:, -1] against forward(x, last_only=True).

    python benchmarks/bench_ssm.py --repeats 50 [--threads 1]

--threads defaults to 1, as in bench_planner.py: with other work on a 2-core machine, two
OpenMP threads wait for each other in barriers whenever the other core is busy, so one thread
keeps runs comparable.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch
import torch.nn.functional as F

from stabledrive.models.ssm import MambaBlock, selective_scan


def naive_scan(u, delta, A, B, C, D, z, delta_bias):
    """Straightforward per-time-step scan: discretisation recomputed inside the loop over L."""
    state = torch.zeros(u.shape[0], u.shape[1], A.shape[1], dtype=u.dtype)
    outputs = []
    for t in range(u.shape[-1]):
        delta_t = F.softplus(delta[:, :, t] + delta_bias)  # (B, E)
        decay = torch.exp(delta_t[..., None] * A)  # (B, E, N)
        drive = delta_t[..., None] * B[:, None, :, t] * u[:, :, t, None]  # (B, E, N)
        state = decay * state + drive
        y_t = (state * C[:, None, :, t]).sum(-1) + D * u[:, :, t]  # (B, E)
        outputs.append(y_t * F.silu(z[:, :, t]))
    return torch.stack(outputs, dim=-1)


def precomputed_scan(u, delta, A, B, C, D, z, delta_bias):
    """Discretisation vectorised over all steps up front, then the recurrence over L."""
    delta = F.softplus(delta + delta_bias[:, None])  # (B, E, L)
    decay = torch.exp(delta[..., None] * A[:, None, :])  # (B, E, L, N)
    drive = (delta * u)[..., None] * B.transpose(1, 2)[:, None]  # (B, E, L, N)
    c_steps = C.transpose(1, 2)[:, None]  # (B, 1, L, N)
    state = torch.zeros_like(drive[:, :, 0])
    outputs = []
    for t in range(u.shape[-1]):
        state = decay[:, :, t] * state + drive[:, :, t]
        outputs.append((state * c_steps[:, :, t]).sum(-1))
    return (torch.stack(outputs, dim=-1) + D[:, None] * u) * F.silu(z)


def ours(u, delta, A, B, C, D, z, delta_bias):
    return selective_scan(u, delta, A, B, C, D=D, z=z, delta_bias=delta_bias,
                          delta_softplus=True)


def ours_last(u, delta, A, B, C, D, z, delta_bias):
    return selective_scan(u, delta, A, B, C, D=D, z=z, delta_bias=delta_bias,
                          delta_softplus=True, last_only=True)


def median_ms(fn: Callable[[], object], repeats: int) -> float:
    for _ in range(3):  # warm-up: allocator and thread pool
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times)


def make_inputs(rows: int, d_inner: int, length: int, d_state: int, requires_grad: bool):
    gen = torch.Generator().manual_seed(0)
    tensors = {
        "u": torch.randn(rows, d_inner, length, generator=gen),
        "delta": torch.randn(rows, d_inner, length, generator=gen) * 0.5,
        "A": -torch.arange(1, d_state + 1, dtype=torch.float32).repeat(d_inner, 1),
        "B": torch.randn(rows, d_state, length, generator=gen),
        "C": torch.randn(rows, d_state, length, generator=gen),
        "D": torch.ones(d_inner),
        "z": torch.randn(rows, d_inner, length, generator=gen),
        "delta_bias": torch.full((d_inner,), -3.0),
    }
    return {k: v.requires_grad_(requires_grad) for k, v in tensors.items()}


def bench_shape(label: str, rows: int, d_inner: int, length: int, repeats: int) -> None:
    for mode in ("forward", "forward+backward"):
        grad = mode != "forward"
        inputs = make_inputs(rows, d_inner, length, 16, requires_grad=grad)

        def run(scan, grad=grad, inputs=inputs):
            def call():
                if grad:
                    scan(**inputs).sum().backward()
                else:
                    with torch.no_grad():
                        scan(**inputs)
            return call

        expected = naive_scan(**inputs)
        torch.testing.assert_close(ours_last(**inputs), expected[..., -1], rtol=1e-4, atol=1e-5)
        timings = {"last": median_ms(run(ours_last), repeats)}
        for name, scan in (("naive", naive_scan), ("precomputed", precomputed_scan),
                           ("ours", ours)):
            torch.testing.assert_close(scan(**inputs), expected, rtol=1e-4, atol=1e-5)
            timings[name] = median_ms(run(scan), repeats)
        print(f"{label:8s} rows={rows} E={d_inner} L={length:2d} {mode:17s} "
              f"naive {timings['naive']:7.3f} ms  precomputed {timings['precomputed']:7.3f} ms  "
              f"ours {timings['ours']:7.3f} ms  last {timings['last']:7.3f} ms  | ours vs naive "
              f"{timings['naive'] / timings['ours']:4.2f}x, vs precomputed "
              f"{timings['precomputed'] / timings['ours']:4.2f}x; last vs naive "
              f"{timings['naive'] / timings['last']:4.2f}x")


def bench_block(d_model: int, rows: int, length: int, repeats: int) -> None:
    """MambaBlock on (rows, length, d_model) tokens: every output then the last, or the last."""
    torch.manual_seed(0)
    block = MambaBlock(d_model)
    x = torch.randn(rows, length, d_model, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        torch.testing.assert_close(block(x, last_only=True), block(x)[:, -1], rtol=1e-4,
                                   atol=1e-5)
        full = median_ms(lambda: block(x)[:, -1], repeats)
        last = median_ms(lambda: block(x, last_only=True), repeats)
    print(f"MambaBlock(d_model={d_model}) rows={rows} L={length} forward, no grad: "
          f"forward(x)[:, -1] {full:7.3f} ms  last_only {last:7.3f} ms  ratio {full / last:4.2f}x")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30, help="timed calls per measurement")
    parser.add_argument("--batch", type=int, default=8, help="batch size (rows = 18 x batch)")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch CPU threads (default 1: see the module docstring)")
    args = parser.parse_args()
    if args.repeats < 1 or args.batch < 1:
        parser.error("--repeats and --batch must be >= 1")
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, "
          f"median of {args.repeats}, fp32, CPU")
    rows = 18 * args.batch
    bench_shape("SMM", rows, 2 * 128, 2, args.repeats)
    bench_shape("horizon", rows, 2 * 128, 12, args.repeats)
    for d_model in (64, 256):
        for batch in (1, args.batch):
            for length in (2, 5):  # SMM with 1 and 4 history frames
                bench_block(d_model, 18 * batch, length, args.repeats)
    for d_model in (128, 256):
        count = sum(p.numel() for p in MambaBlock(d_model).parameters())
        print(f"MambaBlock(d_model={d_model}) parameters: {count}")


if __name__ == "__main__":
    main()
