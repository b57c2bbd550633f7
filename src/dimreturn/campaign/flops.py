"""Floating-point operations of a JAX program, counted on its jaxpr; the FLOPs of one update.

Why not XLA's ``cost_analysis()``: it counts each loop body *once*, whatever its trip count, so
an update whose target rolls H steps through the simulator inside a ``lax.scan`` (and brax's
own scans inside each step) is counted as if it took one step, and the count hardly grows with
H (``benchmarks/sac.py`` counts only the loop-free updates for that reason). Here the jaxpr of
``jax.make_jaxpr`` is walked instead, from abstract shapes only (nothing is compiled or run),
and every loop body is multiplied by its trip count.

Conventions (:func:`count_jaxpr`):

* ``dot_general``: ``2 * batch * M * N * K``, i.e. 2 x output elements x contracted size (a
  multiply and an add per term, as XLA counts it);
* ``conv_general_dilated``: 2 x output elements x kernel spatial size x input channels per
  group;
* elementwise arithmetic, comparisons and ``select_n``: one per output element; transcendental
  functions (exp, log, tanh, sqrt, erf_inv, pow, ...) too, and they are also tallied apart in
  ``transcendentals`` (XLA reports them *only* there, not in its flops); ``integer_pow`` is its
  multiplications by repeated squaring (``x**2``: 1, ``x**3``: 2, as XLA expands it);
* reductions (``reduce_sum``, ``reduce_max``, ``argmax``, ``cumsum``, ...): one per *input*
  element (XLA counts input minus output elements, so a reduction here is higher by its output
  size);
* only floating-point work is a FLOP: an operation whose operands and results are all integer
  or boolean (index arithmetic, masks, the threefry bit mixing of ``random_bits``) goes to
  ``integer_ops`` instead (XLA counts the integer ones in its flops), and ``random_bits`` itself,
  whose jaxpr hides its implementation, counts nothing;
* data movement (reshape, broadcast, slice, gather, scatter, concatenate, pad, convert, copy)
  counts nothing;
* ``scan``: its body x ``length``; ``while``: body x trip count and condition x (trip count + 1)
  where the trip count is static: a counter carried with a known start, a constant step and a
  comparison against a known bound (``fori_loop`` with traced bounds lowers to this; with Python
  bounds it is a ``scan``). A condition that ANDs such a bound with a data-dependent test (a
  solver's tolerance) is counted at the bound, an upper bound of the work (``bounded_loops``); a
  loop with no derivable bound is counted once and reported in ``unbounded_loops``, with the
  FLOPs of that one pass in ``unbounded_flops``: where they are not 0 the count is a lower bound
  (a loop of integer work only, such as a game's search for a free slot, leaves it exact);
* ``cond`` / ``switch``: the most expensive branch (under ``vmap`` a ``cond`` becomes a
  ``select_n`` of both branches, already in the jaxpr);
* every other primitive with sub-jaxprs (``jit``/``pjit``, ``custom_jvp_call``,
  ``custom_vjp_call``, ``remat``, ``closed_call``, ...): its sub-jaxprs, once each;
* dead code is removed first (JAX's ``dce_jaxpr``, recursively), as XLA would remove it;
* a primitive without a rule counts nothing and is listed in ``unknown``.

:func:`flops_per_update` applies this to one gradient update of a config (one seed):
:meth:`dimreturn.rl.train.Train.update` traced on the shapes of the run's state. The FLOPs inside
:data:`dimreturn.rl.models.MODEL_SCOPE` (each step of the dynamics model within a rollout: the
simulator for the oracle, the ensemble for the learned model) are counted apart as
``model_flops``, the model's share of the update.

Tracing one config's update takes one to ten seconds (the simulator's step is traced anew for
every config), so the counts of the figures' grids at every budget are committed in
``src/dimreturn/measured/flops.json`` (:class:`FlopTable`), made by ``python -m dimreturn.cli flops --write``;
:func:`update_count` reads a count there when the table was made with the packages installed
now, and traces the config otherwise. ``tests/test_flops.py`` compares two of its smoke entries
(SAC-CE-oracle, DQN) with a fresh trace, which a change of the networks, the targets or the
simulator fails; regenerate the table after such a change.
"""

