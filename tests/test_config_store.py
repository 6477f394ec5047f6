"""Protocol and device options are put in Hydra's ConfigStore as files, built on use."""

from __future__ import annotations

from pathlib import Path

import pytest
from hydra.core.config_store import ConfigStore
from omegaconf import OmegaConf

from hilo_protocol.config import load


def test_an_option_is_built_from_its_file_once_and_each_load_is_a_copy(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    file = tmp_path / "walk.yaml"
    file.write_text("name: walk\ndays: 2\noptimisation: {bouts: 3}\n")
    built = []
    real = load.group_node
    monkeypatch.setattr(load, "group_node", lambda g, f: built.append(f) or real(g, f))
    load.store_group_file("test_lazy_group", "walk", file)
    assert built == []  # nothing read until a run composes it
    store = ConfigStore.instance()
    first = store.load("test_lazy_group/walk.yaml")
    second = store.load("test_lazy_group/walk.yaml")
    assert built == [file]
    assert OmegaConf.to_container(first.node) == {"name": "walk", "days": 2,
                                                   "optimisation": {"bouts": 3}}
    first.node.days = 5  # a composition's changes stay in its copy
    assert second.node.days == 2 and store.load("test_lazy_group/walk.yaml").node.days == 2
    assert "walk.yaml" in store.list("test_lazy_group")


def test_the_shipped_options_are_all_listed() -> None:
    load.register_shipped_groups()
    store = ConfigStore.instance()
    assert {"paper.yaml", "quick.yaml"} <= set(store.list("protocol"))
    assert {"sim.yaml", "exo_h3.yaml"} <= set(store.list("device"))
    assert store.load("protocol/paper.yaml").node.name == "hilo-gait-training"
