"""DrivingDataModule: split by log, exact batch shapes, seeded shuffling, explicit splits."""

from __future__ import annotations

import pytest
import torch

from lady.data.datamodule import DrivingDataModule, split_logs

LOGS = [f"log_{i:03d}" for i in range(20)]


def test_split_by_log_is_a_deterministic_partition() -> None:
    a = split_logs(LOGS, (0.7, 0.2, 0.1), seed=0)
    assert [len(a[s]) for s in ("train", "val", "test")] == [14, 4, 2]
    assert sorted(a["train"] + a["val"] + a["test"]) == LOGS
    assert a == split_logs(list(reversed(LOGS)), (0.7, 0.2, 0.1), seed=0)  # input order does not matter
    assert a != split_logs(LOGS, (0.7, 0.2, 0.1), seed=1)
    small = split_logs(LOGS[:3], (0.8, 0.1, 0.1), seed=0)
    assert [len(small[s]) for s in ("train", "val", "test")] == [1, 1, 1]
    with pytest.raises(ValueError, match="summing to 1"):
        split_logs(LOGS, (0.5, 0.1, 0.1), seed=0)
    with pytest.raises(ValueError, match="train would be empty"):
        split_logs(LOGS[:2], (0.2, 0.4, 0.4), seed=0)


def test_no_log_leaks_across_splits(fake_cache_ro) -> None:
    cache, _ = fake_cache_ro
    dm = DrivingDataModule(cache, history_frames=1, batch_size=1, split=(0.6, 0.2, 0.2), load_metric=False)
    dm.setup()
    seen = {s: {b["log"][0] for b in dm._loader(s)} for s in ("train", "val", "test")}
    for s in seen:
        assert seen[s] == set(dm.split_logs[s]) and seen[s]
    assert not (seen["train"] & seen["val"] or seen["train"] & seen["test"] or seen["val"] & seen["test"])


def test_window_batch_shapes_and_dtypes(fake_cache_ro) -> None:
    cache, _ = fake_cache_ro
    dm = DrivingDataModule(cache, history_frames=5, batch_size=3, split=(0.6, 0.2, 0.2))
    dm.setup()
    b = next(iter(dm.train_dataloader()))
    shapes = {k: (tuple(v.shape), v.dtype) for k, v in b.items() if isinstance(v, torch.Tensor)}
    assert shapes == {
        "camera": ((3, 5, 3, 64, 256), torch.float32),
        "lidar": ((3, 5, 1, 64, 64), torch.float32),
        "status": ((3, 5, 8), torch.float32),
        "valid": ((3, 5), torch.bool),
        "trajectory": ((3, 8, 3), torch.float32),
        "agent_states": ((3, 30, 5), torch.float32),
        "agent_labels": ((3, 30), torch.bool),
        "bev_semantic_map": ((3, 32, 64), torch.int64),
    }
    m = {k: (tuple(v.shape), v.dtype) for k, v in b["metric"].items()}
    assert m == {
        "drivable_area": ((3, 192, 192), torch.bool),
        "drivable_origin_res": ((3, 3), torch.float32),
        "centerline": ((3, 101, 3), torch.float32),
        "objects": ((3, 64, 50, 5), torch.float32),
        "objects_valid": ((3, 64, 50), torch.bool),
        "objects_type": ((3, 64), torch.int64),
        "expert_progress": ((3,), torch.float32),
        "ego_dynamics": ((3, 4), torch.float32),
        "route_band": ((3, 2), torch.float32),
        "junctions": ((3, 4, 4), torch.float32),
        "junctions_valid": ((3, 4), torch.bool),
        "light_zones": ((3, 4, 2), torch.float32),
        "light_red": ((3, 4, 41), torch.bool),
        "past_ego": ((3, 15, 7), torch.float32),
        "past_ego_valid": ((3, 15), torch.bool),
    }
    assert all(len(b[k]) == 3 and all(isinstance(x, str) for x in b[k]) for k in ("token", "log", "scenario"))
    dm = DrivingDataModule(cache, history_frames=2, batch_size=2, load_metric=False, split=(0.6, 0.2, 0.2))
    dm.setup()
    assert "metric" not in next(iter(dm.train_dataloader()))


def test_route_batch_shapes(fake_cache_ro) -> None:
    cache, _ = fake_cache_ro
    dm = DrivingDataModule(cache, mode="routes", batch_size=2, chunk_frames=3, split=(0.6, 0.2, 0.2))
    dm.setup()
    b = next(iter(dm.train_dataloader()))
    shapes = {k: tuple(v.shape) for k, v in b.items() if isinstance(v, torch.Tensor)}
    assert shapes == {
        "camera": (2, 3, 3, 64, 256),
        "lidar": (2, 3, 1, 64, 64),
        "status": (2, 3, 8),
        "trajectory": (2, 3, 8, 3),
        "agent_states": (2, 3, 30, 5),
        "agent_labels": (2, 3, 30),
        "bev_semantic_map": (2, 3, 32, 64),
        "frame_index": (2, 3),
        "valid": (2, 3),
        "first_chunk": (2,),
    }
    assert b["metric"]["centerline"].shape == (2, 3, 101, 3)
    assert len(b["log"]) == 2 and len(b["token"]) == 2 and all(len(t) == 3 for t in b["token"])


