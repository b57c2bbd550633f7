"""Experiment configuration: one frozen, validated dataclass per run.

A :class:`Config` names a point of the paper's grid (env, agent, expansion, model, horizon,
particles, gamma) plus the budget it runs at. Everything else -- step counts, batch sizes,
learning rates -- is filled in at construction from the per-env paper presets
(:data:`ENV_PRESETS`, the paper's Table ``tab:hyper_parameters``) and the budget
(:data:`BUDGETS`), so a stored ``config.json`` is complete and its hash is a stable key.

Bad values raise :class:`ValueError` naming the field, the value and what is allowed, before
anything is compiled.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from typing import Any, Mapping

CONTINUOUS_ENVS = ("inverted_pendulum", "cartpole_swingup", "hopper", "walker2d", "halfcheetah")
DISCRETE_ENVS = ("breakout", "freeway", "asterix", "space_invaders")
ENVS = CONTINUOUS_ENVS + DISCRETE_ENVS
#: The envs' names in the paper's spelling, for figures and tables.
ENV_LABELS = {
    "inverted_pendulum": "InvertedPendulum", "cartpole_swingup": "Cartpole SwingUp", "hopper": "Hopper",
    "walker2d": "Walker2d", "halfcheetah": "HalfCheetah", "breakout": "Breakout", "freeway": "Freeway",
    "asterix": "Asterix", "space_invaders": "SpaceInvaders",
}
AGENTS = ("sac", "ddpg", "dqn")
EXPANSIONS = ("none", "critic", "actor", "retrace")
MODELS = ("oracle", "ensemble")
BUDGET_NAMES = ("smoke", "quick", "paper")
PAPER_HORIZONS = (0, 1, 3, 5, 10, 20, 30)
DQN_HORIZONS = (0, 1, 3, 5, 10)

#: The expansion methods, the paper's rows: label -> (expansion, model) of a config, in the row
#: order of the paper's learning-curve figures (CE oracle, CE NN, Retrace, AE oracle, AE NN). A
#: run's full label prefixes its agent (:func:`method_name`): ``sac-ce-oracle``, ``dqn-retrace``.
METHODS: dict[str, tuple[str, str | None]] = {
    "ce-oracle": ("critic", "oracle"),
    "ce-ensemble": ("critic", "ensemble"),
    "retrace": ("retrace", None),
    "ae-oracle": ("actor", "oracle"),
    "ae-ensemble": ("actor", "ensemble"),
}
CONTINUOUS_METHODS = tuple(METHODS)
#: DQN has no actor, so no actor expansion; the paper runs no learned model for it.
DQN_METHODS = ("ce-oracle", "retrace")
#: tab:computation_times lists the methods in another order: the model-based ones, then Retrace.
TIME_TABLE_METHODS = ("ce-oracle", "ce-ensemble", "ae-oracle", "ae-ensemble", "retrace")
_EXPANSION_SHORT = {"none": "", "critic": "ce", "actor": "ae", "retrace": "retrace"}


def method_name(agent: str, expansion: str, model: str | None) -> str:
    """A run's label: ('sac', 'critic', 'oracle') -> 'sac-ce-oracle'; ('sac', 'none', None) -> 'sac'."""
    short = _EXPANSION_SHORT[expansion]
    return "-".join([agent] + ([short] if short else []) + ([model] if model else []))


def parse_method(name: str) -> tuple[str, str, str | None]:
    """The inverse of :func:`method_name`: 'sac-ce-oracle' -> ('sac', 'critic', 'oracle')."""
    agent, *rest = name.split("-")
    if not rest:
        return agent, "none", None
    expansion = {v: k for k, v in _EXPANSION_SHORT.items() if v}[rest[0]]
    return agent, expansion, (rest[1] if len(rest) > 1 else None)

#: Bumped whenever the meaning of a stored record changes; part of every record key.
SCHEMA_VERSION = 1

#: Field metadata naming the value at which a field is *absent* from a record key.
ABSENT = "dimreturn.absent"


