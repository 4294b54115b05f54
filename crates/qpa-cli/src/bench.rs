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
use qpa_learn::nets::to_vec;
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

    // Peak: one large square matmul.
    let n = spec.matmul;
    let plain = Device::from(device.clone());
    let a: Tensor<2> = Tensor::from_data(TensorData::new(random(n * n, 1), [n, n]), &plain);
    let b: Tensor<2> = Tensor::from_data(TensorData::new(random(n * n, 2), [n, n]), &plain);
    let t = time(spec.iters.min(10), || {
        let c = a.clone().matmul(b.clone());
        let _ = to_vec(c.slice([0..1, 0..1]));
    });
    let peak = 2.0 * (n as f64).powi(3) / t / 1e12;
    writeln!(md, "fp32 matmul {n}x{n}: {:.3} ms, **{peak:.2} TFLOP/s** (the peak below)\n", t * 1e3)?;
    eprintln!("matmul peak {peak:.1} TFLOP/s");
    save(out, &md)?;

    // SAC updates.
    writeln!(md, "| workload | R | ms per call | run-updates/s | achieved TFLOP/s | % of peak |")?;
    writeln!(md, "|---|---:|---:|---:|---:|---:|")?;
    let cfg = SacConfig { hidden_dim: spec.hidden, batch_size: spec.batch, ..Default::default() };
    let flops = sac_update_flops(spec.obs, spec.act, spec.hidden, cfg.hidden_layers, spec.batch);
    for &r in &spec.runs {
        let seeds: Vec<u64> = (0..r as u64).collect();
        let mut sac = Sac::new(&cfg, spec.obs, spec.act, &seeds, &device);
        let (bt, o, a) = (spec.batch, spec.obs, spec.act);
        let batch = Batch {
            runs: r,
            batch: bt,
            obs: random(r * bt * o, 3),
            act: random(r * bt * a, 4),
            reward: random(r * bt, 5),
            next_obs: random(r * bt * o, 6),
            not_done: vec![1.0; r * bt],
        };
        let mut rng = stream(7, Stream::Act, 0);
        let noise: Vec<f32> = (0..r * bt * a).map(|_| StandardNormal.sample(&mut rng)).collect();
        let t = time(spec.iters, || {
            let m = sac.update(&batch, noise.clone(), noise.clone());
            let _ = to_vec(m.critic_loss);
        });
        let tflops = flops * r as f64 / t / 1e12;
        writeln!(
            md,
            "| SAC update (obs {o}, act {a}, {}x2, batch {bt}) | {r} | {:.2} | {:.0} | {tflops:.3} | {:.1}% |",
            spec.hidden,
            t * 1e3,
            r as f64 / t,
            100.0 * tflops / peak
        )?;
        eprintln!("sac R={r}: {:.2} ms", t * 1e3);
        save(out, &md)?;
    }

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
        let t0 = Instant::now();
        model.train(&data, &train_spec, &mut rngs);
        let t = t0.elapsed().as_secs_f64() / k as f64;
        writeln!(md, "| reward minibatch (128 pairs x 50 steps, 20 snippets, 3x256) | {r} | {:.2} | {:.0} | | |", t * 1e3, r as f64 / t)?;

        let rows = random(spec.relabel.min(2_000_000) * d, 9);
        let refs: Vec<&[f32]> = (0..r).map(|_| rows.as_slice()).collect();
        let t0 = Instant::now();
        let relabelled = model.predict(&refs)[0].len();
        let t = t0.elapsed().as_secs_f64();
        writeln!(md, "| relabel {relabelled} transitions per run | {r} | {:.1} | {:.2} M transitions/s | | |", t * 1e3, (r * relabelled) as f64 / t / 1e6)?;
        eprintln!("reward R={r} done");
        save(out, &md)?;
    }
    println!("{md}");
    save(out, &md)
}

/// Write the table so far: a bench cut short keeps the rows it measured.
fn save(out: Option<&Path>, md: &str) -> Result<()> {
    if let Some(p) = out {
        std::fs::write(p, md).with_context(|| format!("cannot write {}", p.display()))?;
    }
    Ok(())
}
