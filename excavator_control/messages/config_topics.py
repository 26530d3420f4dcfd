"""The configuration as it travels with the loop: the texts of the latched ``controller/config``
(the controller's sections as a ROS 2 parameter file, no plant section) and ``plant/config``
(the simulated plant's ``plant:`` section), and the :class:`RunConfig` read back from them.
No rclpy: the nodes, the offline run and the analysis use it alike.
"""
from __future__ import annotations

from typing import Any, Mapping

import yaml

from ..core.params import (SECTIONS, ParameterError, RunConfig, _same, overrides_from_ros_yaml,
                           yaml_load)

#: the sections ``controller/config`` carries
CONTROLLER_SECTIONS = ('machine', 'soil', 'loop', 'planner', 'controller')


def _values(cfg_or_values: RunConfig | Mapping[str, Any], key: str) -> Any:
    if isinstance(cfg_or_values, RunConfig):
        return getattr(cfg_or_values, key)
    return cfg_or_values[key]


def controller_yaml(values: RunConfig | Mapping[str, Any]) -> str:
    """The text of ``controller/config`` for a run (a :class:`RunConfig`) or for the
    dataclasses a controller declared (``{'machine': MachineParams, ...}``)."""
    cfg = RunConfig(**{k: _values(values, k) for k in CONTROLLER_SECTIONS})
    doc = yaml_load(cfg.to_ros_yaml())
    for key in [k for k in doc if str(k).rsplit('/', 1)[-1] == 'plant']:
        doc.pop(key)                       # /**/plant: the plant's, not the controller's
    head = ('# excavator_control: the controller\'s parameters (machine, soil, loop, planner, '
            'controller; no plant section)\n'
            '# planner: also under controller (declared there as planner.*)\n')
    return head + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None)


def plant_yaml(plant: Any) -> str:
    """The text of ``plant/config``: the plant section (a :class:`PlantParams`)."""
    doc = {'plant': {'ros__parameters': plant.to_dict()}}
    return ('# excavator_control: the simulated plant\'s parameters (plant section)\n'
            + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None))


def sections_of(text: str, where: str) -> dict[str, Any]:
    """``{'section.name': value}`` of one parameter file text; ParameterError naming
    ``where`` if it is not one."""
    try:
        doc = yaml_load(text) or {}
        return overrides_from_ros_yaml(doc)
    except (yaml.YAMLError, ParameterError) as exc:
        raise ParameterError(f'{where}: invalid run configuration: {exc}') from None


def config_from_texts(texts: Mapping[str, str], preset: str = ''
                      ) -> tuple[RunConfig, tuple[str, ...]]:
    """The RunConfig of parameter file texts (``{where: text}``, e.g. the controller's and
    the plant's topics) and the sections they gave. Values given twice must agree (as
    :func:`overrides_from_ros_yaml` demands within one file); ParameterError otherwise."""
    values: dict[str, Any] = {}
    where: dict[str, str] = {}
    for name, text in texts.items():
        for key, v in sections_of(text, name).items():
            if key in values and not _same(values[key], v):
                raise ParameterError(f'{key} is {values[key]!r} in {where[key]} but {v!r} in '
                                     f'{name}')
            values.setdefault(key, v)
            where.setdefault(key, name)
    given = tuple(s for s in SECTIONS if any(k.partition('.')[0] == s for k in values))
    return RunConfig(preset=preset).with_overrides(values), given
