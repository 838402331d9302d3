"""The five backbones: step == sequence (outputs, state, gradients), episode isolation at resets,
constant state size / bounded Transformer-XL cache, the real mixer's beta and keys, NumPy
references of the DeltaNet-family stack and the LSTM, parameter-count matching."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from networks.backbones import (
    BACKBONES,
    BackboneConfig,
    deltanet_param_count,
    make_backbone,
    tiny_config,
)
from networks.params import backbone_param_count, count_params

# XLA's LLVM optimisation level 0 compiles ~40% faster; at these sizes run time does not matter.
jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})

B, T = 2, 14  # T: not a multiple of the chunk (4); > layers x Transformer-XL window + 1
RESET_AT = {0: (4,), 1: (0, 9)}  # resets inside the window, and at its first step


def _resets() -> jnp.ndarray:
    r = np.zeros((B, T), bool)
    for b, ts in RESET_AT.items():
        r[b, list(ts)] = True
    return jnp.asarray(r)


def _split(state):
    """Float leaves (differentiable) and a function putting them back with the others."""
    leaves, treedef = jax.tree.flatten(state)
    is_float = [jnp.issubdtype(x.dtype, jnp.floating) for x in leaves]

    def merge(floats):
        it = iter(floats)
        return jax.tree.unflatten(
            treedef, [next(it) if f else x for x, f in zip(leaves, is_float, strict=True)]
        )

    return [x for x, f in zip(leaves, is_float, strict=True) if f], merge


class Case:
    """One backbone at the tiny size with a warm (non-zero) initial state and jitted calls."""

    def __init__(self, kind: str) -> None:
        self.cfg = tiny_config(kind)
        self.bb = make_backbone(self.cfg)
        # RBG keys: the same statistics for init, a fraction of threefry's CPU compile time.
        k = jax.random.split(jax.random.key(0, impl="rbg"), 4)
        d = self.cfg.d_model
        self.xs = jax.random.normal(k[0], (B, T, d))
        self.resets = _resets()
        # Backbone.init at XLA opt level 0 (same computation, faster compile).
        init = jit(functools.partial(self.bb.module.init, method=self.bb.module.step))
        self.params = init(k[1], self.bb.initial_state(B), self.xs[:, 0], jnp.zeros(B, bool))
        self.sequence = jit(self.bb.sequence)
        # Warm state: a previous window with a reset in it (Transformer-XL: partly valid memory).
        warm_resets = jnp.zeros((B, T), bool).at[0, T - 3].set(True)
        self.state0, _ = self.sequence(
            self.params, self.bb.initial_state(B), jax.random.normal(k[2], (B, T, d)), warm_resets
        )
        self.key = k[3]


@functools.cache
def get_case(kind: str) -> Case:
    return Case(kind)


@pytest.fixture(params=BACKBONES)
def case(request) -> Case:
    return get_case(request.param)


def _scan_steps(bb, params, state, xs, resets):
    def body(s, inp):
        return bb.step(params, s, *inp)

    state, ys = jax.lax.scan(body, state, (jnp.swapaxes(xs, 0, 1), jnp.swapaxes(resets, 0, 1)))
    return state, jnp.swapaxes(ys, 0, 1)


def test_step_over_window_equals_sequence(case: Case):
    """Outputs, final state and gradients w.r.t. params and the initial state agree."""
    bb, xs, resets = case.bb, case.xs, case.resets
    floats0, merge = _split(case.state0)
    wy = jax.random.normal(case.key, xs.shape)
    ws = [jnp.cos(jnp.arange(x.size, dtype=jnp.float32)).reshape(x.shape) for x in floats0]

    def make_loss(run):
        def loss(params, floats):
            state, ys = run(bb, params, merge(floats), xs, resets)
            s_floats, _ = _split(state)
            total = jnp.sum(ys * wy) + sum(
                jnp.sum(a * w) for a, w in zip(s_floats, ws, strict=True)
            )
            return total, (state, ys)

        return jax.value_and_grad(loss, argnums=(0, 1), has_aux=True)

    run_seq = lambda bb, p, s, x, r: bb.sequence(p, s, x, r)

    @jit
    def both(params, floats):
        return make_loss(_scan_steps)(params, floats), make_loss(run_seq)(params, floats)

    ((_, (s_a, y_a)), g_a), ((_, (s_b, y_b)), g_b) = both(case.params, floats0)
    np.testing.assert_allclose(y_a, y_b, rtol=2e-4, atol=2e-5)
    for a, b in zip(jax.tree.leaves(s_a), jax.tree.leaves(s_b), strict=True):
        if jnp.issubdtype(a.dtype, jnp.floating):
            np.testing.assert_allclose(a, b, rtol=2e-4, atol=2e-5)
        else:
            np.testing.assert_array_equal(a, b)
    for a, b in zip(jax.tree.leaves(g_a), jax.tree.leaves(g_b), strict=True):
        scale = float(jnp.max(jnp.abs(b))) + 1e-6
        np.testing.assert_allclose(a, b, rtol=5e-4, atol=5e-5 * scale)
    # The carried state matters (memory crosses windows): its gradient is not zero.
    assert any(float(jnp.max(jnp.abs(g))) > 1e-4 for g in g_b[1])


def test_reset_isolates_episodes(case: Case):
    """After a reset, outputs do not depend on anything before it (inputs or carried state)."""
    other_xs = case.xs.at[:, :4].add(3.0)  # changes only steps before env 0's reset at t=4
    other_state = jax.tree.map(lambda x: x * 2 + 1 if x.dtype == jnp.float32 else x, case.state0)
    _, ys = case.sequence(case.params, case.state0, case.xs, case.resets)
    _, ys_x = case.sequence(case.params, case.state0, other_xs, case.resets)
    _, ys_s = case.sequence(case.params, other_state, case.xs, case.resets)
    np.testing.assert_allclose(ys_x[0, 4:], ys[0, 4:], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(ys_x[1, 9:], ys[1, 9:], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(ys_s[1], ys[1], rtol=1e-5, atol=1e-6)  # env 1 resets at t=0
    np.testing.assert_allclose(ys_s[0, 4:], ys[0, 4:], rtol=1e-5, atol=1e-6)
    # ... while the same changes do reach the steps before the reset.
    assert not np.allclose(ys_x[0, :4], ys[0, :4], atol=1e-3)
    assert not np.allclose(ys_s[0, :4], ys[0, :4], atol=1e-3)


@pytest.mark.parametrize("kind", [k for k in BACKBONES if k != "transformer_xl"])
def test_state_size_does_not_grow(kind: str):
    """The recurrent state's shapes and dtypes after 1, 3 or 200 steps equal the initial state's."""
    cfg = tiny_config(kind)
    bb = make_backbone(cfg)
    x = jax.ShapeDtypeStruct((B, cfg.d_model), jnp.float32)
    params = jax.eval_shape(bb.init, jax.random.key(0), x)
    expected = jax.tree.map(lambda a: (a.shape, a.dtype), bb.initial_state(B))
    for t in (3, 200):
        xs = jax.ShapeDtypeStruct((B, t, cfg.d_model), jnp.float32)
        rs = jax.ShapeDtypeStruct((B, t), bool)
        state, _ = jax.eval_shape(bb.sequence, params, bb.initial_state(B), xs, rs)
        assert jax.tree.map(lambda a: (a.shape, a.dtype), state) == expected
    state, _ = jax.eval_shape(bb.step, params, bb.initial_state(B), x, jnp.zeros(B, bool))
    assert jax.tree.map(lambda a: (a.shape, a.dtype), state) == expected


def test_transformer_xl_cache_is_bounded():
    """The cache is W slots whatever the window length, and the receptive field is exactly
    layers x W steps: an input L*W steps back still matters, one step further back never does."""
    cfg = tiny_config("transformer_xl")
    w, layers = cfg.txl_window, cfg.num_layers
    case = get_case("transformer_xl")
    for t in (1, w, 5 * w):
        xs = jax.ShapeDtypeStruct((B, t, cfg.d_model), jnp.float32)
        state, _ = jax.eval_shape(
            case.bb.sequence, case.params, case.bb.initial_state(B), xs, jnp.zeros((B, t), bool)
        )
        assert state["memory"].shape == (B, layers, w, cfg.d_model)
        assert state["valid"].shape == (B, w)
    no_resets = jnp.zeros((B, T), bool)
    zero = case.bb.initial_state(B)
    _, ys = case.sequence(case.params, zero, case.xs, no_resets)
    _, ys2 = case.sequence(case.params, zero, case.xs.at[:, 0].add(1.0), no_resets)
    reach = layers * w
    assert T > reach + 1
    np.testing.assert_allclose(ys[:, reach + 1 :], ys2[:, reach + 1 :], rtol=1e-6, atol=1e-6)
    assert not np.allclose(ys[:, reach], ys2[:, reach], atol=1e-5)


@pytest.mark.parametrize("kind", ["deltanet", "gated_deltanet"])
def test_mixer_beta_in_unit_interval_and_keys_unit_norm(kind: str):
    """Read from the real layer through flax's sow: beta in (0, 1) and input-dependent, |k| = 1,
    and the gated decay alpha = exp(log_alpha) in (0, 1)."""
    case = get_case(kind)
    module = case.bb.module
    apply = jit(
        lambda p, s, x, r: module.apply(
            p, s, x, r, method=module.sequence, mutable=["intermediates"]
        )[1]["intermediates"]
    )
    inter = apply(case.params, case.state0, 3.0 * case.xs, case.resets)
    h, dh = case.cfg.num_heads, case.cfg.head_dim
    for i in range(case.cfg.num_layers):
        mixer = inter[f"block_{i}"]["mixer"]
        (beta,), (k,) = mixer["beta_values"], mixer["keys"]
        assert beta.shape == (B, T, h) and k.shape == (B, T, h, dh)
        assert float(beta.min()) > 0.0 and float(beta.max()) < 1.0
        assert float(beta.std()) > 1e-3  # a function of the input, not a constant
        np.testing.assert_allclose(jnp.linalg.norm(k, axis=-1), 1.0, atol=1e-5)
        if kind == "gated_deltanet":
            (log_alpha,) = mixer["log_alpha_values"]
            assert log_alpha.shape == (B, T, h) and float(log_alpha.max()) < 0.0


# ----------------------------------------------------------------------------------------------
# NumPy references (loops over time written from the paper's equations)
# ----------------------------------------------------------------------------------------------


def _np(tree):
    return jax.tree.map(lambda a: np.asarray(a, np.float64), tree)


def _rms(x, scale, eps=1e-6):
    return x / np.sqrt(np.mean(x * x, axis=-1, keepdims=True) + eps) * scale


def _silu(x):
    return x / (1 + np.exp(-x))


def _sigmoid(x):
    return 1 / (1 + np.exp(-x))


def _delta_stack_reference(p, state, xs, resets, cfg):
    """The paper's DeltaNet-Transformer stack, S in its own d_v x d_k layout."""
    h, dh = cfg.num_heads, cfg.head_dim
    ys = np.zeros_like(xs)
    s_paper = [np.swapaxes(s, -1, -2).copy() for s in state]  # [B, H, V, K]
    for b in range(xs.shape[0]):
        for t in range(xs.shape[1]):
            x = xs[b, t]
            for i in range(cfg.num_layers):
                blk = p[f"block_{i}"]
                mx = blk["mixer"]
                xn = _rms(x, blk["attn_norm"]["scale"])
                heads = lambda m: m.reshape(h, dh)
                q = heads(_silu(xn @ mx["q"]["kernel"]))
                k = heads(_silu(xn @ mx["k"]["kernel"]))
                q /= np.linalg.norm(q, axis=-1, keepdims=True)
                k /= np.linalg.norm(k, axis=-1, keepdims=True)
                v = heads(xn @ mx["v"]["kernel"])
                if resets[b, t]:
                    s_paper[i][b] = 0.0
                o = np.zeros((h, dh))
                for j in range(h):
                    s = s_paper[i][b, j]
                    if cfg.kind == "linear_attention":
                        s = s + np.outer(v[j], k[j])
                    else:
                        beta = _sigmoid(xn @ mx["beta"]["kernel"] + mx["beta"]["bias"])[j]
                        if cfg.kind == "gated_deltanet":
                            a = xn @ mx["a"]["kernel"] + mx["a"]["bias"] + mx["dt_bias"]
                            s = s * np.exp(-np.exp(mx["A_log"]) * np.log1p(np.exp(a)))[j]
                        s = s @ (np.eye(dh) - beta * np.outer(k[j], k[j])) + beta * np.outer(
                            v[j], k[j]
                        )
                    s_paper[i][b, j] = s
                    o[j] = s @ q[j]
                o = _rms(o, mx["o_norm"]["scale"]).reshape(-1)
                x = x + o @ mx["o"]["kernel"]
                f = blk["ffn"]
                xn = _rms(x, blk["ffn_norm"]["scale"])
                x = (
                    x
                    + (_silu(xn @ f["gate"]["kernel"]) * (xn @ f["up"]["kernel"]))
                    @ f["down"]["kernel"]
                )
            ys[b, t] = x
    return _rms(ys, p["final_norm"]["scale"])