def optional(absent: Any = None, **kwargs: Any) -> Any:
    """A config field that is left out of the record key while it holds ``absent`` (its default).

    Every field added to :class:`Config` or to one of its hyperparameter dataclasses after the
    first records were stored is declared this way, so that adding it keeps every stored key:
    a config that does not use the new setting hashes exactly as before (:func:`canonical`).
    ``tests/test_store.py`` fails on a new field declared without it.
    """
    return field(default=absent, metadata={ABSENT: absent, **kwargs.pop("metadata", {})}, **kwargs)


def canonical(value: Any) -> Any:
    """The content a record key hashes: dataclasses as dicts of their fields, recursively, with
    every :func:`optional` field at its absent value left out (``dataclasses.asdict`` otherwise)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        out = {}
        for f in dataclasses.fields(value):
            v = getattr(value, f.name)
            if ABSENT in f.metadata and v == f.metadata[ABSENT]:
                continue
            out[f.name] = canonical(v)
        return out
    if isinstance(value, (list, tuple)):
        return [canonical(v) for v in value]
    if isinstance(value, Mapping):
        return {k: canonical(v) for k, v in value.items()}
    return value


@dataclass(frozen=True)
class EnvPreset:
    """The paper's per-environment settings (arXiv 2412.20537, appendix, ``tab:hyper_parameters``)."""

    name: str
    family: str  # "brax" or "minatar"
    total_steps: int  # collected transitions at the paper budget (warm-up included)
    num_envs: int
    action_repeat: int
    gamma: float
    batch_size: int
    min_replay: int
    max_replay: int
    episode_length: int  # simulator steps per episode; agent steps = episode_length // action_repeat
    num_evals: int  # evaluations along a paper-budget run


ENV_PRESETS: dict[str, EnvPreset] = {
    p.name: p
    for p in (
        EnvPreset("inverted_pendulum", "brax", 10_000, 1, 4, 0.95, 256, 512, 2**20, 1000, 100),
        EnvPreset("cartpole_swingup", "brax", 100_000, 1, 2, 0.99, 256, 512, 2**20, 1000, 100),
        EnvPreset("hopper", "brax", 1_000_000, 128, 2, 0.99, 256, 2**16, 2**20, 1000, 200),
        EnvPreset("walker2d", "brax", 1_000_000, 128, 2, 0.99, 256, 2**16, 2**20, 1000, 200),
        EnvPreset("halfcheetah", "brax", 1_000_000, 128, 1, 0.95, 512, 2**16, 2**20, 1000, 200),
        # MinAtar, reference DQN of Young & Tian (2019): frames = agent steps (no frame skip in
        # gymnax), replay 100k, batch 32, replay start 5000. Episodes end by the game itself;
        # the cap below only bounds evaluation rollouts.
        EnvPreset("breakout", "minatar", 5_000_000, 1, 1, 0.99, 32, 5_000, 100_000, 10_000, 100),
        EnvPreset("freeway", "minatar", 5_000_000, 1, 1, 0.99, 32, 5_000, 100_000, 10_000, 100),
        EnvPreset("asterix", "minatar", 5_000_000, 1, 1, 0.99, 32, 5_000, 100_000, 10_000, 100),
        EnvPreset("space_invaders", "minatar", 5_000_000, 1, 1, 0.99, 32, 5_000, 100_000, 10_000, 100),
    )
}


@dataclass(frozen=True)
class ContinuousHyper:
    """SAC / DDPG settings shared by every env (arXiv 2412.20537, appendix, ``tab:hyper_parameters``);
    a budget may change some for one env (:attr:`BudgetSpec.continuous_by_env`)."""

    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    alpha_lr: float = 5e-5
    alpha_init: float = 1.0
    target_entropy_scale: float = -0.5  # target entropy = scale * |A|
    tau: float = 0.005
    hidden: tuple[int, ...] = (256, 256)
    retrace_lambda: float = 1.0
    exploration_noise: float = 0.1  # DDPG: Gaussian noise std before the tanh
    updates_per_step: int = 1  # gradient updates per collected transition