from __future__ import annotations

import json
import math
import os
import re
import sys
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import jax
import numpy as np
import pandas as pd
from jax.extend import core as jcore

from dimreturn.config import Config
from dimreturn.files import write_atomic

# ----- primitive tables -------------------------------------------------------------------------
TRANSCENDENTAL = frozenset({
    "exp", "exp2", "log", "log1p", "expm1", "tanh", "logistic", "sin", "cos", "tan", "asin", "acos", "atan",
    "atan2", "sinh", "cosh", "asinh", "acosh", "atanh", "erf", "erfc", "erf_inv", "lgamma", "digamma", "igamma",
    "igammac", "igamma_grad_a", "random_gamma_grad", "bessel_i0e", "bessel_i1e", "polygamma", "zeta", "pow",
    "sqrt", "rsqrt", "cbrt",
})
ELEMENTWISE = frozenset({
    "add", "add_any", "sub", "mul", "div", "rem", "max", "min", "neg", "abs", "sign", "floor", "ceil", "round",
    "nextafter", "square", "reciprocal", "is_finite", "eq", "ne", "lt", "le", "gt", "ge", "eq_to", "lt_to", "le_to",
    "select_n", "clamp",
    "and", "or", "not", "xor", "shift_left", "shift_right_logical", "shift_right_arithmetic", "population_count",
    "clz", "conj", "real", "imag", "complex", "copysign", "logaddexp",
}) | TRANSCENDENTAL
REDUCTIONS = frozenset({
    "reduce_sum", "reduce_max", "reduce_min", "reduce_prod", "reduce_and", "reduce_or", "reduce_xor", "argmax",
    "argmin", "cumsum", "cumprod", "cummax", "cummin", "cumlogsumexp", "reduce",
})
DATA_MOVEMENT = frozenset({
    "reshape", "broadcast_in_dim", "transpose", "squeeze", "expand_dims", "slice", "dynamic_slice",
    "dynamic_update_slice", "gather", "scatter", "concatenate", "pad", "iota", "convert_element_type",
    "bitcast_convert_type", "copy", "copy_p", "device_put", "stop_gradient", "rev", "tile", "split", "stack",
    "unstack", "random_wrap", "random_unwrap", "random_seed", "random_split", "random_fold_in", "random_bits",
    "random_key_data", "threefry2x32", "sharding_constraint", "mesh_cast", "reshard", "pvary", "optimization_barrier",
    "reduce_precision", "squeeze_p", "full_like", "zeros_like", "empty", "axis_index", "debug_callback",
    "name", "broadcast", "real_p", "sort_key",
})
#: Scatters that combine (one operation per update element).
SCATTER_COMBINE = frozenset({"scatter-add", "scatter_add", "scatter-mul", "scatter_mul", "scatter-min",
                             "scatter_min", "scatter-max", "scatter_max"})
#: Primitives with a rule of :func:`_eqn_cost`, whatever sub-jaxprs they carry (a generic
#: reduction's or a scatter's combining function is applied per element, not once).
_RULED = ELEMENTWISE | REDUCTIONS | SCATTER_COMBINE | DATA_MOVEMENT | {
    "dot_general", "conv_general_dilated", "integer_pow", "sort", "argsort", "reduce_window_sum",
    "reduce_window_max", "reduce_window_min", "reduce_window"}
#: Comparison primitives a loop counter can be tested with, as ``counter OP bound``.
_COMPARE = {"lt", "le", "gt", "ge", "ne"}
_FLIP = {"lt": "gt", "le": "ge", "gt": "lt", "ge": "le", "ne": "ne"}