def _lstm_reference(p, state, xs, resets, cfg):
    carry = [list(map(np.copy, c)) for c in state]
    ys = []
    for t in range(xs.shape[1]):
        x = xs[:, t]
        for i in range(cfg.lstm_layers):
            lp = p[f"lstm_{i}"]
            c, hh = carry[i]
            c[resets[:, t]] = 0.0
            hh[resets[:, t]] = 0.0
            g = x @ lp["w_x"] + hh @ lp["w_h"] + lp["bias"]
            gi, gf, gu, go = np.split(g, 4, axis=-1)
            c = _sigmoid(gf) * c + _sigmoid(gi) * np.tanh(gu)
            hh = _sigmoid(go) * np.tanh(c)
            carry[i] = [c, hh]
            x = hh
        ys.append(x @ p["out"]["kernel"] + p["out"]["bias"])
    return np.stack(ys, axis=1)


def test_matches_numpy_reference(case: Case):
    """The delta family and the LSTM against loops written from the paper's equations."""
    if case.cfg.kind == "transformer_xl":
        pytest.skip("Transformer-XL is checked by step == sequence, windows and resets")
    _, ys = case.sequence(case.params, case.state0, case.xs, case.resets)
    p, state, xs = _np(case.params["params"]), _np(case.state0), _np(case.xs)
    resets = np.asarray(case.resets)
    ref_fn = _lstm_reference if case.cfg.kind == "lstm" else _delta_stack_reference
    np.testing.assert_allclose(ys, ref_fn(p, state, xs, resets, case.cfg), rtol=1e-4, atol=1e-4)


# ----------------------------------------------------------------------------------------------
# Sizes and configs
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("preset", ["tiny", "paper"])
def test_parameter_counts_matched_within_10_percent(preset: str):
    base = tiny_config() if preset == "tiny" else BackboneConfig()
    ref = backbone_param_count(dataclasses.replace(base, kind="deltanet"))
    assert ref == deltanet_param_count(base)
    for kind in BACKBONES:
        n = backbone_param_count(dataclasses.replace(base, kind=kind))
        assert abs(n / ref - 1) < 0.10, (kind, n, ref)


def test_count_params_counts_scalars():
    assert count_params({"a": jnp.zeros((3, 4)), "b": [jnp.zeros(5), jnp.zeros(())]}) == 18


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"kind": "gru"}, "kind"),
        ({"d_model": 30, "num_heads": 4}, "d_model"),
        ({"num_layers": 0}, "num_layers"),
        ({"txl_window": -1}, "txl_window"),
        ({"lstm_hidden": 0}, "lstm_hidden"),
    ],
)
def test_config_validation_names_the_field(kwargs: dict, field: str):
    with pytest.raises(ValueError, match=field):
        BackboneConfig(**kwargs)
