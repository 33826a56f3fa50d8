"""
Named analytic primitives and their spec strings (``'sphere:radius=0.5,center=0;0;0'``).

Each primitive has an implicit form (the default where it exists) and/or a parametric form.
"""

from __future__ import annotations

import inspect
from typing import Callable, Dict, List, Optional

import numpy as np

from .base import Model
from .implicit import ImplicitCurve, ImplicitSurface
from .parametric import ParametricCurve, ParametricSurface


_VECTOR_PARAMS = {'center', 'point', 'normal', 'axis', 'radii', 'rotvec'}
_FORMS: Dict[str, Dict[str, Callable[..., Model]]] = {
    'plane': {'implicit': ImplicitSurface.plane, 'parametric': ParametricSurface.plane},
    'sphere': {'implicit': ImplicitSurface.sphere, 'parametric': ParametricSurface.sphere},
    'cylinder': {'implicit': ImplicitSurface.cylinder, 'parametric': ParametricSurface.cylinder},
    'torus': {'implicit': ImplicitSurface.torus, 'parametric': ParametricSurface.torus},
    'ellipsoid': {'implicit': ImplicitSurface.ellipsoid,
                  'parametric': ParametricSurface.ellipsoid},
    'superquadric': {'implicit': ImplicitSurface.superquadric},
    'circle': {'implicit': ImplicitCurve.circle, 'parametric': ParametricCurve.circle},
    'ellipse': {'implicit': ImplicitCurve.ellipse, 'parametric': ParametricCurve.ellipse},
    'helix': {'parametric': ParametricCurve.helix},
}
PRIMITIVES: List[str] = list(_FORMS)


def primitive(name: str, form: Optional[str] = None, **params) -> Model:
    """
    Build a named analytic primitive.

    ``name`` is one of :data:`PRIMITIVES`; ``form`` is 'implicit' (the default where it
    exists) or 'parametric'; ``params`` are the keyword arguments of the constructor, e.g.
    ``primitive('sphere', center=(0, 0, 0), radius=0.5)``.
    """
    key = str(name).strip().lower()
    if key not in _FORMS:
        raise ValueError(f'unknown primitive {name!r}; known: {", ".join(PRIMITIVES)}')
    forms = _FORMS[key]
    if form is None:
        form = 'implicit' if 'implicit' in forms else 'parametric'
    if form not in forms:
        raise ValueError(f'primitive {key!r} has no {form!r} form; it has: '
                         f'{", ".join(forms)}')
    ctor = forms[form]
    accepted = set(inspect.signature(ctor).parameters)
    unknown = set(params) - accepted
    if unknown:
        raise ValueError(f'primitive {key!r} ({form}) has no parameter(s) '
                         f'{", ".join(sorted(unknown))}; known: {", ".join(sorted(accepted))}')
    return ctor(**params)


def is_primitive_spec(text: str) -> bool:
    """
    Tell whether ``text`` is a primitive spec.

    True when it looks like ``name`` or ``name:key=value,...`` of a known primitive.
    """
    head = str(text).split(':', 1)[0].strip().lower()
    return head in _FORMS and ('/' not in str(text)) and ('\\' not in str(text))


def parse_primitive_spec(spec: str) -> Model:
    """
    Build a primitive from ``'name:key=value,key=v1;v2;v3,...'``.

    Vectors separate components by ';' (or spaces); ``form=parametric`` selects the parametric
    form. Example: ``'sphere:radius=0.5,center=0;0;0'``, ``'torus:major_radius=1,
    minor_radius=0.2,axis=0;0;1'``.
    """
    text = str(spec).strip()
    name, _, rest = text.partition(':')
    name = name.strip().lower()
    if name not in _FORMS:
        raise ValueError(f'unknown primitive {name!r} in spec {spec!r}; known: '
                         f'{", ".join(PRIMITIVES)}')
    params: Dict[str, object] = {}
    form = None
    for item in filter(None, (s.strip() for s in rest.split(','))):
        key, eq, value = item.partition('=')
        key, value = key.strip().lower(), value.strip()
        if not eq or not key or not value:
            raise ValueError(f'bad item {item!r} in primitive spec {spec!r}; expected key=value')
        if key == 'form':
            form = value.lower()
            continue
        parts = [p for p in value.replace(';', ' ').split() if p]
        try:
            numbers = [float(p) for p in parts]
        except ValueError:
            raise ValueError(f'bad value {value!r} for {key!r} in primitive spec {spec!r}: '
                             'expected numbers') from None
        if key in _VECTOR_PARAMS:
            params[key] = np.array(numbers)
        elif len(numbers) == 1:
            params[key] = numbers[0]
        else:
            raise ValueError(f'{key!r} in primitive spec {spec!r} takes one number, '
                             f'got {value!r}')
    return primitive(name, form=form, **params)
