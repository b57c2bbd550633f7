"""The paper's tables, printed from the code and the records, never retyped.

- :func:`hyperparameter_table` (tab:hyper_parameters): read from :mod:`dimreturn.config`, by
  building each env's :class:`~dimreturn.config.Config` at a budget, so it shows exactly what a
  run uses.
- :func:`computation_time_table` (tab:computation_times): wall-clock per H, method and env
  group from the records' timings.
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd

from dimreturn.analysis.labels import method_label
from dimreturn.config import CONTINUOUS_ENVS, ENV_LABELS, ENV_PRESETS, TIME_TABLE_METHODS, Config, parse_method

#: The paper's env groups of tab:computation_times (Hopper and Walker2d share a row group).
ENV_GROUPS = {
    "inverted_pendulum": "InvertedPendulum", "cartpole_swingup": "Cartpole SwingUp",
    "hopper": "Hopper & Walker2d", "walker2d": "Hopper & Walker2d", "halfcheetah": "HalfCheetah",
    "breakout": "Breakout", "freeway": "Freeway", "asterix": "Asterix", "space_invaders": "SpaceInvaders",
}

# (row label, where the value lives): "cfg.<field>" on the Config, "agent.<field>" on its
# ContinuousHyper / DQNHyper, "model.<field>" on the EnsembleHyper of an ensemble config.
_PAPER_ROWS = [  # tab:hyper_parameters, in the paper's order
    ("policy learning rate", "agent.actor_lr"), ("critic learning rate", "agent.critic_lr"),
    ("α learning rate", "agent.alpha_lr"), ("target network τ", "agent.tau"),
    ("Retrace λ", "agent.retrace_lambda"), ("number parallel envs", "cfg.num_envs"),
    ("min replay size", "cfg.min_replay"), ("minibatch size", "cfg.batch_size"),
    ("discount γ", "cfg.gamma"), ("action repeat", "cfg.action_repeat"),
]
_CONTINUOUS_EXTRA = [
    ("α init", "agent.alpha_init"), ("target entropy / |A|", "agent.target_entropy_scale"),
    ("hidden layers (actor, critic)", "agent.hidden"), ("updates per collected transition", "agent.updates_per_step"),
    ("DDPG exploration noise", "agent.exploration_noise"), ("max replay size", "cfg.max_replay"),
    ("env steps (collected transitions)", "cfg.total_steps"), ("episode length (simulator steps)", "cfg.episode_length"),
    ("evaluations per run", "cfg.num_evals"), ("evaluation envs", "cfg.eval_envs"), ("seeds", "cfg.seeds"),
]
_ENSEMBLE_ROWS = [
    ("model: ensemble members", "model.members"), ("model: hidden layers", "model.hidden"),
    ("model: learning rate", "model.lr"), ("model: weight decay", "model.weight_decay"),
    ("model: log-variance bounds (init)", ("model.logvar_min_init", "model.logvar_max_init")),
    ("model: bound penalty", "model.logvar_bound_penalty"), ("model: minibatch size", "model.batch_size"),
    ("model: updates per collected transition", "model.updates_per_step"),
    ("model: held-out fraction", "model.holdout_fraction"), ("model: pretraining steps", "model.pretrain_steps"),
]
_DQN_ROWS = [
    ("learning rate", "agent.lr"), ("optimizer", "agent.optimizer"), ("target update period (frames)", "agent.target_period"),
    ("ε start", "agent.eps_start"), ("ε end", "agent.eps_end"), ("ε decay (frames)", "agent.eps_steps"),
    ("evaluation ε", "agent.eval_eps"), ("conv features (3x3)", "agent.conv_features"), ("hidden units", "agent.hidden"),
    ("Retrace λ", "agent.retrace_lambda"), ("updates per collected transition", "agent.updates_per_step"),
    ("number parallel envs", "cfg.num_envs"), ("min replay size", "cfg.min_replay"), ("max replay size", "cfg.max_replay"),
    ("minibatch size", "cfg.batch_size"), ("discount γ", "cfg.gamma"), ("env steps (frames)", "cfg.total_steps"),
    ("evaluations per run", "cfg.num_evals"), ("evaluation envs", "cfg.eval_envs"), ("seeds", "cfg.seeds"),
]


def format_value(v: Any) -> str:
    """Table formatting: 3e-4 for small floats, 2^16 for large powers of two, 1,000,000 for
    large integers, '2 x 256' for repeated layer widths."""
    if isinstance(v, tuple):
        if len(set(v)) == 1 and len(v) > 1:
            return f"{len(v)} x {v[0]}"
        return ", ".join(format_value(x) for x in v)
    if isinstance(v, bool) or v is None or isinstance(v, str):
        return str(v)
    if isinstance(v, int):
        if v >= 1024 and v & (v - 1) == 0:
            return f"2^{int(math.log2(v))}"
        return f"{v:,}" if v >= 10_000 else str(v)
    if isinstance(v, float):
        if v != 0 and abs(v) < 1e-2:
            m, e = f"{v:.1e}".split("e")
            return f"{float(m):g}e{int(e)}"
        return f"{v:g}"
    return str(v)


def _get(cfg: Config, path) -> Any:
    if isinstance(path, tuple):
        return tuple(_get(cfg, p) for p in path)
    where, name = path.split(".")
    obj = {"cfg": cfg, "agent": cfg.dqn if cfg.discrete else cfg.continuous, "model": cfg.ensemble}[where]
    return getattr(obj, name)


def hyperparameter_table(envs: Sequence[str] | None = None, *, budget: str = "paper", extended: bool = True,
                         ensemble: bool = True, formatted: bool = True) -> pd.DataFrame:
    """tab:hyper_parameters: rows are parameters, columns envs (default: the five continuous
    envs; pass :data:`~dimreturn.config.DISCRETE_ENVS` for the DQN table). Values come from the
    :class:`~dimreturn.config.Config` each env resolves to at ``budget`` (``'paper'``: the
    paper's values). The first rows are the paper's table in its order; ``extended`` adds the
    remaining settings a run uses, ``ensemble`` the learned model's. ``formatted`` gives strings
    (3e-4, 2^16); otherwise the raw values."""
    envs = list(CONTINUOUS_ENVS if envs is None else envs)
    families = {ENV_PRESETS[e].family for e in envs}
    if len(families) != 1:
        raise ValueError(f"envs {envs} mix continuous and discrete envs; make one table per family")
    discrete = families == {"minatar"}
    if discrete:
        rows = _DQN_ROWS
        configs = {e: Config(env=e, agent="dqn", budget=budget) for e in envs}
    else:
        rows = _PAPER_ROWS + (_CONTINUOUS_EXTRA if extended else [])
        configs = {e: Config(env=e, agent="sac", budget=budget) for e in envs}
    data = {label: [_get(configs[e], path) for e in envs] for label, path in rows}
    if ensemble and not discrete:
        model_cfgs = {e: Config(env=e, agent="sac", expansion="critic", model="ensemble", horizon=1, budget=budget)
                      for e in envs}
        data.update({label: [_get(model_cfgs[e], path) for e in envs] for label, path in _ENSEMBLE_ROWS})
    df = pd.DataFrame.from_dict(data, orient="index", columns=[ENV_LABELS.get(e, e) for e in envs])
    df.index.name = "parameter"
    df.attrs["budget"] = budget
    return df.map(format_value) if formatted else df


def format_duration(seconds: float) -> str:
    """'45s', '12m', '1h20m', '278h' (the paper's style: minutes below an hour)."""
    if seconds is None or not np.isfinite(seconds):
        return "–"
    s = float(seconds)
    if s < 60:
        return f"{s:.0f}s"
    m = int(round(s / 60))
    if m < 60:
        return f"{m}m"
    h, m = divmod(m, 60)
    return f"{h}h" if m == 0 else f"{h}h{m:02d}m"


def computation_time_table(records: pd.DataFrame, *, include_compile: bool = False, per_seed: bool = False,
                           env_groups: Mapping[str, str] | None = None, formatted: bool = True) -> pd.DataFrame:
    """tab:computation_times from records with columns env, method, horizon, run_s, compile_s,
    seeds, device: rows (env group, method), columns H, values the wall-clock of a run (all its
    seeds, vmapped in one program) -- ``run_s``, plus ``compile_s`` with ``include_compile``,
    divided by ``seeds`` with ``per_seed``; the mean over the envs of a group (Hopper &
    Walker2d share one, as in the paper). The H = 0 run (method = the agent) fills the H = 0
    column of every method of its agent. Timings from several devices get a leading device
    level (they are not comparable). ``df.attrs['device']`` names the device(s)."""
    need = {"env", "method", "horizon", "run_s", "compile_s", "seeds", "device"}
    if need - set(records):
        raise ValueError(f"records lack columns {sorted(need - set(records))}")
    groups = {**ENV_GROUPS, **dict(env_groups or {})}
    r = records.copy()
    r["seconds"] = r["run_s"] + (r["compile_s"] if include_compile else 0.0)
    if per_seed:
        r["seconds"] = r["seconds"] / r["seeds"]
    r["group"] = r["env"].map(lambda e: groups.get(e, e))
    r["agent"] = r["method"].map(lambda m: parse_method(m)[0])
    base = r[r["horizon"] == 0]
    exp = r[r["horizon"] > 0]
    # The baseline belongs to every method of its agent.
    rows = [exp]
    for method in exp["method"].unique():
        agent = parse_method(method)[0]
        b = base[(base["agent"] == agent) & (base["method"] == agent)]
        rows.append(b.assign(method=method))
        own = base[base["method"] == method]
        if len(own):
            rows.append(own)
    r = pd.concat(rows, ignore_index=True) if len(exp) else base
    multi_device = r["device"].nunique() > 1
    index = (["device"] if multi_device else []) + ["group", "method"]
    table = r.pivot_table(index=index, columns="horizon", values="seconds", aggfunc="mean")
    order = {g: i for i, g in enumerate(dict.fromkeys(groups.values()))}
    method_rank = {parse_method(f"sac-{m}")[1:]: i for i, m in enumerate(TIME_TABLE_METHODS)}  # (expansion, model)

    def sort_key(idx):
        if idx.name == "group":
            return idx.map(lambda v: order.get(v, len(order)))
        if idx.name == "method":  # the paper's order: CE, AE, Retrace
            return idx.map(lambda v: (parse_method(v)[0], method_rank.get(parse_method(v)[1:], 99), v))
        return idx
    table = table.sort_index(key=sort_key)
    table.index = table.index.set_levels(
        [lvl.map(method_label) if name == "method" else lvl for lvl, name in zip(table.index.levels, table.index.names)])
    table.columns.name = "H"
    table.attrs["device"] = ", ".join(sorted(r["device"].astype(str).unique()))
    table.attrs["unit"] = ("seconds per seed" if per_seed else "seconds per run (all seeds)") + (
        ", compile included" if include_compile else ", compile excluded")
    return table.map(format_duration) if formatted else table