@dataclass(frozen=True)
class DQNHyper:
    """DQN on MinAtar. Young & Tian (2019) where the paper is silent; choices marked."""

    lr: float = 2.5e-4
    # Young & Tian used centred RMSProp (alpha 0.95, eps 0.01); we use Adam (eps 0.01/32), the
    # optimiser of most current JAX DQNs (PureJaxRL, rejax). The paper does not say.
    optimizer: str = "adam"
    eps_start: float = 1.0
    eps_end: float = 0.1
    eps_steps: int = 100_000  # frames over which epsilon decays linearly
    eval_eps: float = 0.0  # greedy evaluation
    target_period: int = 1_000  # frames between hard target-network updates
    hidden: int = 128  # conv 16 filters 3x3 stride 1, then dense 128
    conv_features: int = 16
    retrace_lambda: float = 1.0
    updates_per_step: int = 1


@dataclass(frozen=True)
class EnsembleHyper:
    """MBPO-style probabilistic ensemble (tex appendix 'Learned Dynamics Model')."""

    members: int = 5
    hidden: tuple[int, ...] = (256, 256, 256, 256)
    lr: float = 1e-3
    weight_decay: float = 0.0
    logvar_min_init: float = -10.0
    logvar_max_init: float = 0.5
    logvar_bound_penalty: float = 0.01
    batch_size: int = 256
    updates_per_step: float = 1.0  # model gradient steps per collected transition
    holdout_fraction: float = 0.1  # transitions kept out of training, for held-out metrics
    holdout_block: int = 40  # held out in whole blocks of buffer rows (whole windows stay out)
    pretrain_steps: int = 1_000  # gradient steps on the warm-up data before training starts
    # The authors trained one full epoch over the buffer after every env step; > 0 reproduces
    # that (epochs per vectorised env step) instead of `updates_per_step` minibatches.
    epochs_per_step: float = 0.0
    normalize_targets: bool = True  # standardise [delta obs, reward] (MBPO scales inputs only)
    eval_transitions: int = 1024  # held-out transitions of the one-step metrics
    eval_starts: int = 128  # held-out starts of the compounding-error metric


@dataclass(frozen=True)
class TargetAnalysis:
    """The Q3 analysis of ``fig:sac_h_target_wasserstein``, measured at every log interval.

    For ``samples`` replayed ``(s, a)``, ``particles`` H-step targets ``Q^H(s, a)``
    (``eq:n_step_q``, oracle rollouts) per horizon, compared with ``particles`` Monte Carlo
    returns of ``mc_horizon`` steps (the paper: P = 100, horizon 300, 10^4 samples, 25
    checkpoints = ``num_evals``).
    """

    samples: int = 10_000
    particles: int = 100
    mc_horizon: int = 300
    horizons: tuple[int, ...] = PAPER_HORIZONS
    chunk: int = 1_000  # samples rolled out at once (memory bound)

    @classmethod
    def for_budget(cls, budget: str) -> "TargetAnalysis":
        if budget == "smoke":
            return cls(samples=8, particles=4, mc_horizon=8, horizons=(0, 1, 3), chunk=8)
        if budget == "quick":  # sized by the cost model: at 128 x 32 it alone was 4 job-hours
            return cls(samples=64, particles=16, mc_horizon=100, horizons=PAPER_HORIZONS, chunk=64)
        return cls()


