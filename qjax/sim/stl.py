"""Requirements in Signal Temporal Logic: the language, and its robustness computed while the
rollout runs (no trace stored).

Grammar (loosest first; ``->`` is right-associative, the others left)::

    formula := implies
    implies := or ("->" implies)?
    or      := and ("|" and)*
    and     := until ("&" until)*
    until   := unary ("U" interval unary)?
    unary   := "!" unary | ("G" | "F") interval? unary | "(" formula ")" | atom
    atom    := SIGNAL ("<" | "<=" | ">" | ">=") NUMBER
    interval:= "[" NUMBER "," NUMBER "]"          (seconds from the time the operator is read)

``G`` without an interval is the whole horizon. The discrete-time space robustness (Donzé and
Maler 2010) on the samples ``t_k = k T``: ``s < c`` and ``s <= c`` give ``c - s``, ``s > c`` and
``s >= c`` give ``s - c``; ``!`` negates, ``&`` / ``|`` take the min / max,
``G[a,b] f`` the min and ``F[a,b] f`` the max of ``f`` over ``t + [a, b]``, and
``f U[a,b] g`` is ``max over t' in t + [a, b] of min(g(t'), min over t <= t'' < t' of f(t''))``
(rtamt's discrete-time semantics, against which it is tested). A requirement holds when its
robustness at t = 0 is positive.

Streaming: a requirement is evaluated at t = 0 only, so each temporal operator whose operand is
a state formula (no temporal operator inside) reduces to a running min or max over its window,
one or two scalars in the carry whatever the horizon. Temporal operators nested inside another
(``G[a,b] F[0,c] f``) need a sliding window over the inner operator's values and are refused for
now, with that message.

The smooth robustness replaces every min and max over n terms (the samples of a window, or the
two sides of ``&`` / ``|``) by the log-mean-exp with temperature ``beta``,
``softmin(x) = -log(mean exp(-beta x)) / beta`` (``softmax`` alike): it lies between the min and
the mean, tends to the min as beta grows, and is differentiable everywhere. (The log-sum-exp
without the mean lies below the min by up to ``log(n) / beta``, which over a window of
thousands of samples would swamp the margin.) It serves gradients, the exact one verdicts.
"""

from __future__ import annotations

import re
from typing import Any, NamedTuple

import jax.numpy as jnp

_TOKEN = re.compile(r"\s*(?:(?P<num>[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)|(?P<op><=|>=|->|[<>!&|()\[\],])|(?P<name>[A-Za-z_][A-Za-z0-9_]*))")
COMPARE = ("<", "<=", ">", ">=")


class FormulaError(ValueError):
    """A formula that does not parse or check: ``column`` is 1-based."""

    def __init__(self, column: int, message: str):
        super().__init__(f"column {column}: {message}")
        self.column = column


def _tokens(text: str) -> list[tuple[str, str, int]]:
    out, pos = [], 0
    while pos < len(text):
        if text[pos:].strip() == "":
            break
        m = _TOKEN.match(text, pos)
        if m is None or m.end() == pos:
            col = pos + len(text[pos:]) - len(text[pos:].lstrip()) + 1
            raise FormulaError(col, f"unexpected character {text[col - 1]!r}")
        kind = m.lastgroup
        out.append((kind, m.group(kind), m.start(kind) + 1))
        pos = m.end()
    out.append(("end", "", len(text) + 1))
    return out


class _Parser:
    def __init__(self, text: str, signals):
        self.toks, self.i, self.signals = _tokens(text), 0, signals

    def peek(self):
        return self.toks[self.i]

    def take(self, value=None, kind=None):
        tok = self.toks[self.i]
        if (value is not None and tok[1] != value) or (kind is not None and tok[0] != kind):
            want = repr(value) if value is not None else {"num": "a number", "name": "a signal"}.get(kind, kind)
            raise FormulaError(tok[2], f"expected {want}, got {tok[1]!r}" if tok[0] != "end" else f"expected {want} at the end")
        self.i += 1
        return tok

    def formula(self):
        left = self.disjunction()
        if self.peek()[1] == "->":
            self.take("->")
            return ("or", ("not", left), self.formula())
        return left

    def disjunction(self):
        node = self.conjunction()
        while self.peek()[1] == "|":
            self.take("|")
            node = ("or", node, self.conjunction())
        return node

    def conjunction(self):
        node = self.until()
        while self.peek()[1] == "&":
            self.take("&")
            node = ("and", node, self.until())
        return node

    def until(self):
        left = self.unary()
        if self.peek() == ("name", "U", self.peek()[2]):
            col = self.take("U")[2]
            a, b = self.interval(col)
            return ("U", a, b, left, self.unary(), col)
        return left

    def interval(self, col):
        if self.peek()[1] != "[":
            return None
        self.take("[")
        a = float(self.take(kind="num")[1])
        self.take(",")
        b = float(self.take(kind="num")[1])
        self.take("]")
        if not 0 <= a <= b:
            raise FormulaError(col, f"interval [{a:g}, {b:g}]: needs 0 <= a <= b")
        return a, b

    def unary(self):
        kind, value, col = self.peek()
        if value == "!":
            self.take("!")
            return ("not", self.unary())
        if kind == "name" and value in ("G", "F"):
            self.take()
            a_b = self.interval(col)
            return (value, *(a_b or (None, None)), self.unary(), col)
        if value == "(":
            self.take("(")
            node = self.formula()
            self.take(")")
            return node
        return self.atom()

    def atom(self):
        kind, name, col = self.take(kind="name")
        if name not in self.signals:
            raise FormulaError(col, f"unknown signal {name!r}; known: {', '.join(self.signals)}")
        op = self.peek()
        if op[1] not in COMPARE:
            raise FormulaError(op[2], f"expected a comparison ({' '.join(COMPARE)}) after {name}")
        self.take()
        value = float(self.take(kind="num")[1])
        return ("atom", name, op[1], value)


