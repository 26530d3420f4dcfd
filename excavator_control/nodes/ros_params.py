"""The nodes' ROS 2 parameters, declared from the parameter dataclasses of :mod:`..core.params`:
one parameter per field (shared sections prefixed, ``machine.a2``; the node's own without,
``kp``), its descriptor (doc, unit, range, bounds in words, read-only) from the field's
metadata, values validated by the dataclass, and runtime changes applied through it or refused
with the reason (docs/PARAMETERS.md). Integers given for doubles are converted.
"""
from __future__ import annotations

import array
import dataclasses
import math
import re
from typing import Any, Callable, Mapping, Sequence

from ..core.params import NODE_DECLARES, ControllerParams, ParameterError, RunConfig, _Params

INT64_MIN = -(2 ** 63)
INT64_MAX = 2 ** 63 - 1

#: Which dataclass sections each node declares (the controller and the plant: also the task,
#: as ``planner.*``).
NODE_SECTIONS: dict[str, tuple[str, ...]] = NODE_DECLARES


def _ros_types():
    from rcl_interfaces.msg import ParameterType
    return ParameterType


def field_type(default: Any) -> int:
    """The ROS parameter type of a dataclass field, from its default."""
    PT = _ros_types()
    if isinstance(default, tuple):
        strings = default and isinstance(default[0], str)
        return PT.PARAMETER_STRING_ARRAY if strings else PT.PARAMETER_DOUBLE_ARRAY
    for cls, name in ((bool, 'BOOL'), (int, 'INTEGER'), (float, 'DOUBLE'), (str, 'STRING')):
        if isinstance(default, cls):            # bool before int: a bool is an int
            return getattr(PT, f'PARAMETER_{name}')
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
        return cls(node, {key: ('' if key == OWN[role] else f'{key}.', SECTIONS[key])
                          for key in NODE_SECTIONS[role]})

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
        try:
            self._declare_all(decls)
        except Exception as exc:   # InvalidParameterTypeException, InvalidParameterValueException
            raise ParameterError(f'{self.node.get_name()}: {exc}') from None
        values = {}
        for key, (prefix, klass) in self.sections.items():
            d = {f.name: _plain(self.node.get_parameter(prefix + f.name).value)
                 for f in dataclasses.fields(klass)}
            values[key] = klass.from_dict(d)
        self.values = values
        return values

    def _declare_all(self, decls: list) -> None:
        """``declare_parameters`` in order; a double parameter whose override has another
        type (an integer one, ``kp: [100, 100, 100]``) stops it there (rclpy keeps the ones
        declared before): that one is declared dynamically typed, its typed descriptor set
        with the value converted to double (``Node.set_descriptor``; any other type, or out
        of range, is refused there), and the rest declared on."""
        from rcl_interfaces.msg import ParameterDescriptor
        from rclpy.exceptions import InvalidParameterTypeException
        node = self.node
        while decls:
            try:
                node.declare_parameters('', decls)
                return
            except InvalidParameterTypeException:
                name, default, desc = next(d for d in decls if not node.has_parameter(d[0]))
                if name not in self._double:
                    raise
            dynamic = ParameterDescriptor(name=name, description=desc.description,
                                          dynamic_typing=True)
            node.declare_parameter(name, default, dynamic)
            value = _as_double(node.get_parameter(name)).get_parameter_value()
            node.set_descriptor(name, desc, alternative_value=value)
            decls = [d for d in decls if not node.has_parameter(d[0])]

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
#: ROS arguments (``--ros-args``) followed by one value, besides ``-p`` and ``--params-file``.
_ONE_VALUE = ('-r', '--remap', '-e', '--enclave', '--log-level', '--log-config-file',
              '--log-file-name')


def _node_matches(key: str, fqn: str) -> bool:
    """Whether a node name of a parameter file or a ``-p node:`` rule (``controller``,
    ``/excavator1/controller``, ``/**``, ``/*/controller``) names the node ``fqn``."""
    parts = []
    for token in re.sub('/+', '/', '/' + key).strip('/').split('/'):
        parts.append('(?:/[^/]+)*' if token == '**'
                     else '/' + '[^/]*'.join(re.escape(t) for t in token.split('*')))
    return re.fullmatch(''.join(parts), fqn) is not None


def _file_names(path: str, fqn: str) -> set[str]:
    """The parameter names a ROS 2 parameter file gives the node ``fqn`` (node names nested
    under namespaces too: ``excavator1: {controller: {ros__parameters: ...}}``)."""
    import yaml
    with open(path) as f:
        doc = yaml.safe_load(f)
    names: set[str] = set()

    def flat(d: Mapping[Any, Any], prefix: str) -> None:
        for k, v in d.items():
            if isinstance(v, dict):
                flat(v, f'{prefix}{k}.')
            else:
                names.add(f'{prefix}{k}')

    def walk(d: Mapping[Any, Any], node: str) -> None:
        for k, v in d.items():
            if not isinstance(v, dict):
                continue
            if k == 'ros__parameters':
                if _node_matches(node, fqn):
                    flat(v, '')
            else:
                walk(v, f'{node}/{k}')
    if isinstance(doc, dict):
        walk(doc, '')
    return names


def override_names(fqn: str, argv: Sequence[str]) -> set[str]:
    """The names of the parameters the ROS arguments in ``argv`` (``--ros-args ... [--]``:
    ``--params-file``, ``-p [node:]name:=value``) give the node ``fqn``, as rcl matches
    node names (the node's own, ``/**``, ``*`` wildcards)."""
    names: set[str] = set()
    inside, it = False, iter(list(argv)[1:])
    for arg in it:
        if arg == '--ros-args':
            inside = True
        elif not inside:
            continue
        elif arg == '--':
            inside = False
        elif arg in ('-p', '--param'):
            rule = next(it, '').partition(':=')[0]
            node, _, name = rule.rpartition(':')
            if not node or _node_matches(node, fqn):
                names.add(name)
        elif arg == '--params-file':
            names |= _file_names(next(it, ''), fqn)
        elif arg in _ONE_VALUE:
            next(it, None)
    return names


def warn_unknown_overrides(node, argv: Sequence[str] | None = None) -> list[str]:
    """Log (and return) the overrides the process's command line (``argv``, default
    ``sys.argv``: parameter files and ``-p``) gives the node but the node did not declare: a
    misspelt name would otherwise be ignored silently. Call after declaring."""
    import sys
    try:
        given = override_names(node.get_fully_qualified_name(),
                               sys.argv if argv is None else argv)
    except Exception as exc:  # noqa: BLE001 - rcl has read the same files: not expected
        node.get_logger().warning(f'unknown parameters not checked: {exc}')
        return []
    unknown = sorted(n for n in given if not node.has_parameter(n)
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
        # recorder's gate), so a short debounce is enough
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
