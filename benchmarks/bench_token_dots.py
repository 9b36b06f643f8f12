"""The matrix products of one planning token step at paper size, alone: the floor of a step on this machine.

    .venv/bin/python benchmarks/bench_token_dots.py [--devices 2]

A token step of the paper-size planner (8 blocks of width 512, MLP ratio 4, a 1027-way head) reads every weight
once; here only its 33 products run, in a jitted ``lax.scan`` of 19 steps as planning runs them, on random
weights, for the 2 rows of classifier-free guidance (cond and uncond stacked), 1 row, the 2 rows as two
independent 1-row chains, the 2 rows with each product run row by row (how planning runs them now:
scemos_jax.models.layers.few_row_dot_general), and (``--devices 2``: two XLA host devices) one row on each
device. What a step of ``bench_planner.py`` costs beyond these is attention, norms and sampling.
"""

from __future__ import annotations

import argparse
import os
import time

WIDTH, LAYERS, VOCAB, STEPS = 512, 8, 1027, 19


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--devices", type=int, default=1, help="XLA host devices (2: also one row per device)")
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args()
    if args.devices > 1:  # before JAX starts
        os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={args.devices} " + os.environ.get(
            "XLA_FLAGS", ""
        )
    import jax
    import jax.numpy as jnp
    import numpy as np

    rng = np.random.default_rng(0)
    w = WIDTH
    shapes = [(w, 3 * w), (w, w), (w, 4 * w), (4 * w, w)]  # qkv, out, fc1, fc2
    params = [[jnp.asarray(rng.normal(size=s).astype(np.float32) * 0.02) for s in shapes] for _ in range(LAYERS)]
    head = jnp.asarray(rng.normal(size=(w, VOCAB)).astype(np.float32) * 0.02)
    nbytes = sum(x.nbytes for x in jax.tree.leaves((params, head)))

    from scemos_jax.models.layers import few_row_dot_general

    def steps(x, params, head, mm=jnp.matmul):
        def body(x, _):
            for a, b, c, d in params:
                x = x + mm(mm(x, a)[:, :w], b)
                x = x + mm(jax.nn.gelu(mm(x, c)), d)
            return x + mm(x, head)[:, :w] * 1e-3, None

        return jax.lax.scan(body, x, None, length=STEPS)[0]

    def two_chains(x, params, head):
        return jnp.concatenate([steps(x[:1], params, head), steps(x[1:], params, head)])

    def row_by_row(x, params, head):  # the products as planning runs them now
        return steps(x, params, head, lambda h, a: few_row_dot_general(h, a, (((1,), (0,)), ((), ()))))

    def ms_per_step(f, *a):
        jax.block_until_ready(f(*a))
        times = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            jax.block_until_ready(f(*a))
            times.append(time.perf_counter() - t)
        return float(np.median(times)) / STEPS * 1e3

    x2 = jnp.asarray(rng.normal(size=(2, w)).astype(np.float32))
    print(f"device: {jax.devices()[0].platform} x{jax.device_count()}, jax {jax.__version__}; load average "
          f"{os.getloadavg()[0]:.2f}; {nbytes / 1e6:.1f} MB of weights per step")  # fmt: skip
    rows = {"2 rows (guidance, stacked)": (jax.jit(steps), x2), "1 row": (jax.jit(steps), x2[:1]),
            "2 rows as two 1-row chains": (jax.jit(two_chains), x2),
            "2 rows, each product row by row": (jax.jit(row_by_row), x2)}  # fmt: skip
    if args.devices > 1:
        from jax.sharding import Mesh, NamedSharding
        from jax.sharding import PartitionSpec as P

        mesh = Mesh(np.array(jax.devices()[:2]), ("r",))
        f = jax.jit(jax.shard_map(steps, mesh=mesh, in_specs=(P("r"), P(), P()), out_specs=P("r")))
        rows["2 rows, one per device"] = (f, jax.device_put(x2, NamedSharding(mesh, P("r"))))
    for name, (f, x) in rows.items():
        t = ms_per_step(f, x, params, head)
        print(f"{name:>32}: {t:.2f} ms a step ({nbytes / t / 1e6:.1f} GB/s of weights read)", flush=True)
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
