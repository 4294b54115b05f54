//! `qpa bench`: fixed workloads timed on one device, each beside a baseline measured in the same process:
//! the device's fp32 matmul peak (what "achieved TFLOP/s" is a fraction of), batched SAC updates at the
//! paper's sizes for several run counts, a reward-model minibatch and a whole-buffer relabel. Every timed
//! iteration reads a result back, so the clock stops after the device finished.

use std::fmt::Write as _;
use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result};
use burn::tensor::{Device, Tensor, TensorData};
use rand::Rng as _;
use rand_distr::{Distribution, StandardNormal};

use qpa_core::config::{RewardConfig, RewardSchedule, SacConfig};
use qpa_core::preference::PreferenceBuffer;
use qpa_core::replay::Batch;
use qpa_core::rng::{Stream, stream};
use qpa_learn::device::{DeviceChoice, describe, select};
use qpa_learn::nets::{MatmulPrecision, set_matmul_precision, to_vec};
use qpa_learn::reward::{RewardModel, RunData, TrainSpec, WindowSpec};
use qpa_learn::sac::Sac;

/// What to time.
#[derive(Debug, Clone)]
pub struct BenchSpec {
    pub runs: Vec<usize>,
    pub obs: usize,
    pub act: usize,
    pub hidden: usize,
    pub batch: usize,
    pub iters: usize,
    pub relabel: usize,
    pub matmul: usize,
    /// Matmul operand precisions to time the peak and the SAC rows at.
    pub precisions: Vec<MatmulPrecision>,
    /// Also compare a few hundred updates on this device with the CPU backend from the same start.
    pub check_cpu: usize,
    /// Skip the reward-model and relabel rows.
    pub no_reward: bool,
}

/// Matmul FLOPs of one SAC update of one run (forward 2·in·out per row per layer, backward twice that).
pub fn sac_update_flops(obs: usize, act: usize, hidden: usize, layers: usize, batch: usize) -> f64 {
    let mlp = |i: usize, o: usize| {
        let mut dims = vec![i];
        dims.extend(std::iter::repeat_n(hidden, layers));
        dims.push(o);
        dims.windows(2).map(|w| 2.0 * (w[0] * w[1]) as f64).sum::<f64>() * batch as f64
    };
    let (actor, q) = (mlp(obs, 2 * act), mlp(obs + act, 1));
    // critic step: actor fwd on s', 2 target Q fwd, 2 Q fwd + bwd; actor step: actor fwd + bwd, 2 Q fwd + bwd
    let critic_step = actor + 2.0 * q + 2.0 * 3.0 * q;
    let actor_step = 3.0 * actor + 2.0 * 3.0 * q;
    critic_step + actor_step
}

fn time<F: FnMut()>(iters: usize, mut f: F) -> f64 {
    f();
    f();
    let t0 = Instant::now();
    for _ in 0..iters {
        f();
    }
    t0.elapsed().as_secs_f64() / iters as f64
}

