"""The motion planner: KV-cached decoding = full recomputation, guidance, causality, CFG dropping, one compile,
and a tiny training run that memorises its sequences."""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from scemos_jax.models.planner import (
    MotionPlanner,
    PlannerConfig,
    corrupt_tokens,
    generate,
    sample_drop_masks,
    teacher_forcing,
    text_slots,
)
from scemos_jax.training.optim import OptimConfig
from scemos_jax.training.planner_stage import (
    PlannerStage,
    check_planner_batch,
    planner_batch_spec,
    random_planner_batch,
)

pytestmark = pytest.mark.slow  # model and training tests: `make test`, not the unit tier (test-fast)

B, S = 3, 7


def tiny(**kw):
    base = dict(num_layers=2, num_heads=4, width=32, codebook_size=16, max_tokens=6, text_dim=12, image_dim=10,
                image_patches=5, max_text_tokens=S, dropout=0.0)  # fmt: skip
    return PlannerConfig(**{**base, **kw})


def inputs(cfg, seed=0, b=B):
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    if cfg.text_input == "tokens":
        text = jax.random.normal(k1, (b, S, cfg.text_dim))
        mask = jnp.arange(S)[None] < jnp.asarray([3, 7, 1, 5, 2, 6][:b])[:, None]
    else:
        text, mask = jax.random.normal(k1, (b, cfg.text_dim)), None
    return text, mask, jax.random.normal(k2, (b, cfg.image_patches, cfg.image_dim))


def init(cfg, seed=0):
    """The model and random parameters drawn on the host with the init's shapes (a jitted flax init costs
    seconds of XLA compilation per config on CPU; the tests only need generic weights): kernels ~ N(0, 1/fan_in),
    norm scales ~ 1 + N(0, 0.1^2), everything else ~ N(0, 0.1^2)."""
    m = MotionPlanner(cfg)
    text, mask, image = inputs(cfg)
    shapes = jax.eval_shape(lambda k: m.init(k, jnp.zeros((B, 2), jnp.int32), text, mask, image), jax.random.key(0))
    rng = np.random.default_rng(seed)

    def draw(path, s):
        name = jax.tree_util.keystr(path)
        x = rng.standard_normal(s.shape).astype(np.float32)
        if name.endswith("['kernel']"):
            fan_in = s.shape[0] if "qkv" in name else np.prod(s.shape[:-1])  # qkv: [W, 3, H, D]
            return jnp.asarray(x / np.sqrt(fan_in))
        return jnp.asarray(1.0 + 0.1 * x if name.endswith("['scale']") else 0.1 * x)

    return m, jax.tree_util.tree_map_with_path(draw, shapes["params"])


@partial(jax.jit, static_argnums=0)
def forward(m, params, toks, text, mask, image, drop_text=None, drop_image=None):
    return m.apply({"params": params}, toks, text, mask, image, drop_text=drop_text, drop_image=drop_image)


def full_decode(m, params, text, mask, image, n, scale=None, drop=None):
    """Reference decoder without a cache: each step re-runs the whole forward pass on the sequence so far
    (right-padded with PAD to n inputs, so that it compiles once; causality, tested below, makes the padding
    irrelevant) and greedily appends the argmax of the last real position."""
    cfg = m.cfg
    b = image.shape[0]
    seq = np.full((b, n), cfg.pad_id, np.int32)
    seq[:, 0] = cfg.start_id
    toks, logits = [], []
    done = np.zeros(b, bool)
    for t in range(n):

        def run(d, t=t):
            return np.asarray(forward(m, params, seq, text, mask, image, *[jnp.full((b,), d)] * 2)[:, t])

        if scale is None:
            lg = run(bool(drop))
        else:
            u = run(True)
            lg = u + scale * (run(False) - u)
        masked = lg.copy()
        masked[:, [cfg.start_id, cfg.pad_id]] = -np.inf
        nxt = np.where(done, cfg.pad_id, masked.argmax(-1))
        done |= nxt == cfg.end_id
        toks.append(nxt)
        logits.append(lg)
        if t + 1 < n:
            seq[:, t + 1] = nxt
    return np.stack(toks, 1), np.stack(logits, 1)


CONDS = [("prefix", "tokens"), ("prefix", "pooled"), ("concat", "tokens")]  # concat + pooled: a subset of these


@pytest.mark.parametrize("conditioning,text_input", CONDS)
def test_kv_cache_equals_full_recompute(conditioning, text_input):
    cfg = tiny(conditioning=conditioning, text_input=text_input)
    m, params = init(cfg)
    text, mask, image = inputs(cfg, seed=1)
    n = cfg.max_tokens + 1
    # guided decoding runs the conditional and the unconditional rows through the cache; None: the conditional
    # rows alone
    for scale in (None, 2.5):
        plan = generate(m, params, text, image, jax.random.PRNGKey(0), text_mask=mask, num_tokens=n,
                        guidance_scale=scale, return_logits=True)  # fmt: skip
        ref_tok, ref_logits = full_decode(m, params, text, mask, image, n, scale)
        np.testing.assert_array_equal(np.asarray(plan.tokens), ref_tok)
        np.testing.assert_allclose(np.asarray(plan.logits), ref_logits, atol=1e-5, rtol=1e-5)
        assert plan.tokens.shape == (B, n) and plan.tokens.dtype == jnp.int32
        # the sequences differ between prompts (the conditioning reaches the logits)
        assert len({tuple(r) for r in ref_tok.tolist()}) > 1


