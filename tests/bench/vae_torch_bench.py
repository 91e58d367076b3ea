#!/usr/bin/env python3
"""PyTorch CPU baseline: World Models convolutional VAE *training* throughput.

What it measures
----------------
Images per second of full VAE training steps on the CPU, in float32:
each step is ``zero_grad -> forward -> loss -> backward -> optimizer.step``
(Adam, lr 1e-4).  The input is one fixed, seeded random batch of ``--batch``
images in [0, 1], reused for every step, so only compute is measured (no data
loading, no host-to-device copies).  After ``--warmup`` untimed steps, the
script runs ``--reps`` timed repetitions of ``--steps`` steps each; one
repetition gives ``batch * steps / seconds`` images/s, and the median, min and
max over the repetitions are reported.

Why
---
It is the reference point for the C++ benchmark ``tests/bench/vae_bench``,
which trains the same network with the same loss and optimiser and calls this
script as a subprocess (``--json``) to print both figures side by side.

Installing PyTorch (Debian packages only, nothing from pip)
-----------------------------------------------------------
    apt-get install -y python3-torch        # sudo apt-get ... when not root

Debian's torch is installed for the system interpreter (/usr/bin/python3).
If ``python3`` on PATH is another interpreter (pyenv, venv) that cannot import
torch, the script re-executes itself once with /usr/bin/python3.  If torch
still cannot be imported it prints a message to stderr and exits with code 3,
so the caller can say "PyTorch not installed: apt-get install python3-torch".

Note: Debian's python3-torch is built with BLAS_INFO=generic, i.e. it uses
whatever ``libblas.so.3`` the Debian alternatives system points at (the
reference netlib BLAS unless e.g. libopenblas0 is installed).  Forward
convolutions go through oneDNN (mkldnn); transposed convolutions and Linear
layers go through that BLAS.  The "blas" field of the output names the
library actually loaded, so results from different machines can be compared.

Architecture (must match the C++ VAE exactly; NCHW, float32)
------------------------------------------------------------
    input  3x64x64 in [0, 1]
    encoder: Conv2d(3,32,k4,s2)    ReLU   -> 32x31x31
             Conv2d(32,64,k4,s2)   ReLU   -> 64x14x14
             Conv2d(64,128,k4,s2)  ReLU   -> 128x6x6
             Conv2d(128,256,k4,s2) ReLU   -> 256x2x2   (no padding anywhere)
             flatten -> 1024; mu = Linear(1024,32), logvar = Linear(1024,32)
    z = mu + exp(logvar / 2) * eps,  eps ~ N(0, 1) drawn every step
    decoder: Linear(32,1024) (no activation), view as 1024x1x1
             ConvTranspose2d(1024,128,k5,s2) ReLU -> 128x5x5
             ConvTranspose2d(128,64,k5,s2)   ReLU -> 64x13x13
             ConvTranspose2d(64,32,k6,s2)    ReLU -> 32x30x30
             ConvTranspose2d(32,3,k6,s2)  sigmoid -> 3x64x64
    loss = mean_n( sum_{c,h,w} (x - x_hat)^2 )
         + mean_n( max(KL_n, 0.5 * latent) ),
      KL_n = -0.5 * sum_j (1 + logvar_j - mu_j^2 - exp(logvar_j))
    optimiser: Adam(lr=1e-4), PyTorch defaults otherwise
               (betas 0.9/0.999, eps 1e-8, no weight decay)

All layers use PyTorch's default initialisation and have biases.  The encoder
kernels are 4 / stride 2 for every layer; ``--channels``,
``--decoder_channels``, ``--decoder_kernels`` and ``--latent`` change the
widths so that a tiny model can be run too.  The Linear(latent, F) that feeds
the decoder has F = flattened encoder output size (1024 for the default
model); the decoder must produce 3x64x64 or the script exits with code 2.

Usage
-----
    python3 tests/bench/vae_torch_bench.py --batch 32 --threads 1 \\
        --steps 20 --warmup 3 --reps 5 [--json]

``--warmup`` counts untimed training steps.  torch.set_num_threads(threads)
and torch.set_num_interop_threads(1) are applied before any work.  With
``--json`` exactly one line of flat JSON (strings, numbers, booleans only) is
printed to stdout; without it, one human-readable line.
"""

