"""
A registry of named variants per ICP stage.

Each variant is a dataclass whose fields are its hyperparameters; a field's ``metadata``
may hold ``doc`` (one line), ``range`` ((lo, hi), inclusive) and ``choices``. The
configuration schema, the YAML presets and the ROS parameter declarations are all
generated from these fields, so a variant's parameters are written once.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import (Any, Callable, Dict, Generic, List, Optional, Sequence, Tuple,
                    TypeVar)

from .types import ConfigError

T = TypeVar('T')


class Registry(Generic[T]):
    """Variants of one stage, by snake_case name."""

    def __init__(self, stage: str) -> None:
        self.stage = stage
        self._classes: Dict[str, type] = {}

    def register(self, name: str) -> Callable[[type], type]:
        """Class decorator: register a dataclass variant under ``name``."""
        def deco(cls: type) -> type:
            if name in self._classes:
                raise ValueError(f'{self.stage} variant {name!r} registered twice')
            if not dataclasses.is_dataclass(cls):
                cls = dataclasses.dataclass(frozen=True)(cls)
            cls.name = name
            self._classes[name] = cls
            return cls
        return deco

    def names(self) -> List[str]:
        """Return the registered names, in registration order."""
        return list(self._classes)

    def __contains__(self, name: str) -> bool:
        return name in self._classes

    def get(self, name: str) -> type:
        """Return the variant class, or raise ConfigError naming the known variants."""
        try:
            return self._classes[name]
        except KeyError:
            raise ConfigError(
                f'unknown {self.stage} method {name!r}; known: {", ".join(self.names())}'
            ) from None

    def create(self, name: str, **params: Any) -> T:
        """Instantiate variant ``name`` with ``params`` (unknown keys are refused)."""
        cls = self.get(name)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(params) - known
        if unknown:
            raise ConfigError(
                f'{self.stage}.{name} has no parameter(s) {", ".join(sorted(unknown))}; '
                f'known: {", ".join(sorted(known)) or "none"}')
        try:
            return cls(**params)
        except ConfigError:
            raise
        except (TypeError, ValueError) as err:
            raise ConfigError(f'{self.stage}.{name}: {err}') from None


def check_value(name: str, value: Any, bounds: Optional[Tuple[Any, Any]] = None,
                choices: Optional[Sequence[Any]] = None) -> None:
    """
    Check one value against inclusive ``bounds`` (lo, hi; None is open) and ``choices``.

    Raises ConfigError naming ``name``, the valid range or choices and the value. A list or
    tuple is checked element by element; NaN is outside every range. Every schema (stage
    variants, configuration sections, the node's own parameters) checks values with this.
    """
    if isinstance(value, (list, tuple)):
        for v in value:
            check_value(name, v, bounds, choices)
        return
    if bounds is not None and isinstance(value, numbers.Real):
        lo, hi = bounds
        if (lo is not None and value < lo) or (hi is not None and value > hi) \
                or (isinstance(value, float) and math.isnan(value)):
            want = (f'in [{lo}, {hi}]' if lo is not None and hi is not None
                    else f'>= {lo}' if lo is not None else f'<= {hi}')
            raise ConfigError(f'{name} must be {want}, got {value!r}')
    if choices is not None and value not in choices:
        raise ConfigError(f'{name} must be one of {", ".join(map(str, choices))}, '
                          f'got {value!r}')


def check_range(owner: str, obj: Any) -> None:
    """Validate every field of dataclass ``obj`` against its metadata ``range``/``choices``."""
    for f in dataclasses.fields(obj):
        check_value(f'{owner}.{f.name}' if owner else f.name, getattr(obj, f.name),
                    f.metadata.get('range'), f.metadata.get('choices'))