@dataclass(frozen=True)
class Probes:
    """Probes of the paper's Q4 and Q5 causes at every log interval of a run that trains no
    model (H = 0 or Retrace), for every horizon of ``horizons`` and model of ``models``:

    * the actor-expansion gradient's standard deviation (``sec:gradient_analysis``: over all
      policy parameters, of the gradient of the batch-averaged ``eq:h_step_actor_loss`` of
      ``batch_size`` replayed states, as the runs log ``actor_grad_std``), averaged over
      ``gradient_batches`` minibatches;
    * the critic-expansion target's (``eq:h_step_critic_loss``) variance over ``particles`` and
      its bias against ``particles`` Monte Carlo returns of ``mc_horizon`` steps, averaged over
      ``samples`` replayed ``(s, a)`` (``sec:target_analysis``).

    The oracle is the simulator restarted from replayed snapshots; the ensemble
    (:class:`EnsembleHyper`, as a CE (NN) run of the config has it) is fitted on the replay at
    every probed checkpoint for ``fit_steps`` gradient steps, from where it stood at the previous
    one. ``every``: the probes measure at every ``every``-th checkpoint and at the last (their
    columns are NaN at the others): on the slow simulators they cost more than the training
    between two checkpoints. ``micro_batch``: the gradient probe differentiates its minibatch in
    chunks of this many states, one after the other (the gradient of a batch mean is the mean of
    its equal chunks' gradients), which bounds the memory of back-propagating through long
    rollouts of the simulator; None: the whole minibatch at once.
    """

    samples: int = 10_000
    particles: int = 100
    mc_horizon: int = 300
    horizons: tuple[int, ...] = PAPER_HORIZONS
    models: tuple[str, ...] = MODELS
    gradient_batches: int = 10
    fit_steps: int = 2_000
    chunk: int = 1_000  # samples of the target probe rolled out at once (memory bound)
    every: int = optional(1)
    micro_batch: int | None = optional(None)

    @classmethod
    def for_budget(cls, budget: str, env: str | None = None) -> "Probes":
        """The budget's probes; ``env``: with what that env changes of them (:data:`QUICK_PROBES_BY_ENV`)."""
        # smoke: every = 2, so the first of its two checkpoints skips the probes and the last has them;
        # H = 0 and one multi-step H, as every smoke grid (each H is a rollout of its own in the
        # program: H = 1 added 85 % to its compile)
        if budget == "smoke":
            return cls(samples=4, particles=4, mc_horizon=8, horizons=(0, 3), gradient_batches=1, fit_steps=4,
                       chunk=4, every=2, micro_batch=8)
        if budget == "quick":  # 10 of the 50 checkpoints (book/measured/probes.md: what each costs)
            # micro_batch: back-propagating 256 Hopper states through 30 positional steps at once
            # took more than the machine's 23 GB
            spec = cls(samples=64, particles=16, mc_horizon=100, horizons=PAPER_HORIZONS, gradient_batches=4,
                       fit_steps=500, chunk=64, every=5, micro_batch=32)
            return dataclasses.replace(spec, **QUICK_PROBES_BY_ENV.get(env, {}))
        return cls()


#: quick: what an env changes of the probes. HalfCheetah's batch is 512 (Hopper's and Walker2d's
#: 256) and its simulator the slowest to back-propagate through, so at the common spec the actor
#: gradients of 4 minibatches would take 645 of a probed checkpoint's 757 CPU seconds per seed,
#: and the run's 10 probed checkpoints 6.3 h of the campaign's 30 job-hours (benchmarks/probes.py,
#: book/measured/probes.md). One minibatch of 512 states, as many states as two of Hopper's,
#: takes them to 2.3 h.
QUICK_PROBES_BY_ENV: Mapping[str, Mapping[str, Any]] = {"halfcheetah": {"gradient_batches": 1}}


@dataclass(frozen=True)
class BudgetSpec:
    """What a budget changes. ``None`` keeps the paper's value."""

    name: str
    seeds: int
    eval_envs: int
    steps_fraction: float | None = None  # of the paper's total_steps (continuous)
    steps_cap: Mapping[str, int] = field(default_factory=dict)  # per-env absolute step counts
    num_envs_cap: int | None = None
    min_replay: int | None = None
    min_replay_by_env: Mapping[str, int] = field(default_factory=dict)  # per-env warm-up, before min_replay
    batch_size: int | None = None
    max_replay: int | None = None
    episode_length: int | None = None
    num_evals: int | None = None
    ensemble_pretrain_steps: int | None = None
    ensemble_eval_transitions: int | None = None  # of the model's held-out metrics (EnsembleHyper)
    ensemble_eval_starts: int | None = None
    dqn_eps_steps: int | None = None
    dqn_target_period: int | None = None
    #: what an env changes of :class:`ContinuousHyper` at this budget, where a config gives none
    continuous_by_env: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    #: False: XLA compiles the run without its backend optimisation passes (``compiler_options``).
    #: For the smoke budget, whose numbers mean nothing and whose runs are mostly compile time.
    xla_optimization: bool = True


