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

Streaming: a requirement is evaluated at t = 0 only, so each temporal operator at the top (not
inside another) reduces to a running min or max over its window, 6 scalars in the carry
whatever the horizon. A nested operator (the ``F[0,c]`` of ``G[a,b] F[0,c] f``) is a *stream*:
its value at sample j needs samples up to ``j + c``, so it comes out ``c`` steps late, from a ring
of its operand's last values as long as its window; ``&`` and ``|`` delay the faster side to the
slower. Memory per rollout is bounded by the nested windows' lengths, never by the horizon
(:func:`memory`).

The smooth robustness replaces every min and max over n terms (the samples of a window, or the
two sides of ``&`` / ``|``) by the log-mean-exp with temperature ``beta``,
``softmin(x) = -log(mean exp(-beta x)) / beta`` (``softmax`` alike): it lies between the min and
the mean, tends to the min as beta grows, and is differentiable everywhere. (The log-sum-exp
without the mean lies below the min by up to ``log(n) / beta``, which over a window of
thousands of samples would swamp the margin.) It serves gradients, the exact one verdicts.
"""

from __future__ import annotations

import math
import re
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

_TOKEN = re.compile(r"\s*(?:(?P<num>[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)|(?P<op><=|>=|->|[<>!&|()\[\],])|(?P<name>[A-Za-z_][A-Za-z0-9_]*))")
COMPARE = ("<", "<=", ">", ">=")
MAX_DEPTH = 64  # operators and parentheses nested in one another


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
        self.toks, self.i, self.signals, self.depth = _tokens(text), 0, signals, 0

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
            a_b = self.interval(col)
            if a_b is None:  # the grammar's U always has one (it unpacked None: a TypeError's traceback)
                raise FormulaError(self.peek()[2], "U needs an interval: f U[a,b] g")
            return ("U", *a_b, left, self.unary(), col)
        return left

    def interval(self, col):
        if self.peek()[1] != "[":
            return None
        self.take("[")
        a = self.number()
        self.take(",")
        b = self.number()
        self.take("]")
        if not 0 <= a <= b:
            raise FormulaError(col, f"interval [{a:g}, {b:g}]: needs 0 <= a <= b")
        return a, b

    def unary(self):
        self.depth += 1  # each operator or parenthesis nests one level (deep nesting overflowed Python's stack)
        try:
            if self.depth > MAX_DEPTH:
                raise FormulaError(self.peek()[2], f"nested deeper than {MAX_DEPTH} operators and parentheses")
            return self._unary()
        finally:
            self.depth -= 1

    def _unary(self):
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
        return ("atom", name, op[1], self.number())

    def number(self) -> float:
        _, text, col = self.take(kind="num")
        if not math.isfinite(value := float(text)):  # 1e400: accepted, it was simulated as inf
            raise FormulaError(col, f"{text} is not a finite number")
        return value


def parse(text: str, signals) -> tuple:
    """The formula's syntax tree (nested tuples, hashable); :class:`FormulaError` names the column."""
    p = _Parser(text, signals)
    tree = p.formula()
    p.take(kind="end")
    return tree


def atoms_of(node) -> list[tuple]:
    """The formula's atoms ``("atom", signal, comparison, threshold)``, left to right."""
    if node[0] == "atom":
        return [node]
    children = {"not": node[1:2], "and": node[1:3], "or": node[1:3], "G": node[3:4], "F": node[3:4], "U": node[3:5]}[node[0]]
    return [a for c in children for a in atoms_of(c)]


def signals_of(node) -> set[str]:
    return {a[1] for a in atoms_of(node)}


# ----------------------------------------------------------------------------- the monitor


class Window(NamedTuple):
    """One temporal operator read at t = 0 (or a state formula: F[0, 0]), in control steps,
    over operand streams (:class:`Stream`) that lag the samples by ``delay`` steps."""

    kind: str  # "G", "F" or "U"
    first: int
    last: int
    operand: "Stream"  # U: the left operand
    right: "Stream | None" = None  # U: the right one
    delay: int = 0  # the operands' common lag (the faster one is delayed to it)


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
        ops = (stream(node[3], dt),) + ((stream(node[4], dt),) if kind == "U" else ())
        delay = max(o.delay for o in ops)
        ops = tuple(_delayed(o, delay) for o in ops)
        if last + delay > n_steps - 1:
            reach = (last + delay) * dt
            raise FormulaError(node[-1], f"interval [{a:g}, {b:g}] s reaches past the horizon ({(n_steps - 1) * dt:g} s)"
                               + (f": with the operators inside it, to {reach:g} s" if delay else ""))  # fmt: skip
        return (Window(kind, first, last, ops[0], ops[1] if kind == "U" else None, delay),)
    return (Window("F", 0, 0, _State(node)),)


def memory(node, dt: float, n_steps: int) -> int:
    """Scalars per rollout that a formula's monitor carries: 6 per operator read at t = 0 plus
    its operand streams' rings (a ring per nested operator, as long as its window)."""
    return sum(6 + w.operand.size + (w.right.size if w.right is not None else 0) for w in windows(node, dt, n_steps))


