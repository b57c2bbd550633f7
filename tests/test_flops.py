"""The jaxpr FLOP counter (:mod:`dimreturn.campaign.flops`) against hand counts and XLA, and the FLOPs of
one update of smoke configs."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

from dimreturn.campaign import flops
from dimreturn.analysis import beyond, tidy
from dimreturn.config import Config, parse_method
from dimreturn.campaign.grids import GRIDS
from dimreturn.rl.models import MODEL_SCOPE


def _mlp_loss(p, x, y):
    h = jax.nn.relu(x @ p["w1"] + p["b1"])
    o = h @ p["w2"] + p["b2"]
    return jnp.sum((o - y) ** 2)


def _mlp(B, D, H, O):
    p = dict(w1=jnp.ones((D, H)), b1=jnp.ones(H), w2=jnp.ones((H, O)), b2=jnp.ones(O))
    return p, jnp.ones((B, D)), jnp.ones((B, O))


def _xla(fn, *args) -> dict:
    cost = jax.jit(fn).lower(*args).compile().cost_analysis()
    return cost[0] if isinstance(cost, (list, tuple)) else cost


def test_mlp_forward_and_backward_by_hand():
    B, D, H, O = 32, 8, 64, 4
    c = flops.count(jax.value_and_grad(_mlp_loss), *_mlp(B, D, H, O))
    # Matrix products: forward x W1, h W2; backward dW2 = h^T g, dh = g W2^T, dW1 = x^T dh (no dx).
    dots = 2 * B * D * H + 2 * B * H * O + 2 * B * H * O + 2 * B * H * O + 2 * B * D * H
    # Forward: bias adds (BH, BO), relu (BH), o - y (BO), square (BO), the sum (BO inputs).
    forward = 2 * B * H + 4 * B * O
    # Backward: d(e^2) = 2 e (BO) times the cotangent (BO); db2 sums g over the batch (BO) and
    # the bias broadcast's size-1 axis (O); relu's mask h > 0 (BH) and select (BH); db1 (BH + H).
    backward = 2 * B * O + B * O + O + 2 * B * H + B * H + H
    assert c.flops == dots + forward + backward
    assert c.transcendentals == 0 and c.integer_ops == 0 and not c.unknown


def test_scan_multiplies_its_body():
    W = jnp.ones((16, 16))

    def body(x, _):
        return x @ W, None

    one = flops.count(lambda x: body(x, None)[0], jnp.ones((4, 16))).flops
    assert one == 2 * 4 * 16 * 16
    for length in (1, 7, 30):
        c = flops.count(lambda x: jax.lax.scan(body, x, None, length=length)[0], jnp.ones((4, 16)))
        assert c.flops == length * one


def test_fori_loop_and_while_trip_counts():
    W = jnp.ones((8, 8))
    one = 2 * 8 * 8 * 8

    def step(i, x):
        return x @ W

    x = jnp.ones((8, 8))
    # Python bounds: a scan.
    assert flops.count(lambda x: jax.lax.fori_loop(0, 5, step, x), x).flops == 5 * one
    # A counter test alone: a while loop with a static trip count (condition counted trips + 1 times).
    c = flops.count(lambda x: jax.lax.while_loop(lambda c: c[0] < 7, lambda c: (c[0] + 2, c[1] @ W), (1, x))[1], x)
    assert (c.flops, c.integer_ops, c.static_loops) == (3 * one, 3 + 4, 1)
    # Traced bounds with known values: fori_loop's while form, the bound a carried constant.
    c = flops.count(lambda x: jax.lax.fori_loop(jnp.int32(2), jnp.int32(2) + 4, step, x), x)
    assert c.flops == 4 * one and c.static_loops == 1
    # A counter test ANDed with a data-dependent one (a solver's tolerance): counted at the bound.
    c = flops.count(lambda x: jax.lax.while_loop(lambda c: (c[0] < 6) & (c[1].sum() < 1e9),
                                                 lambda c: (c[0] + 1, c[1] @ W), (0, x))[1], x)
    assert c.bounded_loops == 1 and c.flops == 6 * one + 7 * (64 + 1)  # the sum and the comparison
    # No bound at all: counted once, and said.
    c = flops.count(lambda x, n: jax.lax.fori_loop(0, n, step, x), x, 3)
    assert c.unbounded_loops == 1 and c.flops == c.unbounded_flops == one


def test_cond_counts_the_costlier_branch():
    W = jnp.ones((8, 8))
    c = flops.count(lambda p, x: jax.lax.cond(p, lambda x: x @ W @ W, lambda x: x + 1.0, x), True, jnp.ones((8, 8)))
    assert c.flops == 2 * (2 * 8 * 8 * 8)


def test_data_movement_is_free_and_a_scatter_add_adds_its_updates():
    x = jnp.ones((6, 4))

    def move(x):
        return jnp.concatenate([x.T.reshape(-1), x[2:4, 1], jnp.take(x, jnp.array([0, 5]), axis=0).ravel()])

    assert flops.count(move, x).flops == 0
    c = flops.count(lambda x, i: jnp.zeros(8).at[i].add(x[:, 0]), x, jnp.arange(6))
    assert c.flops == 6 and not c.unknown


def test_named_scope_share_through_vmap_and_grad():
    W = jnp.ones((8, 8))

    def f(x):
        with jax.named_scope(MODEL_SCOPE):
            y = jnp.tanh(x @ W)
        return jnp.sum(y @ W)

    c = flops.count(jax.vmap(jax.grad(f)), jnp.ones((3, 8)), scope=MODEL_SCOPE)
    assert 0 < c.scoped_flops < c.flops
    assert c.scoped_flops >= 3 * (2 * 8 * 8 + 8)  # at least the scope's forward: x W and tanh


def test_agrees_with_xla_on_loop_free_dense_functions():
    p, x, y = _mlp(256, 17, 256, 6)

    def forward(p, x):
        return jnp.tanh(jax.nn.relu(x @ p["w1"] + p["b1"]) @ p["w2"] + p["b2"])

    # No reduction: XLA's flops + transcendentals is exactly this count (XLA puts tanh only in
    # its transcendentals).
    mine, xla = flops.count(forward, p, x), _xla(forward, p, x)
    assert mine.flops == xla["flops"] + xla["transcendentals"]
    assert mine.transcendentals == xla["transcendentals"]
    # Forward and backward: XLA counts a reduction of n inputs to m outputs its own way (about
    # n - m, padded) and simplifies away multiplications by one; within 3 %.
    vg = jax.value_and_grad(_mlp_loss)
    assert flops.count(vg, p, x, y).flops == pytest.approx(_xla(vg, p, x, y)["flops"], rel=0.03)


def test_xla_counts_a_scan_body_once():
    """Why the counter exists: XLA's cost analysis of a 30-step scan is about one step's."""
    W = jnp.ones((64, 64))

    def f(x):
        return jax.lax.scan(lambda x, _: (x @ W, None), x, None, length=30)[0]

    mine, xla = flops.count(f, jnp.ones((64, 64))).flops, _xla(f, jnp.ones((64, 64)))["flops"]
    assert mine == 30 * 2 * 64 ** 3 and xla < mine / 10


# ----- one update of a config -----------------------------------------------------------------
def _smoke(method: str, horizon: int) -> Config:
    agent, expansion, model = parse_method(method)
    env = "breakout" if agent == "dqn" else "inverted_pendulum"
    return Config(env=env, agent=agent, expansion=expansion, model=model, horizon=horizon, budget="smoke")


def test_update_flops_grow_with_the_horizon_through_the_oracle():
    h0 = flops.trace_count(_smoke("sac", 0))
    ce = [flops.trace_count(_smoke("sac-ce-oracle", h)) for h in (1, 3)]
    rt = [flops.trace_count(_smoke("sac-retrace", h)) for h in (1, 3)]
    for u in [h0, *ce, *rt]:
        assert u.unbounded_loops == 0 and not u.unknown
    assert h0.model_flops == 0 and all(u.model_flops == 0 for u in rt)
    # Each oracle step is the same simulator step: its share is linear in H, and so is the update.
    assert ce[1].model_flops == 3 * ce[0].model_flops > 0
    assert h0.flops < ce[0].flops < ce[1].flops
    assert ce[1].flops - ce[0].flops == pytest.approx(2 * (ce[0].flops - h0.flops), rel=0.01)
    # Retrace: no model, but one policy and two critic passes more per step of the window.
    assert h0.flops < rt[0].flops < rt[1].flops
    assert flops.update_count(_smoke("sac-ce-oracle", 3), table=False) is ce[1]  # cached in-process


def test_dqn_update_flops():
    dqn, ce = flops.trace_count(_smoke("dqn", 0)), flops.trace_count(_smoke("dqn-ce-oracle", 3))
    assert 0 == dqn.model_flops < ce.model_flops and dqn.flops < ce.flops
    assert dqn.unbounded_loops == 0 and not dqn.unknown
    # Asterix spawns an enemy with a while loop over free slots (gymnax): no bound, but integer
    # work only, so the FLOP count is exact.
    asterix = flops.trace_count(Config(env="asterix", agent="dqn", expansion="critic", model="oracle", horizon=1,
                                       budget="smoke"))
    assert asterix.unbounded_loops == 1 and asterix.unbounded_flops == 0 and not asterix.unknown


def test_the_committed_table_is_what_a_trace_gives_now():
    table = flops.FlopTable.load()
    if not table.current:
        pytest.skip("the package's measured/flops.json was traced with other package versions (it is not read)")
    for grid, method in (("sac_main", "sac-ce-oracle"), ("dqn_main", "dqn")):
        config = next(c for c in GRIDS[grid].configs("smoke") if c.method == method)
        assert config.key in table.counts, "regenerate it: python -m dimreturn.cli flops --write"
        fresh = flops.trace_count(config)
        assert dataclasses.replace(table.counts[config.key], trace_s=0.0) == dataclasses.replace(fresh, trace_s=0.0), \
            "the update's count changed: python -m dimreturn.cli flops --write"
        assert flops.flops_per_update(config) == float(fresh.flops)


def test_table_round_trip(tmp_path):
    counts = [_fake(Config(env="hopper", expansion="critic", horizon=h, budget="smoke")) for h in (1, 3)]
    path = flops.FlopTable(counts).save(tmp_path / "flops.json")
    back = flops.FlopTable.load(path)
    assert back.current and back.counts == {c.key: c for c in counts}
    stale = flops.FlopTable(counts, packages={"jax": "0.0"})
    assert not flops.FlopTable.load(stale.save(tmp_path / "old.json")).current


# ----- into the book --------------------------------------------------------------------------
def _fake(config: Config) -> flops.UpdateCount:
    n = 1000 * (config.horizon + 1)
    return flops.UpdateCount(config.key, n, 10 * config.horizon, 0, 0, 0, 0, 0, 0, (), 0.0)


def test_with_flops_fills_the_column_by_key():
    configs = [Config(env="hopper", budget="smoke"),
               Config(env="hopper", expansion="critic", horizon=3, budget="smoke")]
    timing = pd.DataFrame(dict(key=[configs[1].key, configs[0].key, "not-a-config"], run_s=[1.0, 2.0, 3.0]))
    out = flops.with_flops(timing, configs, count_fn=_fake)
    assert list(out.columns) == ["key", "run_s", "flops_per_update", "model_flops_per_update"]
    np.testing.assert_array_equal(out["flops_per_update"], [4000.0, 1000.0, np.nan])
    np.testing.assert_array_equal(out["model_flops_per_update"], [30.0, 0.0, np.nan])
    assert beyond.available_costs(out) == ["seconds_per_transition", "flops_per_update"]


def test_timing_records_with_flops(monkeypatch):
    configs = [Config(env="hopper", budget="smoke"), Config(env="hopper", expansion="critic", horizon=3,
                                                            budget="smoke")]

    class Store:
        def has(self, config):
            return True

        def provenance(self, config):
            return dict(compile_s=1.0, run_s=10.0, platform="cpu", cpu="Test CPU", cpu_count=2)

    monkeypatch.setattr(flops, "update_count", _fake)
    plain = tidy.timing_records(Store(), configs)
    assert "flops_per_update" not in plain
    out = tidy.timing_records(Store(), configs, flops=True)
    assert list(out["flops_per_update"]) == [1000.0, 4000.0]
    assert list(out["model_flops_per_update"]) == [0.0, 30.0]
