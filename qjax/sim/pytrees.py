"""Frozen dataclasses registered as JAX pytrees (every field is a traced leaf)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import jax


def pytree(cls):
    """Make ``cls`` a frozen dataclass whose fields are all pytree leaves.

    Static (hashable, non-traced) settings live in :class:`qjax.rollout.SimConfig`
    instead, so a params pytree is always safe to ``vmap``, ``grad`` and shard.
    """
    cls = dataclasses.dataclass(frozen=True)(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    return jax.tree_util.register_dataclass(cls, data_fields=names, meta_fields=[])



class Table(Mapping):
    """An immutable ``name -> pytree`` mapping whose children are named like attributes, so a
    dotted params path reaches into it (``controller.plugins.l1.a_s``) and a flattened key path
    reads the same way. Keys are sorted: the leaf order does not depend on insertion order."""

    __slots__ = ("_items",)

    def __init__(self, items=()):
        object.__setattr__(self, "_items", dict(sorted(dict(items).items())))

    def __getitem__(self, key):
        return self._items[key]

    def __getattr__(self, key):
        try:
            return self._items[key]
        except KeyError:
            raise AttributeError(key) from None

    def __iter__(self):
        return iter(self._items)

    def __len__(self):
        return len(self._items)

    def __repr__(self):
        return f"Table({self._items!r})"

    def replace(self, **changes) -> "Table":
        return Table({**self._items, **changes})


jax.tree_util.register_pytree_with_keys(
    Table,
    lambda t: ([(jax.tree_util.GetAttrKey(k), v) for k, v in t.items()], tuple(t)),
    lambda keys, children: Table(zip(keys, children)),
    flatten_func=lambda t: (list(t.values()), tuple(t)),
)
