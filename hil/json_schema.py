"""JSON schemas Foxglove can plot, and messages checked against them: the subset a typed topic uses.

The builders (:func:`number_field`, :func:`number_array_field`, :func:`nullable`,
:func:`string_field`, :func:`object_schema`) make schema nodes; :func:`check_schema` accepts a
schema made of objects, arrays and leaf types, and :func:`conform` turns a value into plain JSON
data checked against such a schema.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

_LEAF_TYPES = ("number", "integer", "string", "boolean")


def number_field(description: str, unit: str = "") -> dict[str, Any]:
    """A number property; ``unit`` goes in the title Foxglove shows."""
    return {"type": "number", "description": description, **({"title": unit} if unit else {})}


def number_array_field(description: str, unit: str = "") -> dict[str, Any]:
    """An array-of-numbers property (a state vector, a plan)."""
    return {"type": "array", "items": {"type": "number"}, "description": description,
            **({"title": unit} if unit else {})}


def nullable(field: Mapping[str, Any]) -> dict[str, Any]:
    """``field`` (a number property or an array of numbers) that also takes null where the
    producer has no finite value (JSON has no NaN): ``"type": ["number", "null"]``."""
    out = dict(field)
    if out["type"] == "array":
        out["items"] = {**out["items"], "type": [out["items"]["type"], "null"]}
    else:
        out["type"] = [out["type"], "null"]
    return out


def string_field(description: str) -> dict[str, Any]:
    """A string property."""
    return {"type": "string", "description": description}


def object_schema(title: str, description: str, properties: Mapping[str, Mapping[str, Any]],
                  required: Iterable[str] | None = None) -> dict[str, Any]:
    """A top-level topic schema; every property required unless ``required`` says otherwise."""
    props = {k: dict(v) for k, v in properties.items()}
    return {"type": "object", "title": title, "description": description, "properties": props,
            "required": list(props) if required is None else list(required)}


def check_schema(schema: Mapping[str, Any], path: str = "") -> None:
    """Raise ValueError naming the property if ``schema`` is not one Foxglove can show.

    Accepted: objects with ``properties`` (and optional ``required``), arrays with ``items``,
    and the leaf types number, integer, string, boolean, each with one ``type``; the only union
    is a leaf type or null (``["number", "null"]``). Annotations (title, description,
    contentEncoding, ...) are free.
    """
    where = path or "the schema"
    if not isinstance(schema, Mapping):
        raise ValueError(f"{where}: a schema node must be an object, got {schema!r}")
    kind = schema.get("type")
    if isinstance(kind, list):
        if len(kind) != 2 or kind[1] != "null" or kind[0] not in _LEAF_TYPES:
            raise ValueError(f"{where}: type {kind!r}: the only union is [leaf type, 'null']")
        return
    if kind == "object":
        props = schema.get("properties")
        if not isinstance(props, Mapping):
            raise ValueError(f"{where}: an object needs a 'properties' object")
        for name, sub in props.items():
            if not isinstance(name, str) or not name:
                raise ValueError(f"{where}: property name {name!r} is not a non-empty string")
            check_schema(sub, f"{path}.{name}" if path else name)
        required = schema.get("required", [])
        if not isinstance(required, list) or not all(isinstance(r, str) for r in required):
            raise ValueError(f"{where}: 'required' must be a list of property names")
        unknown = sorted(set(required) - set(props))
        if unknown:
            raise ValueError(f"{where}: 'required' names unknown properties {unknown}")
    elif kind == "array":
        check_schema(schema.get("items"), f"{path}[]")
    elif kind not in _LEAF_TYPES:
        raise ValueError(f"{where}: type {kind!r} is not one of object, array, "
                         f"{', '.join(_LEAF_TYPES)}")


def conform(schema: Mapping[str, Any], value: Any, path: str = "") -> Any:
    """``value`` as plain JSON data checked against a schema that passed :func:`check_schema`.

    numpy scalars and arrays are accepted and converted. Raises ValueError naming the field for
    a wrong type, a missing required or an unknown property, and for NaN or infinity (JSON has
    neither; a field typed ``[leaf, "null"]`` takes None for them).
    """
    kind = schema["type"]
    where = path or "the message"
    if isinstance(kind, list):
        if value is None:
            return None
        kind = kind[0]
    if kind == "number":
        if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Real):
            raise ValueError(f"{where} = {value!r} is not a number")
        number = float(value)
        if not math.isfinite(number):
            raise ValueError(f"{where} is {number!r}: JSON has no NaN or infinity")
        return number
    if kind == "integer":
        if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Integral):
            raise ValueError(f"{where} = {value!r} is not an integer")
        return int(value)
    if kind == "string":
        if not isinstance(value, str):
            raise ValueError(f"{where} = {value!r} is not a string")
        return value
    if kind == "boolean":
        if not isinstance(value, bool | np.bool_):
            raise ValueError(f"{where} = {value!r} is not a boolean")
        return bool(value)
    if kind == "array":
        if isinstance(value, np.ndarray):
            if value.ndim == 0:
                raise ValueError(f"{where} is a 0-d array, not an array")
            value = list(value)
        if not isinstance(value, list | tuple):
            raise ValueError(f"{where} = {value!r} is not an array")
        items = schema["items"]
        return [conform(items, v, f"{path}[{i}]") for i, v in enumerate(value)]
    if not isinstance(value, Mapping):
        raise ValueError(f"{where} = {value!r} is not an object")
    props = schema["properties"]
    unknown = sorted(set(value) - set(props))
    if unknown:
        raise ValueError(f"{where}: unknown fields {unknown} (the schema has {sorted(props)})")
    missing = [r for r in schema.get("required", []) if r not in value]
    if missing:
        raise ValueError(f"{where}: missing required fields {missing}")
    return {k: conform(props[k], v, f"{path}.{k}" if path else k) for k, v in value.items()}