@dataclass
class FlopCount:
    """What :func:`count_jaxpr` counted (see the module docstring for the conventions).

    ``flops``: floating-point operations, transcendentals included; ``transcendentals``: the part
    of ``flops`` in transcendental functions; ``integer_ops``: integer and boolean operations
    (not FLOPs); ``scoped_flops``: the part of ``flops`` under the named scope asked for;
    ``static_loops`` / ``bounded_loops`` / ``unbounded_loops``: ``while`` loops (each counted once
    however often it runs) with a static trip count, counted at a static bound of a data-dependent
    exit, and counted once for want of a bound; ``unbounded_flops``: the FLOPs of the one pass
    counted of the last kind; ``unknown``: primitives counted as nothing."""

    flops: int = 0
    transcendentals: int = 0
    integer_ops: int = 0
    scoped_flops: int = 0
    static_loops: int = 0
    bounded_loops: int = 0
    unbounded_loops: int = 0
    unbounded_flops: int = 0
    unknown: Counter = field(default_factory=Counter)

    def add(self, other: "FlopCount", times: int = 1) -> None:
        self.flops += times * other.flops
        self.transcendentals += times * other.transcendentals
        self.integer_ops += times * other.integer_ops
        self.scoped_flops += times * other.scoped_flops
        self.static_loops += other.static_loops
        self.bounded_loops += other.bounded_loops
        self.unbounded_loops += other.unbounded_loops
        self.unbounded_flops += times * other.unbounded_flops
        self.unknown.update(other.unknown)


# ----- helpers ----------------------------------------------------------------------------------
def _size(aval) -> int:
    shape = getattr(aval, "shape", ())
    return int(np.prod(shape, dtype=np.int64)) if shape else 1


def _is_float(aval) -> bool:
    dtype = getattr(aval, "dtype", None)
    if dtype is None:
        return False
    try:
        return bool(np.issubdtype(dtype, np.inexact))
    except TypeError:  # extended dtypes (PRNG keys)
        return False


def _floating(eqn) -> bool:
    return any(_is_float(v.aval) for v in list(eqn.invars) + list(eqn.outvars))


def _subjaxprs(value) -> list:
    """The jaxprs in one eqn param (a jaxpr, a closed jaxpr, or a tuple of them)."""
    out = []
    for v in value if isinstance(value, (tuple, list)) else (value,):
        if isinstance(v, jcore.ClosedJaxpr):
            out.append(v)
        elif isinstance(v, jcore.Jaxpr):
            out.append(jcore.ClosedJaxpr(v, ()))
    return out


def _in_scope(eqn, scope: str | None) -> bool:
    """Whether ``eqn`` was traced inside ``jax.named_scope(scope)`` (through vmap, jvp, transpose)."""
    if scope is None:
        return False
    return re.search(rf"(^|[/(]){re.escape(scope)}([/)]|$)", str(eqn.source_info.name_stack)) is not None


def _lookup(table: dict, x) -> Any:
    """``table.get(x)`` for a jaxpr atom (literals are not hashable, and are no table's key)."""
    return None if isinstance(x, jcore.Literal) else table.get(x)


def _known_scalar(x, env: dict) -> Any:
    """The value of a literal or of a variable known to hold a constant scalar, else None."""
    if isinstance(x, jcore.Literal):
        val = x.val
    else:
        val = env.get(x)
    if val is None:
        return None
    arr = np.asarray(val)
    return arr.item() if arr.size == 1 else None


_FOLD = {"add": np.add, "sub": np.subtract, "mul": np.multiply, "max": np.maximum, "min": np.minimum}


