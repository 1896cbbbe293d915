"""The speed target of `python mse2c.py bench`: the same network and loss in eager PyTorch.

Optional and outside the product: mse2c needs no torch. To run it, in a separate
environment:

    pip install torch numpy
    python benchmarks/torch_baseline.py

It builds the default Config (K = 5, locally-linear transition with a full A, Gershgorin
stability, float32) for the mlp and deconv decoders from the same parameter dict as
mse2c, prints how far autograd's loss and gradients are from mse2c.loss_and_grads (float32
round-off is about 1e-6 relative), then milliseconds per forward + backward call, and with
an Adam step, for N = 128. With --products it times the mlp model's largest matrix
products alone, in NumPy and in PyTorch.
"""

import argparse
import pathlib
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
import mse2c  # noqa: E402


def dense(p, net, h, n_layers, relu_last=False):
    for i in range(n_layers):
        h = h @ p[f"{net}.{i}.W"] + p[f"{net}.{i}.b"]
        if i < n_layers - 1 or relu_last:
            h = torch.relu(h)
    return h


def decode(p, cfg, z):
    if cfg.decoder == "mlp":
        return dense(p, "dec", z, len(cfg.decoder_hidden) + 1)
    n = len(cfg.deconv_channels)
    side = int(round(cfg.x_dim ** 0.5)) // 2 ** n
    h = dense(p, "dec", z, 1, relu_last=True).reshape(z.shape[0], cfg.deconv_channels[0],
                                                       side, side)
    for i in range(n):
        h = F.conv_transpose2d(h, p[f"dec.deconv{i}.W"], p[f"dec.deconv{i}.b"],
                               stride=2, padding=1)
        if i < n - 1:
            h = torch.relu(h)
    return h.reshape(z.shape[0], -1)


def gersh(X, eps):
    diag = torch.diagonal(X, dim1=-2, dim2=-1)
    rows = diag + X.abs().sum(-1) - diag.abs() + eps
    return torch.clamp(rows, min=0).sum(-1)


def total_loss(p, cfg, x, u, eps, w):
    N, K, Z, U, D = x.shape[0], cfg.K, cfg.z_dim, cfg.u_dim, cfg.x_dim
    out = dense(p, "enc", x.reshape(N * (K + 1), D), len(cfg.encoder_hidden) + 1)
    mu, logvar = out[:, :Z].reshape(N, K + 1, Z), out[:, Z:].reshape(N, K + 1, Z)
    var0 = torch.exp(logvar[:, 0])
    z = mu[:, 0] + torch.sqrt(var0) * eps
    h = dense(p, "trans", z, len(cfg.transition_hidden), relu_last=True)
    A = (h @ p["trans.A.W"] + p["trans.A.b"]).reshape(N, Z, Z)
    B = (h @ p["trans.B.W"] + p["trans.B.b"]).reshape(N, Z, U)
    o = h @ p["trans.o.W"] + p["trans.o.b"]
    eye = torch.eye(Z, dtype=x.dtype)
    mean, Sigma, sample = mu[:, 0], torch.diag_embed(var0), z
    samples, kl_cons = [z], 0
    for j in range(K):
        drive = torch.einsum("nzu,nu->nz", B, u[:, j]) + o
        mean = torch.einsum("nab,nb->na", A, mean) + drive
        Sigma = A @ Sigma @ A.transpose(1, 2) + cfg.sigma_w ** 2 * eye
        sample = torch.einsum("nab,nb->na", A, sample) + drive + cfg.sigma_w * w[:, j]
        samples.append(sample)
        m0, lv0 = mu[:, j + 1], logvar[:, j + 1]
        d = mean - m0
        kl_cons = kl_cons + 0.5 * (
            (torch.diagonal(Sigma, dim1=1, dim2=2) / lv0.exp()).sum(-1)
            + (d * d / lv0.exp()).sum(-1) - Z + lv0.sum(-1) - torch.logdet(Sigma))
    logits = decode(p, cfg, torch.stack(samples, 1).reshape(N * (K + 1), Z))
    bce = F.binary_cross_entropy_with_logits(logits, x.reshape(N * (K + 1), D),
                                             reduction="none").sum(-1).reshape(N, K + 1)
    kl_prior = 0.5 * (var0 + mu[:, 0] ** 2 - 1 - logvar[:, 0]).sum(-1)
    stab = gersh(A, cfg.gersh_eps) + gersh(B, cfg.gersh_eps)
    return (bce.sum(1) + kl_prior + cfg.lambda_consistency * kl_cons
            + cfg.lambda_stability * stab).mean()


