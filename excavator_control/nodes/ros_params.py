"""ROS 2 parameters of the nodes, declared from the parameter dataclasses of :mod:`params`.

Every field of a dataclass becomes one ROS parameter: ``machine.a2``, ``soil.delta``,
``loop.period`` (shared sections, prefixed) and the node's own section without
prefix (``kp``, ``start_x``, ``substeps``...). Defaults, documentation, units,
bounds and read-only flags all come from the dataclass field and its metadata;
nothing is repeated here:

* ``description`` = the field's doc and unit, ``additional_constraints`` = the
  bounds/choices in words (also for arrays, where ROS ranges do not apply);
* ``floating_point_range`` / ``integer_range`` from ``lo``/``hi`` for scalars
  (ROS ranges are closed; an open bound such as ``> 0`` is enforced by the
  dataclass);
* ``read_only`` from the metadata (e.g. ``loop.*``, ``controller.joints``).

Values are read into the dataclass, so validation is the dataclass's own
(:class:`~excavator_control.core.params.ParameterError` names the parameter and the
bound or reason). Arrays have no ROS range (ROS ranges apply to scalars only): their
bounds are the dataclass's, checked in the callback, and stated in
``additional_constraints``.

At run time :class:`RosParams` registers an ``on_set_parameters`` callback that
builds *new* dataclasses with all the parameters rclpy hands it applied at once
(cross-field checks included) and hands them to the node, which swaps its core
objects; any error refuses what it was handed, with the reason in
``SetParametersResult``. What rclpy hands it (rclpy 7.1.5, ``parameter_service.py``):

* ``SetParametersAtomically``: the whole request in one call: all or nothing;
* ``SetParameters``: one call per parameter, in the order of the request, each
  validated against the values in force (including the ones applied before it in the
  same request) and applied or refused on its own: a request may be applied in part,
  and ``results[i]`` says which (``AsyncParameterClient.set_parameters`` calls it).
  Changes that must hold together (``position_min`` with ``position_max``, a sloped
  line's ``end_z`` with ``slope``) go through ``SetParametersAtomically``
  (``rclpy.parameter_client.AsyncParameterClient.set_parameters_atomically``).

Integers where a double is expected (``kp: [100, 100, 100]`` in a hand-written
file, ``ros2 param set /controller kp "[50, 50, 50]"``) are converted, as the
dataclass would do, instead of failing with a type error.

This module imports rclpy and is used by the nodes only; :func:`node_extra_parameters`
(the cross-section values some nodes need) is used by the launcher and the launch
file too.
"""
from __future__ import annotations

import array
import dataclasses
import math
from typing import Any, Callable, Mapping

from ..core.params import NODE_DECLARES, ControllerParams, ParameterError, RunConfig, _Params

INT64_MIN = -(2 ** 63)
INT64_MAX = 2 ** 63 - 1

#: Which dataclass sections each node declares (:data:`params.NODE_DECLARES`). The
#: shared sections come from ``/**`` of the run's parameter file, the node's own
#: section from ``<node>: ros__parameters:``. The controller and the plant also need
#: the digging task (the soil load acts along the task line, at the task's angles):
#: they declare it as ``planner.*``, read from ``controller: ros__parameters: planner:``
#: (:meth:`RunConfig.to_ros_yaml` writes it there; the launcher passes it again, see
#: :func:`node_extra_parameters`).
NODE_SECTIONS: dict[str, tuple[str, ...]] = NODE_DECLARES


def _ros_types():
    from rcl_interfaces.msg import ParameterType
    return ParameterType


def field_type(default: Any) -> int:
    """The ROS parameter type of a dataclass field, from its default."""
    PT = _ros_types()
    if isinstance(default, tuple):
        if default and isinstance(default[0], str):
            return PT.PARAMETER_STRING_ARRAY
        return PT.PARAMETER_DOUBLE_ARRAY
    if isinstance(default, bool):
        return PT.PARAMETER_BOOL
    if isinstance(default, int):
        return PT.PARAMETER_INTEGER
    if isinstance(default, float):
        return PT.PARAMETER_DOUBLE
    if isinstance(default, str):
        return PT.PARAMETER_STRING
    raise TypeError(f'unsupported default {default!r}')  # pragma: no cover


def _constraints(default: Any, meta: Mapping[str, Any]) -> str:
    parts = []
    lo, hi = meta.get('lo'), meta.get('hi')
    each = 'each value ' if isinstance(default, tuple) else ''
    if lo is not None:
        parts.append(f'{each}{">" if meta.get("lo_open") else ">="} {lo:g}')
    if hi is not None:
        parts.append(f'{each}<= {hi:g}')
    if isinstance(default, tuple) and not (default and isinstance(default[0], str)):
        parts.append(f'{len(default)} values')
    if meta.get('allow_inf'):
        parts.append('.inf allowed')
    if meta.get('choices'):
        parts.append('one of ' + ', '.join(meta['choices']))
    return '; '.join(parts)