def test_trimmed_text_slots_give_the_same_plan():
    """generate drops the text slots after every row's last valid one (to a power of two >= 8): the same tokens
    and logits as the whole padded prefix, the full decoder's included, guided or not."""
    long = 40
    cfg = tiny(max_text_tokens=long)
    m, params = init(cfg)
    text, _, image = inputs(cfg, seed=6)
    text = jax.random.normal(jax.random.PRNGKey(7), (B, long, cfg.text_dim))  # padding rows are noise
    mask = jnp.arange(long)[None] < jnp.asarray([3, 9, 1])[:, None]
    assert text_slots(np.asarray(mask)) == 16 and text_slots(np.asarray(mask)[[0, 2]]) == 8
    assert text_slots(np.ones((1, long), bool)) == long and text_slots(np.zeros((1, long), bool)) == 8
    n = cfg.max_tokens + 1
    for scale in (None, 2.0):
        kw = dict(text_mask=mask, num_tokens=n, guidance_scale=scale, return_logits=True)
        trimmed = generate(m, params, text, image, jax.random.PRNGKey(0), **kw)
        whole = generate(m, params, text, image, jax.random.PRNGKey(0), trim_text=False, **kw)
        np.testing.assert_array_equal(np.asarray(trimmed.tokens), np.asarray(whole.tokens))
        np.testing.assert_allclose(np.asarray(trimmed.logits), np.asarray(whole.logits), atol=1e-5, rtol=1e-5)
        ref_tok, ref_logits = full_decode(m, params, text, mask, image, n, scale)
        np.testing.assert_array_equal(np.asarray(trimmed.tokens), ref_tok)
        np.testing.assert_allclose(np.asarray(trimmed.logits), ref_logits, atol=1e-5, rtol=1e-5)
    # the padding's content never reaches the plan
    noise = jnp.where(mask[..., None], text, 100.0 * jax.random.normal(jax.random.PRNGKey(8), text.shape))
    other = generate(m, params, noise, image, jax.random.PRNGKey(0), **kw)  # kw: the guided call's
    np.testing.assert_allclose(np.asarray(other.logits), np.asarray(trimmed.logits), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("greedy", [True, False])
def test_repeat_shares_the_conditioning_and_equals_repeated_inputs(greedy):
    """repeat=r plans each input row r times from one conditioning and prefill: the same tokens and logits as
    the rows repeated on input, forced prefix tokens included; sampled rows of one input differ."""
    cfg = tiny()
    m, params = init(cfg)
    text, mask, image = inputs(cfg, seed=9, b=2)
    r, n = 4, cfg.max_tokens
    prefix = jnp.asarray([[3, 1], [0, 5]], jnp.int32)
    kw = dict(num_tokens=n, guidance_scale=2.0, greedy=greedy, temperature=3.0, allow_end=False, return_logits=True)
    shared = generate(m, params, text, image, jax.random.PRNGKey(1), text_mask=mask, prefix_tokens=prefix,
                      repeat=r, **kw)  # fmt: skip
    rep = lambda a: jnp.repeat(a, r, axis=0)  # noqa: E731
    each = generate(m, params, rep(text), rep(image), jax.random.PRNGKey(1), text_mask=rep(mask),
                    prefix_tokens=rep(prefix), **kw)  # fmt: skip
    assert shared.tokens.shape == (2 * r, n)
    np.testing.assert_array_equal(np.asarray(shared.tokens), np.asarray(each.tokens))
    np.testing.assert_allclose(np.asarray(shared.logits), np.asarray(each.logits), atol=1e-5, rtol=1e-5)
    tokens = np.asarray(shared.tokens)
    assert (tokens[:r, :2] == [3, 1]).all() and (tokens[r:, :2] == [0, 5]).all()
    distinct = len({tuple(row) for row in tokens[:r].tolist()})
    assert distinct == 1 if greedy else distinct > 1
    with pytest.raises(ValueError, match="repeat"):
        generate(m, params, text, image, jax.random.PRNGKey(1), text_mask=mask, repeat=0)


@pytest.mark.parametrize("kind", ["prefix", "concat", "goal_input"])
def test_uncond_cache_keeps_the_null_prefix_and_gives_the_same_plan(kind):
    """uncond_cache: guidance's unconditional rows take their prefix from the cache (computed once per input
    shape, reused for other prompts and views of that shape), and the plans equal those without it: greedy and
    sampled, with repeat, with the goal head's goal or a told one."""
    extra = {"prefix": {}, "concat": dict(conditioning="concat"),
             "goal_input": dict(goal_weight=1.0, goal_head="view", goal_input=True, image_patches=9)}[kind]
    cfg = tiny(**extra)
    m, params = init(cfg)
    cache = {}
    for seed, kw in ((1, dict(greedy=True)), (2, dict(greedy=False, temperature=3.0, repeat=3)),
                     (3, dict(greedy=True, goal=np.asarray([[1.0, 2.0], [0.0, -1.5]], np.float32))
                      if cfg.goal_input else dict(greedy=True))):  # fmt: skip
        text, mask, image = inputs(cfg, seed=seed, b=2)
        kw = dict(text_mask=mask, num_tokens=cfg.max_tokens, guidance_scale=2.5, allow_end=False,
                  return_logits=True, **kw)  # fmt: skip
        cached = generate(m, params, text, image, jax.random.PRNGKey(seed), uncond_cache=cache, **kw)
        plain = generate(m, params, text, image, jax.random.PRNGKey(seed), **kw)
        np.testing.assert_array_equal(np.asarray(cached.tokens), np.asarray(plain.tokens))
        np.testing.assert_allclose(np.asarray(cached.logits), np.asarray(plain.logits), atol=1e-5, rtol=1e-5)
        assert len(cache) == 1  # every prompt here has the same shapes (8 text slots after trimming)
    # a planner of longer texts (its own dict: one per parameter set): keyed by its 12 slots, the same plan
    text = jax.random.normal(jax.random.PRNGKey(4), (1, 12, cfg.text_dim))
    long = tiny(max_text_tokens=12, **extra)
    m2, params2 = init(long)
    mask = jnp.arange(12)[None] < 10
    image = inputs(long, seed=4, b=1)[2]
    kw = dict(text_mask=mask, num_tokens=4, guidance_scale=2.0, return_logits=True)
    other = {}
    cached = generate(m2, params2, text, image, jax.random.PRNGKey(0), uncond_cache=other, **kw)
    plain = generate(m2, params2, text, image, jax.random.PRNGKey(0), **kw)
    np.testing.assert_allclose(np.asarray(cached.logits), np.asarray(plain.logits), atol=1e-5, rtol=1e-5)
    assert [k[0] for k in other] == [(12, cfg.text_dim)]
    # the cached null prefix is what decides the unconditional rows: a wrong one changes the plan
    key = next(iter(cache))
    cache[key] = jax.tree.map(lambda a: -a if a.dtype == jnp.float32 else a, cache[key])
    text, mask, image = inputs(cfg, seed=1, b=2)
    kw = dict(text_mask=mask, num_tokens=cfg.max_tokens, guidance_scale=2.5, return_logits=True)
    spoilt = generate(m, params, text, image, jax.random.PRNGKey(1), uncond_cache=cache, **kw)
    plain = generate(m, params, text, image, jax.random.PRNGKey(1), **kw)
    assert not np.allclose(np.asarray(spoilt.logits), np.asarray(plain.logits), atol=1e-3)
    for bad in (dict(guidance_scale=None), dict(uncond="text")):
        with pytest.raises(ValueError, match="uncond_cache"):
            generate(m, params, text, image, jax.random.PRNGKey(1), text_mask=mask, uncond_cache={},
                     **{"guidance_scale": 2.0, **bad})  # fmt: skip


def test_greedy_first_is_the_greedy_plan_and_the_sampled_ones_in_one_call():
    """greedy_first: row 0 of each input's group is the greedy plan, the others are the plans that a sampling
    call with repeat - 1 and the same key draws (what generation's first round of candidates needs)."""
    cfg = tiny()
    m, params = init(cfg)
    text, mask, image = inputs(cfg, seed=5, b=2)
    r, n, key = 4, cfg.max_tokens, jax.random.PRNGKey(3)
    prefix = jnp.asarray([[2, 7], [4, 4]], jnp.int32)
    kw = dict(text_mask=mask, num_tokens=n, guidance_scale=2.0, temperature=3.0, allow_end=False,
              prefix_tokens=prefix, return_logits=True)  # fmt: skip
    both = generate(m, params, text, image, key, greedy=False, repeat=r, greedy_first=True, **kw)
    best = generate(m, params, text, image, key, greedy=True, **kw)
    drawn = generate(m, params, text, image, key, greedy=False, repeat=r - 1, **kw)
    tokens, logits = np.asarray(both.tokens).reshape(2, r, n), np.asarray(both.logits).reshape(2, r, n, -1)
    np.testing.assert_array_equal(tokens[:, 0], np.asarray(best.tokens))
    np.testing.assert_array_equal(tokens[:, 1:], np.asarray(drawn.tokens).reshape(2, r - 1, n))
    np.testing.assert_allclose(logits[:, 0], np.asarray(best.logits), atol=1e-5, rtol=1e-5)
    assert len({tuple(row) for row in tokens[0].tolist()}) > 1  # the sampled rows are not all the greedy one
    for bad in (dict(greedy=True, repeat=r), dict(greedy=False, repeat=1)):
        with pytest.raises(ValueError, match="greedy_first"):
            generate(m, params, text, image, key, greedy_first=True, **bad, **kw)


def test_guidance_scale_one_is_conditional_and_zero_is_unconditional():
    cfg = tiny()
    m, params = init(cfg)
    text, mask, image = inputs(cfg, seed=2)
    key = jax.random.PRNGKey(0)
    cond = generate(m, params, text, image, key, text_mask=mask, return_logits=True)
    one = generate(m, params, text, image, key, text_mask=mask, guidance_scale=1.0, return_logits=True)
    np.testing.assert_array_equal(np.asarray(one.tokens), np.asarray(cond.tokens))
    np.testing.assert_allclose(np.asarray(one.logits), np.asarray(cond.logits), atol=1e-5)
    zero = generate(m, params, text, image, key, text_mask=mask, guidance_scale=0.0, return_logits=True)
    ref_tok, ref_logits = full_decode(m, params, text, mask, image, cfg.max_tokens, drop=True)
    np.testing.assert_array_equal(np.asarray(zero.tokens), ref_tok)
    np.testing.assert_allclose(np.asarray(zero.logits), ref_logits, atol=1e-5)
    # unconditional: all prompts give the same plan, and another prompt changes nothing
    other_text, other_mask, other_image = inputs(cfg, seed=3)
    zero2 = generate(m, params, other_text, other_image, key, text_mask=other_mask, guidance_scale=0.0)
    np.testing.assert_array_equal(np.asarray(zero2.tokens), np.asarray(zero.tokens))
    assert (np.asarray(zero.tokens) == np.asarray(zero.tokens)[:1]).all()
    assert not np.array_equal(np.asarray(zero.tokens), np.asarray(cond.tokens))


def test_decode_traced_once_for_new_prompts():
    cfg = tiny()
    m, params = init(cfg)
    events = []

    def listen(event, duration, **kw):
        if kw.get("fun_name") in ("_planner_decode", "jit(_planner_decode)"):
            events.append(event)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        text, mask, image = inputs(cfg, seed=10, b=2)
        kw = dict(text_mask=mask, num_tokens=5, guidance_scale=2.0, greedy=False, top_k=4)
        generate(m, params, text, image, jax.random.PRNGKey(0), **kw)
        traces = events.count("/jax/core/compile/jaxpr_trace_duration")
        compiles = events.count("/jax/core/compile/backend_compile_duration")
        assert traces == 1 and compiles == 1
        for seed in (11, 12):  # new prompts, scale, temperature, key, and a fresh module object: no retrace
            text, mask, image = inputs(cfg, seed=seed, b=2)
            kw.update(text_mask=mask, guidance_scale=float(seed))
            generate(MotionPlanner(cfg), params, text, image, jax.random.PRNGKey(seed), temperature=0.5, **kw)
        assert events.count("/jax/core/compile/jaxpr_trace_duration") == 1
        assert events.count("/jax/core/compile/backend_compile_duration") == 1
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)


