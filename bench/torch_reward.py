"""PyTorch baselines for `qpa bench`'s reward-model rows, the same workloads in the reference's framework:

- one reward minibatch: 128 labelled pairs of 50-step segments, QPA's 20 snippets a pair (each pair's two
  snippets share a length in 35..45, at random offsets), a 3 x 256 leaky-ReLU network with a tanh output,
  the Bradley-Terry cross-entropy on the snippets' summed rewards, one Adam step (lr 3e-4);
- a whole-buffer relabel: r-hat of 500k transitions per run, in chunks of 16,384 rows, read back to the host.

The minibatch is timed three ways:
- `batched_per_step`: R runs batched (bmm over a leading run dimension), r-hat once for every step of the
  stored segments and each snippet's sum taken as a window of them. This is qpa's arithmetic: the same loss
  and gradients, with ~1/18 of the network work at 20 snippets of 35-45 steps.
- `batched_per_snippet`: batched, r-hat of every snippet step (the snippets copied out, zero-padded, masked).
- `reference_loop`: as the reference trains its runs, one nn.Sequential per run stepped one after another in
  one process, per snippet.
- `reference_host`: the same, with the host side the reference has and the rows above leave out (they hold
  one minibatch on the device): every step of every run draws its minibatch on the host (its labelled pairs
  by a fresh permutation, new snippets cut at random starts and lengths) and copies it to the device. qpa's
  rows do this host work too (gather, fresh windows, upload).

Every timed call synchronises the device (the relabel's read-back does).

    python bench/torch_reward.py --runs 1 5 15 --out torch_reward.json           # a CUDA GPU
    python bench/torch_reward.py --device cpu --runs 1 2 --pairs 8 --relabel 2000 --iters 2   # a quick check
"""

import argparse
import json
import time

import torch
import torch.nn.functional as F

SEG, SNIPPETS, MIN_LEN, MAX_LEN, CHUNK = 50, 20, 35, 45, 16_384


def batched_params(r, dims, device):
    ps = []
    for i, o in zip(dims[:-1], dims[1:]):
        bound = 1 / i**0.5  # nn.Linear's default initialisation, per run
        ps += [torch.empty(r, i, o, device=device).uniform_(-bound, bound).requires_grad_()]
        ps += [torch.empty(r, 1, o, device=device).uniform_(-bound, bound).requires_grad_()]
    return ps


def batched_reward(ps, x):
    """r-hat of x [R, n, dim] -> [R, n, 1]."""
    for j in range(0, len(ps), 2):
        x = torch.baddbmm(ps[j + 1], x, ps[j])
        x = F.leaky_relu(x) if j + 2 < len(ps) else torch.tanh(x)
    return x


def reference_net(dim, hidden, layers, device):
    mods, i = [], dim
    for _ in range(layers):
        mods += [torch.nn.Linear(i, hidden), torch.nn.LeakyReLU()]
        i = hidden
    return torch.nn.Sequential(*mods, torch.nn.Linear(i, 1), torch.nn.Tanh()).to(device)


def snippets(pairs, dim, gen, device):
    """One minibatch of random segments and their snippets. Returns the segments [pairs, 2, SEG, dim]; the
    snippets copied out and zero-padded, x [pairs*SNIPPETS, 2, MAX_LEN, dim] with their step mask
    [pairs*SNIPPETS, 2, MAX_LEN, 1]; the same snippets as windows of the segments, [pairs*SNIPPETS, 2, SEG]
    0/1; and the labels [pairs*SNIPPETS] (each pair's label for its snippets)."""
    seg = torch.randn(pairs, 2, SEG, dim, generator=gen)
    labels = torch.randint(0, 2, (pairs,), generator=gen)
    n = pairs * SNIPPETS
    x = torch.zeros(n, 2, MAX_LEN, dim)
    mask = torch.zeros(n, 2, MAX_LEN, 1)
    windows = torch.zeros(n, 2, SEG)
    lens = torch.randint(MIN_LEN, MAX_LEN + 1, (n,), generator=gen)
    for k in range(n):
        p, length = k // SNIPPETS, int(lens[k])
        for side in range(2):
            start = int(torch.randint(0, SEG - length + 1, (1,), generator=gen))
            x[k, side, :length] = seg[p, side, start : start + length]
            mask[k, side, :length] = 1
            windows[k, side, start : start + length] = 1
    to = lambda t: t.to(device)
    return to(seg), to(x), to(mask), to(windows), to(labels.repeat_interleave(SNIPPETS))


