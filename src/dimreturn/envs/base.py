"""The one adapter every simulator hides behind.

All functions act on a single environment; callers ``vmap`` them. Nothing here auto-resets:
the training loop resets finished episodes itself, and model rollouts run on past a
termination only under a ``jnp.where`` mask.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class EnvState:
    """A simulator state plus what the agent sees of its last step."""

    sim: Any  # backend state (brax pipeline state, gymnax state)
    obs: jax.Array
    reward: jax.Array  # reward of the last agent step, summed over the action repeat
    terminated: jax.Array  # bool: the last step entered a terminal state
    truncated: jax.Array  # bool: the last step hit the time limit without terminating
    t: jax.Array  # int32 agent steps since reset
    key: jax.Array  # simulator randomness (gymnax games); split at every step


@struct.dataclass
class Snapshot:
    """The compact array pytree from which :meth:`Env.restore` restarts a simulator exactly."""

    sim: Any  # only the leaves the backend's step and observation read
    t: jax.Array
    key: jax.Array
    # A terminal state is absorbing (see Env.step), so whether it is one is part of the state.
    terminated: jax.Array


class Env:
    """Interface. Subclasses: ``BraxEnv`` (continuous) and ``MinAtarEnv`` (discrete)."""

    name: str
    discrete: bool
    obs_shape: tuple[int, ...]
    action_size: int  # continuous: action dimension; discrete: 1
    num_actions: int  # discrete: number of actions; continuous: 0
    action_repeat: int
    episode_steps: int  # agent steps before time-limit truncation
    backend: str  # 'generalized' | 'positional' | 'spring' | 'mjx' | 'gymnax'

    def reset(self, key: jax.Array) -> EnvState:
        raise NotImplementedError

    def prepare_restore(self) -> None:
        """Build, outside any trace, what :meth:`restore` reads (nothing here)."""

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        """One agent step: ``action_repeat`` simulator steps with the same action, rewards summed.

        Sub-steps after a termination inside the repeat leave the state unchanged and add no
        reward. A terminated state is absorbing: stepping it returns it unchanged, with reward 0
        and ``terminated`` still set, so a rollout that runs on past a termination never drives
        the simulator out of its valid region (Brax's inverted pendulum reaches NaN there, and
        a NaN poisons gradients even under a ``jnp.where`` mask). ``truncated`` is set when
        ``t`` reaches ``episode_steps`` and the step did not terminate.
        """
        raise NotImplementedError

    def snapshot(self, state: EnvState) -> Snapshot:
        raise NotImplementedError

    def restore(self, snapshot: Snapshot) -> EnvState:
        """The state that ``snapshot`` was taken from: stepping it equals stepping the original."""
        raise NotImplementedError

    def termination_fn(self, obs: jax.Array, action: jax.Array, next_obs: jax.Array) -> jax.Array:
        """The env's own termination rule on observations (what a learned model needs)."""
        raise NotImplementedError

    def random_action(self, key: jax.Array) -> jax.Array:
        """Uniform over the action space (warm-up policy)."""
        if self.discrete:
            return jax.random.randint(key, (), 0, self.num_actions)
        return jax.random.uniform(key, (self.action_size,), minval=-1.0, maxval=1.0)


def strong(x: Any) -> jax.Array:
    """``x`` as an array of its own dtype, not weakly typed (a scan carry must keep its type)."""
    x = jnp.asarray(x)
    return jnp.asarray(x, x.dtype)


def tree_where(cond: jax.Array, x: Any, y: Any) -> Any:
    """Leaf-wise ``jnp.where`` with a scalar condition: a NaN in the unselected branch never leaks."""
    return jax.tree_util.tree_map(lambda a, b: jnp.where(cond, a, b), x, y)