import argparse
import json
import os
import statistics
import sys
import time

EXIT_BAD_ARGS = 2
EXIT_NO_TORCH = 3
SYSTEM_PYTHON = "/usr/bin/python3"
REEXEC_ENV = "VAE_TORCH_BENCH_REEXEC"
IMAGE_SIZE = 64
IMAGE_CHANNELS = 3


def import_torch():
    """Import torch, re-executing under the system python once if needed."""
    # With an OpenBLAS-backed torch (Debian's libopenblas0-pthread installed
    # as libblas.so.3), OpenBLAS's own threads on top of torch's intra-op
    # threads oversubscribe the cores and halve the throughput here: torch
    # alone decides the parallelism.
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    try:
        import torch  # noqa: F401
        return torch
    except ImportError as exc:
        err = exc
    here = os.path.realpath(sys.executable or "")
    if (os.environ.get(REEXEC_ENV) != "1" and os.path.exists(SYSTEM_PYTHON)
            and here != os.path.realpath(SYSTEM_PYTHON)):
        env = dict(os.environ)
        env[REEXEC_ENV] = "1"
        sys.stdout.flush()
        sys.stderr.flush()
        try:
            os.execve(SYSTEM_PYTHON,
                      [SYSTEM_PYTHON, os.path.abspath(__file__)] + sys.argv[1:],
                      env)
        except OSError:
            pass
    sys.stderr.write(
        "vae_torch_bench: PyTorch not installed (cannot import torch: %s; "
        "interpreter %s). Install it from Debian: "
        "apt-get install -y python3-torch\n" % (err, sys.executable))
    sys.exit(EXIT_NO_TORCH)


def int_list(text):
    try:
        vals = [int(v) for v in text.split(",") if v.strip() != ""]
    except ValueError:
        raise argparse.ArgumentTypeError("expected comma-separated integers: %r" % text)
    if not vals or any(v <= 0 for v in vals):
        raise argparse.ArgumentTypeError("expected positive integers: %r" % text)
    return vals


def positive_int(text):
    v = int(text)
    if v <= 0:
        raise argparse.ArgumentTypeError("must be > 0: %r" % text)
    return v


def non_negative_int(text):
    v = int(text)
    if v < 0:
        raise argparse.ArgumentTypeError("must be >= 0: %r" % text)
    return v


def parse_args(argv):
    p = argparse.ArgumentParser(
        description="PyTorch CPU baseline for World Models VAE training throughput "
                    "(baseline for tests/bench/vae_bench).")
    p.add_argument("--batch", type=positive_int, default=32, help="images per step (32)")
    p.add_argument("--threads", type=positive_int, default=1,
                   help="torch.set_num_threads (1); interop threads are always 1")
    p.add_argument("--steps", type=positive_int, default=20,
                   help="training steps per timed repetition (20)")
    p.add_argument("--warmup", type=non_negative_int, default=3,
                   help="untimed training steps before timing (3)")
    p.add_argument("--reps", type=positive_int, default=5, help="timed repetitions (5)")
    p.add_argument("--seed", type=int, default=1234, help="seed for data, init and eps")
    p.add_argument("--latent", type=positive_int, default=32, help="latent size (32)")
    p.add_argument("--channels", type=int_list, default=[32, 64, 128, 256],
                   help='encoder conv channels, k4 s2 each ("32,64,128,256")')
    p.add_argument("--decoder_channels", type=int_list, default=[128, 64, 32, 3],
                   help='decoder deconv output channels ("128,64,32,3"); last must be 3')
    p.add_argument("--decoder_kernels", type=int_list, default=[5, 5, 6, 6],
                   help='decoder deconv kernels, stride 2 each ("5,5,6,6")')
    p.add_argument("--json", action="store_true", help="print one line of JSON")
    args = p.parse_args(argv)
    if len(args.decoder_channels) != len(args.decoder_kernels):
        p.error("--decoder_channels and --decoder_kernels must have the same length")
    if args.decoder_channels[-1] != IMAGE_CHANNELS:
        p.error("last of --decoder_channels must be %d" % IMAGE_CHANNELS)
    return args


