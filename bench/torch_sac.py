"""PyTorch baselines for `qpa bench`: the SAC update at the paper's sizes as the reference runs it (one
process per run, nn.Linear, eager) and batched over runs (bmm over a leading run dimension), fp32 and TF32.

    python bench/torch_sac.py --runs 1 5 15 45 --procs 1 5 15 --out torch.json

Same update as qpa's: critic step (target from a squashed-Gaussian actor on s' and twin target critics),
actor + temperature step on the updated critic, Polyak averaging every second update. Each timed iteration
synchronises the device.
"""

import argparse
import json
import math
import multiprocessing as mp
import time

import torch
import torch.nn.functional as F


def mlp_params(r, dims, device):
    ps = []
    for i, o in zip(dims[:-1], dims[1:]):
        w = torch.empty(r, i, o, device=device)
        for k in range(r):
            torch.nn.init.orthogonal_(w[k].T)
        ps += [w.requires_grad_(), torch.zeros(r, 1, o, device=device, requires_grad=True)]
    return ps


def mlp(ps, x):
    for j in range(0, len(ps), 2):
        x = torch.baddbmm(ps[j + 1], x, ps[j])
        if j + 2 < len(ps):
            x = F.relu(x)
    return x


class BatchedSac:
    def __init__(self, r, obs, act, hidden, device):
        self.r, self.act = r, act
        self.actor = mlp_params(r, [obs, hidden, hidden, 2 * act], device)
        self.q1 = mlp_params(r, [obs + act, hidden, hidden, 1], device)
        self.q2 = mlp_params(r, [obs + act, hidden, hidden, 1], device)
        self.t1 = [p.detach().clone() for p in self.q1]
        self.t2 = [p.detach().clone() for p in self.q2]
        self.log_alpha = torch.full((r, 1, 1), math.log(0.1), device=device, requires_grad=True)
        self.opt_a = torch.optim.Adam(self.actor, lr=5e-4)
        self.opt_c = torch.optim.Adam(self.q1 + self.q2, lr=5e-4)
        self.opt_t = torch.optim.Adam([self.log_alpha], lr=1e-4)
        self.n = 0

    def sample(self, o, eps):
        out = mlp(self.actor, o)
        mu, ls = out[..., : self.act], torch.tanh(out[..., self.act :])
        ls = -5 + 3.5 * (ls + 1)
        u = mu + ls.exp() * eps
        logp = (-0.5 * eps**2 - ls - 0.5 * math.log(2 * math.pi) - 2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1, keepdim=True)
        return torch.tanh(u), logp

    def update(self, o, a, rew, o2, eps1, eps2):
        alpha = self.log_alpha.exp().detach()
        with torch.no_grad():
            a2, lp2 = self.sample(o2, eps1)
            x2 = torch.cat([o2, a2], -1)
            y = rew + 0.99 * (torch.min(mlp(self.t1, x2), mlp(self.t2, x2)) - alpha * lp2)
        x = torch.cat([o, a], -1)
        lc = ((mlp(self.q1, x) - y) ** 2).mean((1, 2)).sum() + ((mlp(self.q2, x) - y) ** 2).mean((1, 2)).sum()
        self.opt_c.zero_grad(set_to_none=True)
        lc.backward()
        self.opt_c.step()
        pi, lp = self.sample(o, eps2)
        xp = torch.cat([o, pi], -1)
        la = (alpha * lp - torch.min(mlp(self.q1, xp), mlp(self.q2, xp))).mean((1, 2)).sum()
        lt = (self.log_alpha.exp() * (-lp.detach() + self.act)).mean((1, 2)).sum()
        self.opt_a.zero_grad(set_to_none=True)
        self.opt_t.zero_grad(set_to_none=True)
        (la + lt).backward()
        self.opt_a.step()
        self.opt_t.step()
        if self.n % 2 == 0:
            with torch.no_grad():
                for t, s in zip(self.t1 + self.t2, self.q1 + self.q2):
                    t.mul_(0.995).add_(s.detach(), alpha=0.005)
        self.n += 1
        return lc


def timed(r, iters, obs, act, hidden, batch, device="cuda", bf16=False, pipelined=False):
    """Seconds per update: each update's loss read back before the next (`.item()`), or with `pipelined`
    the updates queued back to back and the device waited for once at the end."""
    if bf16:  # bf16 operands for matmuls (autocast), fp32 parameters and optimizer: qpa's `bf16` rows
        with torch.autocast("cuda", dtype=torch.bfloat16):
            return timed(r, iters, obs, act, hidden, batch, device, pipelined=pipelined)
    sac = BatchedSac(r, obs, act, hidden, device)
    g = lambda *s: torch.randn(*s, device=device)
    data = (g(r, batch, obs), torch.tanh(g(r, batch, act)), g(r, batch, 1), g(r, batch, obs), g(r, batch, act), g(r, batch, act))
    for _ in range(3):
        sac.update(*data)
    torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(iters):
        loss = sac.update(*data)
        if not pipelined:
            loss.item()
    if pipelined:
        loss.item()
    return (time.perf_counter() - t0) / iters


def _proc(args, q):
    torch.backends.cuda.matmul.allow_tf32 = args["tf32"]
    q.put(timed(1, args["iters"], args["obs"], args["act"], args["hidden"], args["batch"]))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", nargs="+", type=int, default=[1, 5, 15, 45])
    ap.add_argument("--procs", nargs="+", type=int, default=[1, 5, 15])
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--obs", type=int, default=24)
    ap.add_argument("--act", type=int, default=6)
    ap.add_argument("--hidden", type=int, default=1024)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--pipelined", action="store_true", help="also each batched row with its updates queued back to back")
    ap.add_argument("--out")
    a = ap.parse_args()
    rows = []
    name = torch.cuda.get_device_name()
    for tf32, bf16 in ((False, False), (True, False), (False, True)):
        torch.backends.cuda.matmul.allow_tf32 = tf32
        for r in a.runs:
            t = timed(r, a.iters, a.obs, a.act, a.hidden, a.batch, bf16=bf16)
            rows.append(dict(kind="batched", tf32=tf32, bf16=bf16, runs=r, ms=t * 1e3, run_updates_per_s=r / t))
            print(json.dumps(rows[-1]), flush=True)
            if a.pipelined:
                t = timed(r, a.iters, a.obs, a.act, a.hidden, a.batch, bf16=bf16, pipelined=True)
                rows.append(dict(kind="batched_pipelined", tf32=tf32, bf16=bf16, runs=r, ms=t * 1e3, run_updates_per_s=r / t))
                print(json.dumps(rows[-1]), flush=True)
    ctx = mp.get_context("spawn")
    for p in a.procs:
        q = ctx.Queue()
        args = dict(tf32=False, iters=a.iters, obs=a.obs, act=a.act, hidden=a.hidden, batch=a.batch)
        ps = [ctx.Process(target=_proc, args=(args, q)) for _ in range(p)]
        for x in ps:
            x.start()
        ts = [q.get() for _ in ps]
        for x in ps:
            x.join()
        rows.append(dict(kind="process_per_run", tf32=False, runs=p, ms=sum(ts) / p * 1e3, run_updates_per_s=sum(1 / t for t in ts)))
        print(json.dumps(rows[-1]), flush=True)
    if a.out:
        json.dump(dict(device=name, rows=rows), open(a.out, "w"), indent=1)


if __name__ == "__main__":
    main()