class SnapshotLayout:
    """Which leaves of a simulator state a snapshot keeps, and how to refill the others.

    ``transition(sim, *args) -> (next_sim, observables)`` is one simulator step followed by
    whatever the env reads off it (observation, reward, termination) and the observation of
    ``sim`` itself. A leaf is *live* when some observable depends on it, directly or through
    the live leaves of later states: the least fixed point of "read by the observables or by
    a live leaf of ``next_sim``", found by dead-code elimination of the traced jaxpr (once,
    at construction). Stepping a state whose dead leaves are replaced by anything gives the
    same observables and the same live leaves, step after step, so a snapshot of the live
    leaves restarts the simulator exactly. DCE is conservative (a primitive without a DCE
    rule keeps all its inputs), so the live set may be larger than necessary, never smaller.
    """

    def __init__(self, transition: Callable[..., tuple[Any, Any]], make_template: Callable[[], Any], *args: Any):
        """``make_template()`` builds a valid simulator state (a reset state): the values of the
        dead leaves on restore. Only its shapes are needed here; it runs at the first restore."""
        from jax._src.interpreters import partial_eval as pe  # no public DCE API in jax 0.10

        abstract = jax.eval_shape(make_template)
        leaves, self.treedef = jax.tree_util.tree_flatten(abstract)
        self.shapes = tuple(leaves)
        n = len(leaves)

        def flat(sim_leaves, *a):
            next_sim, observables = transition(jax.tree_util.tree_unflatten(self.treedef, sim_leaves), *a)
            return jax.tree_util.tree_leaves(next_sim), observables

        closed = jax.make_jaxpr(flat)(list(leaves), *args)
        n_obs = len(closed.jaxpr.outvars) - n
        live = [False] * n
        while True:
            _, used_inputs = pe.dce_jaxpr(closed.jaxpr, live + [True] * n_obs)
            grown = [a or b for a, b in zip(live, used_inputs[:n])]
            if grown == live:
                break
            live = grown
        self.live = tuple(live)
        self._make_template = make_template
        self._template: list[jax.Array] | None = None

    @property
    def template(self) -> list[jax.Array]:
        """The dead leaves' values: a real state, never zeros (a dead leaf may still feed dead
        computations, e.g. a zero quaternion normalised to NaN, which a gradient could meet)."""
        if self._template is None:
            # A compiled executable runs on concrete values even while a caller is being traced
            # (restore inside jit); it needs no speed, so it is compiled without optimisation.
            from dimreturn.compile_cache import UNOPTIMIZED

            compiled = jax.jit(self._make_template).lower().compile(dict(UNOPTIMIZED))
            self._template = [strong(x) for x in jax.tree_util.tree_leaves(compiled())]
        return self._template

    def take(self, sim: Any) -> tuple[jax.Array, ...]:
        return tuple(x for x, keep in zip(jax.tree_util.tree_leaves(sim), self.live) if keep)

    def fill(self, kept: tuple[jax.Array, ...]) -> Any:
        it = iter(kept)
        leaves = [next(it) if keep else x for x, keep in zip(self.template, self.live)]
        return jax.tree_util.tree_unflatten(self.treedef, leaves)

    @property
    def size(self) -> int:
        """Numbers kept per state (simulator leaves only)."""
        return int(sum(x.size for x, keep in zip(self.shapes, self.live) if keep))

    @property
    def full_size(self) -> int:
        return int(sum(x.size for x in self.shapes))