def descriptor(name: str, default: Any, meta: Mapping[str, Any]):
    """The ParameterDescriptor of one field (type, doc + unit, range, read-only)."""
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
    PT = _ros_types()
    ptype = field_type(default)
    doc = meta.get('doc', '')
    unit = meta.get('unit', '')
    d = ParameterDescriptor(
        name=name, type=ptype, description=f'{doc} [{unit}]' if unit else doc,
        additional_constraints=_constraints(default, meta),
        read_only=bool(meta.get('read_only', False)))
    lo, hi = meta.get('lo'), meta.get('hi')
    if lo is not None or hi is not None:
        if ptype == PT.PARAMETER_DOUBLE:
            d.floating_point_range = [FloatingPointRange(
                from_value=float(lo) if lo is not None else -math.inf,
                to_value=float(hi) if hi is not None else math.inf, step=0.0)]
        elif ptype == PT.PARAMETER_INTEGER:
            d.integer_range = [IntegerRange(
                from_value=int(math.ceil(lo)) if lo is not None else INT64_MIN,
                to_value=int(math.floor(hi)) if hi is not None else INT64_MAX, step=1)]
    return d


def _plain(value: Any) -> Any:
    """A parameter value as plain Python (arrays -> lists)."""
    if isinstance(value, (array.array, tuple)):
        return list(value)
    if hasattr(value, 'tolist'):
        return value.tolist()
    return value


def _as_double(param):
    """An INTEGER(_ARRAY) parameter converted to DOUBLE(_ARRAY); others unchanged."""
    from rclpy.parameter import Parameter
    if param.type_ == Parameter.Type.INTEGER:
        return Parameter(param.name, Parameter.Type.DOUBLE, float(param.value))
    if param.type_ == Parameter.Type.INTEGER_ARRAY:
        return Parameter(param.name, Parameter.Type.DOUBLE_ARRAY, [float(v) for v in param.value])
    return param


class RosParams:
    """The dataclass sections of one node as ROS parameters.

    ``sections`` maps a key (``'machine'``, ``'controller'``...) to ``(prefix, cls)``.
    After :meth:`declare` the current values are in :attr:`values` (one frozen
    dataclass per key). :meth:`enable_updates` registers the runtime callback.
    """

    def __init__(self, node, sections: Mapping[str, tuple[str, type[_Params]]]) -> None:
        self.node = node
        self.sections = dict(sections)
        self.values: dict[str, _Params] = {}
        #: ROS name -> (section key, field name)
        self.index: dict[str, tuple[str, str]] = {}
        self._double: set[str] = set()
        self._apply: Callable[[dict[str, _Params]], None] | None = None

    @classmethod
    def for_node(cls, node, role: str) -> 'RosParams':
        """The sections of ``role`` (planner, controller, plant), see :data:`NODE_SECTIONS`."""
        from ..core.params import NODE_SECTIONS as OWN, SECTIONS
        own = OWN[role]
        sections = {}
        for key in NODE_SECTIONS[role]:
            prefix = '' if key == own else f'{key}.'
            sections[key] = (prefix, SECTIONS[key])
        return cls(node, sections)

    def declare(self) -> dict[str, _Params]:
        """Declare every field, read the values and validate them; raises ParameterError."""
        PT = _ros_types()
        decls = []
        for key, (prefix, klass) in self.sections.items():
            defaults = klass().to_dict()           # the dataclass defaults, validated
            for f in dataclasses.fields(klass):
                name = prefix + f.name
                self.index[name] = (key, f.name)
                desc = descriptor(name, f.default, f.metadata)
                if desc.type in (PT.PARAMETER_DOUBLE, PT.PARAMETER_DOUBLE_ARRAY):
                    self._double.add(name)
                decls.append((name, defaults[f.name], desc))
        self._convert_overrides()
        try:
            self.node.declare_parameters('', decls)
        except Exception as exc:   # InvalidParameterTypeException, InvalidParameterValueException
            raise ParameterError(f'{self.node.get_name()}: {exc}') from None
        values = {}
        for key, (prefix, klass) in self.sections.items():
            d = {f.name: _plain(self.node.get_parameter(prefix + f.name).value)
                 for f in dataclasses.fields(klass)}
            values[key] = klass.from_dict(d)
        self.values = values
        return values

    def _convert_overrides(self) -> None:
        """Integer overrides of double parameters (``kp: [100, 100, 100]``) -> doubles."""
        overrides = getattr(self.node, '_parameter_overrides', None)
        if not isinstance(overrides, dict):
            return
        for name in self._double:
            if name in overrides:
                overrides[name] = _as_double(overrides[name])

    def enable_updates(self, apply: Callable[[dict[str, _Params]], None]) -> None:
        """Accept runtime changes: ``apply(new_sections)`` swaps the node's core objects.

        ``new_sections`` holds only the changed sections, already validated. If
        ``apply`` raises (ParameterError, ValueError...), the request is refused with
        that message and nothing changes.
        """
        self._apply = apply
        self.node.add_pre_set_parameters_callback(self._pre_set)
        self.node.add_on_set_parameters_callback(self._on_set)

    def _pre_set(self, params: list) -> list:
        return [_as_double(p) if p.name in self._double else p for p in params]

    def _on_set(self, params: list):
        from rcl_interfaces.msg import SetParametersResult
        changes: dict[str, dict[str, Any]] = {}
        for p in params:
            hit = self.index.get(p.name)
            if hit is not None:
                changes.setdefault(hit[0], {})[hit[1]] = _plain(p.value)
        if not changes:
            return SetParametersResult(successful=True)
        try:
            new = {key: self.sections[key][1].from_dict(d, base=self.values[key])
                   for key, d in changes.items()}
            if self._apply is not None:
                self._apply(new)
        except Exception as exc:  # noqa: BLE001 - any failure refuses the request
            reason = str(exc) or type(exc).__name__
            self.node.get_logger().warning(f'parameter change refused: {reason}')
            return SetParametersResult(successful=False, reason=reason)
        self.values.update(new)
        names = ', '.join(sorted(p.name for p in params if p.name in self.index))
        self.node.get_logger().info(f'parameters changed: {names}')
        return SetParametersResult(successful=True)