def _propagate(eqn, env: dict) -> None:
    """Constant folding of scalar integer arithmetic, enough to see a loop bound computed from
    literals (``n - 1``, a converted Python int)."""
    name = eqn.primitive.name
    if len(eqn.outvars) != 1 or _size(eqn.outvars[0].aval) != 1:
        return
    vals = [_known_scalar(x, env) for x in eqn.invars]
    if any(v is None for v in vals):
        return
    if name in _FOLD and len(vals) == 2:
        env[eqn.outvars[0]] = _FOLD[name](vals[0], vals[1]).item()
    elif name == "neg":
        env[eqn.outvars[0]] = -vals[0]
    elif name in ("convert_element_type", "squeeze", "reshape", "broadcast_in_dim", "copy", "copy_p") and vals:
        env[eqn.outvars[0]] = vals[0]


# ----- while loops ------------------------------------------------------------------------------
def _conjuncts(jaxpr, var) -> list:
    """The comparison eqns whose AND is ``var`` (an opaque term is ``None``)."""
    producer = {v: e for e in jaxpr.eqns for v in e.outvars}
    out, todo = [], [var]
    while todo:
        v = todo.pop()
        e = _lookup(producer, v)
        if e is None:
            out.append(None)
        elif e.primitive.name == "and":
            todo.extend(e.invars)
        elif e.primitive.name in _COMPARE and len(e.invars) == 2:
            out.append(e)
        elif e.primitive.name in ("convert_element_type", "squeeze", "reshape") and len(e.invars) == 1:
            todo.append(e.invars[0])
        else:
            out.append(None)
    return out


def _trips(op: str, start, bound, step) -> int | None:
    """Iterations of ``i = start; while i OP bound: i += step``, or None if it never ends."""
    if step == 0:
        return None
    if op == "ne":
        q, r = divmod(bound - start, step)
        return q if r == 0 and q >= 0 else None
    if op in ("lt", "le"):
        if step < 0:
            return None
        end = bound + (1 if op == "le" else 0)
        return max(0, math.ceil((end - start) / step))
    if step > 0:  # gt / ge with a positive step never ends
        return None
    end = bound - (1 if op == "ge" else 0)
    return max(0, math.ceil((start - end) / -step))


def while_trip_count(eqn, env: dict) -> tuple[int | None, bool]:
    """(trip count, exact) of a ``while`` eqn: exact when every term of its condition is a
    counter test, a bound (not exact) when a counter test is ANDed with another term, (None, False)
    when no counter test is found. A counter is a carried scalar with a known start whose body
    adds a known constant to it; its bound is a literal, a known constant or a carried value the
    body passes through unchanged."""
    p = eqn.params
    cond, body = p["cond_jaxpr"], p["body_jaxpr"]
    nc, nb = p["cond_nconsts"], p["body_nconsts"]
    ins = list(eqn.invars)
    cond_consts, body_consts, init = ins[:nc], ins[nc:nc + nb], ins[nc + nb:]
    c_env = {v: val for v, val in zip(cond.jaxpr.constvars, cond.consts)}
    for v, x in zip(cond.jaxpr.invars[:nc], cond_consts):
        if (val := _known_scalar(x, env)) is not None:
            c_env[v] = val
    for e in cond.jaxpr.eqns:
        _propagate(e, c_env)
    b_env = {v: val for v, val in zip(body.jaxpr.constvars, body.consts)}
    for v, x in zip(body.jaxpr.invars[:nb], body_consts):
        if (val := _known_scalar(x, env)) is not None:
            b_env[v] = val
    producer = {v: e for e in body.jaxpr.eqns for v in e.outvars}
    carry_c = {v: k for k, v in enumerate(cond.jaxpr.invars[nc:])}
    carry_b = body.jaxpr.invars[nb:]

    def step_of(k):  # the constant the body adds to carry k, or None
        out = body.jaxpr.outvars[k]
        e = _lookup(producer, out)
        if e is None or e.primitive.name not in ("add", "sub") or len(e.invars) != 2:
            return None
        a, b = e.invars
        sign = 1 if e.primitive.name == "add" else -1
        if a is carry_b[k] and (s := _known_scalar(b, b_env)) is not None:
            return sign * s
        if e.primitive.name == "add" and b is carry_b[k] and (s := _known_scalar(a, b_env)) is not None:
            return s
        return None

    def value_of(x):  # a known bound: literal, constant, or an invariant carried value
        if (v := _known_scalar(x, c_env)) is not None:
            return v
        k = _lookup(carry_c, x)
        if k is not None and body.jaxpr.outvars[k] is carry_b[k]:
            return _known_scalar(init[k], env)
        return None

    trips, opaque = [], False
    for term in _conjuncts(cond.jaxpr, cond.jaxpr.outvars[0]):
        found = None
        if term is not None:
            a, b = term.invars
            for counter, other, op in ((a, b, term.primitive.name), (b, a, _FLIP[term.primitive.name])):
                k = _lookup(carry_c, counter)
                if k is None:
                    continue
                start, step, bound = _known_scalar(init[k], env), step_of(k), value_of(other)
                if None not in (start, step, bound):
                    found = _trips(op, start, bound, step)
                    break
        if found is None:
            opaque = True
        else:
            trips.append(found)
    if not trips:
        return None, False
    return min(trips), not opaque