BUDGETS: dict[str, BudgetSpec] = {
    # Every code path, numbers meaningless: tiny buffers, short episodes, two evaluations.
    "smoke": BudgetSpec(
        "smoke", seeds=2, eval_envs=2, steps_cap={e: 96 for e in ENVS}, num_envs_cap=2,
        min_replay=32, batch_size=16, max_replay=512, episode_length=60, num_evals=2,
        ensemble_pretrain_steps=4, ensemble_eval_transitions=64, ensemble_eval_starts=8,
        dqn_eps_steps=64, dqn_target_period=16, xla_optimization=False,
    ),
    # A 2-core CPU machine: the cells of each figure that carry the paper's findings (grids.py), at
    # 3 seeds; InvertedPendulum at paper scale, the other envs shortened.
    "quick": BudgetSpec(
        "quick", seeds=3, eval_envs=16,
        # Cartpole, the locomotion tasks and the MinAtar games shortened to what the cost model
        # affords (see the Budgets page); DQN learns Breakout within 100k frames
        # (book/measured/dqn_learning.md). On Hopper critic expansion through the simulator costs
        # about 50x a plain SAC update at H = 5 (book/measured/costs.md): at 30k transitions its
        # H = 1, 3 and 5 runs take about 14 job-hours, at 100k they would take 50.
        steps_cap={"cartpole_swingup": 30_000, "hopper": 30_000, "walker2d": 30_000,
                   "halfcheetah": 30_000, "breakout": 100_000, "freeway": 100_000,
                   "asterix": 100_000, "space_invaders": 100_000},
        num_envs_cap=16, min_replay=None, num_evals=50, ensemble_pretrain_steps=500,
        dqn_eps_steps=50_000,
        # The locomotion tasks' warm-up: the paper's 65,536 random transitions would be twice the
        # run; 5,120 (320 steps of the 16 envs) is the usual SAC start on these tasks.
        min_replay_by_env={"hopper": 5_120, "walker2d": 5_120, "halfcheetah": 5_120},
        # HalfCheetah's temperature learns at brax's rate, 3e-4 (its SAC trainer's fixed value).
        # The paper's 5e-5 is sized for 1M transitions: in quick's 25k updates it takes alpha
        # from 1.0 to about 0.4 only, and on HalfCheetah, whose reward has no alive bonus, the
        # entropy term then outweighs the reward and SAC does not learn (the Benchmarks page's
        # learning check). Hopper and Walker2d learn at 5e-5 as well as brax's trainer at 3e-4 does
        # (the same check), and keep the paper's value.
        continuous_by_env={"halfcheetah": {"alpha_lr": 3e-4}},
    ),
    "paper": BudgetSpec("paper", seeds=9, eval_envs=128),
}


def _fail(name: str, value: Any, allowed: str) -> None:
    raise ValueError(f"config field '{name}' = {value!r} is not allowed; allowed: {allowed}")