def parse(text: str, signals) -> tuple:
    """The formula's syntax tree (nested tuples, hashable); :class:`FormulaError` names the column."""
    p = _Parser(text, signals)
    tree = p.formula()
    p.take(kind="end")
    _check_nesting(tree, inside=False)
    return tree


def _check_nesting(node, inside: bool) -> None:
    kind = node[0]
    if kind in ("G", "F", "U"):
        if inside:
            raise FormulaError(node[-1], f"{kind} inside another temporal operator (e.g. G[a,b] F[0,c] f) is not supported yet")
        for child in (node[3], node[4]) if kind == "U" else (node[3],):
            _check_nesting(child, True)
    elif kind in ("and", "or"):
        _check_nesting(node[1], inside)
        _check_nesting(node[2], inside)
    elif kind == "not":
        _check_nesting(node[1], inside)


def signals_of(node) -> set[str]:
    if node[0] == "atom":
        return {node[1]}
    children = {"not": node[1:2], "and": node[1:3], "or": node[1:3], "G": node[3:4], "F": node[3:4], "U": node[3:5]}[node[0]]
    return set().union(*(signals_of(c) for c in children))


def horizon_of(node) -> float:
    """How far into the future (s) the formula reads; ``G`` without an interval: 0 (the whole horizon)."""
    if node[0] == "atom":
        return 0.0
    if node[0] in ("G", "F", "U"):
        return node[2] or 0.0
    return max(horizon_of(c) for c in node[1:] if isinstance(c, tuple))


# ----------------------------------------------------------------------------- the monitor


class Window(NamedTuple):
    """One temporal operator at t = 0 (or a state formula: F[0, 0]), in control steps."""

    kind: str  # "G", "F" or "U"
    first: int
    last: int
    operand: tuple  # the state formula (U: the left one)
    right: tuple | None = None  # U: the right one


def windows(node, dt: float, n_steps: int) -> tuple[Window, ...]:
    """The temporal operators read at t = 0, in the order :func:`combine` folds them."""
    kind = node[0]
    if kind in ("and", "or"):
        return windows(node[1], dt, n_steps) + windows(node[2], dt, n_steps)
    if kind == "not":
        return windows(node[1], dt, n_steps)
    if kind in ("G", "F", "U"):
        a, b = (0.0, (n_steps - 1) * dt) if node[1] is None else (node[1], node[2])
        first, last = _steps(a, dt, node[-1]), _steps(b, dt, node[-1])
        if last > n_steps - 1:
            raise FormulaError(node[-1], f"interval [{a:g}, {b:g}] s reaches past the horizon ({(n_steps - 1) * dt:g} s)")
        return (Window(kind, first, last, node[3], node[4] if kind == "U" else None),)
    return (Window("F", 0, 0, node),)


def _steps(x: float, dt: float, col: int) -> int:
    k = round(x / dt)
    if abs(k * dt - x) > 1e-9 * max(1.0, abs(x)):
        raise FormulaError(col, f"{x:g} s is not a whole number of control periods ({dt:g} s)")
    return int(k)


def state_robustness(node, sig: dict, beta=None):
    """Robustness of a state formula at one sample (``beta``: the smooth one)."""
    kind = node[0]
    if kind == "atom":
        _, name, op, c = node
        return (c - sig[name]) if op in ("<", "<=") else (sig[name] - c)
    if kind == "not":
        return -state_robustness(node[1], sig, beta)
    a, b = state_robustness(node[1], sig, beta), state_robustness(node[2], sig, beta)
    return _pair(kind == "and", a, b, beta)


def _pair(is_min: bool, a, b, beta):
    if beta is None:
        return jnp.minimum(a, b) if is_min else jnp.maximum(a, b)
    s = -beta if is_min else beta  # log-mean-exp of two, stable
    m = jnp.maximum(s * a, s * b)
    return (m + jnp.log(0.5 * (jnp.exp(s * a - m) + jnp.exp(s * b - m)))) / s


class Acc(NamedTuple):
    """A window's running values: exact ``value`` (and ``prefix``: U's running min of its left
    operand), smooth as log-sum-exp pairs ``(max, sum)`` of ``sign * beta * x``."""

    value: Any
    prefix: Any
    s_max: Any
    s_sum: Any
    p_max: Any
    p_sum: Any


FLOOR = -1e30  # a log-sum-exp's running max before its first term (finite: no NaN in its gradient)


