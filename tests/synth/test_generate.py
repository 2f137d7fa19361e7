"""The synthetic cache: schema, determinism, resumption, scenario families."""

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from lady.data import cache
from lady.data.checks import check_builder
from lady.data.random_cache import random_token
from lady.data.schema import METRIC_BUILDER, REQUIRED_BUILDERS, SCENARIO_FAMILIES, get_profile
from lady.synth.__main__ import parse
from lady.synth.generate import LOG_MANIFEST, WORLD_VERSION, generate

BUILDERS = REQUIRED_BUILDERS + (METRIC_BUILDER,)


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _loaded(root: Path) -> dict[str, object]:
    """Every file of a cache as read back: builder files as their loaded tensors (torch's pickle keys a
    storage by its memory address, so their bytes differ between processes), other files as bytes."""
    out: dict[str, object] = {}
    for p in sorted(root.rglob("*")):
        if p.is_file():
            rel = str(p.relative_to(root))
            out[rel] = cache.read_builder(p) if p.suffix == ".gz" else p.read_bytes()
    return out


def _same(a: dict[str, object], b: dict[str, object]) -> bool:
    if a.keys() != b.keys():
        return False
    for k in a:
        x, y = a[k], b[k]
        if isinstance(x, dict):
            if x.keys() != y.keys() or not all(
                x[n].dtype == y[n].dtype and torch.equal(x[n], y[n]) for n in x
            ):
                return False
        elif x != y:
            return False
    return True


