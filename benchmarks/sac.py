"""SAC/DDPG benchmarks: speed against brax's own SAC trainer, the cost of expansion, and a
learning check. Every comparison is measured side by side in one invocation and reported as
a median ratio (this machine is noisy; absolute times mean something only on a GPU).

    python benchmarks/sac.py speed      # ours vs brax SAC; CE-oracle H=5 and Retrace H=5 costs; 9 vs 1 seeds
    python benchmarks/sac.py turns      # ours vs brax SAC taking turns, interval against epoch (the goal row)
    python benchmarks/sac.py costs      # per update: CE-oracle H=5 and Retrace H=5 over H=0 and over their raw work
    python benchmarks/sac.py learning   # InvertedPendulum (paper budget), Cartpole swing-up (quick budget)

brax 0.14.2's trainer needs jax < 0.10 (google/brax#671), so it runs from its own venv
(``--peer-python``, default /work/peers/brax-sac/bin/python; see benchmarks/peers/brax_sac.py).
Results go to ``book/measured/sac_<mode>.{json,md}`` (the book's Benchmarks page includes the
markdown). In ``speed`` each of our programs is compiled once and then run once per repeat from
new keys, so repeats time running, not compiling (the compile times are reported apart).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
RESULTS = HERE.parent / "book" / "measured"
PEER = HERE / "peers" / "brax_sac.py"
CARTPOLE = HERE.parent / "src" / "dimreturn" / "envs" / "cartpole.py"
LOCOMOTION = HERE.parent / "src" / "dimreturn" / "envs" / "locomotion.py"
LOCOMOTION_TASKS = ("hopper", "walker2d", "halfcheetah")


# ----- the peer ------------------------------------------------------------------------------
def brax_sac(peer_python: str, env: str, transitions: int, seed: int, *, action_repeat: int, gamma: float,
             min_replay: int, num_evals: int, eval_envs: int, batch: int = 256, num_envs: int = 1) -> dict:
    cmd = [peer_python, str(PEER), "--transitions", str(transitions), "--action-repeat", str(action_repeat),
           "--discounting", str(gamma), "--min-replay-size", str(min_replay), "--batch-size", str(batch),
           "--num-envs", str(num_envs), "--num-evals", str(num_evals), "--num-eval-envs", str(eval_envs),
           "--seed", str(seed)]
    if env == "cartpole_swingup":
        cmd += ["--env", "cartpole_swingup", "--env-module", f"{CARTPOLE}:CartpoleSwingup"]
    elif env in LOCOMOTION_TASKS:  # the authors' task definitions, on the pipeline ours runs
        from dimreturn.envs.brax_envs import BACKENDS

        cmd += ["--env", env, "--env-module", f"{LOCOMOTION}:AuthorsLocomotion",
                "--env-kwargs", json.dumps({"name": env}), "--backend", BACKENDS[env]]
    else:
        cmd += ["--env", env]
    out = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "JAX_PLATFORMS": "cpu"})
    lines = [line for line in out.stdout.splitlines() if line.startswith("RESULT ")]
    if out.returncode or not lines:
        raise RuntimeError(f"brax SAC failed ({out.returncode}):\n{out.stderr[-3000:]}")
    return json.loads(lines[-1][len("RESULT "):])


def taking_turns(peer_python: str, rounds: int, per_round: int = 700) -> dict:
    """Ours and brax's trainer taking turns on InvertedPendulum at the paper's settings, one log
    interval of ours against one epoch of brax's, ``per_round`` transitions each, alternating
    which goes first: a slow spell of this shared machine hits both sides of a round alike, and
    both replays hold the same number of transitions in every round. Ours is timed as brax
    counts its epochs: the interval minus its evaluation (timed right after, on the interval's
    final state); brax's epoch seconds are its own (``training/sps``). Round 0 holds brax's
    compile and warm-up and is left out; the ratio is the median over the other rounds of
    brax's seconds over ours (> 1: ours is faster)."""
    import jax
    import jax.numpy as jnp

    from dimreturn.config import Config

    probe = Config("inverted_pendulum", agent="sac", budget="paper")
    T = probe.min_replay + rounds * per_round
    config = Config("inverted_pendulum", agent="sac", budget="paper", seeds=1, total_steps=T, num_evals=rounds,
                    eval_envs=1)
    ours_prog = Compiled(config)
    assert ours_prog.train.schedule.steps_per_interval == per_round
    cmd = [peer_python, str(PEER), "--turns", "--env", "inverted_pendulum", "--transitions", str(T),
           "--action-repeat", str(config.action_repeat), "--discounting", str(config.gamma),
           "--min-replay-size", str(config.min_replay), "--batch-size", str(config.batch_size),
           "--num-envs", "1", "--num-evals", str(rounds + 1), "--num-eval-envs", "1", "--seed", "0"]
    brax = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                            env={**os.environ, "JAX_PLATFORMS": "cpu"})

    def brax_line(prefix: str) -> str:
        for line in brax.stdout:
            if line.startswith(prefix):
                return line[len(prefix):]
        raise RuntimeError(f"brax's trainer ended before printing {prefix!r} (exit {brax.wait()})")

    def brax_turn() -> float:
        brax.stdin.write("go\n")
        brax.stdin.flush()
        return float(brax_line("TURN "))

    rs = jax.block_until_ready(ours_prog.start(jax.vmap(jax.random.PRNGKey)(jnp.arange(1))))

    def ours_turn() -> float:
        nonlocal rs
        t0 = time.perf_counter()
        rs, _ = jax.block_until_ready(ours_prog.advance(rs))
        t1 = time.perf_counter()
        jax.block_until_ready(ours_prog.evaluate(rs))
        return (t1 - t0) - (time.perf_counter() - t1)

    try:
        brax_line("TURN ")  # brax is initialised and has made its first evaluation
        ours_s, brax_s = [], []
        for r in range(rounds):
            if r % 2 == 0:
                brax_s.append(brax_turn())
                ours_s.append(ours_turn())
            else:
                ours_s.append(ours_turn())
                brax_s.append(brax_turn())
            print(f"round {r}: ours {1e3 * ours_s[-1] / per_round:.2f}, brax {1e3 * brax_s[-1] / per_round:.2f} "
                  f"ms per transition", flush=True)
        peer = json.loads(brax_line("RESULT "))
    finally:
        brax.stdin.close()
        brax.wait()
    ratios = [b / o for o, b in zip(ours_s[1:], brax_s[1:])]
    return dict(rounds=rounds, transitions_per_round=per_round, ours_s=ours_s, brax_s=brax_s, ratios=ratios,
                ratio=statistics.median(ratios), ours_per_s=per_round / statistics.median(ours_s[1:]),
                brax_per_s=per_round / statistics.median(brax_s[1:]), brax_jax=peer["jax_version"])


