"""PyTorch twin of the scene-agnostic tokenizer's (A1) train step, timed beside the JAX step in the same run.

    .venv/bin/python benchmarks/bench_tokenizer_torch.py [--size paper|cpu|tiny] [--steps N] [--threads N]

The twin rebuilds :class:`~scemos_jax.models.tokenizer.MotionTokenizer` with ``scene="none"`` in eager PyTorch
with the same layers, shapes and parameter count (encoder: convolutions, stride-2 downsampling, pre-norm ResNet
blocks; decoder: causal convolutions, causal ResNet blocks, repeat-x2 causal upsampling; LayerNorm over channels
with eps 1e-6; flax's initialisers), the same EMA quantiser (first-batch initialisation, EMA codebook update and
dead-code reset under ``torch.no_grad``, straight-through output, beta x commitment), the same loss (weighted
smooth-L1 over the feature groups) and the same optimiser (Adam(W) with the run's lr, betas and weight decay
after global-norm clipping). Sizes are those of ``experiments/tokenizer/common.py`` (``paper``: width 512,
K = 1024 codes of dim 512, batch 128, 80 frames of 268 features; ``cpu``: width 128, K = 256 x 128, batch 16).

The batch is the random normalised features of ``bench_tokenizer.synthetic_inputs``. ``--steps`` torch steps
(default: 3 for paper, 20 otherwise) are timed after one warm-up step, on CUDA when torch sees a GPU (synchronised
before and after) and on the CPU otherwise with ``--threads`` threads (default: all cores). The JAX A1 step is
then timed at the same size by ``bench_tokenizer.bench`` (jitted, compile excluded), and the ratio is printed.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import jax
import torch
import torch.nn.functional as F
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repo root, for experiments/
sys.path.insert(0, str(Path(__file__).resolve().parent))  # this folder, for bench_tokenizer

import bench_tokenizer

from experiments.tokenizer.common import experiment_config
from scemos_jax.models.tokenizer import LOSS_GROUPS, TokenizerConfig
from scemos_jax.training.optim import OptimConfig
from scemos_jax.training.tokenizer_run import optim_config, tokenizer_config


def flax_init(module: nn.Module) -> None:
    """flax's default initialisers on a convolution: lecun-normal kernel (truncated at 2 sigma), zero bias."""
    if isinstance(module, nn.Conv1d):
        fan_in = module.weight.shape[1] * module.weight.shape[2]
        std = fan_in**-0.5 / 0.87962566103423978  # std of the unit normal truncated to [-2, 2]
        nn.init.trunc_normal_(module.weight, std=std, a=-2 * std, b=2 * std)
        nn.init.zeros_(module.bias)


class Conv1d(nn.Conv1d):
    """layers.Conv1D on [B, C, T]: stride 1, 'same' length; the (k - 1) * dilation padding is split evenly, or all
    on the left when causal."""

    def __init__(self, cin: int, cout: int, kernel_size: int = 3, dilation: int = 1, causal: bool = False):
        pad = (kernel_size - 1) * dilation
        super().__init__(cin, cout, kernel_size, padding=0 if causal else pad // 2, dilation=dilation)
        self.left = pad if causal else 0

    def forward(self, x):
        return super().forward(F.pad(x, (self.left, 0)) if self.left else x)


class CausalUpsample1d(Conv1d):
    """layers.CausalUpsample1D: repeat every frame twice, then a causal kernel-3 convolution."""

    def __init__(self, cin: int, cout: int):
        super().__init__(cin, cout, 3, causal=True)

    def forward(self, x):
        return super().forward(x.repeat_interleave(2, dim=-1))


class ChannelLayerNorm(nn.LayerNorm):
    """layers.LayerNorm (over channels, eps 1e-6) on [B, C, T]."""

    def __init__(self, channels: int):
        super().__init__(channels, eps=1e-6)

    def forward(self, x):
        return super().forward(x.transpose(1, 2)).transpose(1, 2)


class ResBlock1d(nn.Module):
    """layers.ResBlock1D: x + Conv_1(Dropout(SiLU(LN(Conv_3,dilation(SiLU(LN(x)))))))."""

    def __init__(self, width: int, dilation: int, causal: bool, dropout: float):
        super().__init__()
        self.norm1, self.norm2 = ChannelLayerNorm(width), ChannelLayerNorm(width)
        self.conv1 = Conv1d(width, width, 3, dilation, causal)
        self.conv2 = Conv1d(width, width, 1)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x):
        h = F.silu(self.norm2(self.conv1(F.silu(self.norm1(x)))))
        return x + self.conv2(self.dropout(h))


def encoder(c: TokenizerConfig) -> nn.Sequential:
    """MotionEncoder: [B, D, N] -> [B, code_dim, N / 2**down]."""
    layers = [Conv1d(c.feature_dim, c.width), nn.SiLU()]
    for _ in range(c.down):
        layers.append(nn.Conv1d(c.width, c.width, 4, stride=2, padding=1))  # layers.Downsample1D
        layers += [ResBlock1d(c.width, c.dilation_growth**d, False, c.dropout) for d in range(c.depth)]
    return nn.Sequential(*layers, ChannelLayerNorm(c.width), nn.SiLU(), Conv1d(c.width, c.code_dim))


