"""`distributed.global_mean_count`: count-normalised losses on two gloo ranks average to the
one-process loss and gradient of the global batch."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import torch

from stabledrive.training.distributed import DistributedContext, global_mean_count

# Each rank takes its share of 8 rows whose valid-element counts differ between the shares
# (rank 0: rows 0-3 with few valid steps, rank 1: rows 4-7 with many) and writes its loss and
# gradient; the one-process values of all 8 rows are computed in the test.
SCRIPT = '''
import sys
import torch
import torch.distributed as dist
from stabledrive.training.distributed import init_distributed
from stabledrive.training.losses import focal_loss, masked_l1
sys.path.insert(0, sys.argv[2])
from rows import rows_and_loss
context = init_distributed("cpu")
loss, weight = rows_and_loss(context, masked_l1, focal_loss, context.rank * 4, 4)
loss.backward()
dist.all_reduce(weight.grad)
torch.save({"loss": loss.detach(), "grad": weight.grad / context.world_size},
           sys.argv[1] + f"/rank{context.rank}.pt")
dist.destroy_process_group()
'''

ROWS = '''
import torch

def rows_and_loss(context, masked_l1, focal_loss, first, count):
    """masked_l1 + focal_loss of rows first..first+count of a fixed batch of 8, and the weight
    the loss depends on (its gradient is what DDP averages)."""
    generator = torch.Generator().manual_seed(0)
    prediction = torch.randn(8, 6, 2, generator=generator)
    target = torch.randn(8, 6, 2, generator=generator)
    logits = torch.randn(8, 5, generator=generator)
    positive = torch.randint(0, 5, (8,), generator=generator)
    steps = torch.tensor([1, 0, 2, 1, 6, 5, 6, 4])  # valid future steps per row
    mask = torch.arange(6)[None] < steps[:, None]
    weight = torch.ones((), requires_grad=True)
    rows = slice(first, first + count)
    loss = (masked_l1(weight * prediction[rows], target[rows], mask[rows], context)
            + focal_loss(weight * logits[rows], positive[rows], mask[rows].any(-1), 2.0, 0.25,
                         context))
    return loss, weight
'''


def test_two_ranks_average_to_the_global_batch_loss_and_gradient(tmp_path: Path) -> None:
    from stabledrive.training.losses import focal_loss, masked_l1

    (tmp_path / "rows.py").write_text(ROWS)
    (tmp_path / "script.py").write_text(SCRIPT)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
         str(tmp_path / "script.py"), str(tmp_path), str(tmp_path)],
        capture_output=True, text=True, env=env, timeout=120, check=False)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-4000:]
    ranks = [torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in range(2)]

    sys.path.insert(0, str(tmp_path))
    try:
        from rows import rows_and_loss
    finally:
        sys.path.remove(str(tmp_path))
    alone, weight = rows_and_loss(None, masked_l1, focal_loss, 0, 8)
    alone.backward()
    mean_loss = (ranks[0]["loss"] + ranks[1]["loss"]) / 2
    torch.testing.assert_close(mean_loss, alone.detach(), rtol=1e-6, atol=0.0)
    torch.testing.assert_close(ranks[0]["grad"], weight.grad, rtol=1e-6, atol=0.0)
    # The shares' own counts would not give it: their mean is far from the global loss.
    own = [rows_and_loss(None, masked_l1, focal_loss, first, 4)[0].item() for first in (0, 4)]
    assert abs((own[0] + own[1]) / 2 - alone.item()) > 1e-2 * alone.item()


def test_one_process_gets_its_own_count_unchanged() -> None:
    count = torch.tensor(7.0)
    assert torch.equal(global_mean_count(count, None), count)
    assert torch.equal(global_mean_count(count, DistributedContext()), count)
    assert torch.equal(global_mean_count(torch.tensor(0.0), None), torch.tensor(1.0))