@dataclass(frozen=True)
class Config:
    """One run: a point of the paper's grid at a budget, with every hyperparameter resolved.

    Fields left ``None`` are filled from :data:`ENV_PRESETS` and :data:`BUDGETS`; fields that do
    not apply to the agent or model are ``None`` in the stored config, so they cannot change a
    record key. ``horizon = 0`` is the plain agent whatever the expansion, so it is stored as
    ``expansion = "none"`` and every method shares one baseline run.
    """

    env: str
    agent: str = "sac"
    expansion: str = "none"
    model: str | None = "oracle"
    horizon: int = 0
    particles: int = 1
    gamma: float | None = None
    seeds: int | None = None
    budget: str = "quick"
    # Schedule (preset x budget).
    total_steps: int | None = None
    num_envs: int | None = None
    action_repeat: int | None = None
    episode_length: int | None = None
    min_replay: int | None = None
    max_replay: int | None = None
    batch_size: int | None = None
    num_evals: int | None = None
    eval_envs: int | None = None
    # Agent and model hyperparameters.
    continuous: ContinuousHyper | None = None
    dqn: DQNHyper | None = None
    ensemble: EnsembleHyper | None = None
    target_analysis: TargetAnalysis | None = None
    probes: Probes | None = optional()

    def __post_init__(self) -> None:
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731  (frozen dataclass)
        if self.env not in ENVS:
            _fail("env", self.env, ", ".join(ENVS))
        if self.agent not in AGENTS:
            _fail("agent", self.agent, ", ".join(AGENTS))
        if self.expansion not in EXPANSIONS:
            _fail("expansion", self.expansion, ", ".join(EXPANSIONS))
        if self.budget not in BUDGET_NAMES:
            _fail("budget", self.budget, ", ".join(BUDGET_NAMES))
        if self.model is not None and self.model not in MODELS:
            _fail("model", self.model, ", ".join(MODELS))
        if not isinstance(self.horizon, int) or isinstance(self.horizon, bool) or self.horizon < 0:
            _fail("horizon", self.horizon, "an integer >= 0 (the paper uses 0, 1, 3, 5, 10, 20, 30)")
        if not isinstance(self.particles, int) or isinstance(self.particles, bool) or self.particles < 1:
            _fail("particles", self.particles, "an integer >= 1")
        preset = ENV_PRESETS[self.env]
        discrete = preset.family == "minatar"
        if self.agent == "dqn" and not discrete:
            _fail("agent", self.agent, f"sac or ddpg for the continuous env '{self.env}'")
        if self.agent != "dqn" and discrete:
            _fail("agent", self.agent, f"dqn for the discrete env '{self.env}'")
        if self.agent == "dqn" and self.expansion == "actor":
            _fail("expansion", self.expansion, "none, critic or retrace with dqn (it has no actor)")
        if self.expansion == "none" and self.horizon > 0:
            _fail("horizon", self.horizon, "0 with expansion 'none' (choose critic, actor or retrace)")
        if self.expansion == "retrace" and self.model == "ensemble":
            _fail("model", self.model, "oracle or None with retrace (it uses replayed trajectories, no model)")
        if self.agent == "dqn" and self.model == "ensemble":
            _fail("model", self.model, "oracle with dqn (the paper's discrete part has no learned model)")
        if self.particles > 1 and self.expansion not in ("critic", "actor"):
            _fail("particles", self.particles, "1 unless expansion is critic or actor")
        if self.particles > 1 and self.agent in ("ddpg", "dqn"):
            _fail("particles", self.particles, f"1 with {self.agent} (deterministic targets need no particles)")
        if self.gamma is not None and not (0.0 <= self.gamma < 1.0):
            _fail("gamma", self.gamma, "a number in [0, 1)")
        if self.seeds is not None and (not isinstance(self.seeds, int) or self.seeds < 1):
            _fail("seeds", self.seeds, "an integer >= 1")
        if self.target_analysis is not None:
            if discrete:
                _fail("target_analysis", self.target_analysis, "None for discrete envs (the analysis is SAC/DDPG's)")
            ta = self.target_analysis
            for name in ("samples", "particles", "mc_horizon", "chunk"):
                if getattr(ta, name) < 1:
                    _fail(f"target_analysis.{name}", getattr(ta, name), "an integer >= 1")
            if any(h < 0 or h > ta.mc_horizon for h in ta.horizons):
                _fail("target_analysis.horizons", ta.horizons, f"integers in [0, mc_horizon = {ta.mc_horizon}]")
        if self.probes is not None:
            self._check_probes(discrete)

        # Canonical form: H = 0 is the plain agent; the model matters only for CE and AE.
        if self.horizon == 0:
            set_("expansion", "none")
            set_("particles", 1)
        if self.expansion in ("critic", "actor"):
            set_("model", self.model or "oracle")
        else:
            set_("model", None)

        budget = BUDGETS[self.budget]
        total = budget.steps_cap.get(self.env, preset.total_steps)
        if budget.steps_fraction is not None:
            total = int(total * budget.steps_fraction)
        num_envs = min(preset.num_envs, budget.num_envs_cap or preset.num_envs)
        defaults = dict(
            gamma=preset.gamma,
            seeds=budget.seeds,
            total_steps=total,
            num_envs=num_envs,
            action_repeat=preset.action_repeat,
            episode_length=budget.episode_length or preset.episode_length,
            min_replay=budget.min_replay_by_env.get(self.env) or budget.min_replay or preset.min_replay,
            max_replay=budget.max_replay or preset.max_replay,
            batch_size=budget.batch_size or preset.batch_size,
            num_evals=budget.num_evals or preset.num_evals,
            eval_envs=budget.eval_envs,
        )
        for k, v in defaults.items():
            if getattr(self, k) is None:
                set_(k, v)
        if discrete:
            set_("continuous", None)
            dqn = self.dqn or DQNHyper()
            if self.dqn is None and budget.dqn_eps_steps:
                dqn = dataclasses.replace(dqn, eps_steps=budget.dqn_eps_steps)
            if self.dqn is None and budget.dqn_target_period:
                dqn = dataclasses.replace(dqn, target_period=budget.dqn_target_period)
            set_("dqn", dqn)
        else:
            set_("dqn", None)
            set_("continuous", self.continuous
                 or ContinuousHyper(**budget.continuous_by_env.get(self.env, {})))
        if self.model == "ensemble":
            ens = self.ensemble or EnsembleHyper()
            if self.ensemble is None:  # the budget's sizes, where it sets them
                sizes = {name: getattr(budget, f"ensemble_{name}")
                         for name in ("pretrain_steps", "eval_transitions", "eval_starts")}
                ens = dataclasses.replace(ens, **{k: v for k, v in sizes.items() if v})
            set_("ensemble", ens)
        else:
            set_("ensemble", None)
        self._check_schedule()

    def _check_probes(self, discrete: bool) -> None:
        pr = self.probes
        if not isinstance(pr, Probes):
            _fail("probes", pr, "None or a Probes")
        if discrete:
            _fail("probes", pr, "None for discrete envs (the probes measure an actor: SAC/DDPG's)")
        if self.horizon > 0 and self.expansion in ("critic", "actor"):
            _fail("probes", pr, "None with critic or actor expansion (the probes are of a run that trains "
                                "no model: H = 0 or Retrace)")
        for name in ("samples", "particles", "mc_horizon", "gradient_batches", "chunk", "every"):
            v = getattr(pr, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                _fail(f"probes.{name}", v, "an integer >= 1")
        h = pr.horizons
        # The CE target at H takes H + 1 steps; its Monte Carlo reference takes mc_horizon.
        if (not isinstance(h, tuple) or not h or len(set(h)) != len(h)
                or any(not isinstance(x, int) or isinstance(x, bool) or not 0 <= x < pr.mc_horizon for x in h)):
            _fail("probes.horizons", h, f"a non-empty tuple of distinct integers in [0, mc_horizon - 1 = "
                                        f"{pr.mc_horizon - 1}]")
        m = pr.models
        if not isinstance(m, tuple) or not m or len(set(m)) != len(m) or any(x not in MODELS for x in m):
            _fail("probes.models", m, f"a non-empty tuple of distinct models among {', '.join(MODELS)}")
        mb = pr.micro_batch
        if mb is not None and (not isinstance(mb, int) or isinstance(mb, bool) or mb < 1):
            _fail("probes.micro_batch", mb, "None or an integer >= 1 dividing batch_size")
        if "ensemble" in m and (not isinstance(pr.fit_steps, int) or isinstance(pr.fit_steps, bool)
                                or pr.fit_steps < 1):
            _fail("probes.fit_steps", pr.fit_steps, "an integer >= 1 (the ensemble's gradient steps per checkpoint)")

    def _check_schedule(self) -> None:
        mb = None if self.probes is None else self.probes.micro_batch
        if mb is not None and self.batch_size % mb:  # once batch_size is resolved
            _fail("probes.micro_batch", mb, f"None or an integer >= 1 dividing batch_size = {self.batch_size}")
        for name in ("total_steps", "num_envs", "action_repeat", "episode_length", "min_replay",
                     "max_replay", "batch_size", "num_evals", "eval_envs"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                _fail(name, v, "an integer >= 1")
        if self.episode_length < self.action_repeat:
            _fail("episode_length", self.episode_length, f">= action_repeat ({self.action_repeat})")
        if self.min_replay > self.max_replay:
            _fail("min_replay", self.min_replay, f"<= max_replay ({self.max_replay})")
        if self.total_steps < self.min_replay + self.num_envs * self.num_evals:
            _fail("total_steps", self.total_steps,
                  f">= min_replay + num_envs * num_evals = {self.min_replay + self.num_envs * self.num_evals}")
        if self.min_replay < self.batch_size:
            _fail("min_replay", self.min_replay, f">= batch_size ({self.batch_size})")

    # ----- derived quantities --------------------------------------------------------------
    @property
    def preset(self) -> EnvPreset:
        return ENV_PRESETS[self.env]

    @property
    def discrete(self) -> bool:
        return self.preset.family == "minatar"

    @property
    def episode_steps(self) -> int:
        """Agent steps per episode (simulator steps / action repeat)."""
        return self.episode_length // self.action_repeat

    @property
    def method(self) -> str:
        """The paper's row label: 'sac', 'sac-ce-oracle', 'ddpg-ae-ensemble', 'dqn-retrace', ..."""
        return method_name(self.agent, self.expansion, self.model)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))

    @property
    def key(self) -> str:
        """Stable record key: hash of the config's canonical content (:func:`canonical`, in which
        an :func:`optional` field at its absent value does not appear) and the schema version."""
        content = json.dumps(canonical(self), sort_keys=True, separators=(",", ":"))
        payload = f"v{SCHEMA_VERSION}:{content}".encode()
        return hashlib.sha256(payload).hexdigest()[:16]

    @property
    def compiler_options(self) -> dict[str, Any]:
        """XLA options for compiling this config's run: none, or at a budget without
        ``xla_optimization`` (smoke) the backend's optimisation passes off and XLA:CPU's
        element-wise emitters in place of its fusion emitters — except for actor expansion
        through the oracle, whose back-propagation through the simulator runs several times
        slower unoptimised, more than the compile saves; it gets the first optimisation level,
        about as fast to run as the default and faster to compile
        (``benchmarks/compile_options.py`` times each option set on a grid's programs)."""
        from dimreturn.compile_cache import LIGHTLY_OPTIMIZED, UNOPTIMIZED, WITHOUT_FUSION_EMITTERS

        if BUDGETS[self.budget].xla_optimization:
            return {}
        backprop_through_simulator = self.expansion == "actor" and self.model == "oracle"
        return {**(LIGHTLY_OPTIMIZED if backprop_through_simulator else UNOPTIMIZED), **WITHOUT_FUSION_EMITTERS}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "Config":
        d = dict(d)
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"config has unknown fields {sorted(unknown)}")
        for name, typ in (("continuous", ContinuousHyper), ("dqn", DQNHyper), ("ensemble", EnsembleHyper),
                          ("target_analysis", TargetAnalysis), ("probes", Probes)):
            if isinstance(d.get(name), Mapping):
                sub = dict(d[name])
                for k, v in sub.items():
                    if isinstance(v, list):
                        sub[k] = tuple(v)
                d[name] = typ(**sub)
        return cls(**d)

    def replace(self, **changes: Any) -> "Config":
        """A new validated config; derived fields are recomputed unless given."""
        base = {k: getattr(self, k) for k in ("env", "agent", "expansion", "model", "horizon",
                                              "particles", "gamma", "seeds", "budget", "target_analysis",
                                              "probes")}
        if "env" in changes or "budget" in changes:
            base["gamma"] = None
        base.update(changes)
        return Config(**base)


def describe(config: Config) -> str:
    """A run's name in a summary line: method, env, horizon, what differs from the preset, key."""
    words = [config.method, config.env, f"H={config.horizon}"]
    if config.particles > 1:
        words.append(f"particles={config.particles}")
    if config.gamma != config.preset.gamma:
        words.append(f"gamma={config.gamma}")
    if config.target_analysis is not None:
        words.append("+target-analysis")
    if config.probes is not None:
        words.append("+probes")
    return " ".join(words) + f" [{config.key}]"