def test_sampling_controls():
    cfg = tiny()
    m, params = init(cfg)
    text, mask, image = inputs(cfg, seed=4)
    a = generate(m, params, text, image, jax.random.PRNGKey(1), text_mask=mask, greedy=False, top_k=1)
    g = generate(m, params, text, image, jax.random.PRNGKey(1), text_mask=mask)
    np.testing.assert_array_equal(np.asarray(a.tokens), np.asarray(g.tokens))  # top-1 sampling is greedy
    draws = [generate(m, params, text, image, jax.random.PRNGKey(k), text_mask=mask, greedy=False,
                      temperature=5.0, allow_end=False).tokens for k in range(3)]  # fmt: skip
    assert not all(np.array_equal(draws[0], d) for d in draws[1:])
    for d in draws:  # never START/PAD/END when END is forbidden: exactly num_tokens codes
        assert (np.asarray(d) < cfg.codebook_size).all()
    with pytest.raises(ValueError, match="num_tokens"):
        generate(m, params, text, image, jax.random.PRNGKey(0), text_mask=mask, num_tokens=cfg.max_tokens + 2)


def test_end_token_then_padding_and_lengths():
    cfg = tiny()
    m, params = init(cfg)
    text, mask, image = inputs(cfg, seed=5)
    params = jax.tree.map(jnp.copy, params)
    # a huge negative / positive END bias: END never / always wins
    bias = params["head"]["bias"].at[cfg.end_id].set(-1e4)
    params["head"]["bias"] = bias
    plan = generate(m, params, text, image, jax.random.PRNGKey(0), text_mask=mask)
    assert (np.asarray(plan.lengths) == cfg.max_tokens).all()  # END never wins
    params["head"]["bias"] = bias.at[cfg.end_id].set(1e4)
    plan = generate(m, params, text, image, jax.random.PRNGKey(0), text_mask=mask)
    np.testing.assert_array_equal(np.asarray(plan.lengths), 0)
    np.testing.assert_array_equal(np.asarray(plan.tokens)[:, 0], cfg.end_id)
    np.testing.assert_array_equal(np.asarray(plan.tokens)[:, 1:], cfg.pad_id)


@pytest.mark.parametrize("conditioning", ["prefix", "concat"])
def test_causality_and_text_padding(conditioning):
    cfg = tiny(conditioning=conditioning)
    m, params = init(cfg)
    text, mask, image = inputs(cfg)
    toks = jax.random.randint(jax.random.PRNGKey(3), (B, cfg.num_positions), 0, cfg.codebook_size)
    base = forward(m, params, toks, text, mask, image)
    assert base.shape == (B, cfg.num_positions, cfg.vocab_size)
    for t in (1, 3, cfg.num_positions - 1):
        other = forward(m, params, toks.at[:, t].set((toks[:, t] + 1) % cfg.codebook_size), text, mask, image)
        np.testing.assert_allclose(np.asarray(other[:, :t]), np.asarray(base[:, :t]), atol=1e-6)
        assert np.abs(np.asarray(other[:, t:]) - np.asarray(base[:, t:])).max() > 1e-3
    # features under text_mask=False never matter
    noise = jax.random.normal(jax.random.PRNGKey(9), text.shape)
    padded = forward(m, params, toks, jnp.where(mask[..., None], text, noise), mask, image)
    np.testing.assert_allclose(np.asarray(padded), np.asarray(base), atol=1e-5)