class SimulatorEnv(Env):
    """What every backend shares: action repeat, absorbing termination, the time limit, and
    exact snapshot/restore through a :class:`SnapshotLayout`.

    A backend supplies three pure functions of one simulator state: ``_reset_sim(key)``,
    ``_sub_step(sim, key, action) -> (sim, obs, reward, terminated)`` (one raw simulator
    step, no auto-reset) and ``_observe(sim)``; then calls :meth:`_build_layout`.
    """

    layout: SnapshotLayout

    def _reset_sim(self, key: jax.Array) -> Any:
        raise NotImplementedError

    def _sub_step(self, sim: Any, key: jax.Array, action: jax.Array) -> tuple[Any, jax.Array, jax.Array, jax.Array]:
        raise NotImplementedError

    def _observe(self, sim: Any) -> jax.Array:
        raise NotImplementedError

    def _build_layout(self) -> None:
        # The simulator's functions, jitted once per env: JAX caches a jitted function's trace by
        # its argument types, so a training program traces the physics once however many places
        # use it (the layout below, collection, resets, model rollouts, evaluation). Tracing is
        # most of a smoke run's compile time. XLA inlines the calls, so the compiled run is as fast
        # (benchmarks/interleaved.py compares two revisions' runs side by side).
        for name in ("_reset_sim", "_sub_step", "_observe"):
            setattr(self, name, jax.jit(getattr(self, name)))
        key = jax.random.PRNGKey(0)
        action = jnp.zeros((), jnp.int32) if self.discrete else jnp.zeros((self.action_size,), jnp.float32)

        def transition(sim, key, action):
            next_sim, obs, reward, terminated = self._sub_step(sim, key, action)
            return next_sim, (obs, reward, terminated, self._observe(sim))

        self.layout = SnapshotLayout(transition, lambda: self._reset_sim(key), key, action)
        sim = jax.tree_util.tree_unflatten(self.layout.treedef, self.layout.shapes)
        self.obs_shape = tuple(jax.eval_shape(self._observe, sim).shape)

    def prepare_restore(self) -> None:
        """Build the snapshot template now: built lazily inside the first traced restore, it
        would be cached as tracers of that trace (a leak on the next one)."""
        self.layout.template

    @property
    def snapshot_size(self) -> int:
        """Numbers per stored state: the live simulator leaves plus ``t``, ``key`` and ``terminated``."""
        return self.layout.size + 1 + int(jnp.size(jax.random.PRNGKey(0))) + 1

    def reset(self, key: jax.Array) -> EnvState:
        key_sim, key_state = jax.random.split(key)
        # Python scalars in a backend's state (gymnax's `pos=4`) become typed arrays, so the
        # state is an array pytree that a scan can carry.
        sim = jax.tree.map(strong, self._reset_sim(key_sim))
        return EnvState(
            sim=sim, obs=self._observe(sim), reward=jnp.zeros((), jnp.float32),
            terminated=jnp.zeros((), bool), truncated=jnp.zeros((), bool),
            t=jnp.zeros((), jnp.int32), key=key_state,
        )

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        def sub_step(carry, _):
            sim, obs, key, reward, done = carry
            key_next, key_step = jax.random.split(key)
            next_sim, next_obs, r, d = self._sub_step(sim, key_step, action)
            sim, obs, key = tree_where(done, (sim, obs, key), (next_sim, next_obs, key_next))
            reward = reward + jnp.where(done, 0.0, jnp.asarray(r, jnp.float32))
            return (sim, obs, key, reward, done | d), None

        carry = (state.sim, state.obs, state.key, jnp.zeros((), jnp.float32), state.terminated)
        (sim, obs, key, reward, terminated), _ = jax.lax.scan(sub_step, carry, None, length=self.action_repeat)
        t = jnp.where(state.terminated, state.t, state.t + 1)
        return EnvState(
            sim=sim, obs=obs, reward=reward, terminated=terminated,
            truncated=(t >= self.episode_steps) & ~terminated, t=t, key=key,
        )

    def snapshot(self, state: EnvState) -> Snapshot:
        return Snapshot(sim=self.layout.take(state.sim), t=state.t, key=state.key, terminated=state.terminated)

    def restore(self, snapshot: Snapshot) -> EnvState:
        sim = self.layout.fill(snapshot.sim)
        return EnvState(
            sim=sim, obs=self._observe(sim), reward=jnp.zeros((), jnp.float32),
            terminated=snapshot.terminated,
            truncated=(snapshot.t >= self.episode_steps) & ~snapshot.terminated,
            t=snapshot.t, key=snapshot.key,
        )