def decoder(c: TokenizerConfig) -> nn.Sequential:
    """InteractionDecoder with scene="none": [B, code_dim, n] -> [B, D, n * 2**down], causal in time."""
    layers = [Conv1d(c.code_dim, c.width, causal=True), nn.SiLU()]
    for _ in range(c.down):
        layers += [ResBlock1d(c.width, c.dilation_growth ** (c.depth - 1 - d), True, c.dropout) for d in range(c.depth)]
        layers.append(CausalUpsample1d(c.width, c.width))
    return nn.Sequential(
        *layers, Conv1d(c.width, c.width, causal=True), ChannelLayerNorm(c.width), nn.SiLU(),
        Conv1d(c.width, c.feature_dim, causal=True),
    )  # fmt: skip


class VectorQuantizer(nn.Module):
    """quantizer.VectorQuantizer in training mode (every window valid): the codebook and its EMA statistics are
    buffers; ``forward(z [M, D]) -> (z_q straight-through, beta * commitment)`` updates them like the JAX call
    (first-batch initialisation selected branch-free, outputs from the codebook before the EMA update)."""

    def __init__(self, k: int, d: int, beta: float, decay: float, reset_threshold: float, eps: float = 1e-5):
        super().__init__()
        self.beta, self.decay, self.reset_threshold, self.eps = beta, decay, reset_threshold, eps
        self.register_buffer("codebook", torch.randn(k, d) / d**0.5)
        self.register_buffer("ema_count", torch.zeros(k))
        self.register_buffer("ema_sum", torch.zeros(k, d))
        self.register_buffer("initialized", torch.zeros((), dtype=torch.bool))

    def _choose_rows(self, pool):
        """K random rows of pool [M, D]: distinct when M >= K (jax.random.choice with uniform p)."""
        k, m = self.codebook.shape[0], pool.shape[0]
        return pool[torch.multinomial(pool.new_ones(m), k, replacement=m < k)]

    def forward(self, flat):
        k = self.codebook.shape[0]
        with torch.no_grad():
            pool = flat.detach()
            init_vecs = self._choose_rows(pool)
            ready = self.initialized
            codebook = torch.where(ready, self.codebook, init_vecs)
            ema_count = torch.where(ready, self.ema_count, torch.ones_like(self.ema_count))
            ema_sum = torch.where(ready, self.ema_sum, init_vecs)
            dist = (codebook * codebook).sum(-1)[None, :] - 2.0 * pool @ codebook.T  # |z|^2 is the same per code
            idx = dist.argmin(-1)
            q = codebook[idx]
            counts = torch.bincount(idx, minlength=k).to(pool.dtype)
            sums = torch.zeros_like(ema_sum).index_add_(0, idx, pool)
            ema_count = self.decay * ema_count + (1.0 - self.decay) * counts
            ema_sum = self.decay * ema_sum + (1.0 - self.decay) * sums
            live = (ema_count > self.eps)[:, None]
            new_codebook = torch.where(live, ema_sum / ema_count.clamp_min(self.eps)[:, None], codebook)
            dead = ema_count < self.reset_threshold
            reset_vecs = self._choose_rows(pool)
            self.codebook.copy_(torch.where(dead[:, None], reset_vecs, new_codebook))
            self.ema_sum.copy_(torch.where(dead[:, None], reset_vecs, ema_sum))
            self.ema_count.copy_(torch.where(dead, 1.0, ema_count))
            self.initialized.fill_(True)
        commitment = self.beta * (q - flat).square().mean()
        return flat + (q - flat).detach(), commitment


class MotionTokenizer(nn.Module):
    """The A1 VQ-VAE: ``forward(features [B, N, D]) -> (recon [B, N, D], commitment)``; normalised features."""

    def __init__(self, c: TokenizerConfig):
        super().__init__()
        self.encoder, self.decoder = encoder(c), decoder(c)
        self.quantizer = VectorQuantizer(c.codebook_size, c.code_dim, c.beta, c.ema_decay, c.reset_threshold)
        self.apply(flax_init)

    def forward(self, features):
        z = self.encoder(features.transpose(1, 2)).transpose(1, 2)  # [B, n, Dz]
        z_q, commitment = self.quantizer(z.reshape(-1, z.shape[-1]))
        recon = self.decoder(z_q.reshape(z.shape).transpose(1, 2))
        return recon.transpose(1, 2), commitment


def tokenizer_loss(c: TokenizerConfig, recon, target, commitment):
    """tokenizer.tokenizer_loss without a mask or the joint-position term: lambda_rec * weighted mean of the
    per-group smooth-L1 (beta 1) + commitment."""
    per = F.smooth_l1_loss(recon, target, reduction="none", beta=1.0)
    weights = {name: getattr(c, f"w_{name}") for name in LOSS_GROUPS}
    rec = sum(weights[name] * per[..., sl].mean() for name, sl in LOSS_GROUPS.items()) / sum(weights.values())
    return c.lambda_rec * rec + commitment


