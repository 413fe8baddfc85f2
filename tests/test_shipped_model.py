"""The shipped model under models/ is ours: regenerable with the committed code, config and seed."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CARD = REPO / "models" / "qnav-default.json"

pytestmark = pytest.mark.skipif(not CARD.is_file(), reason="no shipped model yet")


def test_card_records_what_the_brief_asks_for():
    card = json.loads(CARD.read_text())
    for key in ("config", "seed", "env_steps", "updates", "wall_time_s", "machine", "eval", "config_hash",
                "world_fingerprint", "updates_per_s", "time_to_95_static_success_s"):
        assert key in card, key
    for scenario in ("static", "noise", "moving_noise"):
        assert card["eval"][scenario]["episodes"] == 1000
    assert (REPO / "models" / "qnav-default.md").is_file()
    for f in ("qnav-default.pt", "qnav-default.onnx"):
        assert (REPO / "models" / f).stat().st_size < 5 * 2**20


def test_the_committed_config_and_world_still_produce_the_training_episodes():
    torch = pytest.importorskip("torch")  # noqa: F841
    from qnav.train.config import TrainConfig
    from qnav.train.dqn import world_fingerprint

    card = json.loads(CARD.read_text())
    committed = TrainConfig.load(REPO / "train" / "configs" / "fast.toml")
    assert committed.hash() == card["config_hash"], "train/configs/fast.toml changed since the model was trained"
    assert world_fingerprint(committed) == card["world_fingerprint"], "the world changed since the model was trained"
