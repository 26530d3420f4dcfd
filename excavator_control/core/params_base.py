"""The machinery of the parameter dataclasses: a field with its bounds and doc (:func:`_f`),
its validation (:func:`_coerce`) and the mixin every role's dataclass derives from; the bounds
shared by several roles. :mod:`excavator_control.core.params` re-exports all of it."""
from __future__ import annotations

import dataclasses
import math
from dataclasses import field
from typing import Any, Mapping

JOINTS: tuple[str, str, str] = ('boom_joint', 'stick_joint', 'bucket_joint')

#: Bounds of the controller's parameters (the reasons are in each field's ``doc``).
#: TAU_HI: no joint of a 20 t excavator exerts more than 1e6 N m (twice the boom's
#: capability, see ``torque_limit``): a gain whose product with a unit error (1 rad,
#: 1 rad/s, 1 rad s) is beyond it is no longer a control gain but a switch.
TAU_HI = 1e6
#: RATE_HI: the fastest rate of a discrete update at the 1 ms control period: a time
#: constant below one period is not resolved (Euler steps of dx/dt = -r x diverge for
#: r dt > 2)
RATE_HI = 1000.0
#: TORQUE_LIMIT: per joint |tau| a 20 t excavator can exert: the cylinder force at the
#: 35 MPa relief pressure times its moment arm about the joint (boom: two 140 mm bores at
#: ~0.5 m; stick: 150 mm at ~0.4 m; bucket: 130 mm at ~0.32 m, via the linkage)
TORQUE_LIMIT = (500e3, 250e3, 150e3)


class ParameterError(ValueError):
    """A parameter has a wrong name, type or value; the message says which and why."""


def _f(default: Any, doc: str, *, lo: float | None = None, hi: float | None = None,
       lo_open: bool = False, choices: tuple[str, ...] | None = None,
       allow_inf: bool = False, read_only: bool = False, unit: str = '') -> Any:
    meta = dict(doc=doc, lo=lo, hi=hi, lo_open=lo_open, choices=choices,
                allow_inf=allow_inf, read_only=read_only, unit=unit)
    if isinstance(default, (list, tuple)):
        return field(default=tuple(default), metadata=meta)
    return field(default=default, metadata=meta)


def _check_number(where: str, v: Any, meta: Mapping[str, Any]) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ParameterError(f'{where}: expected a number, got {type(v).__name__} {v!r}')
    v = float(v)
    if math.isnan(v) or (math.isinf(v) and not meta['allow_inf']):
        raise ParameterError(f'{where}: must be finite, got {v}')
    lo, hi = meta['lo'], meta['hi']
    if lo is not None and (v < lo or (meta['lo_open'] and v == lo)):
        rel = '>' if meta['lo_open'] else '>='
        raise ParameterError(f'{where}: must be {rel} {lo}, got {v}')
    if hi is not None and v > hi:
        raise ParameterError(f'{where}: must be <= {hi}, got {v}')
    return v


def _coerce(section: str, f: dataclasses.Field, v: Any) -> Any:
    """Check and convert one value against its field; raise ParameterError naming it."""
    where = f'{section}.{f.name}'
    meta = f.metadata
    default = f.default
    if isinstance(default, tuple):
        if isinstance(v, (str, bytes)) or not hasattr(v, '__len__'):
            raise ParameterError(f'{where}: expected a list of {len(default)} values, got {v!r}')
        v = list(v)
        if len(v) != len(default):
            what = ' (one per joint)' if len(default) == 3 else ''
            raise ParameterError(f'{where}: expected {len(default)} values{what}, got {len(v)}')
        if default and isinstance(default[0], str):
            if not all(isinstance(x, str) for x in v):
                raise ParameterError(f'{where}: expected strings, got {v!r}')
            return tuple(v)
        return tuple(_check_number(f'{where}[{i}]', x, meta) for i, x in enumerate(v))
    if isinstance(default, bool):
        if not isinstance(v, bool):
            raise ParameterError(f'{where}: expected true or false, got {v!r}')
        return v
    if isinstance(default, int):
        if isinstance(v, bool) or not isinstance(v, int):
            if isinstance(v, float) and v.is_integer():
                v = int(v)
            else:
                raise ParameterError(f'{where}: expected an integer, got {v!r}')
        return int(_check_number(where, v, meta))
    if isinstance(default, float):
        return _check_number(where, v, meta)
    if isinstance(default, str):
        if not isinstance(v, str):
            raise ParameterError(f'{where}: expected a string, got {v!r}')
        if meta['choices'] and v not in meta['choices']:
            raise ParameterError(f'{where}: must be one of {list(meta["choices"])}, got {v!r}')
        return v
    raise TypeError(f'unsupported field type for {where}')  # pragma: no cover


class _Params:
    """Mixin: validation on construction, conversion to and from flat dicts."""

    SECTION = ''

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name, _coerce(self.SECTION, f, getattr(self, f.name)))
        self._check()

    def _check(self) -> None:
        """Cross-field checks; override."""

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], base: '_Params | None' = None) -> Any:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ParameterError(
                f'{cls.SECTION}: unknown parameter(s) {unknown}; known: {sorted(names)}')
        values = dataclasses.asdict(base) if base is not None else {}
        values.update(d)
        return cls(**values)

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = list(v) if isinstance(v, tuple) else v
        return out

    def replace(self, **changes: Any) -> Any:
        return self.from_dict(changes, base=self)

    @classmethod
    def describe(cls) -> list[tuple[str, Any, Mapping[str, Any]]]:
        """(name, default, metadata) of every field: used to declare ROS parameters."""
        return [(f.name, f.default, f.metadata) for f in dataclasses.fields(cls)]
