"""Names and numbers for readers: the paper's spelling of envs and methods, and how a number and
its interval are written, shared by figures, tables and the verdicts' prose (so that code
deciding a verdict needs no plotting library, and every page writes a number the same way)."""

from __future__ import annotations

import numpy as np

from dimreturn.config import ENV_LABELS, method_name, parse_method

#: The words of every verdict on a claim of the paper (:mod:`dimreturn.analysis.findings`, the
#: saturating-horizon table of :mod:`dimreturn.analysis.beyond`): the run's evidence supports it,
#: contradicts it, cannot decide it (its intervals overlap, or the grid is too short), or lacks
#: the measurement.
HOLDS, FAILS, UNSETTLED, UNMEASURED = "holds", "does not hold", "not settled", "not measured"
VERDICTS = (HOLDS, FAILS, UNSETTLED, UNMEASURED)

#: The envs in the paper's order.
ENV_ORDER = tuple(ENV_LABELS)
_EXPANSION = {"critic": "CE", "actor": "AE", "retrace": "Retrace"}
_MODEL = {"oracle": "oracle", "ensemble": "NN"}


def env_label(env: str) -> str:
    """'inverted_pendulum' -> 'InvertedPendulum' (the paper's spelling)."""
    return ENV_LABELS.get(env, env.replace("_", " ").title())


def expansion_label(expansion: str) -> str:
    """'critic' -> 'CE', 'actor' -> 'AE', 'retrace' -> 'Retrace' (the paper's abbreviations)."""
    return _EXPANSION[expansion]


def family_label(agent: str, expansion: str) -> str:
    """A method family without its model: ('sac', 'critic') -> 'SAC-CE'."""
    return method_label(method_name(agent, expansion, None))


def method_label(method: str, agent: bool = True) -> str:
    """'sac-ce-oracle' -> 'SAC-CE (oracle)'; 'sac-ae-ensemble' -> 'SAC-AE (NN)'; 'sac' -> 'SAC'.
    With ``agent=False`` the agent prefix is dropped ('CE (oracle)')."""
    name, expansion, model = parse_method(method)
    out = name.upper()
    if expansion != "none":
        out = f"{out}-{_EXPANSION[expansion]}" if agent else _EXPANSION[expansion]
    if model is not None:
        out += f" ({_MODEL.get(model, model)})"
    return out


def num(x: float | None, digits: int = 3, signed: bool = False) -> str:
    """A number in prose: 3 significant digits (with its sign, ``signed``), 'n/a' for None or NaN."""
    if x is None or not np.isfinite(x):
        return "n/a"
    return f"{x:+.{digits}g}" if signed else f"{x:.{digits}g}"


def ci(lo: float, hi: float, estimate: float | None = None) -> str:
    """An interval in prose, '95 % CI 1.2 to 3.4' (after the estimate where given: '2.1 (95 % CI 1.2
    to 3.4)'). Every interval of the book is a 95 % one (:mod:`dimreturn.analysis.intervals`)."""
    text = f"95 % CI {num(lo)} to {num(hi)}"
    return text if estimate is None else f"{num(estimate)} ({text})"


def ci_cell(estimate: float, lo: float, hi: float) -> str:
    """An estimate and its 95 % interval in a table cell: '0.52 (0.40–0.63)', two decimals."""
    return f"{estimate:.2f} ({lo:.2f}–{hi:.2f})"
