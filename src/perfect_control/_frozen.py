"""A cheaper ``__init__`` for the frozen dataclasses built on every solve.

A frozen dataclass's generated ``__init__`` sets each field through
``object.__setattr__`` (its own ``__setattr__`` refuses): about 0.35 µs a
field, 4 µs for a :class:`~perfect_control.solvers.base.SolveRecord` — a
tenth of a one-step QP step. :func:`fast_init` gives such a class an
``__init__`` with the same signature that fills the instance's ``__dict__``
in one call; instances stay immutable (``__setattr__`` still refuses) and
``dataclasses.replace``, ``fields``, ``asdict``, ``repr`` and ``==`` work as
before.
"""

from __future__ import annotations

import dataclasses

__all__ = ["fast_init"]


def fast_init(cls: type) -> type:
    """Replace the ``__init__`` of the frozen dataclass ``cls`` (declared with ``init=False``).

    Fields with a ``default_factory`` or ``init=False`` are not supported
    (none of the per-solve records has one); they raise ``TypeError``.
    """
    params = dataclasses.fields(cls)
    for f in params:
        if f.default_factory is not dataclasses.MISSING or not f.init:
            raise TypeError(f"fast_init: field {f.name!r} of {cls.__name__} needs the generated __init__")
    defaults = {f.name: f.default for f in params if f.default is not dataclasses.MISSING}
    signature = ", ".join(f.name + (f"=_defaults[{f.name!r}]" if f.name in defaults else "") for f in params)
    body = ", ".join(f"{f.name}={f.name}" for f in params)
    source = f"def __init__(self, {signature}):\n    self.__dict__.update({body})\n"
    namespace: dict = {"_defaults": defaults}
    exec(source, namespace)  # the technique of dataclasses itself: a plain function with the fields' signature
    init = namespace["__init__"]
    init.__qualname__ = f"{cls.__qualname__}.__init__"
    init.__doc__ = f"Fill the fields of {cls.__name__} (see :func:`perfect_control._frozen.fast_init`)."
    cls.__init__ = init
    return cls