def conv_out(size, k, s):
    return (size - k) // s + 1


def deconv_out(size, k, s):
    return (size - 1) * s + k


def build_vae(torch, args):
    nn = torch.nn

    size = IMAGE_SIZE
    for _ in args.channels:
        size = conv_out(size, 4, 2)
        if size <= 0:
            raise ValueError("encoder reduces a %dx%d image below 1x1" % (IMAGE_SIZE, IMAGE_SIZE))
    flat = args.channels[-1] * size * size

    dsize = 1
    for k in args.decoder_kernels:
        dsize = deconv_out(dsize, k, 2)
    if dsize != IMAGE_SIZE:
        raise ValueError("decoder kernels %s give %dx%d output, need %dx%d"
                         % (args.decoder_kernels, dsize, dsize, IMAGE_SIZE, IMAGE_SIZE))

    class VAE(nn.Module):
        def __init__(self):
            super().__init__()
            enc = []
            cin = IMAGE_CHANNELS
            for c in args.channels:
                enc += [nn.Conv2d(cin, c, kernel_size=4, stride=2), nn.ReLU()]
                cin = c
            self.encoder = nn.Sequential(*enc)
            self.fc_mu = nn.Linear(flat, args.latent)
            self.fc_logvar = nn.Linear(flat, args.latent)
            self.fc_dec = nn.Linear(args.latent, flat)
            dec = []
            cin = flat
            n = len(args.decoder_channels)
            for i, (c, k) in enumerate(zip(args.decoder_channels, args.decoder_kernels)):
                dec.append(nn.ConvTranspose2d(cin, c, kernel_size=k, stride=2))
                dec.append(nn.Sigmoid() if i == n - 1 else nn.ReLU())
                cin = c
            self.decoder = nn.Sequential(*dec)
            self.flat = flat

        def forward(self, x, eps):
            h = self.encoder(x).reshape(x.shape[0], -1)
            mu = self.fc_mu(h)
            logvar = self.fc_logvar(h)
            z = mu + torch.exp(logvar / 2) * eps
            d = self.fc_dec(z).view(x.shape[0], self.flat, 1, 1)
            return self.decoder(d), mu, logvar

    return VAE(), flat


def vae_loss(torch, x, x_hat, mu, logvar, latent):
    r_loss = (x - x_hat).pow(2).sum(dim=(1, 2, 3)).mean()
    kl = -0.5 * (1 + logvar - mu.pow(2) - torch.exp(logvar)).sum(dim=1)
    kl_loss = torch.clamp(kl, min=0.5 * latent).mean()
    return r_loss + kl_loss


def blas_description(torch):
    """Short BLAS description: build-time BLAS/LAPACK info plus loaded library."""
    parts = []
    try:
        cfg = torch.__config__.show()
    except Exception:  # pragma: no cover - very old torch
        cfg = ""
    for key in ("BLAS_INFO", "LAPACK_INFO"):
        idx = cfg.find(key + "=")
        if idx >= 0:
            val = cfg[idx + len(key) + 1:].split(",")[0].strip()
            parts.append("%s=%s" % (key, val))
    low = cfg.lower()
    if "math kernel library" in low or "blas_info=mkl" in low:
        parts.append("mkl")
    # Which BLAS shared object is actually mapped (Debian: alternatives decide).
    loaded = []
    try:
        with open("/proc/self/maps") as f:
            for line in f:
                path = line.split()[-1] if len(line.split()) >= 6 else ""
                base = os.path.basename(path)
                if any(t in base for t in ("blas", "mkl_rt", "mkl_core", "blis")):
                    real = os.path.realpath(path)
                    if real not in loaded:
                        loaded.append(real)
    except OSError:
        pass
    for real in loaded:
        tag = real
        if "openblas" in real:
            tag = "openblas (%s)" % real
        elif "/blas/libblas" in real:
            tag = "reference netlib blas (%s)" % real
        elif "blis" in real:
            tag = "blis (%s)" % real
        elif "mkl" in real:
            tag = "mkl (%s)" % real
        parts.append("loaded: " + tag)
    return "; ".join(parts) if parts else "unknown"


