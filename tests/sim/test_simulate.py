"""`python -m lady.simulate` end to end on one synthetic route (config composed as the CLI does)."""

import csv
import json

import pytest
import torch
from hydra import compose, initialize_config_dir
from PIL import Image

from lady.simulate import CONF_DIR, simulate


def _cfg(*overrides: str):
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose("simulate", overrides=["sim.routes=1", "sim.gif_every=10", *overrides])


def test_expert_beats_stand_still_and_files_are_written(tmp_path):
    cfg = _cfg("sim.planners=[expert,stand_still]", "sim.blocked_s=5", "sim.families=[merging]")
    simulate(cfg, tmp_path)
    result = json.loads((tmp_path / "closed_loop.json").read_text())
    expert, still = result["results"]["expert"], result["results"]["stand_still"]
    assert set(expert) >= {
        "driving_score",
        "success_rate",
        "efficiency",
        "comfort",
        "abilities",
        "ability_mean",
    }
    assert set(expert["abilities"]) == {
        "merging",
        "overtaking",
        "emergency_brake",
        "give_way",
        "traffic_signs",
    }
    assert result["routes"] == [{"index": 0, "seed": 1000, "families": ["merging"]}]
    assert still["route_completion"] < 5.0 and still["success_rate"] == 0.0  # it brakes from its start speed
    assert expert["driving_score"] > 50.0 > still["driving_score"]
    assert still["efficiency"] is None or still["efficiency"] < 15.0
    rows = list(csv.DictReader((tmp_path / "closed_loop_routes.csv").open()))
    from lady.sim.closed_loop import ROUTE_COLUMNS

    assert list(rows[0]) == list(ROUTE_COLUMNS)
    assert [r["planner"] for r in rows] == ["expert", "stand_still"]
    assert "| expert |" in (tmp_path / "closed_loop.md").read_text()
    gif = Image.open(tmp_path / "closed_loop_expert.gif")
    assert gif.n_frames > 5


def _random_checkpoint(tmp_path):
    """A checkpoint of a randomly initialised tiny LADY, as load_planner reads it."""
    from lady.model import build_lady

    torch.manual_seed(0)
    net = build_lady("tiny")
    ckpt = tmp_path / "last.ckpt"
    torch.save(
        {
            "lady_model_config": {"_target_": "lady.model.build_lady", "size": "tiny"},
            "state_dict": {f"net.{k}": v for k, v in net.state_dict().items()},
        },
        ckpt,
    )
    return ckpt


def test_lady_checkpoint_in_two_history_modes(tmp_path):
    ckpt = _random_checkpoint(tmp_path)
    # A 1 s time budget: two plans per mode, enough to run every piece of the loop.
    cfg = _cfg(f"ckpt_path={ckpt}", "sim.frames=[1,inf]", "sim.min_route_speed=1e6", "sim.extra_time_s=1.0",
               "sim.gif=false")  # fmt: skip
    simulate(cfg, tmp_path)
    result = json.loads((tmp_path / "closed_loop.json").read_text())
    assert set(result["results"]) == {"lady/frames=1", "lady/frames=inf"}
    assert result["profile"] == "tiny" and result["train_frames"] == 4
    for summary in result["results"].values():
        assert summary["outputs_finite"] is True
        assert summary["routes"] == 1


def test_select_overrides_the_checkpoints_ranking(tmp_path):
    from lady.simulate import build_planners

    ckpt = _random_checkpoint(tmp_path)
    _, model = build_planners(_cfg(f"ckpt_path={ckpt}", "sim.frames=[1]"))
    assert model.select == "score"  # the checkpoint's
    _, model = build_planners(_cfg(f"ckpt_path={ckpt}", "sim.frames=[1]", "sim.select=confidence"))
    assert model.select == "confidence"
    with pytest.raises(ValueError, match="sim.select='best'"):
        simulate(_cfg(f"ckpt_path={ckpt}", "sim.select=best"), tmp_path)


def test_bad_planner_name_and_missing_checkpoint_raise(tmp_path):
    with pytest.raises(ValueError, match="unknown planners"):
        simulate(_cfg("sim.planners=[autopilot]"), tmp_path)
    with pytest.raises(ValueError, match="needs ckpt_path"):
        simulate(_cfg("planner=lady"), tmp_path)


def test_planners_are_built_from_the_closed_loop_block_of_their_config():
    from lady.sim.planners import ConstantVelocityPlanner, ExpertPlanner, StandStillPlanner
    from lady.simulate import build_planners, closed_loop_planners

    assert set(closed_loop_planners()) == {
        "lady",
        "expert",
        "expert_tracked",
        "constant_velocity",
        "stand_still",
    }
    cfg = _cfg("planner=expert", "sim.planners=[expert,expert_tracked,constant_velocity,stand_still]")
    planners, model = build_planners(cfg)
    assert model is None
    assert [type(p) for p in planners] == [
        ExpertPlanner,
        ExpertPlanner,
        ConstantVelocityPlanner,
        StandStillPlanner,
    ]
    assert [p.name for p in planners] == ["expert", "expert_tracked", "constant_velocity", "stand_still"]
    assert planners[0].drives_itself and not planners[1].drives_itself
    with pytest.raises(ValueError, match=r"unknown planners \['ego_mlp'\].*constant_velocity"):
        build_planners(_cfg("sim.planners=[ego_mlp]"))


def test_docs_list_the_route_csv_columns():
    import re
    from pathlib import Path

    from lady.sim.closed_loop import ROUTE_COLUMNS

    doc = (Path(__file__).resolve().parents[2] / "docs" / "simulation.md").read_text()
    row = next(line for line in doc.splitlines() if line.startswith("| `closed_loop_routes.csv`"))
    listed = re.search(r"columns `([^`]+)`", row).group(1).split(", ")
    assert listed == list(ROUTE_COLUMNS)