@pytest.mark.parametrize("conditioning", ["prefix", "concat"])
def test_cfg_dropping_replaces_the_conditioning(conditioning):
    cfg = tiny(conditioning=conditioning, cond_drop_prob=0.3, text_drop_prob=0.3, image_drop_prob=0.3)
    m, params = init(cfg)
    text, mask, image = inputs(cfg, seed=0)
    text2, mask2, image2 = inputs(cfg, seed=1)  # other prompts, other text lengths
    toks = jnp.full((B, 3), 2, jnp.int32).at[:, 0].set(cfg.start_id)
    run = lambda t, mk, im, dt, di: np.asarray(  # noqa: E731
        forward(m, params, toks, t, mk, im, jnp.full((B,), dt), jnp.full((B,), di))
    )
    # a dropped condition does not depend on its input; a kept one does
    np.testing.assert_allclose(run(text, mask, image, True, False), run(text2, mask2, image, True, False), atol=1e-6)
    np.testing.assert_allclose(run(text, mask, image, False, True), run(text, mask, image2, False, True), atol=1e-6)
    np.testing.assert_allclose(run(text, mask, image, True, True), run(text2, mask2, image2, True, True), atol=1e-6)
    assert np.abs(run(text, mask, image, False, False) - run(text2, mask2, image, False, False)).max() > 1e-3
    assert np.abs(run(text, mask, image, False, False) - run(text, mask, image2, False, False)).max() > 1e-3
    assert np.abs(run(text, mask, image, True, False) - run(text, mask, image, False, False)).max() > 1e-3
    # the training path draws its masks from the explicit key and applies exactly them
    bb = 64
    big = lambda a: None if a is None else jnp.concatenate([a] * (-(-bb // B)))[:bb]  # noqa: E731
    t, mk, im, tk = big(text), big(mask), big(image), big(toks)
    key = jax.random.PRNGKey(4)
    dt, di = sample_drop_masks(cfg, key, bb)
    dt_np, di_np = np.asarray(dt), np.asarray(di)
    assert dt_np.any() and (~dt_np).any() and di_np.any() and (~di_np).any() and (dt_np != di_np).any()
    sampled = jax.jit(lambda p: m.apply({"params": p}, tk, t, mk, im, train=True, cond_key=key,
                                        rngs={"dropout": key}))(params)  # fmt: skip
    explicit = forward(m, params, tk, t, mk, im, dt, di)
    # (jitted against op-by-op: XLA's fusion reorders float sums, ~2e-6 here)
    np.testing.assert_allclose(np.asarray(sampled), np.asarray(explicit), atol=1e-5)
    # drop rates: about cond + (1 - cond) * own
    rate = np.asarray(sample_drop_masks(cfg, jax.random.PRNGKey(0), 20000)[0]).mean()
    assert abs(rate - (0.3 + 0.7 * 0.3)) < 0.02


def test_teacher_forcing_targets():
    cfg = tiny()
    end, pad, start = cfg.end_id, cfg.pad_id, cfg.start_id
    assert (start, end, pad, cfg.vocab_size) == (16, 17, 18, 19)
    tokens = np.array([[1, 2, 3, 4], [5, 6, pad, pad], [7, end, 8, 9]], np.int32)
    inp, tgt, w, lengths = teacher_forcing(tokens, cfg)
    np.testing.assert_array_equal(lengths, [4, 2, 1])
    np.testing.assert_array_equal(tgt, [[1, 2, 3, 4, end], [5, 6, end, pad, pad], [7, end, pad, pad, pad]])
    np.testing.assert_array_equal(inp, [[start, 1, 2, 3, 4], [start, 5, 6, end, pad], [start, 7, end, pad, pad]])
    np.testing.assert_array_equal(w, [[1, 1, 1, 1, 1], [1, 1, 1, 0, 0], [1, 1, 0, 0, 0]])
    with pytest.raises(ValueError, match="max_tokens"):
        teacher_forcing(np.zeros((1, cfg.max_tokens + 1), np.int32), cfg)


def test_batch_spec_and_validation():
    cfg = tiny()
    spec = planner_batch_spec(cfg, 4)
    assert spec["tokens"].shape == (4, 6) and spec["tokens"].dtype == jnp.int32
    assert spec["text_tokens"].shape == (4, S, 12) and spec["text_mask"].dtype == jnp.bool_
    assert spec["image"].shape == (4, 5, 10) and spec["mask"].shape == (4,)
    assert "text_pooled" in planner_batch_spec(tiny(text_input="pooled"), 2)
    batch = random_planner_batch(cfg, 4)
    assert {k: (v.shape, v.dtype) for k, v in batch.items()} == {k: (s.shape, s.dtype) for k, s in spec.items()}
    check_planner_batch(cfg, batch)
    with pytest.raises(ValueError, match="image"):
        check_planner_batch(cfg, {**batch, "image": batch["image"][:, :4]})
    with pytest.raises(ValueError, match="text_mask"):
        check_planner_batch(cfg, {**batch, "text_mask": batch["text_mask"][:, :3]})
    with pytest.raises(ValueError, match=r"missing \['text_pooled'\]"):
        check_planner_batch(tiny(text_input="pooled"), batch)
    with pytest.raises(ValueError, match="conditioning"):
        tiny(conditioning="cross")


def test_training_memorises_sequences():
    """150 steps on 4 fixed sequences with distinct prompts: the loss falls from ~log(V) to ~0 and
    greedy decoding of each prompt reproduces its own sequence followed by END."""
    cfg = tiny(dropout=0.0, cond_drop_prob=0.0)
    stage = PlannerStage(cfg, OptimConfig.cosine(lr=5e-3, warmup_steps=10, total_steps=150, weight_decay=0.0))
    batch = random_planner_batch(cfg, 4, seed=1)
    batch["tokens"] = np.array([[1, 2, 3, 4, 5, 6], [6, 5, 4, 3, 2, 1], [7, 7, 8, 8, 9, 9], [0, 15, 0, 15, 0, 15]],
                               np.int32)  # fmt: skip
    key = jax.random.PRNGKey(0)
    state = stage.init_state(key, batch, None)
    step = jax.jit(stage.train_step)
    losses = []
    for _ in range(150):
        state, metrics = step(state, batch, key, None)
        losses.append(metrics["loss"])
    losses = np.asarray(losses)  # loss of the parameters before each update (no dropout, no CFG dropping)
    assert losses[0] > 2.0  # ~log(19) = 2.94 at init
    assert losses[-1] < 0.05 and float(metrics["accuracy"]) == 1.0
    assert float(metrics["lr"]) < 5e-3 * 0.05  # cosine decay near its end
    assert int(state.step) == 150
    plan = generate(stage.model, state.params, batch["text_tokens"], batch["image"], key,
                    text_mask=batch["text_mask"], num_tokens=cfg.max_tokens + 1)  # fmt: skip
    np.testing.assert_array_equal(np.asarray(plan.tokens)[:, : cfg.max_tokens], batch["tokens"])
    np.testing.assert_array_equal(np.asarray(plan.tokens)[:, -1], cfg.end_id)
    np.testing.assert_array_equal(np.asarray(plan.lengths), cfg.max_tokens)


def test_prefix_tokens_are_kept_and_the_rest_continues_from_them():
    """Continuing a motion: the first m tokens are the given ones, and the rest is what the model samples after
    that prefix -- the same as greedy decoding would give had it produced the prefix itself."""
    cfg = tiny()
    m, params = init(cfg)
    text, mask, image = inputs(cfg, seed=3)
    key = jax.random.PRNGKey(0)
    free = np.asarray(generate(m, params, text, image, key, text_mask=mask, allow_end=False).tokens)
    same = generate(m, params, text, image, key, text_mask=mask, allow_end=False, prefix_tokens=free[:, :3])
    np.testing.assert_array_equal(np.asarray(same.tokens), free)  # its own prefix: nothing changes
    forced = (free[:, :3] + 1) % cfg.codebook_size
    other = np.asarray(generate(m, params, text, image, key, text_mask=mask, allow_end=False,
                                prefix_tokens=forced).tokens)  # fmt: skip
    np.testing.assert_array_equal(other[:, :3], forced)
    assert (other[:, 3:] != free[:, 3:]).any()  # what follows depends on the prefix
    with pytest.raises(ValueError, match="prefix_tokens must be"):
        generate(m, params, text, image, key, text_mask=mask, prefix_tokens=free)


@pytest.mark.slow
def test_goal_head_learns_from_the_view_and_ignores_rows_without_a_goal():
    """With goal_weight > 0 the start token's output predicts a body-frame goal: trained on goals that are a
    function of the image input, the error falls far below the spread of the goals; rows whose goal_mask is
    False contribute nothing; the token logits and generation do not depend on the head."""
    cfg = tiny(goal_weight=1.0, cond_drop_prob=0.0)
    stage = PlannerStage(cfg, OptimConfig.cosine(lr=3e-3, warmup_steps=10, total_steps=300, weight_decay=0.0))
    batch = random_planner_batch(cfg, 8, seed=2)
    batch["goal"] = (3.0 * batch["image"][:, 0, :2]).astype(np.float32)  # metres, a function of the view
    batch["goal_mask"] = np.arange(8) < 6
    key = jax.random.PRNGKey(0)
    state = stage.init_state(key, batch, None)
    assert "goal_head" in state.params
    metrics0 = stage.eval_step(state.params, batch)
    # a row without a goal: its goal value does not change the loss
    other = {**batch, "goal": batch["goal"].copy()}
    other["goal"][7] += 100.0
    assert float(stage.eval_step(state.params, other)["loss"]) == pytest.approx(float(metrics0["loss"]), abs=1e-6)
    step = jax.jit(stage.train_step)
    for _ in range(300):
        state, _ = step(state, batch, key, None)
    spread = float(np.mean(np.linalg.norm(batch["goal"][:6] - batch["goal"][:6].mean(0), axis=-1)))
    final = stage.eval_step(state.params, batch)
    assert float(final["goal_error_m"]) < 0.2 * spread < float(metrics0["goal_error_m"])
    assert float(final["loss"]) == pytest.approx(float(final["token_loss"]) + float(final["goal_loss"]), rel=1e-5)
    # the paper's planner (no head) gives the same logits from the same token parameters
    plain = PlannerStage(tiny(cond_drop_prob=0.0))
    no_head = {k: v for k, v in state.params.items() if k != "goal_head"}
    inputs_, _, _, text, text_mask, image = stage._inputs(batch)
    logits, goal = stage.model.apply({"params": state.params}, inputs_, text, text_mask, image, return_goal=True)
    np.testing.assert_allclose(plain.model.apply({"params": no_head}, inputs_, text, text_mask, image), logits,
                               atol=1e-5)  # fmt: skip
    assert goal.shape == (8, 2)
    plan = generate(stage.model, state.params, batch["text_tokens"], batch["image"], key,
                    text_mask=batch["text_mask"], num_tokens=cfg.max_tokens)  # fmt: skip
    assert plan.tokens.shape == (8, cfg.max_tokens)
    with pytest.raises(ValueError, match="goal_weight"):
        check_planner_batch(cfg, {k: v for k, v in batch.items() if k != "goal"})
    with pytest.raises(ValueError, match="goal_weight"):
        tiny(goal_weight=-1.0)


@pytest.mark.slow
@pytest.mark.parametrize("conditioning", ["prefix", "concat"])
def test_bfloat16_computation_matches_float32(conditioning):
    """dtype="bfloat16" computes the dense layers in bfloat16 on the same float32 parameters: the teacher-forced
    log-probabilities stay within 0.05 nats of float32's (bfloat16 keeps 8 bits of mantissa; measured ~0.01),
    the logits are float32, the KV-cached decoder runs, and a training step is finite."""
    f32 = tiny(conditioning=conditioning)
    bf16 = tiny(conditioning=conditioning, dtype="bfloat16")
    text, mask, image = inputs(f32)
    toks = jnp.asarray(np.random.default_rng(0).integers(0, 16, (B, 5)), jnp.int32)
    tin = jnp.concatenate([jnp.full((B, 1), f32.start_id, jnp.int32), toks], axis=1)
    params = MotionPlanner(f32).init(jax.random.PRNGKey(0), tin, text, mask, image)["params"]
    lp32 = jax.nn.log_softmax(MotionPlanner(f32).apply({"params": params}, tin, text, mask, image))
    out16 = MotionPlanner(bf16).apply({"params": params}, tin, text, mask, image)
    assert out16.dtype == jnp.float32
    assert float(jnp.abs(jax.nn.log_softmax(out16) - lp32).max()) < 0.05
    plan = generate(MotionPlanner(bf16), params, text, image, jax.random.PRNGKey(1), text_mask=mask,
                    guidance_scale=2.0)  # fmt: skip
    assert plan.tokens.shape == (B, bf16.max_tokens)
    stage = PlannerStage(bf16, OptimConfig.cosine(lr=1e-3, warmup_steps=1, total_steps=10))
    batch = random_planner_batch(bf16, 4, seed=3)
    state = stage.init_state(jax.random.PRNGKey(0), batch)
    state, metrics = jax.jit(stage.train_step)(state, batch, jax.random.PRNGKey(2), None)
    assert np.isfinite(float(metrics["loss"])) and jax.tree.leaves(state.params)[0].dtype == jnp.float32


# ----------------------------------------------------------------------------------------- the view goal head


def test_ego_patch_table_is_where_the_ego_camera_sees_each_patch():
    """The goal head's initial patch table: the floor point under each patch centre of the ego view, in the
    view's frame (+z ahead = image up, +x left = image left), for any heading."""
    from scemos_jax.models.planner import EGO_HALF_WIDTH_M, ego_patch_floor_xz
    from scemos_jax.rotations import rotate_y
    from scemos_jax.scene import bev

    assert EGO_HALF_WIDTH_M == pytest.approx(bev.EGO_HEIGHT * np.tan(np.radians(bev.EGO_FOV / 2)))
    table = ego_patch_floor_xz(7)
    for h in (0.0, 2.0, -1.2):
        cam = bev.ego_camera((0.5, -1.0), h, resolution=224)
        for p, (x, z) in enumerate(table):
            world = np.array([0.5, 0.0, -1.0]) + rotate_y(np.array([x, 0.0, z]), h)
            (c, r), _ = cam.project(world)
            assert (int(r // 32), int(c // 32)) == divmod(p, 7)
            assert (c % 32, r % 32) == pytest.approx((16.0, 16.0), abs=1e-3)


def test_view_to_body_inverts_the_pose_channels():
    """A world point seen in a view's frame (render point, camera yaw) comes back in the body frame of the
    window's start, as window_goals computes it."""
    from scemos_jax.data.planner_data import POSE_CHANNELS as DATA_POSE_CHANNELS
    from scemos_jax.data.planner_data import pose_channels
    from scemos_jax.models.planner import POSE_CHANNELS, view_to_body
    from scemos_jax.rotations import rotate_y

    assert POSE_CHANNELS == DATA_POSE_CHANNELS
    rng = np.random.default_rng(0)
    start = np.concatenate([rng.uniform(-3, 3, (16, 2)), rng.uniform(-np.pi, np.pi, (16, 1))], axis=1)
    view = start[:, :2] + rng.uniform(-0.25, 0.25, (16, 2))
    yaw = start[:, 2] + rng.uniform(-0.4, 0.4, 16)
    target = rng.uniform(-4, 4, (16, 2))
    lift = lambda a: np.stack([a[:, 0], np.zeros(len(a)), a[:, 1]], -1)  # noqa: E731
    in_view = rotate_y(lift(target - view), -yaw)[:, [0, 2]]
    want = rotate_y(lift(target - start[:, :2]), -start[:, 2])[:, [0, 2]]
    got = view_to_body(jnp.asarray(in_view), jnp.asarray(pose_channels(start, view, yaw)))
    np.testing.assert_allclose(np.asarray(got), want, atol=1e-5)



def test_attention_mode_moves_from_the_mean_to_the_nearest_mass():
    """attention_mode: attention split 0.6 / 0.4 over two objects 2 m apart reads out at the larger one (the
    soft mean lies between them, on neither); attention within the radius of its mean reads out at the mean;
    a start with no weight within reach stays."""
    from scemos_jax.models.planner import attention_mode, ego_patch_floor_xz

    table = jnp.asarray(ego_patch_floor_xz(16))  # patches 0.72 m apart
    pos = np.asarray(table)
    a, b = (int(np.argmin(np.linalg.norm(pos - [x, 1.0], axis=1))) for x in (-1.0, 1.0))
    nb = int(np.argsort(np.linalg.norm(pos - pos[a], axis=1))[1])  # a's neighbour
    att = np.zeros((2, 256), np.float32)
    att[0, [a, b]] = [0.6, 0.4]
    att[1, [a, nb]] = [0.7, 0.3]  # one object over two patches
    att = jnp.asarray(att)
    soft = np.asarray(att @ table)
    assert np.linalg.norm(soft[0] - pos[a]) < 1.0 < np.linalg.norm(soft[0] - pos[b])  # the premise
    assert min(np.linalg.norm(soft[0] - pos[a]), np.linalg.norm(soft[0] - pos[b])) > 0.5  # on neither
    got = np.asarray(attention_mode(att, table, jnp.asarray(soft), 1.0))
    np.testing.assert_allclose(got[0], pos[a], atol=1e-5)
    np.testing.assert_allclose(got[1], soft[1], atol=1e-5)
    far = jnp.asarray([[9.0, 9.0]] * 2, jnp.float32)
    np.testing.assert_array_equal(np.asarray(attention_mode(att, table, far, 1.0)), np.asarray(far))


def test_goal_head_pools_turned_views_in_the_body_frame():
    """predict_goal on [B, K, P, D] views of one start pose: one view equals the single-view head (mean and
    mode); K views' pooled mean is the mean of their body-frame goals (1 / K each); views turned by 90 degrees at
    a time that show the same floor (each patch's feature where the first view saw its floor point) give the
    first view's goal; attention_mode with a table per row equals it row by row."""
    from scemos_jax.models.planner import attention_mode, ego_patch_floor_xz, view_to_body

    cfg = tiny(goal_weight=1.0, goal_head="view", image_patches=9, cond_drop_prob=0.0)
    model, params = init(cfg)
    params["grounding"]["patch_xz"] = jnp.asarray(ego_patch_floor_xz(3))  # the ego view's grid (init's table)
    text, mask, image = inputs(cfg)
    rng = np.random.default_rng(0)
    image = np.asarray(image).copy()

    def pose(rel, d=None):  # pose channels [B, 1, 4]: the body's heading minus the camera's yaw, the offset
        d = np.zeros((B, 2)) if d is None else d
        return np.concatenate([np.sin(rel)[:, None], np.cos(rel)[:, None], d], -1)[:, None].astype(np.float32)

    rel = rng.uniform(-np.pi, np.pi, B)
    image[..., -4:] = pose(rel)

    def head(img, radius=None):
        g, att = model.apply({"params": params}, text, mask, jnp.asarray(img, jnp.float32), radius,
                             method=MotionPlanner.predict_goal)  # fmt: skip
        return np.asarray(g), np.asarray(att)

    for radius in (None, 1.0):
        np.testing.assert_allclose(head(image[:, None], radius)[0], head(image, radius)[0], atol=1e-5)
    # K views with poses of their own: the pooled mean is the mean of the views' body-frame means
    others = [np.concatenate([rng.standard_normal(image[..., :-4].shape).astype(np.float32),
                              np.broadcast_to(pose(rng.uniform(-np.pi, np.pi, B), rng.uniform(-0.2, 0.2, (B, 2))),
                                              image[..., -4:].shape)], -1) for _ in range(3)]  # fmt: skip
    views = np.stack([image, *others], axis=1)
    pooled, att = head(views)
    assert att.shape == (B, 4, 9) and np.allclose(att.sum(-1), 1.0, atol=1e-5)
    np.testing.assert_allclose(pooled, np.mean([head(views[:, j])[0] for j in range(4)], axis=0), atol=1e-5)
    # turned views of the same floor: patch q of the view turned by j x 90 degrees sees the floor point of
    # patch perm[q] of the first one
    table = jnp.asarray(ego_patch_floor_xz(3))[None]
    body0 = np.asarray(view_to_body(table, jnp.asarray(image[:, :1, -4:])))  # [B, 9, 2]
    turned = [image]
    for j in (1, 2, 3):
        img = image.copy()
        img[..., -4:] = pose(rel - j * np.pi / 2)
        body = np.asarray(view_to_body(table, jnp.asarray(img[:, :1, -4:])))
        for b in range(B):
            perm = np.argmin(np.linalg.norm(body[b][:, None] - body0[b][None], axis=-1), axis=1)
            np.testing.assert_allclose(body[b], body0[b][perm], atol=1e-4)  # the premise: the turn permutes
            img[b, :, :-4] = image[b, perm, :-4]
        np.testing.assert_allclose(head(img)[0], head(image)[0], atol=1e-4)
        turned.append(img)
    for radius in (None, 1.0):
        np.testing.assert_allclose(head(np.stack(turned, axis=1), radius)[0], head(image, radius)[0], atol=1e-4)
    # attention_mode with a table per row
    tables = jnp.asarray(rng.uniform(-3, 3, (B, 12, 2)), jnp.float32)
    a = jax.nn.softmax(jnp.asarray(3.0 * rng.standard_normal((B, 12)), jnp.float32), axis=-1)
    start = jnp.einsum("bp,bpd->bd", a, tables)
    rows = [np.asarray(attention_mode(a[b : b + 1], tables[b], start[b : b + 1], 1.0))[0] for b in range(B)]
    np.testing.assert_allclose(np.asarray(attention_mode(a, tables, start, 1.0)), rows, atol=1e-5)


def _ground_batch(cfg, n=32, seed=0):
    """Images whose patch under the goal's floor point carries a marker feature, texts that are noise: the
    head must find the marked patch (rows get the identity pose)."""
    rng = np.random.default_rng(seed)
    batch = random_planner_batch(cfg, n, seed=seed)
    batch["image"][..., -4:] = np.array([0.0, 1.0, 0.0, 0.0], np.float32)
    batch["image"][..., : cfg.image_dim - 4] = 0.1 * rng.standard_normal((n, cfg.image_patches, cfg.image_dim - 4))
    from scemos_jax.models.planner import ego_patch_floor_xz

    table = ego_patch_floor_xz(int(np.sqrt(cfg.image_patches)))
    cell = rng.integers(0, cfg.image_patches, n)
    batch["image"][np.arange(n), cell, 0] = 3.0
    batch["goal"] = table[cell].astype(np.float32)
    batch["goal_mask"] = np.ones(n, bool)
    return batch


def test_view_goal_head_finds_the_marked_patch_and_feeds_the_decoder():
    """goal_head="view": trained on goals marked in the image, the head locates them in new images (not
    memorised); with goal_input the goal is one more prefix slot: the cached decoder equals the full forward,
    a told goal changes the plan's logits, and a row that drops its condition ignores the goal."""
    cfg = tiny(goal_weight=1.0, goal_head="view", goal_input=True, image_patches=9, cond_drop_prob=0.0)
    stage = PlannerStage(cfg, OptimConfig.cosine(lr=3e-3, warmup_steps=1, total_steps=300))
    batch = _ground_batch(cfg, seed=0)
    state = stage.init_state(jax.random.key(0), batch)
    assert {"grounding", "goal_proj", "null_goal", "goal_slot"} <= set(state.params)
    step = jax.jit(stage.train_step)
    for i in range(300):
        state, _ = step(state, _ground_batch(cfg, seed=i), jax.random.key(1))
    new = _ground_batch(cfg, seed=10_000)
    text, mask = jnp.asarray(new["text_tokens"]), jnp.asarray(new["text_mask"])
    goal, att = stage.model.apply({"params": state.params}, text, mask, jnp.asarray(new["image"]),
                                  method=MotionPlanner.predict_goal)  # fmt: skip
    err = np.linalg.norm(np.asarray(goal) - new["goal"], axis=-1)
    spread = np.linalg.norm(new["goal"] - new["goal"].mean(0), axis=-1).mean()
    assert err.mean() < 0.25 * spread
    assert att.shape == (32, 9) and np.allclose(np.asarray(att).sum(-1), 1.0, atol=1e-5)

    image = jnp.asarray(new["image"][:B])
    plan = generate(stage.model, state.params, text[:B], image, jax.random.key(0), text_mask=mask[:B],
                    num_tokens=4, return_logits=True, allow_end=False)  # fmt: skip
    inputs = jnp.concatenate([jnp.full((B, 1), cfg.start_id), plan.tokens[:, :3]], axis=1)
    full = stage.model.apply({"params": state.params}, inputs, text[:B], mask[:B], image)
    np.testing.assert_allclose(np.asarray(plan.logits), np.asarray(full), rtol=1e-4, atol=1e-4)
    told = generate(stage.model, state.params, text[:B], image, jax.random.key(0), text_mask=mask[:B],
                    num_tokens=4, return_logits=True, allow_end=False, goal=np.full((B, 2), 3.0))  # fmt: skip
    assert not np.allclose(np.asarray(told.logits[:, 0]), np.asarray(plan.logits[:, 0]), atol=1e-4)
    drop = jnp.ones((B,), bool)
    a = stage.model.apply({"params": state.params}, inputs, text[:B], mask[:B], image, drop_text=drop,
                          drop_image=drop)  # fmt: skip
    b = stage.model.apply({"params": state.params}, inputs, text[:B], mask[:B], image, drop_text=drop,
                          drop_image=drop, goal=np.full((B, 2), 3.0), goal_mask=np.ones(B, bool))  # fmt: skip
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_goal_head_on_its_own_finer_grid():
    """goal_patches: the image input carries the head's finer grid after the decoder's patches. The head reads
    only those (and the pose), the decoder only its own, and a head trained on goals marked in the fine grid
    finds them in new images more closely than the coarse grid's patch centres could."""
    from scemos_jax.models.planner import ego_patch_floor_xz

    cfg = tiny(goal_weight=1.0, goal_head="view", image_patches=9, goal_patches=36, cond_drop_prob=0.0)
    assert (cfg.input_patches, cfg.goal_grid_patches) == (45, 36)
    stage = PlannerStage(cfg, OptimConfig.cosine(lr=3e-3, warmup_steps=1, total_steps=300))

    def batch_of(seed, n=32):
        rng = np.random.default_rng(seed)
        b = random_planner_batch(cfg, n, seed=seed)
        b["image"][..., :-4] = 0.1 * rng.standard_normal((n, 45, cfg.image_dim - 4))
        b["image"][..., -4:] = np.array([0.0, 1.0, 0.0, 0.0], np.float32)
        cell = rng.integers(0, 36, n)
        b["image"][np.arange(n), 9 + cell, 0] = 3.0  # the marker is in the fine grid only
        b["goal"], b["goal_mask"] = ego_patch_floor_xz(6)[cell], np.ones(n, bool)
        return b

    state = stage.init_state(jax.random.key(0), batch_of(0))
    assert state.params["grounding"]["patch_xz"].shape == (36, 2)
    step = jax.jit(stage.train_step)
    for i in range(300):
        state, _ = step(state, batch_of(i), jax.random.key(1))
    new = batch_of(10_000)
    text, mask, image = jnp.asarray(new["text_tokens"]), jnp.asarray(new["text_mask"]), new["image"]

    def head(img):
        return stage.model.apply({"params": state.params}, text, mask, jnp.asarray(img),
                                 method=MotionPlanner.predict_goal)  # fmt: skip

    goal, att = head(image)
    assert att.shape == (32, 36)
    err = np.linalg.norm(np.asarray(goal) - new["goal"], axis=-1)
    coarse = np.linalg.norm(new["goal"][:, None] - ego_patch_floor_xz(3)[None], axis=-1).min(1)
    assert err.mean() < 0.5 * coarse.mean()
    other = image.copy()
    other[:, :9, :-4] = 5.0  # the decoder's patches: no effect on the head
    np.testing.assert_array_equal(np.asarray(head(other)[0]), np.asarray(goal))
    other = image.copy()
    other[:, 9:, :-4] = 0.0  # the head's grid: a different goal
    assert not np.allclose(np.asarray(head(other)[0]), np.asarray(goal), atol=1e-3)
    tokens = jnp.concatenate([jnp.full((B, 1), cfg.start_id), jnp.asarray(new["tokens"][:B, :3])], axis=1)
    logits = stage.model.apply({"params": state.params}, tokens, text[:B], mask[:B], jnp.asarray(image[:B]))
    other = image[:B].copy()
    other[:, 9:, :-4] = 0.0  # without goal_input the decoder never reads the head's grid
    same = stage.model.apply({"params": state.params}, tokens, text[:B], mask[:B], jnp.asarray(other))
    np.testing.assert_array_equal(np.asarray(logits), np.asarray(same))
    with pytest.raises(ValueError, match=r"must be \[B, 45, 10\]"):
        check_planner_batch(cfg, {**new, "image": new["image"][:, :9]})
    with pytest.raises(ValueError, match="square patch grid"):
        tiny(goal_weight=1.0, goal_head="view", image_patches=9, goal_patches=10)


def test_goal_input_teacher_rows_feed_the_true_goal():
    """In training, rows with a target feed the true goal with probability goal_teacher_prob: with 1 the
    loss depends on the batch's goals, with 0 it does not (the head's prediction is fed)."""
    for p, depends in ((1.0, True), (0.0, False)):
        cfg = tiny(goal_weight=1.0, goal_head="view", goal_input=True, image_patches=9, goal_teacher_prob=p,
                   cond_drop_prob=0.0)  # fmt: skip
        stage = PlannerStage(cfg)
        batch = _ground_batch(cfg, n=8)
        state = stage.init_state(jax.random.key(0), batch)
        other = {**batch, "goal": batch["goal"] + 2.0}
        m1 = stage.eval_step(state.params, batch)  # eval: never teacher goals
        m2 = stage.eval_step(state.params, other)
        assert float(m1["token_loss"]) == pytest.approx(float(m2["token_loss"]), rel=1e-6)
        _, t1 = stage.train_step(state, batch, jax.random.key(3))
        _, t2 = stage.train_step(state, other, jax.random.key(3))
        assert (abs(float(t1["token_loss"]) - float(t2["token_loss"])) > 1e-6) == depends


def test_goal_every_token_reaches_each_step_and_the_cache_still_matches():
    """goal_every_token adds a projection of the fed goal to every token's input as well as its prefix slot: it
    starts at zero (a fresh model equals the slot-only one), once trained it changes the logits, the cached
    decoder still equals the full forward, and a row that drops its condition still ignores the goal."""
    cfg = tiny(goal_weight=1.0, goal_head="view", goal_input=True, image_patches=9, goal_every_token=True)
    base = PlannerConfig(**{**cfg.__dict__, "goal_every_token": False})
    batch = _ground_batch(cfg, n=4)
    fresh = PlannerStage(cfg).init_state(jax.random.key(0), batch).params
    assert set(fresh) - set(PlannerStage(base).init_state(jax.random.key(0), batch).params) == {"goal_token_proj"}
    assert not np.any(np.asarray(fresh["goal_token_proj"]["kernel"]))
    m, params = init(cfg)  # generic non-zero weights, as after training
    text, mask, image = inputs(cfg)
    told = np.asarray([[1.0, 2.0], [-2.0, 0.5], [0.0, -3.0]], np.float32)
    plan = generate(m, params, text, image, jax.random.key(0), text_mask=mask, num_tokens=4, return_logits=True,
                    allow_end=False, goal=told)  # fmt: skip
    toks = jnp.concatenate([jnp.full((B, 1), cfg.start_id), plan.tokens[:, :3]], axis=1)
    kw = dict(goal=told, goal_mask=np.ones(B, bool))
    full = m.apply({"params": params}, toks, text, mask, image, **kw)
    np.testing.assert_allclose(np.asarray(plan.logits), np.asarray(full), rtol=1e-4, atol=1e-4)
    slot_only = MotionPlanner(base).apply({"params": params}, toks, text, mask, image, **kw)
    assert not np.allclose(np.asarray(slot_only[:, 1:]), np.asarray(full[:, 1:]), atol=1e-4)
    drop = jnp.ones((B,), bool)
    a = m.apply({"params": params}, toks, text, mask, image, drop_text=drop, drop_image=drop, **kw)
    b = m.apply({"params": params}, toks, text, mask, image, drop_text=drop, drop_image=drop,
                goal=told + 3.0, goal_mask=np.ones(B, bool))  # fmt: skip
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_corrupt_tokens_replaces_codes_only_at_the_given_rate():
    cfg = tiny(codebook_size=64, max_tokens=20, token_keep_prob=0.6)
    codes = np.random.default_rng(0).integers(0, 64, (400, 20))
    codes[::3, 15:] = cfg.end_id  # shorter sequences: END then PAD
    inputs_, _, _, _ = teacher_forcing(codes, cfg)
    out = np.asarray(corrupt_tokens(inputs_, jax.random.key(1), cfg))
    inp = np.asarray(inputs_)
    special = inp >= cfg.codebook_size  # START, END, PAD
    np.testing.assert_array_equal(out[special], inp[special])
    assert out[~special].min() >= 0 and out[~special].max() < cfg.codebook_size
    changed = np.mean(out[~special] != inp[~special])
    assert changed == pytest.approx(0.4 * (1 - 1 / 64), abs=0.02)  # a redrawn code may equal the old one
    np.testing.assert_array_equal(np.asarray(corrupt_tokens(inputs_, jax.random.key(1), cfg)), out)
    assert not np.array_equal(np.asarray(corrupt_tokens(inputs_, jax.random.key(2), cfg)), out)
    same = PlannerConfig(**{**cfg.__dict__, "token_keep_prob": 1.0})
    np.testing.assert_array_equal(np.asarray(corrupt_tokens(inputs_, jax.random.key(1), same)), inp)
    # the training step corrupts its inputs (same parameters, batch and key: a different loss), evaluation never
    small = tiny(token_keep_prob=0.5)
    batch = random_planner_batch(small, 8, text_len=S)
    clean, noisy = PlannerStage(tiny()), PlannerStage(small)
    state = clean.init_state(jax.random.key(0), batch)
    _, m1 = clean.train_step(state, batch, jax.random.key(5))
    _, m2 = noisy.train_step(state, batch, jax.random.key(5))
    assert abs(float(m1["loss"]) - float(m2["loss"])) > 1e-4
    assert float(clean.eval_step(state.params, batch)["loss"]) == float(noisy.eval_step(state.params, batch)["loss"])


def test_view_goal_head_config_errors():
    with pytest.raises(ValueError, match="goal_every_token needs goal_input"):
        tiny(goal_every_token=True)
    for p in (0.0, 1.5):
        with pytest.raises(ValueError, match="token_keep_prob must be in"):
            tiny(token_keep_prob=p)
    with pytest.raises(ValueError, match="square patch grid"):
        tiny(goal_weight=1.0, goal_head="view", image_patches=5)
    with pytest.raises(ValueError, match="goal_input needs"):
        tiny(goal_input=True, image_patches=9)
    with pytest.raises(ValueError, match="goal_head must be one of"):
        tiny(goal_head="oracle")
    cfg = tiny(image_patches=9)
    batch = random_planner_batch(cfg, 2)
    state = PlannerStage(cfg).init_state(jax.random.key(0), batch)
    with pytest.raises(ValueError, match="goal_input planners only"):
        generate(MotionPlanner(cfg), state.params, batch["text_tokens"], batch["image"], jax.random.key(0),
                 text_mask=batch["text_mask"], goal=np.zeros((2, 2)))  # fmt: skip