# ----------------------------------------------------------------------------- streams (nested operators)


def _temporal(node) -> bool:
    return node[0] in ("G", "F", "U") or (node[0] in ("not", "and", "or") and any(_temporal(c) for c in node[1:] if isinstance(c, tuple)))


def stream(node, dt: float) -> "Stream":
    """A sub-formula as a stream of its robustness: the value at sample ``j`` comes out at step
    ``j + delay`` (a nested operator looks ``b`` steps ahead, so it lags by ``b``)."""
    if not _temporal(node):
        return _State(node)
    kind = node[0]
    if kind == "not":
        return _Neg(stream(node[1], dt))
    if kind in ("and", "or"):
        l, r = stream(node[1], dt), stream(node[2], dt)
        d = max(l.delay, r.delay)
        return _Bool(kind == "and", _delayed(l, d), _delayed(r, d))
    if node[1] is None:
        raise FormulaError(node[-1], f"{kind} inside another operator needs an interval ({kind}[a,b])")
    a, b = _steps(node[1], dt, node[-1]), _steps(node[2], dt, node[-1])
    if kind == "U":
        l, r = stream(node[3], dt), stream(node[4], dt)
        d = max(l.delay, r.delay)
        return _Until(a, b, _delayed(l, d), _delayed(r, d))
    return _Win(kind == "G", a, b, stream(node[3], dt))


def _lme(x, s, axis=-1):
    """log-mean-exp: ``log(mean exp(s x)) / s`` (s = -beta: the smooth min, +beta: the max)."""
    m = jnp.max(s * x, axis=axis, keepdims=True)
    return (jnp.squeeze(m, axis) + jnp.log(jnp.mean(jnp.exp(s * x - m), axis=axis))) / s


def _push(ring, x):
    return jnp.concatenate([ring[1:], x[None]])


class _State:
    """A state formula: its robustness at the current sample (no lag, no memory)."""

    delay, size = 0, 0

    def __init__(self, f):
        self.f = f

    def init(self, zero):
        return ()

    def step(self, st, sig, beta):
        return (), state_robustness(self.f, sig), state_robustness(self.f, sig, beta)


class _Neg:
    def __init__(self, child):
        self.child, self.delay, self.size = child, child.delay, child.size

    def init(self, zero):
        return self.child.init(zero)

    def step(self, st, sig, beta):
        st, x, xs = self.child.step(st, sig, beta)
        return st, -x, -xs


class _Delay:
    """A stream held back ``d`` steps by a ring of its last values."""

    def __init__(self, child, d):
        self.child, self.d, self.delay, self.size = child, d, child.delay + d, child.size + 2 * d

    def init(self, zero):
        ring = jnp.zeros((self.d,), zero.dtype) + zero
        return (self.child.init(zero), ring, ring)

    def step(self, st, sig, beta):
        inner, ring, ring_s = st
        inner, x, xs = self.child.step(inner, sig, beta)
        return (inner, _push(ring, x), _push(ring_s, xs)), ring[0], ring_s[0]


def _delayed(s, d):
    return s if d == s.delay else _Delay(s, d - s.delay)


class _Bool:
    def __init__(self, is_min, l, r):  # noqa: E741
        self.is_min, self.l, self.r, self.delay, self.size = is_min, l, r, l.delay, l.size + r.size

    def init(self, zero):
        return (self.l.init(zero), self.r.init(zero))

    def step(self, st, sig, beta):
        sl, x, xs = self.l.step(st[0], sig, beta)
        sr, y, ys = self.r.step(st[1], sig, beta)
        return (sl, sr), _pair(self.is_min, x, y, None), _pair(self.is_min, xs, ys, beta)


class _Win:
    """``G[a,b]`` / ``F[a,b]`` inside another operator: the min / max over a ring of the
    operand's last ``b - a + 1`` values (they are ``j + a .. j + b`` for ``j`` = now - delay)."""

    def __init__(self, is_min, a, b, child):
        self.is_min, self.a, self.b, self.child = is_min, a, b, child
        self.delay, self.size = child.delay + b, child.size + 2 * (b - a + 1)

    def init(self, zero):
        ring = jnp.zeros((self.b - self.a + 1,), zero.dtype) + zero
        return (self.child.init(zero), ring, ring)

    def step(self, st, sig, beta):
        inner, ring, ring_s = st
        inner, x, xs = self.child.step(inner, sig, beta)
        ring, ring_s = _push(ring, x), _push(ring_s, xs)
        value = jnp.min(ring) if self.is_min else jnp.max(ring)
        return (inner, ring, ring_s), value, _lme(ring_s, -beta if self.is_min else beta)


