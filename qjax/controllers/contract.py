"""The contract a plug-in law's functions are held to while the rollout is traced.

A :class:`~qjax.controllers.interface.LawSpec` from outside qjax runs through :func:`checked`:
its four functions are wrapped, in Python, so that each call (at trace time: a compiled rollout
runs none of this) turns a failure inside the law, or a result the rollout cannot use, into one
:class:`~qjax.errors.LawError` line that names the law, the function, what was expected and
the line of the law's code where it failed. Without it, a law that returns a next state of
another shape ends, deep inside ``lax.scan``, in a JAX traceback of a hundred lines.

What the rollout needs of each function:

* ``law(c)`` and ``initial_state(c)``: pytrees of JAX values;
* ``control(state, ...)``: a pair ``(Command, next state)``; every field of the
  :class:`~qjax.controllers.common.Command` one floating-point scalar per rollout, and the next
  state of the structure, shapes and dtypes of the state it was given (the scan's carry);
* ``estimates(state, law)``: an :class:`~qjax.controllers.common.Estimates` of scalars.

The built-in laws are not wrapped (their calls are plain, so their programs are those of
before); their tests hold them to the same contract.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import traceback
from typing import Callable

import jax
import jax.numpy as jnp

from qjax.controllers.common import Command, Estimates
from qjax.errors import LawError, QjaxError

_JAX_DIR = os.path.dirname(jax.__file__)
_VIEWS: dict[int, tuple] = {}  # id(spec) -> (spec, its checked view); the spec is kept so its id stays its own


def checked(spec):
    """``spec`` (a ``LawSpec``) with its four functions guarded by the contract above."""
    entry = _VIEWS.get(id(spec))
    if entry is None or entry[0] is not spec:
        guard = lambda name, check: _guard(spec.family, name, getattr(spec, name), check)  # noqa: E731
        view = dataclasses.replace(spec, law=guard("law", _values), initial_state=guard("initial_state", _values),
                                   control=guard("control", _control), estimates=guard("estimates", _estimates))  # fmt: skip
        _VIEWS[id(spec)] = entry = (spec, view)
    return entry[1]


def _guard(family: str, name: str, fn: Callable, check: Callable) -> Callable:
    @functools.wraps(fn)
    def call(*args):
        try:
            out = fn(*args)
        except QjaxError:
            raise
        except Exception as e:  # the law's own code may raise anything: one line, with where it happened
            raise LawError(f"{family}.{name}() raised {type(e).__name__}: {_first_line(e)}{_place(e)}") from None
        problem = check(out, *args)
        if problem:
            raise LawError(f"{family}.{name}() {problem}")
        return out

    return call


def _first_line(e: Exception) -> str:
    lines = [s for s in str(e).strip().splitlines() if s.strip()]
    text = lines[0] if lines else "(no message)"
    return text if len(text) <= 300 else text[:297] + "..."


def _place(e: Exception) -> str:
    """`` (at FILE:LINE, in FUNCTION)`` of the innermost frame outside JAX (the law's, or the
    qjax helper it called), or nothing."""
    frames = [f for f in traceback.extract_tb(e.__traceback__) if not f.filename.startswith(_JAX_DIR) and f.filename != __file__]
    if not frames:
        return ""
    f = frames[-1]
    return f" (at {os.path.basename(f.filename)}:{f.lineno}, in {f.name})"


def _kind(x) -> str:
    return f"{jnp.result_type(x).name}{list(jnp.shape(x))}" if _is_value(x) else type(x).__name__


def _is_value(x) -> bool:
    return isinstance(x, (jax.Array, int, float, bool, complex)) or hasattr(x, "dtype") and hasattr(x, "shape")


def _values(out, *args) -> str | None:
    for path, leaf in jax.tree_util.tree_flatten_with_path(out)[0]:
        if not _is_value(leaf):
            return f"returned a {type(leaf).__name__} at {jax.tree_util.keystr(path) or 'its top'}; it must return JAX values (a NamedTuple of scalars)"
    return None


def _scalars(out, cls) -> str | None:
    if not isinstance(out, cls):
        return f"must return a qjax.controllers.common.{cls.__name__}, got a {type(out).__name__}"
    for field, x in zip(cls._fields, out):
        if not _is_value(x) or jnp.shape(x) != () or not jnp.issubdtype(jnp.result_type(x), jnp.floating):
            return f"returned {cls.__name__}.{field} as {_kind(x)}; each field is one floating-point scalar per rollout"
    return None


def _control(out, state, *args) -> str | None:
    if not (isinstance(out, tuple) and not hasattr(out, "_fields") and len(out) == 2):
        return f"must return a pair (Command, next state), got a {type(out).__name__}"
    cmd, nxt = out
    problem = _scalars(cmd, Command)
    if problem:
        return problem.replace("must return", "must return first", 1)
    given, got = jax.tree_util.tree_structure(state), jax.tree_util.tree_structure(nxt)
    if given != got:
        return f"returned a next state of structure {got}, where the state it was given (initial_state()'s) is {given}"
    for (path, a), b in zip(jax.tree_util.tree_flatten_with_path(state)[0], jax.tree.leaves(nxt)):
        if not _is_value(b) or jnp.shape(a) != jnp.shape(b) or jnp.result_type(a) != jnp.result_type(b):
            return f"returned the next state's {jax.tree_util.keystr(path) or 'value'} as {_kind(b)}, where the state it was given has {_kind(a)}"
    return None


def _estimates(out, *args) -> str | None:
    return _scalars(out, Estimates)


# calls whose jaxpr maps their inputs and outputs one to one (followed into); any other
# equation with a sub-jaxpr (a loop, a conditional) reads every input once any output is live
_CALLS = ("pjit", "jit", "closed_call", "core_call", "custom_jvp_call", "custom_vjp_call", "checkpoint", "remat")


def unread_inputs(closed) -> list[bool]:
    """Per input of a closed jaxpr, whether no output depends on it. Sound, not exact: a loop
    or a conditional counts as reading all its inputs, so an input called unread is unread."""
    return [not r for r in _reads(closed.jaxpr, (True,) * len(closed.jaxpr.outvars), {})]


def _reads(jaxpr, wanted: tuple, memo: dict) -> tuple:
    """Per input of ``jaxpr``, whether an output in ``wanted`` depends on it (memoised per
    jaxpr and ``wanted``: a call's jaxpr recurs at every call site)."""
    key = (id(jaxpr), wanted)
    if key not in memo:
        live = {v for v, w in zip(jaxpr.outvars, wanted) if w and not hasattr(v, "val")}
        for eqn in reversed(jaxpr.eqns):
            out = tuple(v in live for v in eqn.outvars)
            if not (any(out) or eqn.effects):
                continue
            inner = _call_jaxpr(eqn)
            reads = (True,) * len(eqn.invars) if inner is None else _reads(inner, out, memo)
            live |= {v for v, r in zip(eqn.invars, reads) if r and not hasattr(v, "val")}
        memo[key] = (jaxpr, tuple(v in live for v in jaxpr.invars))  # the jaxpr is kept so that its id stays its own
    return memo[key][1]


def _call_jaxpr(eqn):
    if eqn.primitive.name not in _CALLS:
        return None
    subs = [getattr(v, "jaxpr", v) for v in eqn.params.values() if hasattr(v, "eqns") or hasattr(getattr(v, "jaxpr", None), "eqns")]
    fits = [j for j in subs if len(j.invars) == len(eqn.invars) and len(j.outvars) == len(eqn.outvars)]
    return fits[0] if fits else None