# ----- the walk ---------------------------------------------------------------------------------
def _eqn_cost(eqn, acc: FlopCount) -> None:
    """The cost of one primitive without sub-jaxprs, added to ``acc`` (without scope)."""
    name = eqn.primitive.name
    out = sum(_size(v.aval) for v in eqn.outvars)
    if name == "dot_general":
        (lc, _), _ = eqn.params["dimension_numbers"]
        lhs = eqn.invars[0].aval.shape
        n = 2 * out * int(np.prod([lhs[d] for d in lc], dtype=np.int64))
    elif name == "conv_general_dilated":
        rhs = eqn.invars[1].aval.shape
        out_feature_dim = eqn.params["dimension_numbers"].rhs_spec[0]
        n = 2 * out * int(np.prod(rhs, dtype=np.int64)) // rhs[out_feature_dim]
    elif name == "integer_pow":
        y = abs(int(eqn.params["y"]))
        n = out * max(1, y.bit_length() - 1 + bin(y).count("1") - 1 + (eqn.params["y"] < 0))
    elif name in ELEMENTWISE:
        n = out
    elif name in REDUCTIONS:
        n = sum(_size(v.aval) for v in eqn.invars if hasattr(v.aval, "shape"))
    elif name in SCATTER_COMBINE:
        n = _size(eqn.invars[2].aval) if len(eqn.invars) > 2 else out
    elif name in ("sort", "argsort"):
        dim = eqn.params.get("dimension", -1)
        shape = eqn.invars[0].aval.shape
        length = shape[dim] if shape else 1
        n = _size(eqn.invars[0].aval) * max(1, math.ceil(math.log2(max(length, 2))))
    elif name in ("reduce_window_sum", "reduce_window_max", "reduce_window_min", "reduce_window"):
        n = out * int(np.prod(eqn.params["window_dimensions"], dtype=np.int64))
    else:  # data movement
        return
    if _floating(eqn):
        acc.flops += n
        if name in TRANSCENDENTAL:
            acc.transcendentals += n
    else:
        acc.integer_ops += n