def make_step(c: TokenizerConfig, optim: OptimConfig, model: MotionTokenizer):
    """The train step ``step(features) -> loss``: forward, loss, backward, global-norm clipping, AdamW."""
    params = list(model.parameters())
    opt = torch.optim.AdamW(params, optim.lr, (optim.b1, optim.b2), eps=1e-8, weight_decay=optim.weight_decay)

    def step(features):
        recon, commitment = model(features)
        loss = tokenizer_loss(c, recon, features, commitment)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if optim.clip_norm:
            nn.utils.clip_grad_norm_(params, optim.clip_norm)
        opt.step()
        return loss.detach()

    return step


MATMUL_N = 4096


def matmul_rate_jax(repeats: int = 5) -> float:
    """GFLOP/s of a jitted MATMUL_N^2 float32 matmul on JAX's default device (best of ``repeats``)."""
    a = jax.numpy.ones((MATMUL_N, MATMUL_N), jax.numpy.float32)
    f = jax.jit(lambda a: a @ a)
    f(a).block_until_ready()
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        f(a).block_until_ready()
        best = min(best, time.perf_counter() - t)
    return 2 * MATMUL_N**3 / best / 1e9


def matmul_rate_torch(dev, repeats: int = 5) -> float:
    """GFLOP/s of the same matmul in torch on ``dev``."""
    a = torch.ones(MATMUL_N, MATMUL_N, device=dev)
    best = float("inf")
    for _ in range(repeats + 1):
        t = time.perf_counter()
        a @ a
        if dev.type == "cuda":
            torch.cuda.synchronize()
        best = min(best, time.perf_counter() - t)
    return 2 * MATMUL_N**3 / best / 1e9


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", default="paper", choices=("paper", "cpu", "tiny"))
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    args = ap.parse_args()
    steps = args.steps or (3 if args.size == "paper" else 20)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")

    config = experiment_config("A1", args.size)
    cfg, optim = tokenizer_config(config), optim_config(config)
    if cfg.dtype != "float32" or cfg.w_joints_m or optim.warmup_steps:
        raise SystemExit("bench_tokenizer_torch: the twin has no low-precision compute, joint term or warm-up")
    dev = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    jdev = jax.devices()[0]
    where = torch.cuda.get_device_name() if dev.type == "cuda" else "cpu"
    print(f"torch {torch.__version__} on {where}, {torch.get_num_threads()} threads | "
          f"jax {jax.__version__} on {jdev.platform} ({jdev.device_kind})")  # fmt: skip

    model = MotionTokenizer(cfg).to(dev).train()
    _, _, batch = bench_tokenizer.synthetic_inputs(cfg, config.train.batch_size)
    features = torch.from_numpy(batch["features"]).to(dev)
    step = make_step(cfg, optim, model)

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize()

    first = step(features)  # warm-up
    sync()
    t = time.perf_counter()
    for _ in range(steps):
        loss = step(features)
    sync()
    torch_s = (time.perf_counter() - t) / steps
    n_params = sum(p.numel() for p in model.parameters())
    n_buffers = sum(b.numel() for b in model.buffers())
    print(f"{args.size} A1: batch {features.shape[0]} x {cfg.window} x {cfg.feature_dim}, width {cfg.width}, "
          f"K={cfg.codebook_size} x {cfg.code_dim}, lr {optim.lr:g}, clip {optim.clip_norm:g}")  # fmt: skip
    print(f"torch: {n_params:,} params ({n_buffers:,} in VQ buffers) | {torch_s:.3f} s/step ({steps} steps timed) "
          f"| loss {first.item():.4f} -> {loss.item():.4f}", flush=True)  # fmt: skip

    r = bench_tokenizer.bench(args.size, "A1", steps)
    jax_s = 1.0 / r["steps_per_s"]
    print(f"jax:   {r['params']:,} params | compile {r['compile_s']:.1f} s | {jax_s:.3f} s/step ({steps} steps timed) "
          f"| loss {r['loss']:.4f}")  # fmt: skip
    print(f"JAX step is {torch_s / jax_s:.2f}x faster than PyTorch")
    # the ceiling of that ratio at equal work: the step's FLOPs at the best rate either framework reaches here
    peak_jax, peak_torch = matmul_rate_jax(), matmul_rate_torch(dev)
    rate = r["gflops"] / jax_s
    print(f"the JAX step does {r['gflops']:.0f} GFLOP (XLA cost analysis): {rate:.0f} GFLOP/s, "
          f"{rate / peak_jax:.0%} of a {MATMUL_N} x {MATMUL_N} float32 matmul's rate here (jax {peak_jax:.0f}, "
          f"torch {peak_torch:.0f} GFLOP/s); at that matmul rate the step would be "
          f"{torch_s * peak_jax / r['gflops']:.2f}x faster than PyTorch's", flush=True)  # fmt: skip
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