# ----- ours -----------------------------------------------------------------------------------
class Compiled:
    """One config's program, compiled once; each call runs the whole schedule from new keys.

    Besides the whole run, a call times each log interval and, apart, the evaluation that ends
    it (the same ``Train.evaluate`` on the interval's final state, compiled on its own), so that
    a transition rate can also be given as brax's ``training/sps`` is: a median over intervals
    of their collection + update time, evaluations and warm-up excluded."""

    def __init__(self, config):
        import jax
        import jax.numpy as jnp

        from dimreturn.rl.train import Train

        self.config, self.train, self.calls = config, Train(config), 0
        keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(config.seeds))
        t0 = time.perf_counter()
        self.start, self.advance = self.train.compile(keys)
        self.compile_s = time.perf_counter() - t0
        tr = self.train
        rs = jax.eval_shape(tr.start, keys)
        self.evaluate = jax.jit(tr.over_seeds(lambda r: tr.evaluate(r, r.key))).lower(rs).compile(
            tr.config.compiler_options)

    def __call__(self) -> dict:
        import jax
        import jax.numpy as jnp

        c, self.calls = self.config, self.calls + 1
        keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(c.seeds) + 1000 * self.calls)
        t0 = time.perf_counter()
        rs = jax.block_until_ready(self.start(keys))
        intervals, evals = [], []
        for _ in range(self.train.schedule.num_intervals):
            t1 = time.perf_counter()
            rs, metrics = jax.block_until_ready(self.advance(rs))
            intervals.append(time.perf_counter() - t1)
        run_s = time.perf_counter() - t0
        for _ in range(self.train.schedule.num_intervals):  # after the run, so it is not slowed
            t1 = time.perf_counter()
            jax.block_until_ready(self.evaluate(rs))
            evals.append(time.perf_counter() - t1)
        per_interval = self.train.schedule.steps_per_interval * c.num_envs
        train_s = statistics.median(intervals) - statistics.median(evals)
        return dict(compile_s=self.compile_s, run_s=run_s, steps_per_s=(c.total_steps - c.min_replay) / run_s,
                    interval_s=intervals, eval_s=evals, train_steps_per_s=per_interval / train_s)