def bt_loss(logits, labels):
    """Bradley-Terry cross-entropy of summed snippet rewards, logits [..., n, 2] (mean over all)."""
    return F.cross_entropy(logits.reshape(-1, 2), labels.repeat(logits.numel() // (2 * labels.numel())), reduction="mean")


def snippet_logits(step_rewards, mask):
    """Per-snippet sums of r-hat over copied-out snippets: step_rewards [..., n, 2, L, 1] -> [..., n, 2]."""
    return (step_rewards * mask).sum((-2, -1))


def window_logits(segment_rewards, windows):
    """Per-snippet sums of r-hat as windows of the segments (r-hat once a stored step, qpa's arithmetic):
    segment_rewards [..., pairs, 2, SEG, 1], windows [n, 2, SEG] -> [..., n, 2]."""
    per_snippet = segment_rewards.squeeze(-1).repeat_interleave(SNIPPETS, dim=-3)  # [..., n, 2, SEG]
    return (per_snippet * windows).sum(-1)


def sync(device):
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def time_calls(fn, iters, device):
    """Warm up until a call is no longer 20 % faster than the one before (at most 8), then time `iters`."""
    last = None
    for _ in range(8):
        t0 = time.perf_counter()
        fn()
        sync(device)
        t = time.perf_counter() - t0
        if last is not None and t > 0.8 * last:
            break
        last = t
    t0 = time.perf_counter()
    for _ in range(iters):
        fn()
    sync(device)
    return (time.perf_counter() - t0) / iters


def minibatch_batched(r, dim, a, gen, device, per_step):
    """R runs batched. `per_step`: r-hat once a step of the stored segments and snippets as windows of them
    (qpa's arithmetic, ~1/18 of the network work at 20 snippets); else r-hat of every snippet step."""
    ps = batched_params(r, [dim] + [a.hidden] * a.layers + [1], device)
    opt = torch.optim.Adam(ps, lr=3e-4)
    seg, x, mask, windows, labels = snippets(a.pairs, dim, gen, device)
    src = seg if per_step else x
    xr = src.unsqueeze(0).expand(r, *src.shape).reshape(r, -1, dim)  # every run the same data: the same arithmetic

    def step():
        rew = batched_reward(ps, xr).reshape(r, *src.shape[:-1], 1)
        logits = window_logits(rew, windows) if per_step else snippet_logits(rew, mask)
        loss = bt_loss(logits, labels) * r  # the sum over runs of each run's mean, as qpa's
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return loss

    return step


def minibatch_reference(r, dim, a, gen, device, on_host=False):
    """As the reference trains: one network per run, each run's step after the other, r-hat of every
    snippet step. `on_host`: with the reference's host side, each run's step gathering its minibatch from a
    host buffer of labelled pairs and cutting fresh snippets there (vectorised, as numpy would), then copying
    it over; else one minibatch held on the device."""
    nets = [reference_net(dim, a.hidden, a.layers, device) for _ in range(r)]
    opts = [torch.optim.Adam(n.parameters(), lr=3e-4) for n in nets]
    if on_host:
        segs = torch.randn(a.pairs, 2, SEG, dim, generator=gen)  # the labelled pairs, on the host
        labels = torch.randint(0, 2, (a.pairs,), generator=gen)
        n, steps = a.pairs * SNIPPETS, torch.arange(MAX_LEN)

        def minibatch():
            order = torch.randperm(a.pairs, generator=gen)
            src = segs[order].repeat_interleave(SNIPPETS, dim=0)  # [n, 2, SEG, dim]
            lens = torch.randint(MIN_LEN, MAX_LEN + 1, (n, 1, 1), generator=gen)  # a pair's two snippets share a length
            starts = (torch.rand(n, 2, 1, generator=gen) * (SEG - lens + 1)).long()
            at = (starts + steps).clamp(max=SEG - 1)  # [n, 2, MAX_LEN]
            mask = (steps < lens).expand(n, 2, MAX_LEN).unsqueeze(-1).float()
            x = torch.gather(src, 2, at.unsqueeze(-1).expand(n, 2, MAX_LEN, dim)) * mask
            return x.to(device), mask.to(device), labels[order].repeat_interleave(SNIPPETS).to(device)
    else:
        held = snippets(a.pairs, dim, gen, device)

        def minibatch():
            _, x, mask, _, labels = held
            return x, mask, labels

    def step():
        for net, opt in zip(nets, opts):
            x, mask, y = minibatch()
            loss = bt_loss(snippet_logits(net(x), mask), y)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

    return step


def relabel_batched(r, dim, a, gen, device):
    ps = [p.detach() for p in batched_params(r, [dim] + [a.hidden] * a.layers + [1], device)]
    rows = torch.randn(a.relabel, dim, generator=gen)  # the host buffer, shared by the runs as in qpa's row

    def relabel():
        out = []
        with torch.no_grad():
            for at in range(0, a.relabel, CHUNK):
                c = rows[at : at + CHUNK].to(device)
                out.append(batched_reward(ps, c.unsqueeze(0).expand(r, *c.shape)).squeeze(-1).cpu())
        return torch.cat(out, 1)

    return relabel


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", nargs="+", type=int, default=[1, 5, 15])
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--obs", type=int, default=24)
    ap.add_argument("--act", type=int, default=6)
    ap.add_argument("--hidden", type=int, default=256)
    ap.add_argument("--layers", type=int, default=3)
    ap.add_argument("--pairs", type=int, default=128)
    ap.add_argument("--relabel", type=int, default=500_000)
    ap.add_argument("--tf32", action="store_true", help="TF32 matmuls (default: full fp32, as qpa's f32 rows)")
    ap.add_argument("--out")
    a = ap.parse_args()
    torch.backends.cuda.matmul.allow_tf32 = a.tf32
    dim = a.obs + a.act
    name = torch.cuda.get_device_name() if a.device.startswith("cuda") else "cpu"
    gen = torch.Generator().manual_seed(0)
    rows = []
    for r in a.runs:
        kinds = (
            ("batched_per_step", lambda: minibatch_batched(r, dim, a, gen, a.device, True)),
            ("batched_per_snippet", lambda: minibatch_batched(r, dim, a, gen, a.device, False)),
            ("reference_loop", lambda: minibatch_reference(r, dim, a, gen, a.device)),
            ("reference_host", lambda: minibatch_reference(r, dim, a, gen, a.device, on_host=True)),
        )
        for kind, make in kinds:
            t = time_calls(make(), a.iters, a.device)
            rows.append(dict(workload="reward_minibatch", kind=kind, runs=r, ms=t * 1e3, run_minibatches_per_s=r / t))
            print(json.dumps(rows[-1]), flush=True)
        t = time_calls(relabel_batched(r, dim, a, gen, a.device), max(1, a.iters // 5), a.device)
        rows.append(dict(workload="relabel", kind="batched", runs=r, transitions_per_run=a.relabel, ms=t * 1e3, m_transitions_per_s=r * a.relabel / t / 1e6))
        print(json.dumps(rows[-1]), flush=True)
    if a.out:
        json.dump(dict(device=name, tf32=a.tf32, pairs=a.pairs, snippets=SNIPPETS, rows=rows), open(a.out, "w"), indent=1)


if __name__ == "__main__":
    main()
