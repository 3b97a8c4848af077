"""The configuration carries the paper's parameters as defaults and round-trips as JSON."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from service.emd import EmdConfig


def test_paper_defaults() -> None:
    c = EmdConfig()
    assert (c.mesh.rows, c.mesh.cols) == (8, 8)
    assert c.signal.fidelity == 0.1  # W of Eq. 4
    assert (c.smoothing.window, c.smoothing.sigma, c.smoothing.weight) == (60, 10.0, 0.4)
    assert c.completion.match_ratio == 0.65
    assert 500 <= c.motion.max_features <= 800


def test_json_round_trip_and_validation() -> None:
    c = EmdConfig.model_validate({"completion": {"enabled": True, "max_range": 4}})
    assert EmdConfig.model_validate_json(c.model_dump_json()) == c
    with pytest.raises(ValidationError):
        EmdConfig.model_validate({"smoothing": {"weight": 1.5}})
    with pytest.raises(ValidationError):
        EmdConfig.model_validate({"mesh": {"row": 8}})  # unknown field