def ours(config) -> dict:
    from dimreturn.rl.train import Train

    res = Train(config).run(progress=False)
    m = res.metrics
    final = m[m.step == m.step.max()].eval_return.to_numpy()
    # Post-warm-up transitions per second of the whole run (warm-up and evaluations included, so
    # this is conservative against brax's figure, which excludes both).
    return dict(compile_s=res.compile_s, run_s=res.run_s,
                steps_per_s=(config.total_steps - config.min_replay) / res.run_s,
                final_returns=[float(x) for x in final], curve=m.groupby("step").eval_return.mean().to_dict())


def expansion_costs(base, ce, rt, rounds: int = 7, n: int = 50) -> dict:
    """Seconds per gradient update (one seed) of ``base`` (H=0), of the critic-expansion config
    ``ce`` and of the Retrace config ``rt``, and of the raw work that each adds to the H=0 update:

    * ``simulator``: one ``ce`` target's ``batch * particles * horizon`` env steps from restored
      snapshots in one vmapped scan, with zero actions; ``simulator_policy``: the same, taking the
      actions of the policy the target rolls out (what any implementation must compute);
    * ``retrace_passes``: the network passes a Retrace target needs beyond the H=0 target's, the
      policy (and its action sample) at ``batch * H`` more states and the twin target critic at
      ``batch * 2H`` more (state, action) pairs (``V(s_1..s_{H+1})`` and ``Q'(s_t, a_t)``,
      ``t = 1..H``, against ``V(s_1)``).

    The programs are compiled first and then timed in interleaved rounds, so that one round's
    ratios (``ce / (h0 + simulator)``, ``rt / (h0 + retrace_passes)``) see one machine state; the
    medians over rounds are reported."""
    import jax
    import jax.numpy as jnp

    from dimreturn.rl import replay as rb
    from dimreturn.rl.train import Train

    flops = {}

    def updates_of(config):
        tr = Train(config.replace(seeds=1))
        rs = jax.jit(lambda k: tr.warmup(tr.init(k)))(jax.random.PRNGKey(0))
        if config.expansion != "critic":  # the simulator's loops would be counted once per loop
            one = jax.jit(lambda rs, k: tr.agent.update(rs.agent, rs.model, rs.norm, rs.replay, k, rs.step))
            flops[config.expansion] = _flops(one, rs, jax.random.PRNGKey(0))

        @jax.jit
        def updates(rs):
            def body(rs, k):
                new, m = tr.agent.update(rs.agent, rs.model, rs.norm, rs.replay, k, rs.step)
                return rs.replace(agent=new), m["critic_loss"]
            return jax.lax.scan(body, rs, jax.random.split(rs.key, n))[1]
        return tr, rs, updates

    _, rs0, updates0 = updates_of(base)
    tr_rt, rs_rt, updates_rt = updates_of(rt)
    tr, rs, updates = updates_of(ce)
    env, B, P, H = tr.env, ce.batch_size, ce.particles, ce.horizon
    snapshots = rb.sample(rs.replay, jax.random.PRNGKey(1), B * P)["next_snapshot"]
    params = rs.agent.params

    def simulator(with_policy: bool):
        @jax.jit
        def raw(snapshots, key):
            def body(state, k):
                if with_policy:
                    action, _ = jax.vmap(lambda o, kk: tr.agent.target_action(params, rs.norm(o), kk))(
                        state.obs, jax.random.split(k, B * P))
                else:
                    action = jnp.zeros((B * P, env.action_size))
                nxt = jax.vmap(env.step)(state, action)
                return nxt, nxt.reward
            states = jax.vmap(env.restore)(snapshots)
            return jax.lax.scan(body, states, jax.random.split(key, H))[1]
        return raw

    ag, Hr = tr_rt.agent, rt.horizon
    w = rb.sample_windows(rs_rt.replay, jax.random.PRNGKey(1), rt.batch_size, Hr + 1)
    extra_obs = rs_rt.norm(w["next_obs"][:, 1:])  # batch * H states ...
    extra_actions = w["action"][:, 1:]  # ... and H replayed actions at the states before them

    @functools.partial(jax.jit, static_argnums=2)
    def retrace_passes(p, key, times=n):
        def body(total, k):
            a, ent = ag.target_action(p, extra_obs, k)
            q = ag.critic_net.apply(p.target_critic, jnp.concatenate([extra_obs, extra_obs], 1),
                                    jnp.concatenate([a, extra_actions], 1))
            return total + q.sum() + ent.sum(), None
        return jax.lax.scan(body, jnp.zeros(()), jax.random.split(key, times))[0]

    flops["retrace_passes"] = _flops(retrace_passes, rs_rt.agent.params, jax.random.PRNGKey(2), 1)
    # (program, arguments, updates per call, calls per round): each timed piece lasts >= ~0.3 s.
    programs = {"h0": (updates0, (rs0,), n, 1), "ce": (updates, (rs,), n, 1), "rt": (updates_rt, (rs_rt,), n, 1),
                "simulator": (simulator(False), (snapshots, jax.random.PRNGKey(2)), 1, 10),
                "simulator_policy": (simulator(True), (snapshots, jax.random.PRNGKey(2)), 1, 10),
                "retrace_passes": (retrace_passes, (rs_rt.agent.params, jax.random.PRNGKey(2)), n, 3)}
    for f, args, _, _ in programs.values():
        jax.block_until_ready(f(*args))
    times = {k: [] for k in programs}
    for _ in range(rounds):
        for k, (f, args, per, calls) in programs.items():
            t0 = time.perf_counter()
            for _ in range(calls):
                jax.block_until_ready(f(*args))
            times[k].append((time.perf_counter() - t0) / (per * calls))
    ratio = lambda num, *den: statistics.median(  # noqa: E731
        a / sum(d) for a, *d in zip(times[num], *(times[k] for k in den)))
    return dict(rounds=rounds, times_s=times, median_s={k: statistics.median(v) for k, v in times.items()},
                ce_over_raw=ratio("ce", "h0", "simulator"),
                ce_over_raw_with_policy=ratio("ce", "h0", "simulator_policy"),
                rt_over_h0_update=ratio("rt", "h0"), rt_over_raw=ratio("rt", "h0", "retrace_passes"),
                raw_rt_over_h0=ratio("retrace_passes", "h0") + 1.0, flops=flops,
                settings=dict(env=base.env, batch=base.batch_size, ce_horizon=H, ce_particles=P, rt_horizon=Hr))


