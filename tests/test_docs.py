"""The docs say what the code does: docs/training.md's key table is TrainConfig's own, and every
recipe parses into a valid config."""

from __future__ import annotations

from pathlib import Path

import pytest

from agents.config import TrainConfig, load_recipe, markdown_table

ROOT = Path(__file__).resolve().parents[1]


def test_training_page_lists_every_key_as_the_config_says():
    page = (ROOT / "docs" / "training.md").read_text()
    assert markdown_table() in page, "docs/training.md's key table differs from agents.config.markdown_table()"


@pytest.mark.parametrize("recipe", sorted(p.name for p in (ROOT / "recipes").glob("*.yaml")))
def test_recipes_are_valid_configs(recipe):
    cfg = TrainConfig.from_dict(load_recipe(ROOT / "recipes" / recipe)).validate()
    assert cfg.time_limit is None  # recipes budget in steps, reproducible on any machine
