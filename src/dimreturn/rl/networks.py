"""Networks as data, and the running statistics (the observation normaliser).

Policy and critic follow the paper's appendix (two hidden layers of 256 ReLU units; the policy
outputs a mean and a per-dimension standard deviation of a Gaussian squashed by tanh; the
critic is a twin Q). Networks see normalised observations.
"""

from __future__ import annotations

from typing import Sequence

import distrax
import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

MIN_STD = 1e-3  # as brax's NormalTanhDistribution: keeps log-probs finite


class MLP(nn.Module):
    hidden: Sequence[int]
    out: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for h in self.hidden:
            x = nn.relu(nn.Dense(h)(x))
        return nn.Dense(self.out)(x)


class GaussianPolicy(nn.Module):
    """Mean and softplus standard deviation of the pre-tanh Gaussian."""

    hidden: Sequence[int]
    action_size: int

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        out = MLP(self.hidden, 2 * self.action_size)(obs)
        mean, raw_std = jnp.split(out, 2, axis=-1)
        return mean, nn.softplus(raw_std) + MIN_STD


class TwinQ(nn.Module):
    """Two independent Q networks on ``[obs, action]``; returns ``[..., 2]``."""

    hidden: Sequence[int]

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        x = jnp.concatenate([obs, action], axis=-1)
        qs = [MLP(self.hidden, 1, name=f"q{i}")(x)[..., 0] for i in range(2)]
        return jnp.stack(qs, axis=-1)


def tanh_log_prob(mean: jax.Array, std: jax.Array, raw_action: jax.Array) -> jax.Array:
    """``log pi(tanh(u))`` from the pre-tanh sample ``u``.

    Working from ``u`` instead of ``arctanh(a)`` keeps saturated actions finite (``arctanh(1)``
    is inf in float32: the defect of the authors' code). The Jacobian term is distrax's
    numerically stable ``log(1 - tanh(u)^2)``.
    """
    base = distrax.MultivariateNormalDiag(mean, std).log_prob(raw_action)
    return base - distrax.Block(distrax.Tanh(), 1).forward_log_det_jacobian(raw_action)


@struct.dataclass
class RunningMoments:
    """Running count, mean and sum of squared deviations of rows (parallel-axis update, Chan et al.).

    One class for the two running statistics of a run: the observation normaliser of the agent
    (:meth:`__call__`, :attr:`std`) and the ensemble's statistics of its training targets
    (:attr:`scale`), which leave held-out rows out through per-row weights.
    """

    count: jax.Array
    mean: jax.Array
    m2: jax.Array

    @classmethod
    def create(cls, shape: int | Sequence[int]) -> "RunningMoments":
        return cls(jnp.zeros(()), jnp.zeros(shape), jnp.zeros(shape))

    def update(self, batch: jax.Array, weights: jax.Array | None = None) -> "RunningMoments":
        """Add the rows of ``batch [N, ...]``; ``weights [N]`` (0 or 1) leave rows out.

        Unweighted, every row counts and the batch's own mean is used as it is (the
        observation normaliser's update); weighted, the counts are guarded against zero, since
        a batch may be all held out.
        """
        if weights is None:
            n = batch.shape[0]
            b_mean = batch.mean(0)
            b_m2 = ((batch - b_mean) ** 2).sum(0)
            count = self.count + n
            delta = b_mean - self.mean
            mean = self.mean + delta * n / count
            m2 = self.m2 + b_m2 + delta**2 * self.count * n / count
            return RunningMoments(count, mean, m2)
        n = weights.sum()
        b_mean = (weights[:, None] * batch).sum(0) / jnp.maximum(n, 1.0)
        b_m2 = (weights[:, None] * jnp.square(batch - b_mean)).sum(0)
        count = self.count + n
        delta = b_mean - self.mean
        mean = self.mean + delta * n / jnp.maximum(count, 1.0)
        m2 = self.m2 + b_m2 + jnp.square(delta) * self.count * n / jnp.maximum(count, 1.0)
        return RunningMoments(count, mean, m2)

    @property
    def std(self) -> jax.Array:
        """The normaliser's standard deviation (plus 1e-6): 1 until two rows are in, and 1 for a
        dimension the rows hold constant, as :attr:`scale` has it.

        A constant dimension (three of Hopper's and Walker2d's observations, which planar motion
        keeps at exactly 0) standardises to 0 either way on real states; a learned model's draw
        there is its noise (about 7e-3 at the ensemble's log-variance bound), which a floor of
        1e-6 would hand the critic, the policy and the model's next input as thousands of standard
        deviations (tests/test_probes.py).
        """
        var = self.m2 / jnp.maximum(self.count, 1.0)
        var = jnp.where((self.count > 1) & (var >= 1e-12), var, 1.0)
        return jnp.sqrt(var) + 1e-6

    @property
    def scale(self) -> jax.Array:
        """Standard deviation; 1 for a (so far) constant dimension, as MBPO's StandardScaler."""
        var = self.m2 / jnp.maximum(self.count, 1.0)
        return jnp.where(var < 1e-12, 1.0, jnp.sqrt(jnp.maximum(var, 1e-12)))

    def __call__(self, obs: jax.Array) -> jax.Array:
        """``obs`` standardised: ``(obs - mean) / std``."""
        return (obs - self.mean) / self.std


#: The agent's running observation normaliser.
Normalizer = RunningMoments
