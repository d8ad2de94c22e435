"""NAVSIM's training with the camera agent's memory carried across a log's frames.

``python -m stabledrive.navsim.train [--segment-length N] HYDRA_OVERRIDE...`` (or
``stabledrive navsim train``) takes ``run_training.py``'s command line and does what
``run_training.py`` does, with NAVSIM's own pieces: Hydra composes NAVSIM's
``config/training/default_training`` (``hydra.main``, so the run folder, logging and
``hydra.searchpath`` behave as there), then ``pl.seed_everything(seed)``, the agent
(``instantiate(cfg.agent)``), ``AgentLightningModule``, ``CacheOnlyDataset``s of ``train_logs``
and ``val_logs``, and ``pl.Trainer(**trainer.params, callbacks=agent's)``. One thing differs:
the training DataLoader walks the logs in stream order (`stream_order`: each of the
``dataloader.params.batch_size`` rows of a rank plays one segment of one log sample by sample,
the segments permuted per epoch by ``seed`` and dealt out per DDP rank), so the camera agent's
forward carries each row's memory and head instances from sample to sample
(`streaming`). Validation is NAVSIM's DataLoader unchanged (the rebuild from the history
frames, as at test time).

Needs: ``use_cache_without_dataset=true`` (the order reads each sample's identity from the cache:
run NAVSIM's ``run_dataset_caching.py`` first with the same agent) and a split cut one cycle
apart (``train_test_split.scene_filter.frame_interval=1``, as navtrain). The Trainer gets
``use_distributed_sampler=False`` (the stream sampler shares the samples out per rank itself;
each rank then validates the whole validation split). Runs in NAVSIM's environment (Python 3.9):
NAVSIM, Hydra and Lightning are imported when `main` runs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Optional, Sequence

from stabledrive.navsim.agent import INSTALL_HINT
from stabledrive.navsim.stream_order import (DEFAULT_SEGMENT_LENGTH, StreamBatchSampler,
                                             StreamDataset, cached_identities, stream_segments)

#: NAVSIM's training config (``run_training.py``'s ``CONFIG_PATH`` / ``CONFIG_NAME``).
CONFIG_NAME = "default_training"


def training_config_folder() -> Path:
    """The folder of NAVSIM's training config (``navsim/planning/script/config/training``)."""
    import navsim.planning.script as script

    return Path(script.__file__).resolve().parent / "config" / "training"


def stream_dataloader(dataset: Any, cache_path: str, params: Any, segment_length: int,
                      seed: int, rank: Optional[int] = None, world_size: Optional[int] = None
                      ) -> Any:
    """The training DataLoader in stream order over a ``CacheOnlyDataset``.

    Args:
        dataset: NAVSIM's ``CacheOnlyDataset`` (its ``tokens``).
        cache_path: its cache folder (the identities are read there).
        params: ``dataloader.params`` (``batch_size`` = rows per rank; the rest as NAVSIM's).
        segment_length: samples per segment at most.
        seed: the per-epoch segment permutation's seed.
        rank, world_size: the DDP rank; None: the process's ``torch.distributed`` rank when
            the loader is first iterated (`stream_order.StreamBatchSampler`).
    """
    from torch.utils.data import DataLoader

    identities = cached_identities(cache_path, dataset.tokens)
    settings = dict(params)
    batch_size = int(settings.pop("batch_size"))
    sampler = StreamBatchSampler(stream_segments(identities, segment_length), batch_size,
                                 rank=rank, world_size=world_size, seed=seed)
    return DataLoader(StreamDataset(dataset, identities), batch_sampler=sampler, **settings)


def run(cfg: Any, segment_length: int) -> None:
    """``run_training.py``'s ``main`` with the stream-ordered training DataLoader (module
    docstring), on a composed NAVSIM training config ``cfg``.

    Raises:
        ValueError: ``use_cache_without_dataset`` is false or there is no ``cache_path``.
    """
    if not cfg.use_cache_without_dataset or cfg.cache_path is None:
        raise ValueError("use_cache_without_dataset=true and a cache_path are needed: the "
                         "stream order reads each sample's log and time from NAVSIM's feature "
                         "cache (run run_dataset_caching.py with this agent first)")
    import pytorch_lightning as pl
    from hydra.utils import instantiate
    from navsim.planning.training.agent_lightning_module import AgentLightningModule
    from navsim.planning.training.dataset import CacheOnlyDataset
    from omegaconf import OmegaConf
    from torch.utils.data import DataLoader

    pl.seed_everything(cfg.seed, workers=True)
    agent = instantiate(cfg.agent)
    module = AgentLightningModule(agent=agent)
    datasets = [CacheOnlyDataset(cache_path=cfg.cache_path,
                                 feature_builders=agent.get_feature_builders(),
                                 target_builders=agent.get_target_builders(), log_names=logs)
                for logs in (cfg.train_logs, cfg.val_logs)]
    trainer = pl.Trainer(**cfg.trainer.params, callbacks=agent.get_training_callbacks(),
                         use_distributed_sampler=False)
    params = OmegaConf.to_container(cfg.dataloader.params, resolve=True)
    train_loader = stream_dataloader(datasets[0], cfg.cache_path, params, segment_length,
                                     int(cfg.seed))
    print(f"navsim train: {len(datasets[0])} training samples in "
          f"{len(train_loader.batch_sampler.segments)} stream segments, {len(datasets[1])} "
          "validation samples", flush=True)
    val_loader = DataLoader(datasets[1], **cfg.dataloader.params, shuffle=False)
    trainer.fit(model=module, train_dataloaders=train_loader, val_dataloaders=val_loader)


def main(argv: Optional[Sequence[str]] = None) -> None:
    """The command line (module docstring): our options, then Hydra's overrides.

    Raises:
        ImportError: NAVSIM, Hydra or pytorch_lightning do not import (naming what to install).
    """
    parser = argparse.ArgumentParser(prog="stabledrive.navsim.train", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--segment-length", type=int, default=DEFAULT_SEGMENT_LENGTH,
                        help="samples per stream segment at most (default "
                             f"{DEFAULT_SEGMENT_LENGTH}: 20 s)")
    args, overrides = parser.parse_known_args(list(sys.argv[1:] if argv is None else argv))
    try:
        import hydra
        import navsim.planning.script  # noqa: F401  (the training config's package)
        import pytorch_lightning  # noqa: F401
    except ImportError as error:
        raise ImportError(f"stabledrive navsim train runs in NAVSIM's environment (NAVSIM, "
                          f"Hydra, pytorch_lightning): {INSTALL_HINT} (import failed: "
                          f"{error})") from None

    def hydra_main(cfg: Any) -> None:
        run(cfg, args.segment_length)

    sys.argv = [sys.argv[0], *overrides]  # hydra.main reads its overrides there
    hydra.main(config_path=str(training_config_folder()), config_name=CONFIG_NAME,
               version_base=None)(hydra_main)()


if __name__ == "__main__":
    main()
