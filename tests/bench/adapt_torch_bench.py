#!/usr/bin/env python3
"""PyTorch CPU baseline: one importance-weight p-step (PAPER.md section 3).

What it measures
----------------
Milliseconds per p-step, p <- p - gamma grad_p J with
J(P) = 1/2 ||G^T P - g_test||^2 and P = softmax(p) (Eqs. 5 to 8), at the
paper's sizes (N = 24,000 training rows, d = 288, A = 5, D = A (d + 1)), in
float32 on the CPU, two ways:

* materialised: G (N x D, row n the per-sample gradient g_n of the softmax
  policy's loss) formed with functorch's per-sample gradients
  (vmap(grad(loss))), as a PyTorch user would; then each p-step is two
  matrix-vector products with G and the softmax Jacobian applied in O(N).
  Forming G is timed separately (it is done once per outer iteration).
* factored: the same step without G, from S and the residuals R, in torch
  matrix products: v = rowsum(R * (S U^T)) and G^T P = [R^T diag(P) S; R^T P],
  the algebra the C++ kernels use.

The C++ benchmark adapt_bench runs this script with --json and prints both
figures beside its own. Medians of --reps repetitions of --steps steps each,
after --warmup untimed steps.

Installing PyTorch: Debian's python3-torch, for /usr/bin/python3 (the script
re-executes itself with it if the interpreter on PATH cannot import torch,
and exits with code 3 if torch cannot be imported at all).
"""
import argparse
import json
import os
import statistics
import sys
import time


def _import_torch():
    try:
        import torch  # noqa: F401
        return torch
    except ImportError:
        if sys.executable != "/usr/bin/python3" and os.path.exists("/usr/bin/python3") \
                and not os.environ.get("METAADAPT_TORCH_REEXEC"):
            os.environ["METAADAPT_TORCH_REEXEC"] = "1"
            os.execv("/usr/bin/python3", ["/usr/bin/python3"] + sys.argv)
        print("PyTorch is not installed: apt-get install python3-torch", file=sys.stderr)
        sys.exit(3)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=24000)
    parser.add_argument("--dim", type=int, default=288)
    parser.add_argument("--actions", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--reps", type=int, default=7)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    torch = _import_torch()
    from functorch import grad, vmap

    torch.set_num_threads(args.threads)
    torch.manual_seed(1)
    N, d, A = args.rows, args.dim, args.actions
    S = torch.randn(N, d)
    a = torch.randint(0, A, (N,))
    W = 0.05 * torch.randn(A, d)
    b = torch.zeros(A)
    g_test = 0.01 * torch.randn(A * (d + 1))
    p = torch.zeros(N)
    gamma = 0.05 * N

    def sample_loss(W, b, s, y):
        return torch.nn.functional.cross_entropy((W @ s + b).unsqueeze(0), y.unsqueeze(0))

    per_sample = vmap(grad(sample_loss, argnums=(0, 1)), in_dims=(None, None, 0, 0))

    def form_G():
        gW, gb = per_sample(W, b, S, a)
        return torch.cat([gW.reshape(N, A * d), gb], dim=1)  # N x D, theta's layout

    with torch.no_grad():
        R = torch.softmax(S @ W.T + b, dim=1)
        R[torch.arange(N), a] -= 1.0

    def step_materialised(G, p):
        P = torch.softmax(p, dim=0)
        u = G.T @ P - g_test
        v = G @ u
        return p - gamma * P * (v - torch.dot(P, v))

    def step_factored(p):
        P = torch.softmax(p, dim=0)
        GtP_W = (R * P[:, None]).T @ S
        GtP_b = R.T @ P
        u = torch.cat([GtP_W.reshape(-1), GtP_b]) - g_test
        U = u[: A * d].reshape(A, d)
        v = (R * (S @ U.T)).sum(dim=1) + R @ u[A * d:]
        return p - gamma * P * (v - torch.dot(P, v))

    def timed(fn, steps):
        times = []
        for _ in range(args.warmup):
            fn()
        for _ in range(args.reps):
            start = time.perf_counter()
            for _ in range(steps):
                fn()
            times.append(1e3 * (time.perf_counter() - start) / steps)
        return statistics.median(times)

    with torch.no_grad():
        G = form_G()
        state = {"p": p.clone()}

        def run_mat():
            state["p"] = step_materialised(G, state["p"])

        def run_fac():
            state["p"] = step_factored(state["p"])

        form_ms = timed(form_G, 1)
        mat_ms = timed(run_mat, args.steps)
        fac_ms = timed(run_fac, args.steps)
    result = {
        "torch_version": torch.__version__,
        "threads": args.threads,
        "rows": N, "dim": d, "actions": A,
        "form_G_ms": form_ms,
        "p_step_materialised_ms": mat_ms,
        "p_step_factored_ms": fac_ms,
    }
    if args.json:
        print(json.dumps(result))
    else:
        for key, value in result.items():
            print(f"{key}: {value}")


if __name__ == "__main__":
    main()
