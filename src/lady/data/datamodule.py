"""``DrivingDataModule``: a NAVSIM-format cache served as history windows or route chunks.

Logs are split into train / val / test (never tokens, so no log leaks across splits), either by
fractions with a seeded permutation of the sorted log names or by explicit lists. ``prepare_cache``
is called in ``prepare_data`` when the cache has no ``index.json`` (the synthetic world plugs in
here). Shuffling is seeded: the same ``seed`` gives the same batches.
Read throughput: ``python -m lady.bench.read`` (:mod:`lady.bench.read`).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, WeightedRandomSampler, default_collate

from lady.data.cache import builder_path
from lady.data.codes import CodedFrames, decode_batch
from lady.data.datasets import SkipCounter, TokenReader
from lady.data.errors import CacheError
from lady.data.index import CacheIndex, profile_from_meta, read_index, read_meta
from lady.data.routes import RouteChunkDataset
from lady.data.schema import INDEX_FILE, META_FILE, METRIC_BUILDER, Profile
from lady.data.splits import official_split, split_names
from lady.data.windows import HistoryWindowDataset
from lady.utils.progress import progress_bar

log = logging.getLogger(__name__)

__all__ = ["DrivingDataModule", "split_logs"]

SPLITS = ("train", "val", "test")


def split_logs(logs: Sequence[str], fractions: Sequence[float], seed: int) -> dict[str, list[str]]:
    """Assign whole logs to train / val / test by ``fractions`` (summing to 1) with a seeded permutation.

    val and test get ``round(f * n)`` logs (at least one when f > 0 and n >= 3); train keeps the rest.
    """
    if len(fractions) != 3 or any(f < 0 for f in fractions) or abs(sum(fractions) - 1.0) > 1e-6:
        raise ValueError(
            f"split fractions must be 3 non-negative numbers summing to 1, got {list(fractions)}"
        )
    names = sorted(logs)
    perm = np.random.default_rng(seed).permutation(len(names))
    n = len(names)
    counts = [round(f * n) if f > 0 else 0 for f in fractions]
    for s in (1, 2):
        if fractions[s] > 0 and n >= 3:
            counts[s] = max(counts[s], 1)
    if n - counts[1] - counts[2] < 1:
        raise ValueError(f"{n} logs are too few for split fractions {list(fractions)}: train would be empty")
    shuffled = [names[i] for i in perm]
    val = sorted(shuffled[: counts[1]])
    test = sorted(shuffled[counts[1] : counts[1] + counts[2]])
    train = sorted(shuffled[counts[1] + counts[2] :])
    return {"train": train, "val": val, "test": test}


def _refuse_packed(cache_dir: Path) -> None:
    from lady.data.packed import PACKED_FILE

    if (cache_dir / PACKED_FILE).is_file():
        raise ValueError(
            f"{cache_dir} is a packed store ({PACKED_FILE}); "
            "read it with format='packed' (data.format=packed)"
        )


class _EpochDataLoader(DataLoader):
    """A DataLoader that tells its route dataset the epoch before each pass.

    Lightning sets the epoch only on samplers, which an IterableDataset has none of; the epoch is
    taken from ``epoch_fn`` (the trainer's epoch) or else counted, and reaches worker processes
    because they copy the dataset at the start of each pass.
    """

    def __init__(self, *args: Any, epoch_fn: Callable[[], int | None], **kwargs: Any):
        super().__init__(*args, **kwargs)
        self._epoch_fn = epoch_fn
        self._passes = 0

    def __iter__(self):
        epoch = self._epoch_fn()
        self.dataset.set_epoch(self._passes if epoch is None else epoch)
        self._passes += 1
        return super().__iter__()


class DrivingDataModule(L.LightningDataModule):
    """History windows (``mode="windows"``) or route chunks (``mode="routes"``) from ``cache_dir``.

    Batches follow Contract 3 (see ``lady.data.collate``). Args:
        history_frames: T of a window (windows mode).
        chunk_frames: L of a route chunk (routes mode); one route per batch row.
        split: (train, val, test) fractions of the logs; or an official NAVSIM split, a name
            (``navtrain``) or a stage -> name mapping (``lady.data.splits``), read from ``split_dir`` /
            ``log_split`` (default: the devkit on the path); ``test_split`` names the test stage's
            scene filter in place of ``split``'s (navtrain for training, navtest for test);
            ``train_logs`` / ``val_logs`` / ``test_logs``
            override fractions (a split not given explicitly is empty).
        scenarios: keep only samples (windows) or routes tagged with one of these.
        skip_bad_samples: skip unreadable tokens and count them (``num_skipped``) instead of raising.
        load_metric: read ``lady_metric.gz`` when the cache has it (batch key ``metric``).
        expected_profile: the resolution profile the model is built for; a cache at another one raises.
        prepare_cache: ``f(cache_dir)`` that writes the cache when ``index.json`` is missing.
        format: ``"gzip"`` reads NAVSIM's cache layout; ``"packed"`` reads the per-log shards that
            ``python -m lady.data.pack`` writes (same batches, bit for bit; much cheaper history windows).
            Packed window loaders yield the camera and LiDAR as 8-bit codes
            (:class:`~lady.data.codes.CodedFrames`), decoded by :meth:`on_after_batch_transfer` once
            the batch is on its device; code that iterates a loader itself calls
            :func:`lady.data.decode_batch`.
        turn_weight: the training sampler draws windows whose current frame's future bends by more than
            ``turn_min_m`` in 4 s (laterally, either side) this many times as often as the others, with
            replacement, the epoch keeping its length (:meth:`turn_weights`); 1 keeps the plain shuffle.
    """

    def __init__(
        self,
        cache_dir: str | os.PathLike,
        history_frames: int = 4,
        batch_size: int = 8,
        num_workers: int = 0,
        pin_memory: bool = False,
        seed: int = 0,
        mode: Literal["windows", "routes"] = "windows",
        chunk_frames: int = 8,
        split: Sequence[float] | str | Mapping[str, str] = (0.8, 0.1, 0.1),
        test_split: str | None = None,
        split_dir: str | os.PathLike | None = None,
        log_split: str | os.PathLike | None = None,
        train_logs: Sequence[str] | None = None,
        val_logs: Sequence[str] | None = None,
        test_logs: Sequence[str] | None = None,
        scenarios: Sequence[str] | None = None,
        skip_bad_samples: bool = False,
        load_metric: bool = True,
        expected_profile: str | None = None,
        prepare_cache: Callable[[Path], None] | None = None,
        val_batch_size: int | None = None,
        format: Literal["gzip", "packed"] = "gzip",
        turn_weight: float = 1.0,
        turn_min_m: float = 2.0,
    ):
        super().__init__()
        if mode not in ("windows", "routes"):
            raise ValueError(f"mode must be 'windows' or 'routes', got {mode!r}")
        if not turn_weight > 0:
            raise ValueError(f"data.turn_weight={turn_weight}: expected a weight > 0 (1: no reweighting)")
        if turn_weight != 1.0 and mode != "windows":
            raise ValueError(
                f"data.turn_weight={turn_weight} reweights history windows; route chunks (mode={mode!r}) "
                "are drawn whole"
            )
        self.turn_weight, self.turn_min_m = float(turn_weight), float(turn_min_m)
        if format not in ("gzip", "packed"):
            raise ValueError(f"format must be 'gzip' or 'packed', got {format!r}")
        self.format = format
        self.cache_dir = Path(cache_dir)
        self.history_frames = history_frames
        self.batch_size = batch_size
        self.val_batch_size = val_batch_size or batch_size
        self.num_workers = num_workers
        self.pin_memory = pin_memory
        self.seed = seed
        self.mode = mode
        self.chunk_frames = chunk_frames
        if isinstance(split, str):
            self.split: tuple[float, ...] | str | dict[str, str] = split
        else:
            self.split = dict(split) if isinstance(split, Mapping) else tuple(split)
        if test_split is not None and not isinstance(self.split, (str, dict)):
            raise ValueError(
                f"data.test_split={test_split!r} names an official split for the test stage, but data.split "
                f"is the fractions {list(self.split)}; set data.test_split=null or name an official split"
            )
        self.test_split = test_split
        self.split_dir, self.log_split = split_dir, log_split
        self.split_tokens: dict[str, frozenset[str]] = {}
        self.split_missing: dict[str, int] = {}
        self.explicit_logs = {"train": train_logs, "val": val_logs, "test": test_logs}
        self.scenarios = None if scenarios is None else list(scenarios)
        self.skip_bad_samples = skip_bad_samples
        self.load_metric = load_metric
        self.expected_profile = expected_profile
        self.prepare_cache = prepare_cache
        self.index: CacheIndex | None = None
        self.profile: Profile | None = None
        self.reader: TokenReader | None = None
        self.split_logs: dict[str, list[str]] = {}
        self.datasets: dict[str, Any] = {}
        self._turn_weights: torch.Tensor | None = None  # of the train windows, per setup (turn_weights)

    # ------------------------------------------------------------------ Lightning hooks

    def prepare_data(self) -> None:
        # a packed store is complete once packed.json exists (written after index.json)
        done = INDEX_FILE if self.format == "gzip" else "packed.json"
        if not (self.cache_dir / done).is_file() and self.prepare_cache is not None:
            self.prepare_cache(self.cache_dir)

    def setup(self, stage: str | None = None) -> None:
        if self.index is not None:
            return
        meta = read_meta(self.cache_dir)
        self.profile = profile_from_meta(meta, self.expected_profile, path=self.cache_dir / META_FILE)
        # neighbouring windows share T - 1 frames: an LRU of 2T decoded frames serves in-order reads
        cache_frames = 2 * self.history_frames if self.mode == "windows" else 0
        if self.format == "packed":
            from lady.data.packed import open_packed

            self.index, self.reader = open_packed(self.cache_dir, self.profile, load_metric=self.load_metric)
        else:
            _refuse_packed(self.cache_dir)
            self.index = read_index(self.cache_dir, skip_missing=self.skip_bad_samples)
            has_metric = False
            if self.load_metric:
                first = next(iter(self.index.logs.items()))
                has_metric = builder_path(
                    self.cache_dir, first[0], first[1].tokens[0], METRIC_BUILDER
                ).is_file()
            self.reader = TokenReader(
                self.cache_dir, self.profile, has_metric=has_metric, frame_cache=cache_frames
            )
        self.split_logs = self._split(sorted(self.index.logs))
        for s in SPLITS:
            self.datasets[s] = self._dataset(s)
        self._turn_weights = None

    def _split(self, logs: list[str]) -> dict[str, list[str]]:
        if isinstance(self.split, (str, dict)):
            names = split_names(self.split)
            if self.test_split is not None:
                names["test"] = self.test_split
            official = official_split(names, self.index, self.split_dir, self.log_split)
            for line in official.report():
                log.warning(line)
            self.split_tokens, self.split_missing = official.tokens, official.missing
            return official.logs
        if all(v is None for v in self.explicit_logs.values()):
            return split_logs(logs, self.split, self.seed)
        out = {s: sorted(v or []) for s, v in self.explicit_logs.items()}
        known = set(logs)
        for s, v in out.items():
            unknown = [lg for lg in v if lg not in known]
            if unknown:
                raise ValueError(f"{s}_logs names logs not in {self.cache_dir / INDEX_FILE}: {unknown[:5]}")
        for a, b in (("train", "val"), ("train", "test"), ("val", "test")):
            both = set(out[a]) & set(out[b])
            if both:
                raise ValueError(
                    f"logs {sorted(both)[:5]} are in both {a}_logs and {b}_logs; a log is in one split"
                )
        return out

    def _dataset(self, split: str) -> Any:
        logs = self.split_logs[split]
        if self.mode == "windows":
            if self.format == "packed":
                from lady.data.packed import PackedWindowDataset

                window_dataset = PackedWindowDataset
            else:
                window_dataset = HistoryWindowDataset
            return window_dataset(
                self.reader,
                self.index,
                logs,
                self.history_frames,
                scenarios=self.scenarios,
                skip_bad_samples=self.skip_bad_samples,
                tokens=self.split_tokens.get(split),
            )
        return RouteChunkDataset(
            self.reader,
            self.index,
            logs,
            self.batch_size if split == "train" else self.val_batch_size,
            self.chunk_frames,
            shuffle=split == "train",
            seed=self.seed,
            scenarios=self.scenarios,
            skip_bad_samples=self.skip_bad_samples,
        )

    def _loader(self, split: str) -> DataLoader:
        if not self.datasets:
            self.setup()
        ds = self.datasets[split]
        if split == "train" and len(ds) == 0:
            raise ValueError(
                f"the train split of {self.cache_dir} is empty (logs {self.split_logs['train'][:5]}, "
                f"scenarios {self.scenarios}); widen the split or the scenario filter"
            )
        # workers are not persistent: each pass re-copies the dataset, which carries the route epoch
        common = dict(num_workers=self.num_workers, pin_memory=self.pin_memory, persistent_workers=False)
        if self.mode == "routes":
            if split != "train":
                return DataLoader(ds, batch_size=None, **common)
            return _EpochDataLoader(ds, batch_size=None, epoch_fn=self._trainer_epoch, **common)
        train = split == "train"
        generator = torch.Generator().manual_seed(self.seed) if train else None
        sampler = None
        if train and self.turn_weight != 1.0:
            weights = self.turn_weights()
            sampler = WeightedRandomSampler(weights, len(ds), replacement=True, generator=generator)
        return DataLoader(
            ds,
            batch_size=self.batch_size if train else self.val_batch_size,
            shuffle=train and sampler is None,
            sampler=sampler,
            drop_last=train and len(ds) >= self.batch_size,
            collate_fn=getattr(ds, "collate_fn", default_collate),
            generator=generator if sampler is None else None,
            **common,
        )

    def turn_weights(self, progress: bool = True) -> torch.Tensor:
        """The sampling weight of every train window (``data.turn_weight``): ``turn_weight`` where the
        current frame's future bends, i.e. its 4 s end point lies more than ``turn_min_m`` to either side
        (turns at junctions, curves, lane changes: a few per cent of the synthetic world's frames, which a
        planner otherwise learns to drive straight through), else 1 (also for an unreadable token that
        ``skip_bad_samples`` lets through). Read once per ``setup``."""
        if self._turn_weights is None:
            ds = self.datasets["train"]
            pairs = [(lg, self.index.logs[lg].tokens[i]) for lg, i, _ in ds.samples]
            futures = self._trajectories(pairs, "turn weights", progress)
            lateral = [0.0 if t is None else float(t[-1, 1]) for t in futures]
            bends = torch.tensor(lateral, dtype=torch.double).abs() > self.turn_min_m
            self._turn_weights = torch.where(bends, self.turn_weight, 1.0).double()
            log.info(
                f"turn_weight {self.turn_weight:g}: {int(bends.sum())} of {len(ds)} train windows bend by > "
                f"{self.turn_min_m:g} m in 4 s ({100 * float(bends.double().mean()) if len(ds) else 0:.1f} %)"
            )
        return self._turn_weights

    def _trainer_epoch(self) -> int | None:
        trainer = getattr(self, "trainer", None)
        return None if trainer is None else int(trainer.current_epoch)

    def train_dataloader(self) -> DataLoader:
        return self._loader("train")

    def val_dataloader(self) -> DataLoader:
        return self._loader("val")

    def test_dataloader(self) -> DataLoader:
        return self._loader("test")

    def predict_dataloader(self) -> DataLoader:
        return self._loader("test")

    def on_after_batch_transfer(self, batch: Any, dataloader_idx: int) -> Any:
        """Decode a packed batch's 8-bit camera / LiDAR codes on the batch's device (``lady.data.codes``):
        the model sees the gzip path's batch, bit for bit. A gzip batch passes unchanged."""
        if not (isinstance(batch, dict) and any(isinstance(v, CodedFrames) for v in batch.values())):
            return batch
        batch = decode_batch(batch)
        trainer = getattr(self, "trainer", None)
        if trainer is not None:
            # "true" precisions (16-true, bf16-true, 64-true) cast a batch's float tensors before the
            # transfer, when these were codes: cast them as the gzip batch's were (idempotent elsewhere)
            batch = trainer.precision_plugin.convert_input(batch)
        return batch

    # ------------------------------------------------------------------ extras

    @property
    def num_skipped(self) -> int:
        """Bad samples skipped in this process (worker processes count their own and log warnings)."""
        return sum(ds.skipped.count for ds in self.datasets.values())

    def train_trajectories(self, progress: bool = True) -> torch.Tensor:
        """The (N, 8, 3) float32 future trajectories of every train-split token (for K-means anchors)."""
        if not self.datasets:
            self.setup()
        pairs = [(lg, tok) for lg in self.split_logs["train"] for tok in self.index.logs[lg].tokens]
        out = [t for t in self._trajectories(pairs, "read trajectories", progress) if t is not None]
        if not out:
            raise ValueError(f"the train split of {self.cache_dir} holds no readable token")
        return torch.stack(out)  # (N, 8, 3)

    def _trajectories(
        self, pairs: Sequence[tuple[str, str]], desc: str, progress: bool
    ) -> list[torch.Tensor | None]:
        """The (8, 3) future trajectory of each (log, token); None for an unreadable token when
        ``skip_bad_samples`` (counted and warned), else its :class:`CacheError` propagates."""
        skipped = SkipCounter()
        out: list[torch.Tensor | None] = []
        for lg, tok in progress_bar(pairs, desc=desc, unit="tok", enabled=progress):
            try:
                out.append(self.reader.targets(lg, tok)["trajectory"])
            except CacheError as e:
                if not self.skip_bad_samples:
                    raise
                skipped.add(e)
                out.append(None)
        return out
