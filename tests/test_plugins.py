"""The plugin convention: every built-in is a ``Plugin[ConfigT]`` handed its own section."""

from __future__ import annotations

import operator
from typing import Any

import pytest
from pydantic import BaseModel

from robotd.config import RobotConfig
from robotd.plugins import BUILTIN, Plugin, PluginContext, load_plugin, section_of


@pytest.mark.parametrize("name", sorted(BUILTIN))
def test_a_builtin_gets_its_own_section(name: str) -> None:
    robot = RobotConfig(name="r")
    cls = load_plugin(name)
    assert cls.name == name
    assert cls.config_model is not None
    assert cls.section
    section = section_of(cls, robot)
    assert section is operator.attrgetter(cls.section)(robot)
    assert isinstance(section, cls.config_model)
    doc = cls.__doc__ or ""
    assert "Reads" in doc, f"{name}'s docstring lists no topics it reads"
    assert "Publishes" in doc, f"{name}'s docstring lists no topics it publishes"


def test_the_model_comes_from_the_type_parameter() -> None:
    class Settings(BaseModel):
        rate: int = 3

    class Typed(Plugin[Settings]):
        name = "typed"

        async def run(self, ctx: PluginContext) -> None:
            raise NotImplementedError

    class Bare(Plugin):  # type: ignore[type-arg]
        name = "bare"

        async def run(self, ctx: PluginContext) -> None:
            raise NotImplementedError

    class Loose(Plugin[Any]):  # Any is a type on 3.11+: it was taken for the model
        name = "loose"

        async def run(self, ctx: PluginContext) -> None:
            raise NotImplementedError

    robot = RobotConfig(name="r", plugins={"typed": {"rate": 5}, "loose": {"x": 1}})
    assert Typed.config_model is Settings
    assert Typed(robot).config == Settings(rate=5)
    assert Bare.config_model is None
    assert Bare(robot).config is None
    assert Loose.config_model is None
    assert Loose(robot).config is None


def test_a_type_parameter_that_is_not_a_model_is_refused_at_once() -> None:
    with pytest.raises(TypeError, match=r"Plugin\[int\] is not a model"):

        class Numbered(Plugin[int]):  # type: ignore[type-var]
            name = "numbered"


def test_a_section_of_another_type_is_a_programming_error() -> None:
    class Other(BaseModel):
        pass

    class Wrong(Plugin[Other]):
        name = "wrong"
        section = "slam"

        async def run(self, ctx: PluginContext) -> None:
            raise NotImplementedError

    with pytest.raises(TypeError, match="section slam"):
        Wrong(RobotConfig(name="r"))