def initial(win: Window, zero) -> Acc:
    inf = zero + jnp.inf
    return Acc(inf if win.kind == "G" else -inf, inf, zero + FLOOR, zero, zero + FLOOR, zero)


def _lse_add(m, s, x):
    m2 = jnp.maximum(m, x)
    return m2, s * jnp.exp(m - m2) + jnp.exp(x - m2)


def update(win: Window, acc: Acc, k, sig: dict, beta) -> Acc:
    """One sample ``k``: fold it into the window if ``first <= k <= last``."""
    inside = (k >= win.first) & (k <= win.last)
    x = state_robustness(win.operand, sig)
    xs = state_robustness(win.operand, sig, beta)
    if win.kind == "U":
        y, ys = state_robustness(win.right, sig), state_robustness(win.right, sig, beta)
        cand = jnp.minimum(y, acc.prefix)  # the prefix covers t'' < t' (k not yet in it)
        count = jnp.maximum(k, 1).astype(x.dtype)  # samples 0 .. k-1 in the prefix
        p_soft = jnp.where(acc.p_sum > 0, -(acc.p_max + jnp.log(jnp.where(acc.p_sum > 0, acc.p_sum, 1.0) / count)) / beta, jnp.inf)
        cand_s = jnp.where(jnp.isfinite(p_soft), _pair(True, ys, jnp.where(jnp.isfinite(p_soft), p_soft, 0.0), beta), ys)
        sm, ss = _lse_add(acc.s_max, acc.s_sum, beta * cand_s)
        pm, ps = _lse_add(acc.p_max, acc.p_sum, -beta * xs)
        before = k < win.first  # the prefix runs from 0
        return Acc(jnp.where(inside, jnp.maximum(acc.value, cand), acc.value), jnp.minimum(acc.prefix, x),
                   jnp.where(inside, sm, acc.s_max), jnp.where(inside, ss, acc.s_sum),
                   jnp.where(inside | before, pm, acc.p_max), jnp.where(inside | before, ps, acc.p_sum))  # fmt: skip
    sign = -1.0 if win.kind == "G" else 1.0
    sm, ss = _lse_add(acc.s_max, acc.s_sum, sign * beta * xs)
    value = jnp.minimum(acc.value, x) if win.kind == "G" else jnp.maximum(acc.value, x)
    return acc._replace(value=jnp.where(inside, value, acc.value), s_max=jnp.where(inside, sm, acc.s_max), s_sum=jnp.where(inside, ss, acc.s_sum))


def final(win: Window, acc: Acc, beta) -> tuple:
    """``(exact, smooth)`` robustness of one window."""
    sign = -1.0 if win.kind == "G" else 1.0
    n = win.last - win.first + 1
    return acc.value, sign * (acc.s_max + jnp.log(acc.s_sum / n)) / beta


def combine(node, values: list, beta=None):
    """The boolean structure above the windows, folded over their values (in :func:`windows` order)."""
    kind = node[0]
    if kind in ("and", "or"):
        a = combine(node[1], values, beta)
        b = combine(node[2], values, beta)
        return _pair(kind == "and", a, b, beta)
    if kind == "not":
        return -combine(node[1], values, beta)
    return values.pop(0)


# the signals a requirement can name: unit, meaning (their values come from qjax.rollout)
SIGNALS = {
    "t": ("s", "time"),
    "pos_err": ("m", "|p_d - p| of O_b"), "err_x": ("m", "x of p_d - p"), "err_y": ("m", "y of p_d - p"), "err_z": ("m", "z of p_d - p"),
    "x": ("m", "position of O_b"), "y": ("m", ""), "altitude": ("m", "z of O_b"),
    "speed": ("m/s", "|v| of O_b, inertial"), "vx": ("m/s", "inertial velocity"), "vy": ("m/s", ""), "vz": ("m/s", ""),
    "tilt": ("deg", "angle between z_b and the vertical"), "roll": ("deg", "ZYX"), "pitch": ("deg", "ZYX"),
    "yaw_err": ("deg", "psi_d - psi, wrapped"),
    "p": ("deg/s", "body rate about x_b"), "q": ("deg/s", "about y_b"), "r": ("deg/s", "about z_b"), "rate": ("deg/s", "|omega|"),
    "rotor_max": ("rad^2/s^2", "largest commanded w^2"), "rotor_min": ("rad^2/s^2", "smallest commanded w^2"),
    "saturated": ("0/1", "1 where a rotor command is clipped"),
    "gamma_x": ("N", "the law's horizontal force estimate"), "gamma_y": ("N", ""), "gamma_z": ("N", "its vertical force estimate"),
    "com_x": ("m", "its CoM estimate"), "com_y": ("m", ""), "mass_est": ("kg", "its mass estimate (NaN: none)"),
    "attached": ("0/1", "1 while a payload is on board (payload scenario)"), "gust": ("0/1", "1 while the gust blows"),
    "since_gust": ("s", "time since the gust ended (negative before; -1e9 without a gust)"),
    "since_payload": ("s", "time since the payload event (negative before; -1e9 without one)"),
}  # fmt: skip