def _tensor_digest(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.gz")):
        h.update(str(p.relative_to(root)).encode())
        data = cache.read_builder(p)
        for k in sorted(data):
            v = data[k].contiguous()
            h.update(f"{k}{v.dtype}{tuple(v.shape)}".encode())
            h.update(v.numpy().tobytes())
    return h.hexdigest()


# sha256 of the loaded tensors of the ``small_cache`` fixture, per WORLD_VERSION (recorded when builder
# files were still written by a byte-stable pickler, before they went through cache.write_token). A change
# of what a seed writes must bump WORLD_VERSION and record the new digest here.
# The bytes are not the same on every machine (two CPUs here wrote the world-5 cache with different
# float rounding somewhere in the world or the renderer), so every digest seen is listed, and a cache
# whose digest is none of them must still match SMALL_CACHE_STATS: per key, the sum and the absolute sum
# of its loaded tensors to 1e-4 relative (another seed or world changes them by far more).
SMALL_CACHE_DIGEST = {
    3: {"6a51fcf97a6f543c9ee9464f2904bc592cbcf1c5d91090272990474ed8863a9c"},
    4: {"9a11a017415f9271d872f4de12fce30d0355472af4dd8e247fc929889f725324"},
    # 5 adds the metric record's version-3 layers; without them the tensors hash to 4's first digest
    5: {
        "46116468fe1a6c3926a7415923e9897b9a74235e9d161861e9ee6b31984f3f9d",
        "834a6e0797883a0d9ef9fbc8fc1aed9f644941f81d260bed56ddf9b59e01b178",
    },
}
SMALL_CACHE_STATS = {
    5: {
        "agent_labels": (41, 41),
        "agent_states": (534.7005624, 1281.40622),
        "bev_semantic_map": (28422, 28422),
        "camera_feature": (803149.2776, 803149.2776),
        "centerline": (102385.1662, 118294.7245),
        "drivable_area": (197176, 197176),
        "drivable_origin_res": (-1778, 1806),
        "ego_dynamics": (207.2829078, 207.5930407),
        "expert_progress": (826.8906841, 826.8906841),
        "junctions": (596.5274849, 596.5274849),
        "junctions_valid": (8, 8),
        "lidar_feature": (249.8000012, 249.8000012),
        "light_red": (0, 0),
        "light_zones": (435.9832726, 435.9832726),
        "objects": (385546.6822, 569579.6063),
        "objects_type": (28, 28),
        "objects_valid": (8281, 8281),
        "past_ego": (-748.6982066, 1061.944294),
        "past_ego_valid": (210, 210),
        "route_band": (28, 126),
        "status_feature": (235.2829078, 235.5930407),
        "trajectory": (3716.055342, 3716.055342),
    },
}


def _tensor_stats(root: Path) -> dict[str, tuple[float, float]]:
    stats: dict[str, list[float]] = {}
    for p in sorted(root.rglob("*.gz")):
        for k, v in cache.read_builder(p).items():
            s = stats.setdefault(k, [0.0, 0.0])
            s[0] += float(v.double().sum())
            s[1] += float(v.double().abs().sum())
    return {k: (a, b) for k, (a, b) in stats.items()}


@pytest.fixture(scope="module")
def small_cache(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth")
    generate(out, logs=7, profile="tiny", seed=3, frames_per_log=4, progress=False)
    return out


def test_cache_follows_the_schema(small_cache):
    index = json.loads((small_cache / "index.json").read_text())
    meta = json.loads((small_cache / "meta.json").read_text())
    assert meta["profile"] == "tiny" and meta["camera_hw"] == [64, 256]
    assert meta["generator"] == "lady.synth" and meta["world_version"] == WORLD_VERSION
    prof = get_profile("tiny")
    assert len(index["logs"]) == 7
    for log, entry in index["logs"].items():
        assert len(entry["tokens"]) == 4 == len(entry["scenario"])
        assert np.all(np.diff(entry["timestamps_us"]) == 500_000)
        for tok in entry["tokens"]:
            for b in BUILDERS:
                data = cache.read_builder(cache.builder_path(small_cache, log, tok, b))
                check_builder(data, b, prof)
            feat = cache.read_builder(cache.builder_path(small_cache, log, tok, "transfuser_feature"))
            assert float(feat["camera_feature"].min()) >= 0.0 and float(feat["camera_feature"].max()) <= 1.0
            assert float(feat["status_feature"][:4].sum()) == 1.0
            tgt = cache.read_builder(cache.builder_path(small_cache, log, tok, "transfuser_target"))
            traj = tgt["trajectory"].numpy()
            # DiffusionDrive's normalisation range, and no driving backwards
            assert (traj[:, 0] > -1.2).all() and (traj[:, 0] < 55.7).all() and (np.abs(traj[:, 1]) < 20).all()
            assert set(np.unique(tgt["bev_semantic_map"].numpy())) <= set(range(7))


def test_navsim_profile_has_navsim_shapes(tmp_path):
    generate(tmp_path, logs=1, profile="navsim", seed=0, frames_per_log=1, progress=False)
    index = json.loads((tmp_path / "index.json").read_text())
    ((log, entry),) = index["logs"].items()
    prof = get_profile("navsim")
    data = {b: cache.read_builder(cache.builder_path(tmp_path, log, entry["tokens"][0], b)) for b in BUILDERS}
    for b in BUILDERS:
        check_builder(data[b], b, prof)
    assert tuple(data["transfuser_feature"]["camera_feature"].shape) == (3, 256, 1024)
    assert tuple(data["transfuser_target"]["bev_semantic_map"].shape) == (128, 256)
    assert json.loads((tmp_path / "meta.json").read_text())["lidar_pixels_per_meter"] == 4.0


def test_every_family_appears(small_cache):
    index = json.loads((small_cache / "index.json").read_text())
    tags = [t for e in index["logs"].values() for t in e["scenario"]]
    assert set(tags) == set(SCENARIO_FAMILIES)


def test_same_seed_same_tensors(small_cache, tmp_path):
    generate(tmp_path, logs=7, profile="tiny", seed=3, frames_per_log=4, progress=False, workers=2)
    assert _same(_loaded(tmp_path), _loaded(small_cache))


def test_loaded_tensors_match_the_recorded_digest(small_cache):
    if _tensor_digest(small_cache) in SMALL_CACHE_DIGEST[WORLD_VERSION]:
        return
    got, want = _tensor_stats(small_cache), SMALL_CACHE_STATS[WORLD_VERSION]
    assert sorted(got) == sorted(want)
    for k, (total, abs_total) in want.items():
        assert got[k][0] == pytest.approx(total, rel=1e-4, abs=1e-6), k
        assert got[k][1] == pytest.approx(abs_total, rel=1e-4, abs=1e-6), k


def test_other_seed_other_data(tmp_path):
    generate(tmp_path / "a", logs=1, profile="tiny", seed=1, frames_per_log=2, progress=False, metric=False)
    generate(tmp_path / "b", logs=1, profile="tiny", seed=2, frames_per_log=2, progress=False, metric=False)
    assert _files(tmp_path / "a") != _files(tmp_path / "b")


def test_resume_skips_done_logs_and_redoes_partial_ones(tmp_path):
    generate(tmp_path, logs=2, profile="tiny", seed=5, frames_per_log=3, progress=False)
    before = _loaded(tmp_path)
    index = json.loads((tmp_path / "index.json").read_text())
    done_log, partial_log = sorted(index["logs"])
    # an interrupted run: one log lost its manifest and a token file, the index is gone
    (tmp_path / partial_log / LOG_MANIFEST).unlink()
    tok = index["logs"][partial_log]["tokens"][1]
    cache.builder_path(tmp_path, partial_log, tok, "transfuser_target").unlink()
    (tmp_path / "index.json").unlink()
    done_file = cache.builder_path(
        tmp_path, done_log, index["logs"][done_log]["tokens"][0], "transfuser_feature"
    )
    mtime = done_file.stat().st_mtime_ns
    generate(tmp_path, logs=2, profile="tiny", seed=5, frames_per_log=3, progress=False)
    assert done_file.stat().st_mtime_ns == mtime  # skipped, not rewritten
    assert _same(_loaded(tmp_path), before)


def test_cli_arguments():
    args = parse(["out=x", "logs=3", "profile=navsim", "workers=2"])
    assert args["out"] == "x" and args["logs"] == 3 and args["profile"] == "navsim" and args["metric"] is True
    with pytest.raises(SystemExit, match="frames_per_log"):
        parse(["out=x", "frame=3"])
    with pytest.raises(SystemExit, match="missing out"):
        parse(["logs=3"])
    with pytest.raises(ValueError, match="unknown resolution profile"):
        generate("unused", logs=1, profile="huge")


def test_write_token_without_fsync_writes_the_same_files(tmp_path):
    tok = random_token(get_profile("tiny"), torch.Generator().manual_seed(0))
    cache.write_token(tmp_path / "a", "log", "t0", tok)
    cache.write_token(tmp_path / "b", "log", "t0", tok, fsync=False)
    a, b = _files(tmp_path / "a"), _files(tmp_path / "b")
    assert a == b and len(a) == 2
    assert not list((tmp_path / "b").rglob("*.tmp"))


def test_route_manifest_records_the_goal(tmp_path):
    generate(tmp_path, logs=1, routes=1, frames_per_route=20, seed=2, metric=False, progress=False)
    mans = {p.parent.name: json.loads(p.read_text()) for p in tmp_path.glob(f"*/{LOG_MANIFEST}")}
    route = next(m for name, m in mans.items() if "route" in name)
    short = next(m for name, m in mans.items() if "route" not in name)
    assert route["route_length_m"] > 20 and route["completed_at_s"] <= 19 * 0.5
    assert "goal_s" not in short


def test_motion_targets_cover_the_agents_of_the_bev_map(small_cache):
    """lady.model.prediction.motion_targets paints the metric record's boxes on the BEV semantic grid: the
    pixels it marks are the map's agent pixels (static objects, vehicles, pedestrians: classes 4-6)."""
    from lady.model.prediction import motion_targets

    index = json.loads((small_cache / "index.json").read_text())
    prof = get_profile("tiny")
    inter = union = 0
    for log, entry in index["logs"].items():
        for tok in entry["tokens"]:
            tgt = cache.read_builder(cache.builder_path(small_cache, log, tok, "transfuser_target"))
            met = cache.read_builder(cache.builder_path(small_cache, log, tok, METRIC_BUILDER))
            metric = {k: met[k][None] for k in ("objects", "objects_valid")}
            _, occupied = motion_targets(metric, prof.bev_hw, prof.bev_pixel_size_m)
            agents = tgt["bev_semantic_map"].long() >= 4
            inter += int((occupied[0] & agents).sum())
            union += int((occupied[0] | agents).sum())
    assert union > 100 and inter / union > 0.95