def main(argv):
    args = parse_args(argv)
    torch = import_torch()

    torch.set_num_threads(args.threads)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:
        pass  # already set (only possible once per process)

    torch.manual_seed(args.seed)
    try:
        model, flat = build_vae(torch, args)
    except ValueError as exc:
        sys.stderr.write("vae_torch_bench: %s\n" % exc)
        return EXIT_BAD_ARGS
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)

    gen = torch.Generator().manual_seed(args.seed)
    x = torch.rand(args.batch, IMAGE_CHANNELS, IMAGE_SIZE, IMAGE_SIZE,
                   generator=gen, dtype=torch.float32)
    eps_gen = torch.Generator().manual_seed(args.seed + 1)

    last_loss = [float("nan")]

    def step():
        opt.zero_grad()
        eps = torch.randn(args.batch, args.latent, generator=eps_gen, dtype=torch.float32)
        x_hat, mu, logvar = model(x, eps)
        loss = vae_loss(torch, x, x_hat, mu, logvar, args.latent)
        loss.backward()
        opt.step()
        return loss

    t_start = time.perf_counter()
    for _ in range(args.warmup):
        step()

    rates = []
    for _ in range(args.reps):
        t0 = time.perf_counter()
        for _ in range(args.steps):
            loss = step()
        dt = time.perf_counter() - t0
        rates.append(args.batch * args.steps / dt)
        last_loss[0] = float(loss.detach())
    elapsed = time.perf_counter() - t_start

    if not (last_loss[0] == last_loss[0]) or last_loss[0] in (float("inf"), float("-inf")):
        sys.stderr.write("vae_torch_bench: loss is not finite (%r)\n" % last_loss[0])
        return 1

    n_params = sum(p.numel() for p in model.parameters())
    result = {
        "torch_version": torch.__version__,
        "blas": blas_description(torch),
        "mkldnn": bool(torch.backends.mkldnn.is_available()),
        "threads": args.threads,
        "batch": args.batch,
        "images_per_second_median": statistics.median(rates),
        "images_per_second_min": min(rates),
        "images_per_second_max": max(rates),
        "reps": args.reps,
        "steps": args.steps,
        "warmup": args.warmup,
        "latent": args.latent,
        "channels": ",".join(str(c) for c in args.channels),
        "decoder_channels": ",".join(str(c) for c in args.decoder_channels),
        "decoder_kernels": ",".join(str(k) for k in args.decoder_kernels),
        "parameters": n_params,
        "final_loss": last_loss[0],
        "elapsed_seconds": elapsed,
    }
    if args.json:
        print(json.dumps(result))
    else:
        print("torch %s VAE train (latent %d, enc %s, dec %s k %s, %d params): "
              "batch %d threads %d: median %.1f images/s (min %.1f, max %.1f; "
              "%d reps x %d steps, %d warmup; %.1f s) mkldnn=%s blas=[%s]"
              % (result["torch_version"], args.latent, result["channels"],
                 result["decoder_channels"], result["decoder_kernels"], n_params,
                 args.batch, args.threads, result["images_per_second_median"],
                 result["images_per_second_min"], result["images_per_second_max"],
                 args.reps, args.steps, args.warmup, elapsed, result["mkldnn"],
                 result["blas"]))
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
