"""gymnax's MinAtar games behind :class:`SimulatorEnv`.

The simulator state is the gymnax game state; we call gymnax's ``step_env``/``reset_env``
(no auto-reset). Randomness comes from ``EnvState.key``, split at every step, so re-stepping
a restored state with the same action is exact (Freeway and Asterix draw in their step).
Observations are gymnax's ``[10, 10, C]`` float32 images; actions are integers in
``[0, num_actions)`` (gymnax's minimal action sets, no sticky actions).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dimreturn.envs.base import SimulatorEnv

GYMNAX_NAMES = {
    "breakout": "Breakout-MinAtar",
    "freeway": "Freeway-MinAtar",
    "asterix": "Asterix-MinAtar",
    "space_invaders": "SpaceInvaders-MinAtar",
}

#: Games with a time limit of their own (MinAtar's Freeway ends after 2500 frames; gymnax
#: reports it as a truncation). The other games end only by the game, and the preset's cap.
GAME_TIME_LIMITS = {"freeway": 2500}


class MinAtarEnv(SimulatorEnv):
    discrete = True
    action_size = 1
    backend = "gymnax"

    def __init__(self, name: str, *, action_repeat: int, episode_steps: int):
        import gymnax

        self.name = name
        self.action_repeat = action_repeat
        self.episode_steps = min(episode_steps, GAME_TIME_LIMITS.get(name, episode_steps))
        self.game, params = gymnax.make(GYMNAX_NAMES[name])
        # Our own time limit decides truncation; the game's must never end an episode first.
        self.params = params.replace(max_steps_in_episode=2**30)
        self.num_actions = int(self.game.num_actions)
        self._build_layout()

    def _reset_sim(self, key):
        return self.game.reset_env(key, self.params)[1]

    def _observe(self, sim):
        return self.game.get_obs(sim).astype(jnp.float32)

    def _sub_step(self, sim, key, action):
        obs, sim, reward, terminated, _ = self.game.step_env(key, sim, action, self.params)
        return sim, obs.astype(jnp.float32), reward, jnp.asarray(terminated, bool)

    def termination_fn(self, obs, action, next_obs):
        raise NotImplementedError(
            f"{self.name}: MinAtar has no termination rule on observations (no learned model is "
            "used there); the oracle reads terminations from the env's own step."
        )