def _flops(jitted, *args) -> float:
    """XLA's count of floating-point operations of one call of a jitted function (its compiled
    cost analysis; a ``lax.scan`` body is counted once, so count one update, not a scan of them)."""
    cost = jitted.lower(*args).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return float(cost["flops"])


def machine() -> dict:
    import jax

    from dimreturn.machine import cpu_model, git_state

    return dict(platform=platform.platform(), cpu=cpu_model(), cores=os.cpu_count(), device=str(jax.devices()[0]),
                load_before=os.getloadavg()[0], jax=jax.__version__, code=git_state())


# ----- the modes -----------------------------------------------------------------------------
def configs(transitions: int):
    """SAC H=0, SAC-CE-oracle H=5 and SAC-Retrace H=5 on InvertedPendulum at the paper's settings."""
    from dimreturn.config import Config

    common = dict(budget="paper", seeds=1, total_steps=transitions, num_evals=5, eval_envs=1)
    return (Config("inverted_pendulum", agent="sac", **common),
            Config("inverted_pendulum", agent="sac", expansion="critic", model="oracle", horizon=5, **common),
            Config("inverted_pendulum", agent="sac", expansion="retrace", horizon=5, **common))


def costs(transitions: int, rounds: int) -> dict:
    where = machine()
    return dict(machine=where, costs=expansion_costs(*configs(transitions), rounds=rounds))


