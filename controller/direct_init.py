"""A frozen dataclass's constructor that stores its fields directly, for results made every cycle.

A frozen dataclass's generated ``__init__`` sets each field with ``object.__setattr__`` (its
own ``__setattr__`` refuses), a Python-level call per field: for the 15 fields of
:class:`controller.mpc.MpcResult` that is about 3.7 us on this machine, where storing into the
instance dict takes a fifth of it. The node makes such results on its latency path (from the
frame that completes a cycle's inputs to the command on the bus), so :func:`direct_init`
replaces the generated constructor by one with the same parameters and defaults that stores
into ``self.__dict__``. Everything else (frozen assignment, equality, hash, repr, ``replace``,
``cached_property``) is the dataclass's own.

It refuses what it could not reproduce: a class that is not a frozen dataclass, one with
``__slots__`` (no instance dict), a ``__post_init__``, a field left out of ``__init__`` or a
default factory.
"""

from __future__ import annotations

import dataclasses
from typing import TypeVar

_T = TypeVar("_T")


def direct_init(cls: type[_T]) -> type[_T]:
    """Give the frozen dataclass ``cls`` a constructor that stores each field into the instance
    dict; same parameters, order and defaults as the generated one. Raises TypeError for a
    class it cannot serve (module docstring)."""
    params = getattr(cls, "__dataclass_params__", None)
    if params is None or not params.frozen:
        raise TypeError(f"direct_init: {cls.__qualname__} is not a frozen dataclass")
    if "__slots__" in cls.__dict__ or hasattr(cls, "__post_init__"):
        raise TypeError(f"direct_init: {cls.__qualname__} has __slots__ or a __post_init__")
    fields = dataclasses.fields(cls)
    defaults: dict[str, object] = {}
    signature = []
    for f in fields:
        if not f.init or f.default_factory is not dataclasses.MISSING:
            raise TypeError(f"direct_init: {cls.__qualname__}.{f.name} is left out of __init__ "
                            "or has a default factory")
        if f.default is dataclasses.MISSING:
            signature.append(f.name)
        else:
            defaults[f"_default_{f.name}"] = f.default
            signature.append(f"{f.name}=_default_{f.name}")
    body = "".join(f"    d[{f.name!r}] = {f.name}\n" for f in fields) or "    pass\n"
    # generated source, as dataclasses itself makes __init__: a Python function per class, the
    # only way to get a real signature without binding arguments at run time
    source = f"def __init__(self, {', '.join(signature)}):\n    d = self.__dict__\n{body}"
    namespace: dict[str, object] = {}
    exec(source, defaults, namespace)
    init = namespace["__init__"]
    init.__qualname__ = f"{cls.__qualname__}.__init__"  # type: ignore[attr-defined]
    init.__module__ = cls.__module__
    init.__doc__ = f"Set every field of {cls.__qualname__} (controller.direct_init)."
    cls.__init__ = init  # type: ignore[misc]
    return cls