#: Parameters rclpy or the launch tools may pass to any node.
_SYSTEM_PARAMS = ('use_sim_time', 'start_type_description_service', 'start_parameter_services')


def warn_unknown_overrides(node) -> list[str]:
    """Log (and return) overrides from the command line / parameter files that the node did
    not declare: a misspelt name would otherwise be ignored silently. Call after declaring."""
    overrides = getattr(node, '_parameter_overrides', None)
    if not isinstance(overrides, dict):
        return []
    unknown = sorted(n for n in overrides if not node.has_parameter(n)
                     and n not in _SYSTEM_PARAMS and not n.startswith('qos_overrides.'))
    if unknown:
        node.get_logger().warning(f'ignoring unknown parameter(s) {unknown}')
    return unknown


def declare_extra(node, name: str, default: Any, description: str, read_only: bool = True):
    """A node-level parameter that is not part of a dataclass (e.g. ``sync.wait_for``).

    An empty tuple default declares a string array without value (an empty list has no
    ROS type); reading it back gives ``[]``.
    """
    from rcl_interfaces.msg import ParameterDescriptor
    from rclpy.parameter import Parameter
    desc = ParameterDescriptor(name=name, description=description, read_only=read_only)
    if isinstance(default, tuple) and not default:
        desc.type = Parameter.Type.STRING_ARRAY.value
        value = node.declare_parameter(name, Parameter.Type.STRING_ARRAY, desc).value
        return [] if value is None else _plain(value)
    value = list(default) if isinstance(default, tuple) else default
    desc.type = Parameter.Type.from_parameter_value(value).value
    return _plain(node.declare_parameter(name, value, desc).value)


# -- what the launcher passes besides the run's parameter file ---------------------------
def node_extra_parameters(cfg: RunConfig, recorders: tuple[str, ...] = (),
                          controller: str = 'controller',
                          plant: str = 'plant') -> dict[str, dict[str, Any]]:
    """Node parameters (``{node: {name: value}}``) beyond the run's ``config.yaml``.

    * controller and plant: the digging task as ``planner.*`` (the soil load needs it);
    * planner: ``joints``, the names of the trajectory's columns (the controller's joints);
    * start-up sync (see the plant and controller nodes): the plant's ``sync.wait_for``
      (controller and ``recorders`` must subscribe to /joint_states before state 0), the
      controller's ``sync.plant`` and ``sync.wait_for`` (``recorders`` must subscribe to
      its commands before it subscribes to /joint_states).
    """
    task = cfg.planner.to_dict()
    ctrl_sync: dict[str, Any] = {'plant': plant}
    if recorders:
        ctrl_sync['wait_for'] = list(recorders)
    return {
        'planner': {'joints': list(cfg.controller.joints)},
        'controller': {'planner': dict(task), 'sync': ctrl_sync},
        # each side checks its writers' matches (controller, plant) or its readers' (the
        # recorder's gate), so a short debounce is enough (was 0.5 s with a recorder)
        'plant': {'planner': dict(task), 'sync': {'wait_for': [controller, *recorders],
                                                  'settle': 0.1}},
    }


def extra_params_yaml(cfg: RunConfig, recorders: tuple[str, ...] = (),
                      controller: str = 'controller', plant: str = 'plant') -> str:
    """:func:`node_extra_parameters` as a ROS 2 parameter file."""
    import yaml
    doc = {node: {'ros__parameters': body} for node, body in
           node_extra_parameters(cfg, tuple(recorders), controller, plant).items()}
    return ('# excavator_control: per-node parameters derived from config.yaml '
            '(task for controller and plant, start-up sync)\n'
            + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None))


#: Default joint names (the controller's ``joints`` default): the planner's ``joints``.
DEFAULT_JOINTS: tuple[str, ...] = ControllerParams().joints