def speed(args) -> dict:
    from dimreturn.config import Config

    where = machine()  # before anything runs: its load average is the machine's, not ours
    env, T = "inverted_pendulum", args.transitions
    base, ce5, rt5 = configs(T)
    programs = {"ours": Compiled(base), "ce5": Compiled(ce5), "rt5": Compiled(rt5)}
    rows: dict[str, list] = {"ours": [], "brax": [], "ce5": [], "rt5": []}
    # Interleaved, so slow spells hit both sides alike; each (ours, brax) pair runs back to back
    # and gives one ratio. The expansion runs (minutes each) take part in the first repeats only.
    for r in range(max(args.repeats, args.expansion_repeats)):
        print(f"repeat {r}", flush=True)
        if r < args.repeats:
            rows["ours"].append(programs["ours"]())
            rows["brax"].append(brax_sac(args.peer_python, env, T, r, action_repeat=base.action_repeat,
                                         gamma=base.gamma, min_replay=base.min_replay, num_evals=5, eval_envs=1))
        if r < args.expansion_repeats:
            rows["ce5"].append(programs["ce5"]())
            rows["rt5"].append(programs["rt5"]())
        print({k: round(v[-1].get("steps_per_s", v[-1].get("transitions_per_s_median", 0)), 1) for k, v in rows.items()},
              flush=True)
    med = lambda key, f: statistics.median(f(x) for x in rows[key])  # noqa: E731
    ours_sps = med("ours", lambda x: x["steps_per_s"])
    brax_sps = med("brax", lambda x: x["transitions_per_s_median"])
    whole = [o["steps_per_s"] / b["transitions_per_s_median"] for o, b in zip(rows["ours"], rows["brax"])]
    like = [o["train_steps_per_s"] / b["transitions_per_s_median"] for o, b in zip(rows["ours"], rows["brax"])]
    costs = expansion_costs(base, ce5, rt5)
    seeds = {}
    for s in (1, 9):
        cfg = Config(env, agent="sac", budget="paper", seeds=s, total_steps=min(T, 3000), num_evals=3, eval_envs=1)
        seeds[s] = ours(cfg)
    result = dict(
        settings=dict(env=env, transitions=T, num_envs=1, batch=256, action_repeat=base.action_repeat,
                      updates_per_transition=1, repeats=args.repeats, expansion_repeats=args.expansion_repeats),
        machine=where, raw=rows,
        ours_steps_per_s=ours_sps, brax_steps_per_s=brax_sps, ratio_vs_brax=ours_sps / brax_sps,
        **run_time_ratios(rows),
        ours_train_steps_per_s=med("ours", lambda x: x["train_steps_per_s"]),
        ratio_vs_brax_per_repeat=whole, ratio_vs_brax_like_for_like_per_repeat=like,
        ratio_vs_brax_median_of_repeats=statistics.median(whole),
        ratio_vs_brax_like_for_like=statistics.median(like),
        ce5_costs=costs, ce5_over_raw=costs["ce_over_raw"],
        seeds={s: dict(compile_s=v["compile_s"], run_s=v["run_s"]) for s, v in seeds.items()},
    )
    return result


def run_time_ratios(rows: dict) -> dict:
    """Each whole expansion run's run time over that of our H=0 run of the same repeat (the two
    run one after the other), and the median over repeats: the machine drifts between repeats."""
    out = {}
    for key in ("ce5", "rt5"):
        per = [o["steps_per_s"] / x["steps_per_s"] for o, x in zip(rows["ours"], rows[key])]
        out[f"{key}_over_h0"], out[f"{key}_over_h0_per_repeat"] = statistics.median(per), per
    return out


def learning(args) -> dict:
    import numpy as np

    from dimreturn.analysis.aggregate import iqm
    from dimreturn.config import Config

    out = {}
    # The locomotion tasks at quick: SAC H = 0 against the peer (their CE runs are the campaign's).
    for env, budget in (("inverted_pendulum", "paper"), ("cartpole_swingup", "quick"),
                        *((task, "quick") for task in LOCOMOTION_TASKS)):
        if (args.envs and env not in args.envs) or (not args.envs and env in LOCOMOTION_TASKS):
            continue
        base = Config(env, agent="sac", budget=budget, seeds=args.seeds)
        ce3 = Config(env, agent="sac", expansion="critic", model="oracle", horizon=3, budget=budget, seeds=args.seeds)
        row = {}
        for name, cfg in (("sac", base), ("sac-ce-oracle-h3", ce3)):
            if name != "sac" and env in LOCOMOTION_TASKS:
                continue
            r = ours(cfg)
            row[name] = dict(final_iqm=float(iqm(np.array(r["final_returns"]))), run_s=r["run_s"],
                             compile_s=r["compile_s"], finals=r["final_returns"], curve=r["curve"])
        finals, times, curves = [], [], []
        for seed in range(base.seeds):
            b = brax_sac(args.peer_python, env, base.total_steps, seed, action_repeat=base.action_repeat,
                         gamma=base.gamma, min_replay=base.min_replay, num_evals=11, eval_envs=base.eval_envs,
                         batch=base.batch_size, num_envs=base.num_envs)
            finals.append(b["final_eval_return"])
            times.append(b["total_wall_seconds"])
            curves.append(b["curve"])
        row["brax-sac"] = dict(final_iqm=float(iqm(np.array(finals))), finals=finals, run_s=sum(times), curves=curves)
        out[env] = dict(budget=budget, seeds=base.seeds, transitions=base.total_steps, particles=ce3.particles,
                        results=row, machine=machine(), date=time.strftime("%Y-%m-%d"),
                        command="python benchmarks/sac.py " + " ".join(sys.argv[1:]))
    return dict(learning=out)


