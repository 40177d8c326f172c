"""Building the runtime's frozen result records on the hot path.

A frozen dataclass's generated ``__init__`` sets each field through ``object.__setattr__`` (one call per
field: ≈ 0.13 µs each, ≈ 2 µs for a :class:`runtime.SafetyReport`); a control step builds five such records.
:func:`maker` gives a constructor that fills the instance dictionary at once instead: the same object (same
class, fields, equality, immutability), for records without a ``__post_init__``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, TypeVar

T = TypeVar("T")


def maker(cls: type[T]) -> Callable[..., T]:
    """A constructor of the frozen dataclass ``cls`` from all its fields, positionally and in order."""
    if not dataclasses.is_dataclass(cls) or hasattr(cls, "__post_init__") or hasattr(cls, "__slots__"):
        raise TypeError(f"{cls.__name__}: expected a dataclass without __post_init__ or __slots__")
    names = tuple(f.name for f in dataclasses.fields(cls))
    new = object.__new__

    def make(*values: Any) -> T:
        obj = new(cls)
        obj.__dict__.update(zip(names, values, strict=True))
        return obj

    make.__doc__ = f"{cls.__name__}({', '.join(names)}) without its generated __init__."
    return make
