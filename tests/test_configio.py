"""Config dataclasses to and from dicts: round trips, field-named errors, the source comments."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import pytest

from ledpretext.augment import AugmentConfig
from ledpretext.config import TrainConfig
from ledpretext.configio import field_docs, from_dict, to_dict
from ledpretext.errors import ConfigError


def test_train_config_round_trips_through_a_dict() -> None:
    config = TrainConfig()
    config.data.recordings = (Path("/d/a.mcap"),)
    config.data.self_mask = None
    assert from_dict(TrainConfig, to_dict(config)) == config


def test_post_init_errors_name_the_nested_field() -> None:
    data = to_dict(TrainConfig())
    data["augment"]["hue"] = 0.9
    with pytest.raises(ConfigError) as err:
        from_dict(TrainConfig, data)
    assert err.value.field == "augment.hue" and "must be in [0, 0.5]" in str(err.value)
    data = to_dict(TrainConfig())
    data["model"]["builder"] = "resnet"
    with pytest.raises(ConfigError) as err:
        from_dict(TrainConfig, data)
    assert err.value.field == "model.builder"
    with pytest.raises(ConfigError) as err:
        from_dict(AugmentConfig, {"hflip_p": 2.0})
    assert err.value.field == "hflip_p"


@dataclass
class Documented:
    # A block comment above
    # two lines long.
    first: int = 1
    second: int = 2  # its own comment
    third: tuple[Path, ...] = ()
    # Covers both of the same type below.
    fourth: tuple[Path, ...] = ()
    fifth: tuple[Path, ...] = ()
    sixth: float = 0.5  # on a continuation line
    seventh: list[int] = field(default_factory=list)


def test_field_docs_read_the_comments_of_the_source() -> None:
    assert field_docs(Documented) == {
        "first": "A block comment above two lines long.",
        "second": "its own comment",
        "fourth": "Covers both of the same type below.",
        "fifth": "Covers both of the same type below.",
        "sixth": "on a continuation line",
    }
    assert field_docs(TrainConfig)["seed"] == "weights, batch order and augmentation"
