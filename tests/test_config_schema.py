"""The weights' config schemas come from the config dataclasses: every field is checked as its
type says, every number has a range, and a range that names no field fails at import."""

from __future__ import annotations

import dataclasses

import pytest

from generator.contract import config_check
from generator.contract.errors import InputError
from generator.model import GeneratorConfig
from renderer.networks import RendererNetConfig
from renderer.posenorm import PoseStats
from renderer.render import RendererConfig

CONFIGS = {
    "generator": GeneratorConfig,
    "renderer.net": RendererNetConfig,
    "renderer": RendererConfig,
    "pose_stats": PoseStats,
}


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_each_config_field_has_its_schema_and_every_number_a_range(name):
    fields = {f.name for f in dataclasses.fields(CONFIGS[name])}
    assert fields <= set(config_check.SCHEMAS[name])
    assert config_check.UNBOUNDED[name] == [], f"give these {name} fields a range in config_check.SCHEMAS"


def test_a_field_without_a_written_range_is_still_checked_by_its_type():
    @dataclasses.dataclass
    class Toy:
        width: int = 8
        sharp: bool = False
        name: str = "a"

    config_check.SCHEMAS["toy"] = {"width": config_check.Int(1, 64)}
    try:
        config_check.register("toy", Toy)
        assert config_check.UNBOUNDED["toy"] == [] and config_check.DEFAULTS["toy"]["width"] == 8
        config_check.check_config("toy", {"width": 8, "sharp": True, "name": "b"})
        for bad in ({"width": 65}, {"sharp": "yes"}, {"name": 3}):
            with pytest.raises(InputError):
                config_check.check_config("toy", bad)
        config_check.SCHEMAS["toy"] = {"depth": config_check.Int(1, 4)}  # a range for a field Toy lacks
        with pytest.raises(RuntimeError, match="depth"):
            config_check.register("toy", Toy)
    finally:
        for table in (config_check.SCHEMAS, config_check.UNBOUNDED, config_check.DEFAULTS):
            table.pop("toy", None)