def best_ms(f, repeats):
    f()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        f()
        times.append(time.perf_counter() - start)
    return min(times) * 1e3


def products(N, K, repeats):
    """The mlp model's five largest matrix products (encoder input layer, decoder output
    layer, forward and backward), timed alone in NumPy and in PyTorch."""
    M, D, E, H = N * (K + 1), 1600, 150, 200
    rng = np.random.default_rng(0)
    shapes = {"x W (encoder)": ((M, D), (D, E)), "x^T dy (encoder dW)": ((D, M), (M, E)),
              "h W (decoder)": ((M, H), (H, D)), "dy W^T (decoder dx)": ((M, D), (D, H)),
              "h^T dy (decoder dW)": ((H, M), (M, D))}
    print(f"matrix products, M={M}, float32, best of {repeats} calls")
    print(f"{'product':>22} {'NumPy ms':>9} {'PyTorch ms':>11}")
    totals = [0.0, 0.0]
    for name, (a_shape, b_shape) in shapes.items():
        a, b = (rng.standard_normal(s).astype(np.float32) for s in (a_shape, b_shape))
        ta, tb = torch.tensor(a), torch.tensor(b)
        ms = [best_ms(lambda: a @ b, repeats), best_ms(lambda: ta @ tb, repeats)]
        totals = [t + m for t, m in zip(totals, ms)]
        print(f"{name:>22} {ms[0]:9.2f} {ms[1]:11.2f}")
    print(f"{'total':>22} {totals[0]:9.2f} {totals[1]:11.2f}")


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--N", type=int, default=128)
    parser.add_argument("--K", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--products", action="store_true",
                        help="time the mlp model's largest matrix products alone instead")
    args = parser.parse_args()
    if args.products:
        products(args.N, args.K, args.repeats)
        return
    rng = np.random.default_rng(0)
    print(f"eager PyTorch {torch.__version__}, {torch.get_num_threads()} threads, "
          f"N={args.N}, K={args.K}, float32, best of {args.repeats} calls")
    print(f"{'decoder':>8} {'fwd+bwd ms':>11} {'+Adam ms':>9} {'loss rel. diff':>15} "
          f"{'max grad rel. diff':>19}   (differences: against mse2c.loss_and_grads)")
    for decoder in mse2c.DECODERS:
        cfg = mse2c.Config(K=args.K, decoder=decoder)
        params = mse2c.init_params(cfg, rng)
        x = (rng.random((args.N, args.K + 1, cfg.x_dim)) < 0.05).astype(np.float32)
        u = rng.uniform(-1, 1, (args.N, args.K, cfg.u_dim)).astype(np.float32)
        noise = mse2c.sample_noise(cfg, args.N, rng)
        loss, grads, _ = mse2c.loss_and_grads(params, cfg, x, u, noise)

        p = {k: torch.tensor(v, requires_grad=True) for k, v in params.items()}
        tx, tu = torch.tensor(x), torch.tensor(u)
        te, tw = torch.tensor(noise["eps"]), torch.tensor(noise["w"])
        torch_loss = total_loss(p, cfg, tx, tu, te, tw)
        torch_loss.backward()
        loss_diff = abs(float(torch_loss.detach()) - loss) / abs(loss)
        diff = max(float((p[k].grad - torch.tensor(grads[k])).abs().max()
                         / torch.tensor(grads[k]).abs().max().clamp(min=1e-30)) for k in p)

        def step(optimiser=None):
            for t in p.values():
                t.grad = None
            total_loss(p, cfg, tx, tu, te, tw).backward()
            if optimiser is not None:
                optimiser.step()

        adam = torch.optim.Adam(list(p.values()), lr=1e-4)
        timings = []
        for optimiser in (None, adam):
            step(optimiser)
            times = []
            for _ in range(args.repeats):
                start = time.perf_counter()
                step(optimiser)
                times.append(time.perf_counter() - start)
            timings.append(min(times) * 1e3)
        print(f"{decoder:>8} {timings[0]:11.1f} {timings[1]:9.1f} {loss_diff:15.2e} {diff:19.2e}")


if __name__ == "__main__":
    main()
