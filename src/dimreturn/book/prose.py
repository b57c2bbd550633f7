"""Text that several pages share, written once.

The continuous and the discrete page end with the same "Beyond the paper" section and every
paper section with the same "findings" section; their explanations live here, so a page's cells
hold a heading and a call. Sentences computed from a run's numbers are not here but in
:mod:`dimreturn.analysis.narrative`.
"""

from __future__ import annotations

from typing import Mapping

# dimreturn.analysis (rliable, matplotlib) is imported where it is used, not here: the command
# line imports this package for its book options, and a sweep needs no analysis library.

#: What the paper says about the saturating horizon, per agent (arXiv 2412.20537, Section 3).
_PAPER_SATURATION = {  # {peak}: dimreturn.analysis.beyond.PAPER_PEAK
    "sac": "every SAC variant peaks at most at H = {peak} (critic expansion and Retrace), and actor "
           "expansion gets worse for long horizons",
    "ddpg": "DDPG shows the same diminishing return as SAC: a peak at most at H = {peak}",
    "dqn": "neither DQN-CE (oracle) nor DQN-Retrace benefits from longer horizons, so the saturating horizon "
           "should be H = 0",
}

#: The part of an update's FLOPs that the model's steps take, per kind of agent.
_MODEL_FLOPS = {
    "continuous": "the dynamics model's steps (the simulator's for the oracle, the ensemble's for NN; 0 for the "
                  "model-free methods)",
    "dqn": "the oracle's steps through the MinAtar game (0 for Retrace)",
}

_BEYOND = {
    "intro": """\
Not in the paper: three questions its figures leave open, answered from the same stored runs
(nothing is trained for them). Every statistic uses each run's *per-seed final score*: the
seed's end-of-training score (its mean normalized return over the last 10 % of checkpoints), so
the IQM of these scores is the end-of-training score above. The probability of improvement and
the performance profiles carry rliable's 95 % stratified-bootstrap CIs (Agarwal et al. 2021,
seeds resampled within each env); the cost and the saturating horizon use the t-intervals of the
end-of-training score and of differences.""",
    "improvement": """\
For each method and H > 0, rliable's probability of improvement: the chance that a seed at H
scores above a seed of the comparison run, averaged over envs, against H = 0 (does expansion
help at all?) and against the previous H of the grid (does *this* step still help?). 0.5
(dashed) is no difference; a CI wholly above 0.5 is a gain one can be sure of at these seeds, a
CI across 0.5 is not. Diminishing returns show as "over the previous H" falling to 0.5 while
"over H = 0" stays high.""",
    "profiles": """\
Per method, one curve per H: the fraction of all (seed, env) final scores above a normalized
score $\\tau$, with its CI band (rliable's score distributions). The dotted line is $\\tau = 1$, the
{baseline} baseline's best IQM. A curve lying to the right of another is better at every threshold;
curves that cross tell a trade (e.g. a higher best case bought with more failures), which a
single mean hides.""",
    "cost": """\
The end-of-training score (as above, mean over envs, 95 % interval) of each method and H against what it
costs: the run time per seed and collected transition, `run_s / (seeds * total_steps)`, as each
run measured it (compile time excluded; read from the records' provenance), on a log axis. One
line per method through its horizons; H = 0, shared by all, is the black star. The panel names
the machine that measured the times: compare methods and horizons, not machines. The second
panel puts the same points against the floating-point operations of one gradient update of one
seed, counted from each run's config (`dimreturn.campaign.flops`: the update's jaxpr, traced on shapes,
nothing compiled or run, each loop body counted as often as it runs; XLA's own cost analysis
counts a loop body once, so H steps through the simulator would count as one). A FLOP count
does not depend on the machine, and it counts work, not time: a batch of network passes and a
chain of simulator steps cost the same per FLOP here, but not on a GPU, where only the first
runs in parallel. The table gives both costs, and `model_flops_per_update`, the part of the
FLOPs spent in {model_flops}.""",
    "saturation": """\
Per env and method (and aggregated over envs when there are several, at the horizons the method
ran in all of them), the smallest H that the best H does not beat: the 95 % interval of the
difference of their end-of-training scores reaches 0. Beyond it, more horizon buys nothing these
seeds can tell apart. The paper: {paper}. The sentences below compare each row with that claim.""",
}