def merged(mode: str, result: dict) -> dict:
    """``learning`` runs one env at a time (each takes hours here), so a run keeps the other envs'
    stored rows instead of overwriting them; ``speed`` always measures everything at once."""
    path = RESULTS / f"sac_{mode}.json"
    if mode != "learning" or not path.exists():
        return result
    old = json.loads(path.read_text())
    envs = {env: {**v, "machine": v.get("machine", old.get("machine"))} for env, v in old["learning"].items()}
    return dict(learning={**envs, **result["learning"]})


def _code(m: dict) -> str:
    """``, code <commit>`` of a stored machine record (runs before 2026-12-17 did not store it)."""
    git = m.get("code") or {}
    if not git.get("commit"):
        return ""
    return f", code {git['commit'][:7]}{' with uncommitted changes' if git.get('dirty') else ''}"


def cost_rows(c: dict) -> list[str]:
    """Table rows of :func:`expansion_costs` (per update, one seed)."""
    t = c["median_s"]
    rows = [f"| CE-oracle H=5 update over raw cost (simulator steps + H=0 update), median of "
            f"{c['rounds']} interleaved rounds | {c['ce_over_raw']:.2f}x | <= 1.3x |",
            f"| the same, the raw simulator steps taking the policy's actions | "
            f"{c['ce_over_raw_with_policy']:.2f}x | |",
            f"| per update, ms: H=0 {1e3 * t['h0']:.1f}, CE-oracle H=5 {1e3 * t['ce']:.1f}; its simulator "
            f"steps {1e3 * t['simulator']:.1f}, with the policy's actions {1e3 * t['simulator_policy']:.1f} | | |",
            f"| Retrace H=5 update over H=0 update | {c['rt_over_h0_update']:.2f}x | <= 1.15x |",
            f"| Retrace H=5 update over raw cost (H=0 update + the network passes Retrace adds) "
            f"| {c['rt_over_raw']:.2f}x | |",
            f"| raw cost over H=0 update: the least a Retrace H=5 update can cost over H=0 on this "
            f"machine | {c['raw_rt_over_h0']:.2f}x | |",
            f"| per update, ms: Retrace H=5 {1e3 * t['rt']:.1f}; the passes it adds "
            f"{1e3 * t['retrace_passes']:.1f} | | |"]
    if "flops" in c:  # the speed run at 7ff9199 predates the count
        f = c["flops"]
        rows.append(f"| per update, GFLOP (XLA's cost analysis): H=0 {f['none'] / 1e9:.2f}, Retrace H=5 "
                    f"{f['retrace'] / 1e9:.2f} ({f['retrace'] / f['none']:.2f}x), the passes it adds "
                    f"{f['retrace_passes'] / 1e9:.2f} | | |")
    return rows


