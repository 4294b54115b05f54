"""Candidates for the cpu backend on several cores, against the serial loop (control steps/s): a thread
pool over slices (the GIL serialises the Python half of a dm_control step), worker processes
(jax_env.cpu_pool), and a ceiling for mujoco.rollout doing the physics substeps (its pool time plus the
serial non-physics Python time of B dm_control steps; not a bit-identical implementation).

    python bench/cpu_candidates.py 40    # steps per measurement
"""
import time, sys, json, numpy as np
from concurrent.futures import ThreadPoolExecutor
sys.path.insert(0, __import__("os").path.join(__import__("os").path.dirname(__file__), ".."))
from jax_env.batch import _DmControl, DM_CONTROL_NAMES

class Threaded:
    def __init__(self, task, seeds, ep, workers):
        sl = np.array_split(np.arange(len(seeds)), workers)
        self.bounds = [(int(a[0]), int(a[-1]) + 1) for a in sl]
        self.parts = [_DmControl(task, list(seeds[lo:hi]), ep, 1) for lo, hi in self.bounds]
        self.ex = ThreadPoolExecutor(workers)
    def reset(self): return np.concatenate([p.reset() for p in self.parts])
    def step(self, a):
        outs = list(self.ex.map(lambda ib: self.parts[ib[0]].step(a[ib[1][0]:ib[1][1]]), enumerate(self.bounds)))
        return tuple(np.concatenate(c) for c in zip(*outs))

def rate(env, B, act_dim, steps):
    rng = np.random.default_rng(0)
    acts = rng.uniform(-1, 1, size=(4, B, act_dim)).astype(np.float32)
    env.reset(); env.step(acts[0]); env.step(acts[1])
    t0 = time.perf_counter()
    for i in range(steps): env.step(acts[i % 4])
    return B * steps / (time.perf_counter() - t0)

def rollout_ceiling(task, B, workers, steps):
    # physics substeps of B envs through mujoco.rollout's pool, plus the non-physics Python time of B dm_control steps (serial)
    import mujoco
    from mujoco import rollout
    from dm_control import suite
    dom, name = DM_CONTROL_NAMES[task]
    e = suite.load(dom, name, task_kwargs={"random": 0}); e.reset()
    m = e.physics.model._model; nsub = e._n_sub_steps
    a = np.zeros(e.action_spec().shape)
    t0 = time.perf_counter()
    for _ in range(200): e.step(a)
    envstep = (time.perf_counter() - t0) / 200
    t0 = time.perf_counter()
    for _ in range(200): e.physics.step(nsub)
    phys = (time.perf_counter() - t0) / 200
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    st = np.zeros((B, mujoco.mj_stateSize(m, spec)))
    d = mujoco.MjData(m); mujoco.mj_getState(m, d, st[0], spec); st[:] = st[0]
    ctrl = np.zeros((B, nsub, m.nu))
    r = rollout.Rollout(nthread=workers)
    datas = [mujoco.MjData(m) for _ in range(workers)]
    r.rollout([m]*B, datas, st, ctrl, nstep=nsub)
    t0 = time.perf_counter()
    for _ in range(steps): r.rollout([m]*B, datas, st, ctrl, nstep=nsub)
    roll = (time.perf_counter() - t0) / steps
    per = roll + B * (envstep - phys)
    return B / per, dict(envstep_us=envstep*1e6, physics_us=phys*1e6, rollout_ms=roll*1e3)

if __name__ == "__main__":
    from jax_env.cpu_pool import CpuPool, resolve_workers
    W = resolve_workers(0, 10**6)
    steps = int(sys.argv[1]) if len(sys.argv) > 1 else 30
    for task in ["walker_walk", "cheetah_run"]:
        for B in [15, 64, 256]:
            seeds = list(range(B)); ep = 1000
            ser = _DmControl(task, seeds, ep, 1); ad = ser.dims()[1]
            row = dict(task=task, B=B, workers=W, serial=rate(ser, B, ad, steps))
            th = Threaded(task, seeds, ep, W); row["threads"] = rate(th, B, ad, steps); th.ex.shutdown()
            pp = CpuPool(task, seeds, ep, W); row["processes"] = rate(pp, B, ad, steps); pp.close()
            row["rollout_ceiling"], row["rollout_detail"] = rollout_ceiling(task, B, W, steps)
            print(json.dumps({k: (round(v) if isinstance(v, float) else v) for k, v in row.items()}), flush=True)
