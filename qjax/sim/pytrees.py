"""Frozen dataclasses registered as JAX pytrees (every field is a traced leaf)."""

from __future__ import annotations

import dataclasses

import jax


def pytree(cls):
    """Make ``cls`` a frozen dataclass whose fields are all pytree leaves.

    Static (hashable, non-traced) settings live in :class:`qjax.rollout.SimConfig`
    instead, so a params pytree is always safe to ``vmap``, ``grad`` and shard.
    """
    cls = dataclasses.dataclass(frozen=True)(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    return jax.tree_util.register_dataclass(cls, data_fields=names, meta_fields=[])