def _walk(closed, scope: str | None, in_scope: bool, env: dict) -> FlopCount:
    jaxpr = closed.jaxpr
    env = dict(env)
    for v, c in zip(jaxpr.constvars, closed.consts):
        if np.size(c) == 1:
            env[v] = c
    acc = FlopCount()
    for eqn in jaxpr.eqns:
        scoped = in_scope or _in_scope(eqn, scope)
        part = FlopCount()
        name = eqn.primitive.name
        p = eqn.params
        if name == "scan":
            body = p["jaxpr"]
            sub_env = {v: val for v, x in zip(body.jaxpr.invars[:p["num_consts"]], eqn.invars[:p["num_consts"]])
                       if (val := _known_scalar(x, env)) is not None}
            part.add(_walk(body, scope, scoped, sub_env), int(p["length"]))
        elif name == "while":
            trips, exact = while_trip_count(eqn, env)
            nc, nb = p["cond_nconsts"], p["body_nconsts"]
            c_env = {v: val for v, x in zip(p["cond_jaxpr"].jaxpr.invars[:nc], eqn.invars[:nc])
                     if (val := _known_scalar(x, env)) is not None}
            b_env = {v: val for v, x in zip(p["body_jaxpr"].jaxpr.invars[:nb], eqn.invars[nc:nc + nb])
                     if (val := _known_scalar(x, env)) is not None}
            body = _walk(p["body_jaxpr"], scope, scoped, b_env)
            cond = _walk(p["cond_jaxpr"], scope, scoped, c_env)
            if trips is None:
                part.unbounded_loops += 1
                part.unbounded_flops += body.flops + cond.flops
                trips = 1
            elif exact:
                part.static_loops += 1
            else:
                part.bounded_loops += 1
            part.add(body, trips)
            part.add(cond, trips + 1)
        elif name == "cond":
            branches = [_walk(b, scope, scoped, {}) for b in p["branches"]]
            part.add(max(branches, key=lambda c: (c.flops, c.integer_ops)))
        elif name in _RULED:
            _eqn_cost(eqn, part)
            _propagate(eqn, env)
        else:
            subs = [j for v in p.values() for j in _subjaxprs(v)]
            for sub in subs:
                sub_env = {v: val for v, x in zip(sub.jaxpr.invars, eqn.invars)
                           if (val := _known_scalar(x, env)) is not None} if len(subs) == 1 else {}
                part.add(_walk(sub, scope, scoped, sub_env))
            if not subs:
                part.unknown[name] += 1
        if scoped:
            part.scoped_flops = part.flops
        acc.add(part)
    return acc


def _dce(closed):
    """``closed`` without dead code (JAX's recursive ``dce_jaxpr``; unchanged where unavailable)."""
    try:
        from jax._src.interpreters import partial_eval as pe
    except ImportError:  # pragma: no cover - a JAX without the private module
        return closed
    jaxpr, used = pe.dce_jaxpr(closed.jaxpr, [True] * len(closed.jaxpr.outvars), instantiate=True)
    del used  # the constvars are kept, the inputs may go unused
    return jcore.ClosedJaxpr(jaxpr, closed.consts)


def count_jaxpr(closed, scope: str | None = None, dce: bool = True) -> FlopCount:
    """The operations of a ``jax.make_jaxpr`` result (conventions: the module docstring);
    ``scope``: also count the FLOPs traced inside ``jax.named_scope(scope)`` (``scoped_flops``)."""
    return _walk(_dce(closed) if dce else closed, scope, False, {})


def count(fn: Callable, *args, scope: str | None = None, dce: bool = True, **kwargs) -> FlopCount:
    """:func:`count_jaxpr` of ``fn(*args, **kwargs)``; the arguments may be
    ``jax.ShapeDtypeStruct`` (nothing is computed)."""
    return count_jaxpr(jax.make_jaxpr(lambda *a: fn(*a, **kwargs))(*args), scope=scope, dce=dce)


# ----- one update of a config -------------------------------------------------------------------
@dataclass(frozen=True)
class UpdateCount:
    """The count of one gradient update of one seed of ``key``'s config (:func:`update_count`):
    ``flops`` in all, ``model_flops`` of them in the dynamics model's steps (the simulator for the
    oracle), and the counter's caveats (``unbounded_loops``: while loops counted once, which make
    ``flops`` a lower bound where their one pass holds FLOPs, ``unbounded_flops``; ``unknown``:
    primitives counted as nothing)."""

    key: str
    flops: int
    model_flops: int
    transcendentals: int
    integer_ops: int
    static_loops: int
    bounded_loops: int
    unbounded_loops: int
    unbounded_flops: int
    unknown: tuple[str, ...]
    trace_s: float