def markdown(mode: str, r: dict) -> str:
    if mode == "costs":
        m, c = r["machine"], r["costs"]
        s = c["settings"]
        return (f"Machine: {m['cpu']} ({m['cores']} cores), {m['device']}, load before {m['load_before']:.1f}"
                f"{_code(m)}.\n\n"
                f"InvertedPendulum, paper settings (batch {s['batch']}), one seed: seconds per gradient update of "
                f"SAC H=0, SAC-CE-oracle H={s['ce_horizon']} ({s['ce_particles']} particle(s)) and SAC-Retrace "
                f"H={s['rt_horizon']}, each update a compiled scan of 50, and of the raw work each adds (the "
                f"simulator steps of a CE target; the policy at batch x H more states and the twin target "
                f"critic at batch x 2H more pairs for Retrace), timed in {c['rounds']} interleaved rounds; "
                f"medians of the per-round ratios.\n\n"
                "| quantity | value | goal |\n|---|---|---|\n" + "\n".join(cost_rows(c)) + "\n")
    if mode == "turns":
        m, t = r["machine"], r["turns"]
        per = t["transitions_per_round"]
        rows = "\n".join(f"| {i} | {1e3 * o / per:.2f} | {1e3 * b / per:.2f} | {b / o:.2f} |"
                          for i, (o, b) in enumerate(zip(t["ours_s"], t["brax_s"])) if i > 0)
        return (f"Machine: {m['cpu']} ({m['cores']} cores), {m['device']}, load before {m['load_before']:.1f}"
                f"{_code(m)}; brax's trainer on jax {t['brax_jax']}, ours on jax {m['jax']}.\n\n"
                f"InvertedPendulum, paper settings (1 env, batch 256, action repeat 4, one update per "
                f"transition). One process each, taking turns: one log interval of ours (its evaluation timed "
                f"apart and taken out) against one epoch of brax's trainer (its own `training/sps`), {per} "
                f"transitions each, which side goes first alternating; round 0 (brax's compile and warm-up) "
                f"left out.\n\n"
                f"**Ours / brax: {t['ratio']:.2f}** (goal >= 1.0), the median over {len(t['ratios'])} rounds of "
                f"brax's seconds over ours; ours {t['ours_per_s']:.0f} and brax {t['brax_per_s']:.0f} transitions/s "
                f"(median rounds).\n\n"
                "| round | ours, ms per transition | brax, ms per transition | ratio brax / ours |\n"
                "|---|---|---|---|\n" + rows + "\n")
    if mode == "speed":
        m, s = r["machine"], r["settings"]
        c = r["ce5_costs"]

        def per_repeat(key):
            return f"; median of the repeats' ratios ({', '.join(f'{x:.1f}' for x in r[f'{key}_over_h0_per_repeat'])})"
        head = (f"Machine: {m['cpu']} ({m['cores']} cores), {m['device']}, load before {m['load_before']:.1f}"
                f"{_code(m)}.\n\n")
        lines = [head, f"InvertedPendulum, {s['transitions']} transitions, 1 env, batch 256, one update per "
                 f"transition; {s['repeats']} (ours, brax) pairs run back to back, each giving one ratio, and "
                 f"{s.get('expansion_repeats', s['repeats'])} whole expansion runs, interleaved with them; medians.\n",
                 "| quantity | value | goal |", "|---|---|---|",
                 f"| ours SAC H=0, transitions/s, whole run (warm-up and evaluations included) "
                 f"| {r['ours_steps_per_s']:.0f} | |",
                 f"| ours SAC H=0, transitions/s as brax counts them (median interval, evaluations and "
                 f"warm-up excluded) | {r['ours_train_steps_per_s']:.0f} | |",
                 f"| brax SAC, transitions/s (its `training/sps`: median epoch, compile, evaluations and "
                 f"warm-up excluded) | {r['brax_steps_per_s']:.0f} | |",
                 f"| ratio ours / brax, like for like: median of the pairs' ratios "
                 f"({', '.join(f'{x:.2f}' for x in r['ratio_vs_brax_like_for_like_per_repeat'])}) "
                 f"| {r['ratio_vs_brax_like_for_like']:.2f} | >= 1.0 (see `turns`) |",
                 f"| ratio ours (whole run) / brax: median of the pairs' ratios "
                 f"({', '.join(f'{x:.2f}' for x in r['ratio_vs_brax_per_repeat'])}) "
                 f"| {r['ratio_vs_brax_median_of_repeats']:.2f} | |",
                 f"| CE-oracle H=5 cost over H=0 (run time{per_repeat('ce5')}) | {r['ce5_over_h0']:.2f}x | |",
                 *cost_rows(c),
                 f"| Retrace H=5 cost over H=0 (run time{per_repeat('rt5')}) | {r['rt5_over_h0']:.2f}x | <= 1.15x |"]
        for s_, v in r["seeds"].items():
            lines.append(f"| {s_} seed(s) in one program: compile / run s | {v['compile_s']:.1f} / {v['run_s']:.1f} | |")
        return "\n".join(lines) + "\n"
    from dimreturn.analysis.intervals import difference
    from dimreturn.analysis.labels import ci

    lines = ["| env (budget, transitions, seeds) | ours SAC H=0 | ours SAC-CE-oracle H=3 | brax SAC "
             "| ours SAC − brax SAC |", "|---|---|---|---|---|"]
    runs = []
    for env, v in r["learning"].items():
        res = v["results"]
        ce = res.get("sac-ce-oracle-h3")  # not run on the locomotion tasks: their CE runs are the campaign's
        d = difference(res["sac"]["finals"], res["brax-sac"]["finals"])
        lines.append(f"| {env} ({v['budget']}, {v['transitions']}, {v['seeds']}) | "
                     f"{res['sac']['final_iqm']:.1f} | {'campaign' if ce is None else format(ce['final_iqm'], '.1f')} | "
                     f"{res['brax-sac']['final_iqm']:.1f} | {d.estimate:.1f} ({ci(d.lo, d.hi)}) |")
        m = v["machine"]
        runs.append(f"- {env}: `{v.get('command', 'python benchmarks/sac.py learning')}`"
                    f"{', ' + v['date'] if 'date' in v else ''}; {m['cpu']} ({m['cores']} cores), {m['device']}, "
                    f"load before {m['load_before']:.1f}{_code(m)}; CE with {v.get('particles', 1)} particle(s) per target.")
    return ("\n".join(lines) + "\n\nFinal IQM eval return over seeds (at most 1000 on InvertedPendulum and Cartpole "
            "swing-up; the locomotion tasks have no maximum); the last column is the difference of the two IQMs with "
            "the 95 % interval of Yuen's two-sample trimmed t-test over the seeds' final returns "
            "(`dimreturn.analysis.intervals.difference`). 'campaign': the locomotion tasks' CE runs are the "
            "campaign's records, on the continuous page.\n\n" + "\n".join(runs) + "\n")


