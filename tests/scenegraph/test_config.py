"""GraphConfig: presets, validation with clear messages, stable hash."""

from __future__ import annotations

import dataclasses
import hashlib

import pytest
from scenegraph.config import GraphConfig


def test_presets() -> None:
    paper = GraphConfig.preset("paper")
    assert (paper.radius, paper.strategy, paper.max_lane_length) == (30.0, "OFF", None)
    assert paper.lane_points == 11 and paper.history_steps == 11 and paper.future_steps == 80
    abl = GraphConfig.preset("ablation")
    assert (abl.radius, abl.strategy, abl.max_lane_length) == (10.0, "OFF", None)
    over = GraphConfig.preset("paper", radius=5, strategy="", max_lane_length=None)
    assert (over.radius, over.strategy) == (5.0, "")
    with pytest.raises(ValueError, match=r"unknown GraphConfig preset 'x'; choose one of"):
        GraphConfig.preset("x")
    with pytest.raises(ValueError, match=r"unknown GraphConfig fields \['bogus'\]"):
        GraphConfig.preset("paper", bogus=1)


def test_frozen() -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        GraphConfig().radius = 3.0  # type: ignore[misc]


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"radius": 0}, r"radius must be a finite number > 0, got 0"),
        ({"radius": float("nan")}, "radius must be a finite number"),
        ({"strategy": "OXF"}, r"strategy 'OXF' has letters \['X'\]; use only O"),
        ({"strategy": 3}, "strategy must be a string"),
        ({"max_lane_length": -1.0}, "max_lane_length must be > 0 or None"),
        ({"lane_points": 1}, "lane_points must be >= 2"),
        ({"lane_points": 2.5}, "lane_points must be an integer"),
        ({"history_steps": 0}, "history_steps must be >= 1"),
    ],
)
def test_validation(kwargs: dict, message: str) -> None:
    with pytest.raises((ValueError, TypeError), match=message):
        GraphConfig(**kwargs)


def test_normalisation_and_hash() -> None:
    assert GraphConfig(strategy=" off ").strategy == "OFF"
    assert GraphConfig(radius=30).config_hash() == GraphConfig(radius=30.0).config_hash()
    paper = GraphConfig.preset("paper")
    assert paper.canonical_json() == (
        '{"future_steps":80,"history_steps":11,"lane_points":11,"max_lane_length":null,'
        '"radius":30.0,"strategy":"OFF"}'
    )
    assert paper.config_hash() == hashlib.sha256(paper.canonical_json().encode()).hexdigest()
    # pinned: a change here invalidates every existing cache name
    assert paper.config_hash().startswith("9070bfbc5e8784cc")
    assert GraphConfig.from_dict(paper.to_dict()) == paper
    assert GraphConfig(strategy="FO").config_hash() != GraphConfig(strategy="OF").config_hash()
    with pytest.raises(ValueError, match="unknown GraphConfig fields"):
        GraphConfig.from_dict({**paper.to_dict(), "extra": 1})