_CACHE: dict[str, UpdateCount] = {}

#: The packages whose versions decide a jaxpr, hence a count (a table made with others is not read).
PACKAGES = ("jax", "jaxlib", "brax", "gymnax", "flax", "optax", "mujoco")
#: The grids whose counts :class:`FlopTable` keeps: the ones the cost figures are drawn from.
TABLE_GRIDS = ("sac_main", "dqn_main")


def default_table_path() -> Path:
    """``$DIMRETURN_FLOPS`` or the package's ``measured/flops.json`` (:func:`dimreturn.files.measured_table`)."""
    from dimreturn.files import measured_table

    return measured_table("flops.json", "DIMRETURN_FLOPS")


def package_versions() -> dict[str, str | None]:
    """The installed versions of :data:`PACKAGES`."""
    from dimreturn.campaign import provenance

    return {name: version for name, version in provenance.package_versions().items() if name in PACKAGES}


class FlopTable:
    """Committed counts by config key, with the package versions they were traced with."""

    def __init__(self, counts: Iterable[UpdateCount] = (), packages: dict | None = None):
        self.counts: dict[str, UpdateCount] = {c.key: c for c in counts}
        self.packages = dict(packages) if packages is not None else package_versions()

    @classmethod
    def load(cls, path: str | os.PathLike | None = None) -> "FlopTable":
        path = Path(path) if path else default_table_path()
        if not path.is_file():
            return cls()
        data = json.loads(path.read_text())
        return cls((UpdateCount(**{**c, "unknown": tuple(c["unknown"]), "trace_s": 0.0}) for c in data["counts"]),
                   data["packages"])

    def save(self, path: str | os.PathLike | None = None) -> Path:
        path = Path(path) if path else default_table_path()
        counts = [{k: v for k, v in asdict(c).items() if k != "trace_s"} for c in
                  sorted(self.counts.values(), key=lambda c: c.key)]
        text = json.dumps(dict(packages=self.packages, counts=counts), indent=1, sort_keys=True) + "\n"
        return write_atomic(path, text.encode())

    @property
    def current(self) -> bool:
        """Whether the table was traced with the packages installed now."""
        return self.packages == package_versions()


_TABLE: FlopTable | None = None


def _table() -> FlopTable:
    global _TABLE
    if _TABLE is None:
        _TABLE = FlopTable.load()
    return _TABLE


def update_count(config: Config, table: bool = True) -> UpdateCount:
    """:class:`UpdateCount` of one gradient update of ``config``'s agent, one seed:
    :meth:`dimreturn.rl.train.Train.update` (the agent's update with its divergence check) traced
    with ``jax.make_jaxpr`` on the shapes of the run's state (``jax.eval_shape`` of its init; no
    training, no compilation). Cached in-process by ``config.key``; ``table``: read from the
    committed :class:`FlopTable` when it has the key and was made with the installed packages.
    A learned model's own training steps (between env steps, not in the update) are not part of
    it."""
    if config.key in _CACHE:
        return _CACHE[config.key]
    if table and _table().current and config.key in _table().counts:
        return _table().counts[config.key]
    return trace_count(config)


def trace_count(config: Config) -> UpdateCount:
    """:func:`update_count` of ``config`` traced now (the table unread), and cached in-process."""
    from dimreturn.rl.models import MODEL_SCOPE
    from dimreturn.rl.train import Train

    t0 = time.perf_counter()
    train = Train(config)  # its update is one seed's, whatever the config's seed count
    key = jax.random.PRNGKey(0)
    state = jax.eval_shape(train.init, key)
    c = count(train.update, state, jax.ShapeDtypeStruct(key.shape, key.dtype), scope=MODEL_SCOPE)
    out = UpdateCount(config.key, c.flops, c.scoped_flops, c.transcendentals, c.integer_ops, c.static_loops,
                      c.bounded_loops, c.unbounded_loops, c.unbounded_flops, tuple(sorted(c.unknown)),
                      time.perf_counter() - t0)
    _CACHE[config.key] = out
    return out