def test_shuffling_is_seeded(fake_cache_ro) -> None:
    cache, _ = fake_cache_ro

    def order(seed: int) -> tuple[list[list[str]], list[list[str]]]:
        dm = DrivingDataModule(
            cache, history_frames=1, batch_size=4, seed=seed, split=(1, 0, 0), load_metric=False
        )
        dm.setup()
        loader = dm.train_dataloader()
        # the first two batches of two epochs
        return tuple([b["token"] for b, _ in zip(loader, range(2))] for _epoch in range(2))

    e1, e2 = order(0)
    assert (e1, e2) == order(0) and e1 != order(1)[0]
    assert e1 != e2  # a new permutation each epoch


def test_explicit_logs_and_train_trajectories(fake_cache_ro) -> None:
    cache, logs = fake_cache_ro
    dm = DrivingDataModule(cache, train_logs=["log_001", "log_004"], val_logs=["log_000"])
    dm.setup()
    assert dm.split_logs == {"train": ["log_001", "log_004"], "val": ["log_000"], "test": []}
    traj = dm.train_trajectories(progress=False)
    assert traj.shape == (22, 8, 3) and traj.dtype == torch.float32
    with pytest.raises(ValueError, match="both train_logs and val_logs"):
        DrivingDataModule(cache, train_logs=["log_001"], val_logs=["log_001"]).setup()
    with pytest.raises(ValueError, match="log_999"):
        DrivingDataModule(cache, train_logs=["log_999"]).setup()
    dm = DrivingDataModule(cache, split=(1, 0, 0), scenarios=["give_way"])
    dm.setup()
    with pytest.raises(ValueError, match="train split .* is empty"):
        dm.train_dataloader()


@pytest.mark.parametrize("mode", ["windows", "routes"])
def test_feeds_a_lightning_trainer(fake_cache_ro, mode: str) -> None:
    import lightning as L

    cache, _ = fake_cache_ro

    class Probe(L.LightningModule):
        def __init__(self):
            super().__init__()
            self.w = torch.nn.Parameter(torch.zeros(1))
            self.seen: list[tuple[int, ...]] = []

        def training_step(self, batch, _):
            self.seen.append(tuple(batch["camera"].shape))
            valid = batch["valid"].float()  # (B, T) or (B, L)
            return (self.w * valid.mean()).sum()

        def configure_optimizers(self):
            return torch.optim.SGD(self.parameters(), lr=0.1)

    dm = DrivingDataModule(
        cache, mode=mode, history_frames=3, chunk_frames=3, batch_size=2, load_metric=False
    )
    probe = Probe()
    trainer = L.Trainer(
        fast_dev_run=2, accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False
    )
    trainer.fit(probe, datamodule=dm)
    assert probe.seen == [(2, 3, 3, 64, 256)] * 2


def test_turn_weight_draws_bending_windows_more_often(fake_cache_ro) -> None:
    cache, _ = fake_cache_ro

    def module(weight: float) -> DrivingDataModule:
        dm = DrivingDataModule(cache, history_frames=2, batch_size=4, split=(0.6, 0.2, 0.2),
                               load_metric=False, turn_weight=weight, turn_min_m=1.0)  # fmt: skip
        dm.setup()
        return dm

    plain = module(1.0)
    assert isinstance(plain.train_dataloader().sampler, torch.utils.data.RandomSampler)
    dm = module(20.0)
    ds = dm.datasets["train"]
    lateral = torch.tensor(
        [
            float(dm.reader.targets(lg, dm.index.logs[lg].tokens[i])["trajectory"][-1, 1])
            for lg, i, _ in ds.samples
        ]
    )
    bends = lateral.abs() > 1.0
    assert 0 < int(bends.sum()) < len(ds)  # the random cache has both kinds
    weights = dm.turn_weights(progress=False)
    assert torch.equal(weights, torch.where(bends, 20.0, 1.0).double())
    sampler = dm.train_dataloader().sampler
    assert isinstance(sampler, torch.utils.data.WeightedRandomSampler) and len(sampler) == len(ds)
    drawn = torch.cat([torch.tensor(list(iter(module(20.0).train_dataloader().sampler))) for _ in range(20)])
    assert bends[drawn].double().mean() > bends.double().mean() + 0.2
    # seeded: the same module draws the same windows
    assert list(iter(module(20.0).train_dataloader().sampler)) == list(
        iter(module(20.0).train_dataloader().sampler)
    )
    with pytest.raises(ValueError, match="data.turn_weight=0"):
        DrivingDataModule(cache, turn_weight=0)
    with pytest.raises(ValueError, match="route chunks"):
        DrivingDataModule(cache, mode="routes", turn_weight=2.0)
