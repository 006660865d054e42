"""The numeric side of an NLP's named variables: where each ``casadi.tools`` entry lives in the vector.

An NLP declares its decision variables and parameters once, as a list of ``entry(...)``; the
symbolic side builds ``struct_symMX``/``struct_symSX`` from it, and :class:`Layout` the index range
of each entry (and of each repetition of a repeated one) in the concatenated vector, from a
``casadi.tools.struct`` of the same entries, so that a numeric ``x[lay["q"]]`` is the symbolic
``X["q"]`` by construction. Built once per shape (:func:`layout`, cached).
"""
from __future__ import annotations

from functools import lru_cache

from casadi.tools import struct


class Layout:
    """Index ranges (slices) of the entries of a ``casadi.tools`` structure, by name (or name and
    repetition), and its ``size``."""

    def __init__(self, entries):
        s = struct(list(entries))
        self.size = int(s.size)
        self._spans: dict = {}
        for e in entries:
            keys = [(e.name, j) for j in range(e.dict["repeat"])] if "repeat" in e.dict else [(e.name,)]
            for key in keys:
                f = s.f[key]
                assert f == list(range(f[0], f[-1] + 1)), key      # an entry is one block of the vector
                self._spans[key if len(key) > 1 else key[0]] = slice(f[0], f[-1] + 1)

    def __getitem__(self, key) -> slice:
        return self._spans[key]

    def __contains__(self, key) -> bool:
        return key in self._spans


@lru_cache(maxsize=64)
def layout(make, *shape) -> Layout:
    """The :class:`Layout` of the entries ``make(*shape)`` returns (cached per function and shape)."""
    return Layout(make(*shape))