def flops_per_update(config: Config) -> float:
    """FLOPs of one gradient update of ``config``'s agent (one seed): :func:`update_count`."""
    return float(update_count(config).flops)


def flops_table(configs: Iterable[Config], table: bool = True) -> pd.DataFrame:
    """One row per distinct config (:func:`update_count`; ``table``: read the committed table):
    key, env, method, horizon, particles, batch_size, flops_per_update, model_flops_per_update,
    transcendentals, integer_ops, static_loops, bounded_loops, unbounded_loops, unbounded_flops,
    unknown (comma-separated), trace_s (seconds it took to trace; 0 for a count read from the table)."""
    rows = []
    for config in {c.key: c for c in configs}.values():
        u = update_count(config, table)
        rows.append(dict(key=u.key, env=config.env, method=config.method, horizon=config.horizon,
                         particles=config.particles, batch_size=config.batch_size, flops_per_update=float(u.flops),
                         model_flops_per_update=float(u.model_flops), transcendentals=float(u.transcendentals),
                         integer_ops=float(u.integer_ops), static_loops=u.static_loops, bounded_loops=u.bounded_loops,
                         unbounded_loops=u.unbounded_loops, unbounded_flops=float(u.unbounded_flops),
                         unknown=", ".join(u.unknown), trace_s=u.trace_s))
    return pd.DataFrame(rows, columns=["key", "env", "method", "horizon", "particles", "batch_size",
                                       "flops_per_update", "model_flops_per_update", "transcendentals",
                                       "integer_ops", "static_loops", "bounded_loops", "unbounded_loops",
                                       "unbounded_flops", "unknown", "trace_s"])


def with_flops(timing: pd.DataFrame, configs: Iterable[Config],
               count_fn: Callable[[Config], UpdateCount] | None = None) -> pd.DataFrame:
    """``timing`` (rows with a ``key`` column, e.g. :func:`dimreturn.analysis.tidy.timing_records`)
    with ``flops_per_update`` and ``model_flops_per_update`` columns, counted from the config of
    each row's key (:func:`update_count`, or ``count_fn``); rows whose key is not among
    ``configs`` get NaN. The records are only read: the counts are computed, not stored."""
    by_key = {c.key: c for c in configs}
    count_fn = count_fn or update_count
    counts = {k: count_fn(by_key[k]) for k in dict.fromkeys(timing["key"]) if k in by_key}
    flops = [float(counts[k].flops) if k in counts else np.nan for k in timing["key"]]
    model = [float(counts[k].model_flops) if k in counts else np.nan for k in timing["key"]]
    return timing.assign(flops_per_update=np.asarray(flops, float), model_flops_per_update=np.asarray(model, float))


def write_table(budgets: Sequence[str], grids: Sequence[str] = TABLE_GRIDS,
                path: str | os.PathLike | None = None) -> Path:
    """Trace every config of ``grids`` at ``budgets`` and write them as the :class:`FlopTable` at
    ``path`` (default :func:`default_table_path`), keeping its other entries when it was made
    with the installed packages."""
    from dimreturn.campaign.grids import GRIDS

    old = FlopTable.load(path)
    table = old if old.current else FlopTable()
    for budget in budgets:
        for config in {c.key: c for g in grids for c in GRIDS[g].configs(budget)}.values():
            u = table.counts[config.key] = trace_count(config)
            print(f"{budget} {config.env} {config.method} H={config.horizon} P={config.particles}: "
                  f"{u.flops:.4g} FLOPs ({u.model_flops:.3g} in the model), traced in {u.trace_s:.1f} s",
                  file=sys.stderr, flush=True)
    return table.save(path)