#: How to read a page's findings (the paragraph under its "findings at this budget" heading);
#: {holds} etc. are the verdicts of dimreturn.analysis.labels.
_FINDINGS = (
    "Each claim of the paper that these runs can test, with the verdict computed from the tables above: "
    "*{holds}*, *{fails}*, *{unsettled}* (the 95 % interval is too wide, or the grid too short, to tell; the "
    "finding then says what would settle it: the seeds per run that the measured spread between seeds implies, or "
    "the horizons the grid lacks) or *{unmeasured}* (no run of this build tests it). A comparison of two runs is "
    "decided by the interval of their difference, never by whether two intervals overlap. How each verdict is "
    "reached, and the margin that \"only marginally\" allows: `dimreturn.analysis.findings`; the seeds each open "
    "finding would need are tabled on the [Budgets](budgets.ipynb) page.")


def beyond(part: str, agent: str) -> str:
    """The explanation of one part of the "Beyond the paper" section (``intro``, ``improvement``,
    ``profiles``, ``cost``, ``saturation``) for ``agent``'s runs ('sac', 'ddpg', 'dqn')."""
    if part not in _BEYOND:
        raise ValueError(f"part = {part!r} is not allowed; allowed: {', '.join(_BEYOND)}")
    if agent not in _PAPER_SATURATION:
        raise ValueError(f"agent = {agent!r} is not allowed; allowed: {', '.join(_PAPER_SATURATION)}")
    from dimreturn.analysis.beyond import PAPER_PEAK

    return _BEYOND[part].format(baseline=agent.upper(), paper=_PAPER_SATURATION[agent].format(peak=PAPER_PEAK),
                                model_flops=_MODEL_FLOPS["dqn" if agent == "dqn" else "continuous"])


def probes(budget: str) -> str:
    """When the probes (:class:`dimreturn.config.Probes`) measure at ``budget``, and where the
    probed runs the figure lacks are listed: the Gradients and Target-variance pages say it."""
    from dimreturn.analysis.labels import env_label
    from dimreturn.config import QUICK_PROBES_BY_ENV, Probes

    spec = Probes.for_budget(budget)
    when = "at every checkpoint of a plain run" if spec.every == 1 else \
        f"at every {_ordinal(spec.every)} checkpoint of a plain run and at its last"
    text = (f"At the {budget} budget the probes measure {when}, the actor-gradient std "
            f"{_minibatches(spec.gradient_batches)}.")
    for env in (QUICK_PROBES_BY_ENV if budget == "quick" else {}):
        own = Probes.for_budget(budget, env)
        if own.every != spec.every:
            text += f" On {env_label(env)} they measure at every {_ordinal(own.every)} checkpoint."
        if own.gradient_batches != spec.gradient_batches:
            text += (f" On {env_label(env)} the actor-gradient std is {_minibatches(own.gradient_batches)}"
                     ": its batch is the largest and its simulator the slowest to back-propagate "
                     "through ([Benchmarks](../book/benchmarks.md#what-a-probed-checkpoint-costs)).")
    return text + (" The envs probed are those in the figure; the [Budgets](budgets.ipynb) page lists the "
                   "locomotion campaign's probed runs still to be trained.")


def _minibatches(n: int) -> str:
    return "of one minibatch" if n == 1 else f"averaged over {n} minibatches"


def _ordinal(n: int) -> str:
    return f"{n}{'th' if 10 <= n % 100 <= 20 else {1: 'st', 2: 'nd', 3: 'rd'}.get(n % 10, 'th')}"


def findings(found: Mapping[str, object]) -> str:
    """A page's findings section: how to read it, then one bullet per finding
    (:func:`dimreturn.analysis.findings.summary` of ``found``, name -> ``Finding``)."""
    from dimreturn.analysis import findings as f
    from dimreturn.analysis.labels import FAILS, HOLDS, UNMEASURED, UNSETTLED

    intro = _FINDINGS.format(holds=HOLDS, fails=FAILS, unsettled=UNSETTLED, unmeasured=UNMEASURED)
    return intro + "\n\n" + f.summary(found)