class _Until:
    """``l U[a,b] r`` inside another operator, over rings of both operands' last ``b + 1``
    values (``j .. j + b``): ``max over p in [a, b] of min(r_p, min over q < p of l_q)``."""

    def __init__(self, a, b, l, r):  # noqa: E741
        self.a, self.b, self.l, self.r = a, b, l, r
        self.delay, self.size = l.delay + b, l.size + r.size + 4 * (b + 1)

    def init(self, zero):
        ring = jnp.zeros((self.b + 1,), zero.dtype) + zero
        return (self.l.init(zero), self.r.init(zero), ring, ring, ring, ring)

    def step(self, st, sig, beta):
        sl, sr, lr, lrs, rr, rrs = st
        sl, x, xs = self.l.step(sl, sig, beta)
        sr, y, ys = self.r.step(sr, sig, beta)
        lr, lrs, rr, rrs = _push(lr, x), _push(lrs, xs), _push(rr, y), _push(rrs, ys)
        inf = jnp.full((1,), jnp.inf, x.dtype)
        prefix = jnp.concatenate([inf, jax.lax.cummin(lr)[:-1]])  # min over q < p
        value = jnp.max(jnp.minimum(rr, prefix)[self.a:])
        # the smooth prefix min over q < p: a cumulative log-mean-exp (p = 0: none, the right operand alone)
        c = jax.lax.cumlogsumexp(-beta * lrs)[:-1] - jnp.log(jnp.arange(1, self.b + 1, dtype=x.dtype))
        cand_s = jnp.concatenate([rrs[:1], _pair(True, rrs[1:], -c / beta, beta)])
        return (sl, sr, lr, lrs, rr, rrs), value, _lme(cand_s[self.a:], beta)


Stream = _State | _Neg | _Delay | _Bool | _Win | _Until


def _steps(x: float, dt: float, col: int) -> int:
    if x / dt > 2**53:  # 1e308 s: past any horizon (round() of an infinite quotient raised OverflowError)
        raise FormulaError(col, f"{x:g} s reaches past the horizon")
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
    operand), smooth as log-sum-exp pairs ``(max, sum)`` of ``sign * beta * x``, and the
    operand streams' states."""

    value: Any
    prefix: Any
    s_max: Any
    s_sum: Any
    p_max: Any
    p_sum: Any
    streams: tuple = ()


FLOOR = -1e30  # a log-sum-exp's running max before its first term (finite: no NaN in its gradient)


def initial(win: Window, zero) -> Acc:
    inf = zero + jnp.inf
    streams = (win.operand.init(zero),) + ((win.right.init(zero),) if win.right is not None else ())
    return Acc(inf if win.kind == "G" else -inf, inf, zero + FLOOR, zero, zero + FLOOR, zero, streams)


def _lse_add(m, s, x):
    m2 = jnp.maximum(m, x)
    return m2, s * jnp.exp(m - m2) + jnp.exp(x - m2)


def update(win: Window, acc: Acc, k, sig: dict, beta) -> Acc:
    """One step ``k``: the operands' value at sample ``i = k - delay``, folded into the window
    if ``first <= i <= last``."""
    i = k - win.delay
    inside = (i >= win.first) & (i <= win.last)
    sl, x, xs = win.operand.step(acc.streams[0], sig, beta)
    if win.kind == "U":
        sr, y, ys = win.right.step(acc.streams[1], sig, beta)
        cand = jnp.minimum(y, acc.prefix)  # the prefix covers t'' < t' (i not yet in it)
        count = jnp.maximum(i, 1).astype(x.dtype)  # samples 0 .. i-1 in the prefix
        p_soft = jnp.where(acc.p_sum > 0, -(acc.p_max + jnp.log(jnp.where(acc.p_sum > 0, acc.p_sum, 1.0) / count)) / beta, jnp.inf)
        cand_s = jnp.where(jnp.isfinite(p_soft), _pair(True, ys, jnp.where(jnp.isfinite(p_soft), p_soft, 0.0), beta), ys)
        sm, ss = _lse_add(acc.s_max, acc.s_sum, beta * cand_s)
        pm, ps = _lse_add(acc.p_max, acc.p_sum, -beta * xs)
        prefix_on = (i >= 0) & (i <= win.last)  # the prefix runs from sample 0
        return Acc(jnp.where(inside, jnp.maximum(acc.value, cand), acc.value), jnp.where(prefix_on, jnp.minimum(acc.prefix, x), acc.prefix),
                   jnp.where(inside, sm, acc.s_max), jnp.where(inside, ss, acc.s_sum),
                   jnp.where(prefix_on, pm, acc.p_max), jnp.where(prefix_on, ps, acc.p_sum), (sl, sr))  # fmt: skip
    sign = -1.0 if win.kind == "G" else 1.0
    sm, ss = _lse_add(acc.s_max, acc.s_sum, sign * beta * xs)
    value = jnp.minimum(acc.value, x) if win.kind == "G" else jnp.maximum(acc.value, x)
    return Acc(jnp.where(inside, value, acc.value), acc.prefix, jnp.where(inside, sm, acc.s_max), jnp.where(inside, ss, acc.s_sum),
               acc.p_max, acc.p_sum, (sl,))  # fmt: skip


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
