"""The paper's environments behind one adapter (:class:`~dimreturn.envs.base.Env`).

``make(name)`` gives an env with the paper's action repeat and episode length
(:data:`dimreturn.config.ENV_PRESETS`; ``episode_length`` counts simulator steps, so an
episode is ``episode_length // action_repeat`` agent steps) on the backend chosen for it
(:data:`dimreturn.envs.brax_envs.BACKENDS`).
"""

from __future__ import annotations

import functools

from dimreturn.config import ENV_PRESETS
from dimreturn.envs.base import Env, EnvState, Snapshot, SnapshotLayout, SimulatorEnv, tree_where

__all__ = ["make", "Env", "EnvState", "Snapshot", "SnapshotLayout", "SimulatorEnv", "tree_where", "BRAX_BACKENDS"]

BRAX_BACKENDS = ("generalized", "positional", "spring", "mjx")


def make(name: str, *, action_repeat: int | None = None, episode_length: int | None = None,
         backend: str | None = None) -> Env:
    """The env ``name`` (one of ``config.ENVS``); ``None`` arguments take the paper's values.

    Envs are cached per arguments: construction traces the simulator once to find the
    snapshot's live leaves, and a shared instance lets ``jit`` reuse its compilations.
    """
    if name not in ENV_PRESETS:
        raise ValueError(f"env {name!r} is not known; allowed: {', '.join(ENV_PRESETS)}")
    preset = ENV_PRESETS[name]
    action_repeat = preset.action_repeat if action_repeat is None else int(action_repeat)
    episode_length = preset.episode_length if episode_length is None else int(episode_length)
    if action_repeat < 1:
        raise ValueError(f"action_repeat = {action_repeat} must be >= 1")
    if episode_length < action_repeat:
        raise ValueError(f"episode_length = {episode_length} simulator steps is shorter than one agent step "
                         f"(action_repeat = {action_repeat})")
    if preset.family == "minatar":
        if backend not in (None, "gymnax"):
            raise ValueError(f"env {name!r} runs on backend 'gymnax' only, not {backend!r}")
        backend = "gymnax"
    else:
        from dimreturn.envs.brax_envs import BACKENDS

        backend = BACKENDS[name] if backend is None else backend
        if backend not in BRAX_BACKENDS:
            raise ValueError(f"backend {backend!r} is not known; allowed: {', '.join(BRAX_BACKENDS)}")
    return _make(name, action_repeat, episode_length // action_repeat, backend)


@functools.lru_cache(maxsize=None)
def _make(name: str, action_repeat: int, episode_steps: int, backend: str) -> Env:
    if backend == "gymnax":
        from dimreturn.envs.minatar import MinAtarEnv

        return MinAtarEnv(name, action_repeat=action_repeat, episode_steps=episode_steps)
    from dimreturn.envs.brax_envs import BraxEnv

    return BraxEnv(name, action_repeat=action_repeat, episode_steps=episode_steps, backend=backend)