def learning_figure(r: dict, path: Path) -> list[str]:
    """Ours (SAC H = 0, mean over seeds) against brax's SAC trainer (each seed, and their mean on
    the union of their evaluation points) per env whose row has brax's curves: eval return
    against collected transitions. Saved as ``path`` (PNG); returns the envs drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    envs = [env for env, v in r["learning"].items() if v["results"]["brax-sac"].get("curves")]
    if not envs:
        return []
    fig, axes = plt.subplots(1, len(envs), figsize=(3.6 * len(envs), 2.8), squeeze=False, layout="constrained")
    for ax, env in zip(axes[0], envs):
        res = r["learning"][env]["results"]
        ours = sorted((int(k), v) for k, v in res["sac"]["curve"].items())
        ax.plot([k for k, _ in ours], [v for _, v in ours], color="#0072B2", lw=1.6,
                label=f"ours SAC (mean of {r['learning'][env]['seeds']} seeds)")
        curves = [np.array(c, dtype=float) for c in res["brax-sac"]["curves"] if c]
        for i, c in enumerate(curves):
            ax.plot(c[:, 0], c[:, 1], color="#D55E00", lw=0.7, alpha=0.5, label="brax SAC, each seed" if i == 0 else None)
        grid = np.unique(np.concatenate([c[:, 0] for c in curves]))
        ax.plot(grid, np.mean([np.interp(grid, c[:, 0], c[:, 1]) for c in curves], axis=0), color="#D55E00", lw=1.6,
                label="brax SAC, mean")
        ax.set_title(env)
        ax.set_xlabel("collected transitions")
        ax.set_ylabel("eval return")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7, loc="best")
    fig.savefig(path, dpi=150)
    plt.close(fig)
    return envs


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("mode", choices=("speed", "turns", "costs", "learning"))
    p.add_argument("--peer-python", default="/work/peers/brax-sac/bin/python")
    p.add_argument("--transitions", type=int, default=4000)
    p.add_argument("--repeats", type=int, default=7, help="speed: (ours, brax) whole-run pairs")
    p.add_argument("--rounds", type=int, default=None,
                   help="turns: rounds of ours and brax taking turns (default 21); costs: interleaved rounds (default 7)")
    p.add_argument("--expansion-repeats", type=int, default=3, help="speed: whole CE-oracle and Retrace H=5 runs")
    p.add_argument("--seeds", type=int, default=None)
    p.add_argument("--envs", nargs="*")
    p.add_argument("--render", action="store_true",
                   help="write the tables (and the learning figure) from the stored JSON; run nothing")
    args = p.parse_args(argv)
    if args.render:
        result = json.loads((RESULTS / f"sac_{args.mode}.json").read_text())
    elif args.mode == "turns":
        result = dict(machine=machine(), turns=taking_turns(args.peer_python, args.rounds or 21))
    elif args.mode == "costs":
        result = costs(args.transitions, args.rounds or 7)
    else:
        result = speed(args) if args.mode == "speed" else learning(args)
    RESULTS.mkdir(exist_ok=True)
    if not args.render:
        result = merged(args.mode, result)
        (RESULTS / f"sac_{args.mode}.json").write_text(json.dumps(result, indent=1, default=str))
    if args.mode == "learning":
        learning_figure(result, RESULTS / "sac_learning.png")
    md = markdown(args.mode, result)
    (RESULTS / f"sac_{args.mode}.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