fn random(n: usize, seed: u64) -> Vec<f32> {
    let mut rng = stream(seed, Stream::Replay, 0);
    (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect()
}

/// Run the workloads and write the table.
pub fn run(choice: DeviceChoice, spec: &BenchSpec, out: Option<&Path>) -> Result<()> {
    let device = select(choice, false)?;
    let name = describe(&device);
    let mut md = String::new();
    let argv: Vec<String> = std::env::args().collect();
    writeln!(md, "# qpa bench on {name}\n\nCommand: `{}`\n", argv.join(" "))?;

    // Peak: one large square matmul, per operand precision.
    let n = spec.matmul;
    let plain = Device::from(device.clone());
    let a: Tensor<2> = Tensor::from_data(TensorData::new(random(n * n, 1), [n, n]), &plain);
    let b: Tensor<2> = Tensor::from_data(TensorData::new(random(n * n, 2), [n, n]), &plain);
    let mut peak = f64::NAN;
    for &p in &spec.precisions {
        set_matmul_precision(p);
        let (a, b) = (a.clone(), b.clone());
        let t = time(spec.iters.min(10), || {
            let c = qpa_learn::nets::matmul(a.clone(), b.clone());
            let _ = to_vec(c.slice([0..1, 0..1]));
        });
        let tf = 2.0 * (n as f64).powi(3) / t / 1e12;
        if p == MatmulPrecision::F32 || peak.is_nan() {
            peak = tf;
        }
        writeln!(md, "{} matmul {n}x{n} (f32 in, {} operands, f32 out): {:.3} ms, **{tf:.2} TFLOP/s**\n", p.name(), p.name(), t * 1e3)?;
        eprintln!("matmul peak {} {tf:.1} TFLOP/s", p.name());
        save(out, &md)?;
    }
    writeln!(md, "% of peak below is against the first f32 row (or the first precision timed).\n")?;

    // SAC updates.
    writeln!(md, "| workload | matmul | R | ms per call | run-updates/s | achieved TFLOP/s | % of peak |")?;
    writeln!(md, "|---|---|---:|---:|---:|---:|---:|")?;
    for &p in &spec.precisions {
        set_matmul_precision(p);
        let mut shapes: Vec<(usize, usize, usize)> = spec.runs.iter().map(|&r| (r, spec.hidden, spec.batch)).collect();
        if p == spec.precisions[0] && (spec.hidden > 64 || spec.batch > 64) {
            // The op-overhead floor: tiny networks and batches, where arithmetic is negligible.
            for &r in [1, *spec.runs.iter().max().unwrap_or(&1)].iter() {
                shapes.push((r, 64, 64));
            }
        }
        for (r, hidden, bt) in shapes {
            let t = time_sac(spec, r, hidden, bt, &device);
            let flops = sac_update_flops(spec.obs, spec.act, hidden, 2, bt);
            let tflops = flops * r as f64 / t / 1e12;
            writeln!(
                md,
                "| SAC update (obs {}, act {}, {hidden}x2, batch {bt}) | {} | {r} | {:.2} | {:.0} | {tflops:.3} | {:.1}% |",
                spec.obs,
                spec.act,
                p.name(),
                t * 1e3,
                r as f64 / t,
                100.0 * tflops / peak
            )?;
            eprintln!("sac {} R={r} hidden={hidden} batch={bt}: {:.2} ms", p.name(), t * 1e3);
            save(out, &md)?;
        }
    }
    set_matmul_precision(spec.precisions.first().copied().unwrap_or(MatmulPrecision::F32));
    if spec.check_cpu > 0 {
        writeln!(md)?;
        check_against_cpu(&device, spec.check_cpu, &mut md)?;
        save(out, &md)?;
    }
    if spec.no_reward {
        println!("{md}");
        return save(out, &md);
    }
    writeln!(md, "\n| workload | R | ms per call | per second |")?;
    writeln!(md, "|---|---:|---:|---:|")?;

    // Reward model: one minibatch (128 pairs of 50 steps, QPA's 20 snippets) and a whole-buffer relabel.
    let d = spec.obs + spec.act;
    for &r in spec.runs.iter().filter(|&&r| r <= 15) {
        let seeds: Vec<u64> = (0..r as u64).collect();
        let mut model = RewardModel::new(&RewardConfig { ensemble: 1, ..Default::default() }, d, &seeds, &device);
        let mut prefs = PreferenceBuffer::new(50, d);
        for i in 0..128 {
            prefs.push(&random(50 * d, 100 + i), &random(50 * d, 300 + i), (i % 2) as f32);
        }
        let data: Vec<RunData> = (0..r).map(|_| RunData { prefs: &prefs, labeled: 128, unlabeled: None, train: true }).collect();
        // ceil(update · 128 / 128) = `update` minibatches; never stops early
        let k = spec.iters as u64;
        let train_spec = TrainSpec {
            schedule: RewardSchedule::Iterations,
            update: k,
            batch_size: 128,
            early_stop: 1.01,
            windows: WindowSpec { rounds: 20, min_len: 35, max_len: 45 },
            semi: None,
        };
        let mut rngs: Vec<_> = seeds.iter().map(|&s| stream(s, Stream::Feedback, 0)).collect();
        eprintln!("reward R={r}: warm-up");
        model.train(&data, &TrainSpec { update: 2, ..train_spec.clone() }, &mut rngs);
        let t0 = Instant::now();
        model.train(&data, &train_spec, &mut rngs);
        eprintln!("reward R={r}: {k} minibatches timed");
        let t = t0.elapsed().as_secs_f64() / k as f64;
        writeln!(md, "| reward minibatch (128 pairs x 50 steps, 20 snippets, 3x256) | {r} | {:.2} | {:.0} run-minibatches |", t * 1e3, r as f64 / t)?;
        save(out, &md)?;

        eprintln!("relabel R={r}");
        let rows = random(spec.relabel.min(2_000_000) * d, 9);
        let refs: Vec<&[f32]> = (0..r).map(|_| rows.as_slice()).collect();
        let t0 = Instant::now();
        let relabelled = model.predict(&refs)[0].len();
        let t = t0.elapsed().as_secs_f64();
        writeln!(md, "| relabel {relabelled} transitions per run | {r} | {:.1} | {:.2} M transitions |", t * 1e3, (r * relabelled) as f64 / t / 1e6)?;
        eprintln!("reward R={r} done");
        save(out, &md)?;
    }
    println!("{md}");
    save(out, &md)
}

/// Seconds per batched SAC update of `r` runs at the given sizes (random batch, fixed noise).
fn time_sac(spec: &BenchSpec, r: usize, hidden: usize, bt: usize, device: &Device) -> f64 {
    let cfg = SacConfig { hidden_dim: hidden, batch_size: bt, ..Default::default() };
    let seeds: Vec<u64> = (0..r as u64).collect();
    let mut sac = Sac::new(&cfg, spec.obs, spec.act, &seeds, device);
    let batch = random_batch(r, bt, spec.obs, spec.act, 3);
    let mut rng = stream(7, Stream::Act, 0);
    let noise: Vec<f32> = (0..r * bt * spec.act).map(|_| StandardNormal.sample(&mut rng)).collect();
    time(spec.iters, || {
        let m = sac.update(&batch, noise.clone(), noise.clone());
        let _ = to_vec(m.critic_loss);
    })
}

fn random_batch(r: usize, bt: usize, o: usize, a: usize, seed: u64) -> Batch {
    Batch {
        runs: r,
        batch: bt,
        obs: random(r * bt * o, seed),
        act: random(r * bt * a, seed + 1),
        reward: random(r * bt, seed + 2),
        next_obs: random(r * bt * o, seed + 3),
        not_done: vec![1.0; r * bt],
    }
}

/// `max |a − b| / max |b|`: the error of `a` relative to the reference `b`'s scale.
pub fn rel_err(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    let scale = b.iter().fold(0f64, |m, x| m.max(x.abs() as f64)).max(f64::MIN_POSITIVE);
    a.iter().zip(b).fold(0f64, |m, (x, y)| m.max((*x as f64 - *y as f64).abs())) / scale
}

/// Every parameter of a module, flattened and concatenated, on the host.
fn params_host<M: burn::module::Module>(m: &M) -> Vec<f32> {
    struct All(Vec<f32>);
    impl burn::module::ModuleVisitor for All {
        fn visit_float<const D: usize>(&mut self, p: &burn::module::Param<Tensor<D>>) {
            self.0.extend(to_vec(p.val()));
        }
    }
    let mut all = All(Vec::new());
    m.visit(&mut all);
    all.0
}

/// Same start, same minibatches, same noise on `device` and on the CPU backend: the largest relative
/// difference of the per-update losses, and of the parameters after the last update. SAC at obs 24, act 6,
/// 256x2, batch 256, R = 3; the reward model (3 members, 3x256) over as many minibatches.
pub fn check_against_cpu(device: &Device, updates: usize, md: &mut String) -> Result<()> {
    let cpu = Device::flex().autodiff();
    let (r, bt, o, a) = (3usize, 256usize, 24usize, 6usize);
    let cfg = SacConfig { hidden_dim: 256, batch_size: bt, ..Default::default() };
    let seeds: Vec<u64> = (0..r as u64).collect();
    let mut gpu_sac = Sac::new(&cfg, o, a, &seeds, device);
    let mut cpu_sac = Sac::new(&cfg, o, a, &seeds, &cpu);
    let mut rng = stream(11, Stream::Act, 0);
    let (mut loss_err, mut first_over) = (0f64, None);
    for u in 0..updates {
        let batch = random_batch(r, bt, o, a, 100 + 4 * u as u64);
        let n1: Vec<f32> = (0..r * bt * a).map(|_| StandardNormal.sample(&mut rng)).collect();
        let n2: Vec<f32> = (0..r * bt * a).map(|_| StandardNormal.sample(&mut rng)).collect();
        let g = gpu_sac.update(&batch, n1.clone(), n2.clone()).to_host();
        let c = cpu_sac.update(&batch, n1, n2).to_host();
        let e = rel_err(&g.critic_loss, &c.critic_loss).max(rel_err(&g.actor_loss, &c.actor_loss));
        if e >= 1e-4 && first_over.is_none() {
            first_over = Some(u);
        }
        loss_err = loss_err.max(e);
    }
    let p_err = rel_err(&params_host(&gpu_sac.actor), &params_host(&cpu_sac.actor))
        .max(rel_err(&params_host(&gpu_sac.critic), &params_host(&cpu_sac.critic)));
    writeln!(md, "Device vs CPU backend, same start and batches ({updates} SAC updates, R = {r}, 256x2, batch {bt}):")?;
    writeln!(
        md,
        "- SAC: max relative error of per-update losses **{loss_err:.2e}** (first update at ≥ 1e-4: {}), of the final parameters **{p_err:.2e}**",
        first_over.map_or("none".to_string(), |u| u.to_string())
    )?;

    let d = o + a;
    let rcfg = RewardConfig { ensemble: 3, ..Default::default() };
    let mut gpu_rm = RewardModel::new(&rcfg, d, &seeds, device);
    let mut cpu_rm = RewardModel::new(&rcfg, d, &seeds, &cpu);
    let mut prefs = PreferenceBuffer::new(50, d);
    for i in 0..256 {
        prefs.push(&random(50 * d, 1000 + i), &random(50 * d, 3000 + i), (i % 2) as f32);
    }
    let data: Vec<RunData> = (0..r).map(|_| RunData { prefs: &prefs, labeled: 256, unlabeled: None, train: true }).collect();
    let spec = TrainSpec {
        schedule: RewardSchedule::Iterations,
        update: updates as u64 / 2,
        batch_size: 128,
        early_stop: 1.01,
        windows: WindowSpec { rounds: 1, min_len: 50, max_len: 50 },
        semi: None,
    };
    let mut rg: Vec<_> = seeds.iter().map(|&s| stream(s, Stream::Feedback, 0)).collect();
    let mut rc = rg.clone();
    let sg = gpu_rm.train(&data, &spec, &mut rg);
    let sc = cpu_rm.train(&data, &spec, &mut rc);
    let rows = random(10_000 * d, 77);
    let refs: Vec<&[f32]> = (0..r).map(|_| rows.as_slice()).collect();
    let (pg, pc) = (gpu_rm.predict(&refs), cpu_rm.predict(&refs));
    let pred_err = pg.iter().zip(&pc).map(|(x, y)| rel_err(x, y)).fold(0f64, f64::max);
    writeln!(
        md,
        "- reward model ({} minibatches per run, ensemble 3): max relative error of predicted rewards on 10k rows **{pred_err:.2e}**; final losses {:?} vs {:?}",
        updates / 2,
        sg.loss,
        sc.loss
    )?;
    eprintln!("check vs cpu: sac loss {loss_err:.2e} params {p_err:.2e}; reward {pred_err:.2e}");
    Ok(())
}

/// Write the table so far: a bench cut short keeps the rows it measured.
fn save(out: Option<&Path>, md: &str) -> Result<()> {
    if let Some(p) = out {
        std::fs::write(p, md).with_context(|| format!("cannot write {}", p.display()))?;
    }
    Ok(())
}
