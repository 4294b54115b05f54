//! `qpa bench` (and the `qpa-bench` binary): fixed workloads timed on one device, each beside a baseline measured in the same process:
//! the device's fp32 matmul peak (what "achieved TFLOP/s" is a fraction of), batched SAC updates at the
//! paper's sizes for several run counts, a reward-model minibatch and a whole-buffer relabel. Every timed
//! iteration reads a result back, so the clock stops after the device finished.

mod args;
pub use args::BenchArgs;

use std::fmt::Write as _;
use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use burn::tensor::{Device, Tensor, TensorData};
use rand::Rng as _;
use rand_distr::{Distribution, StandardNormal};

use qpa_core::config::{RewardConfig, RewardSchedule, SacConfig};
use qpa_core::preference::PreferenceBuffer;
use qpa_core::replay::Batch;
use qpa_core::rng::{Stream, stream};
use qpa_learn::device::{DeviceChoice, describe, select};
use qpa_learn::nets::{MatmulPrecision, set_matmul_precision, to_vec};
use qpa_learn::reward::{RewardModel, RunData, TrainSpec, WindowSpec, planned_minibatches};
use qpa_learn::sac::{HostMetrics, Sac};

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
    /// Skip the SAC rows (and `micro`): the matmul peak, then the reward-model and relabel rows.
    pub no_sac: bool,
    /// Also time the SAC update's parts (matmuls in each layout, one layer and one Q-network forward and
    /// backward, the critic step alone) at the largest R, to see where an update's time goes.
    pub micro: bool,
    /// Each SAC row also pipelined: updates queued back to back, one read-back at the end.
    pub pipelined: bool,
    /// Also list the kernels of one SAC update at the largest R (paper sizes and the op-overhead floor's):
    /// launches, device time per kernel, and the device's idle time between them (GPU builds only).
    pub kernels: bool,
    /// Also run the hand-written Adam kernel (`kernels/`) beside the generic ops at the largest R: their
    /// difference after a few masked steps, and a layer step and the SAC update timed each way (GPU builds only).
    pub adam_kernel: bool,
    /// Seconds any one row may spend timing (after its first call, which is always reported).
    pub row_cap_s: f64,
    /// Training configs (with `iteration_sets`) whose first group times a whole training iteration.
    pub iteration: Vec<std::path::PathBuf>,
    pub iteration_sets: Vec<String>,
    /// Steps per run the iteration row times beyond its warm-up.
    pub iteration_steps: u64,
    /// Instead of the rows: the reward model's predictions on the device against the CPU backend's at each
    /// of these row counts, whole and op by op (where a forward pass first differs, and from which row).
    pub predict_scan: Vec<usize>,
    /// Instead of the rows: batched matmuls `[S, M, K] · [S, K, N]` (each `SxMxKxN`) and their gradients on the
    /// device against a float64 product on the host, on sampled rows, burn's and in pieces ([`qpa_learn::nets::MatmulWay`]).
    pub matmul_scan: Vec<String>,
    /// Instead of the rows: ReLU MLPs (each `SxMxIxHxLxO`), output and gradients with each way of running
    /// the hidden layers ([`qpa_learn::nets::FusedRelu`]) against burn's ops on the same device.
    pub mlp_scan: Vec<String>,
}

/// Matmul FLOPs of one SAC update of one run (forward 2·in·out per row per layer, backward twice that).
pub fn sac_update_flops(obs: usize, act: usize, hidden: usize, layers: usize, batch: usize) -> f64 {
    let (critic_step, actor_step) = sac_step_flops(obs, act, hidden, layers, batch);
    critic_step + actor_step
}

/// [`sac_update_flops`] split into the critic step and the actor step.
fn sac_step_flops(obs: usize, act: usize, hidden: usize, layers: usize, batch: usize) -> (f64, f64) {
    let mlp = |i: usize, o: usize| {
        let mut dims = vec![i];
        dims.extend(std::iter::repeat_n(hidden, layers));
        dims.push(o);
        dims.windows(2).map(|w| 2.0 * (w[0] * w[1]) as f64).sum::<f64>() * batch as f64
    };
    let (actor, q) = (mlp(obs, 2 * act), mlp(obs + act, 1));
    // critic step: actor fwd on s', 2 target Q fwd, 2 Q fwd + bwd; actor step: actor fwd + bwd, 2 Q fwd and
    // their backward to the action only (the critic is frozen there: no weight gradients, one product per
    // layer instead of two; PyTorch's reference computes and discards them, 2 Q x 3 instead of 2 Q x 2)
    let critic_step = actor + 2.0 * q + 2.0 * 3.0 * q;
    let actor_step = 3.0 * actor + 2.0 * 2.0 * q;
    (critic_step, actor_step)
}

/// One row's timing: the first call (compilation, autotuning) on its own, a second call (warm-up: new
/// shapes met after the first call compile there), then up to `iters` calls or `cap_s` seconds
/// (`f64::INFINITY`: no cap), whichever comes first. A long first call does not cost the row its
/// steady-state figure (a fresh GPU process spends minutes compiling before its first update); `None` per
/// call only when the warm-up call alone used the cap.
struct Timed {
    first_s: f64,
    per_call_s: Option<f64>,
    calls: usize,
}

/// The first call (reported on its own: compilation), then warm-up calls until one is no longer 20 %
/// faster than the one before (at most 8, or `max(10 · cap_s, 30 s)`): on a GPU the calls after the first
/// still compile (burn's fusion builds a fused kernel once an op stream has repeated) and autotune, and
/// timing from the second call on mixed that in (H200, bench/results/2026-12-13-h200-f16-iteration-and-reward.md:
/// 5 calls of the f16 R = 15 SAC update gave 41.5 ms, 60 gave 17.7). Then up to `iters` timed calls within
/// `cap_s`; none when a warm call takes longer than the cap.
fn time_capped<F: FnMut()>(iters: usize, cap_s: f64, mut f: F) -> Timed {
    let mut call = || {
        let t = Instant::now();
        f();
        t.elapsed().as_secs_f64()
    };
    let first_s = call();
    let (w0, mut prev) = (Instant::now(), first_s);
    for _ in 0..8 {
        let t = call();
        let faster = t < prev / 1.2;
        prev = t;
        if !faster || w0.elapsed().as_secs_f64() > (10.0 * cap_s).max(30.0) {
            break;
        }
    }
    if prev > cap_s {
        return Timed { first_s, per_call_s: None, calls: 0 };
    }
    let t0 = Instant::now();
    let mut calls = 0;
    while calls < iters && (calls == 0 || t0.elapsed().as_secs_f64() < cap_s) {
        call();
        calls += 1;
    }
    Timed { first_s, per_call_s: Some(t0.elapsed().as_secs_f64() / calls as f64), calls }
}

fn random(n: usize, seed: u64) -> Vec<f32> {
    let mut rng = stream(seed, Stream::Replay, 0);
    (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect()
}

/// Run the workloads and write the table.
pub fn run(choice: DeviceChoice, spec: &BenchSpec, out: Option<&Path>) -> Result<()> {
    let on_a_gpu = choice != DeviceChoice::Cpu && qpa_learn::device::gpu_built();
    if spec.kernels && !on_a_gpu {
        anyhow::bail!(
            "--kernels lists the GPU kernels of an update: it needs --device cuda, vulkan or wgpu in a GPU build (cargo feature cuda, vulkan or wgpu)"
        );
    }
    if spec.adam_kernel && !on_a_gpu {
        anyhow::bail!(
            "--adam-kernel runs a GPU kernel: it needs --device cuda, vulkan or wgpu in a GPU build (cargo feature cuda, vulkan or wgpu)"
        );
    }
    let device = qpa_train::device_setup::select(choice)?;
    let name = describe(&device);
    let mut md = String::new();
    let argv: Vec<String> = std::env::args().collect();
    writeln!(md, "# qpa bench on {name}\n\nCommand: `{}`\n", argv.join(" "))?;
    {
        use burn::tensor::FloatDType::{BF16, F16};
        let (bf16, f16) = (device.supports_dtype(BF16), device.supports_dtype(F16));
        writeln!(md, "Device dtype support (burn's `supports_dtype`): bf16 arithmetic: {bf16}, f16 arithmetic: {f16}\n")?;
    }
    writeln!(md, "Networks' matmuls (QPA_MATMUL): {:?}{}\n", qpa_learn::nets::matmul_way(), cublas_mapped())?;
    writeln!(
        md,
        "The learner's update way (Stable: one CUDA graph on cuda; {}=0: Eager): {:?}\n",
        qpa_learn::stable::CUDA_GRAPH_VAR,
        qpa_learn::stable::default_way(&device)
    )?;

    if !spec.matmul_scan.is_empty() {
        let rows = matmul_scan(&device, &spec.matmul_scan, &spec.precisions, &md, out)?;
        writeln!(md, "{rows}")?;
        save(out, &md)?;
    }
    if !spec.mlp_scan.is_empty() {
        let rows = mlp_scan(&device, &spec.mlp_scan, &spec.precisions, &md, out)?;
        writeln!(md, "{rows}")?;
        save(out, &md)?;
    }
    if !spec.predict_scan.is_empty() {
        writeln!(md, "{}", predict_scan(&device, &spec.predict_scan)?)?;
    }
    if !spec.predict_scan.is_empty() || !spec.matmul_scan.is_empty() || !spec.mlp_scan.is_empty() {
        println!("{md}");
        return save(out, &md);
    }
    if !spec.iteration.is_empty() {
        // the training's networks at the first precision asked for
        set_matmul_precision(spec.precisions.first().copied().unwrap_or(MatmulPrecision::F32));
        iteration_row(spec, &device, &mut md)?;
        let (recorded, refused) = qpa_learn::stable::act_recordings();
        writeln!(
            md,
            "\nThe policy's forward pass as a CUDA graph in training ({}=1 turns it on): recorded {recorded}, refused {refused}\n",
            qpa_learn::stable::ACT_GRAPH_VAR
        )?;
        save(out, &md)?;
    }

    // Peak: one large square matmul, per operand precision.
    let n = spec.matmul;
    let plain = device.clone().without_autodiff();
    let a: Tensor<2> = Tensor::from_data(TensorData::new(random(n * n, 1), [n, n]), &plain);
    let b: Tensor<2> = Tensor::from_data(TensorData::new(random(n * n, 2), [n, n]), &plain);
    let mut peak = f64::NAN;
    for &p in &spec.precisions {
        set_matmul_precision(p);
        let (a, b) = (a.clone(), b.clone());
        let timed = time_capped(spec.iters.min(10), f64::INFINITY, || {
            let c = qpa_learn::nets::matmul(a.clone(), b.clone());
            let _ = to_vec(c.slice([0..1, 0..1]));
        });
        let t = timed.per_call_s.expect("no cap");
        let tf = 2.0 * (n as f64).powi(3) / t / 1e12;
        if p == MatmulPrecision::F32 || peak.is_nan() {
            peak = tf;
        }
        writeln!(md, "{} matmul {n}x{n} (f32 in, {} operands, f32 out): {:.3} ms, **{tf:.2} TFLOP/s**\n", p.name(), p.name(), t * 1e3)?;
        eprintln!("matmul peak {} {tf:.1} TFLOP/s", p.name());
        save(out, &md)?;
    }
    if !spec.no_sac {
        // (first: a call cut short by its time limit still brings back the kernel lists, which the rows
        // written so far are saved with)
        // (the Adam kernel's check first too: it is short)
        if spec.adam_kernel {
            writeln!(md, "\n### The Adam kernel (`kernels/`) beside the generic ops\n")?;
            for &p in &spec.precisions {
                adam_kernel_rows(spec, &device, p, &mut md, out)?;
            }
        }
        if spec.kernels {
            kernel_rows(spec, &device, &mut md, out)?;
        }
        sac_rows(spec, &device, peak, &mut md, out)?;
        let (recorded, refused) = qpa_learn::stable::recordings();
        writeln!(md, "\nSAC update graphs recorded: {recorded}, refused: {refused}\n")?;
        save(out, &md)?;
        if spec.micro {
            micro_rows(spec, &device, &plain, &mut md, out)?;
        }
    }
    set_matmul_precision(spec.precisions.first().copied().unwrap_or(MatmulPrecision::F32));
    if spec.check_cpu > 0 {
        writeln!(md)?;
        let before = qpa_learn::stable::recordings();
        check_against_cpu(&device, spec.check_cpu, spec.precisions.first().copied().unwrap_or(MatmulPrecision::F32), &mut md, out)?;
        // (whether the device side of the check replayed the update's CUDA graph or updated eagerly)
        let after = qpa_learn::stable::recordings();
        writeln!(md, "\nThe check's SAC update graphs: recorded {}, refused {}\n", after.0 - before.0, after.1 - before.1)?;
        save(out, &md)?;
    }
    if spec.no_reward {
        println!("{md}");
        return save(out, &md);
    }
    writeln!(md, "\n| workload | R | first call s | ms per call | per second |")?;
    writeln!(md, "|---|---:|---:|---:|---:|")?;

    // Reward model: one minibatch (128 pairs of 50 steps, QPA's 20 snippets) and a whole-buffer relabel,
    // at f32 operands whatever the precision (see `RewardModel`)
    let d = spec.obs + spec.act;
    for &r in spec.runs.iter().filter(|&&r| r <= 15) {
        let k = spec.iters as u64;
        let rc = RewardConfig { ensemble: 1, ..Default::default() };
        eprintln!("reward R={r}: warm-up");
        let (first, t, model) = time_reward_minibatches(&rc, d, r, 50, WindowSpec { rounds: 20, min_len: 35, max_len: 45 }, k, &device);
        eprintln!("reward R={r}: {k} minibatches timed");
        writeln!(
            md,
            "| reward minibatch (128 pairs x 50 steps, 20 snippets, 3x256) | {r} | {first:.1} ({k} warm-up minibatches) | {:.2} | {:.0} run-minibatches |",
            t * 1e3,
            r as f64 / t
        )?;
        save(out, &md)?;

        // the same relabel twice, the second timed (the first compiles its chunk shapes: 24.8 s at R = 1 on
        // a fresh H200)
        eprintln!("relabel R={r}");
        let rows = random(spec.relabel.min(2_000_000) * d, 9);
        let refs: Vec<&[f32]> = (0..r).map(|_| rows.as_slice()).collect();
        let t0 = Instant::now();
        let relabelled = model.predict(&refs)[0].len();
        let first = t0.elapsed().as_secs_f64();
        let t0 = Instant::now();
        let again = model.predict(&refs)[0].len();
        let t = t0.elapsed().as_secs_f64();
        assert_eq!(relabelled, again);
        writeln!(
            md,
            "| relabel {relabelled} transitions per run | {r} | {first:.1} | {:.1} | {:.2} M transitions |",
            t * 1e3,
            (r * relabelled) as f64 / t / 1e6
        )?;
        eprintln!("reward R={r} done");
        save(out, &md)?;
    }
    println!("{md}");
    save(out, &md)
}

/// The SAC update rows at every precision and run count (and the op-overhead floor at the first
/// precision), their achieved TFLOP/s against `peak`.
fn sac_rows(spec: &BenchSpec, device: &Device, peak: f64, md: &mut String, out: Option<&Path>) -> Result<()> {
    writeln!(md, "% of peak below is against the first f32 row (or the first precision timed).\n")?;
    writeln!(
        md,
        "| workload | matmul | R | first call s | ms per call | run-updates/s | achieved TFLOP/s | % of peak | device memory GB |"
    )?;
    writeln!(md, "|---|---|---:|---:|---:|---:|---:|---:|---:|")?;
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
            let cfg = SacConfig { hidden_dim: hidden, batch_size: bt, ..Default::default() };
            // a group the GPU cannot hold is a row that says so (on an H100, R = 256 panicked inside burn:
            // bench/results/2026-12-21-h100-check-and-largest-r.md)
            if let Err(e) = qpa_learn::device::check_sac_group_fits(device, r, bt, hidden) {
                writeln!(
                    md,
                    "| SAC update (obs {}, act {}, {hidden}x2, batch {bt}) | {} | {r} | does not fit: {e} | – | – | – | – | – |",
                    spec.obs,
                    spec.act,
                    p.name()
                )?;
                save(out, md)?;
                continue;
            }
            device.memory_cleanup();
            let timed = time_sac_capped(spec, &cfg, r, device);
            let mem = memory_gb(device);
            let label = format!(
                "| SAC update (obs {}, act {}, {hidden}x2, batch {bt}) | {} | {r} | {:.1} |",
                spec.obs,
                spec.act,
                p.name(),
                timed.first_s
            );
            let Some(t) = timed.per_call_s else {
                writeln!(md, "{label} warm-up call over the {} s cap | – | – | – | {mem} |", spec.row_cap_s)?;
                save(out, md)?;
                continue;
            };
            let flops = sac_update_flops(spec.obs, spec.act, hidden, 2, bt);
            let tflops = flops * r as f64 / t / 1e12;
            writeln!(md, "{label} {:.2} | {:.0} | {tflops:.3} | {:.1}% | {mem} |", t * 1e3, r as f64 / t, 100.0 * tflops / peak)?;
            eprintln!("sac {} R={r} hidden={hidden} batch={bt}: first call {:.1} s, then {:.2} ms", p.name(), timed.first_s, t * 1e3);
            save(out, md)?;
            if spec.pipelined {
                let t = time_sac_pipelined(spec, &cfg, r, device);
                let tflops = flops * r as f64 / t / 1e12;
                writeln!(
                    md,
                    "| SAC update pipelined (obs {}, act {}, {hidden}x2, batch {bt}) | {} | {r} | – | {:.2} | {:.0} | {tflops:.3} | {:.1}% | {} |",
                    spec.obs,
                    spec.act,
                    p.name(),
                    t * 1e3,
                    r as f64 / t,
                    100.0 * tflops / peak,
                    memory_gb(device)
                )?;
                eprintln!("sac {} R={r} hidden={hidden} batch={bt} pipelined: {:.2} ms", p.name(), t * 1e3);
                save(out, md)?;
            }
        }
    }
    Ok(())
}

/// The parts of one SAC update at the largest R, per precision: the three matmul layouts an MLP layer's
/// forward and backward use, one hidden layer forward and forward + backward through autodiff, one
/// Q-network forward + backward, and (per precision) the critic step alone next to the whole update.
/// `plain` is `device` without autodiff.
fn micro_rows(spec: &BenchSpec, device: &Device, plain: &Device, md: &mut String, out: Option<&Path>) -> Result<()> {
    use qpa_learn::nets::{Activation, BatchedLinear, BatchedMlp, Init, matmul, tensor3};
    let r = *spec.runs.iter().max().unwrap_or(&1);
    let (h, bt) = (spec.hidden, spec.batch);
    writeln!(
        md,
        "\n### Parts of an update (R = {r}, hidden {h}, batch {bt}; each row: first call, then up to {} calls or {} s)\n",
        spec.iters, spec.row_cap_s
    )?;
    writeln!(md, "| part | matmul | first call ms | ms per call | calls | TFLOP/s |")?;
    writeln!(md, "|---|---|---:|---:|---:|---:|")?;
    let row = |md: &mut String, name: &str, p: MatmulPrecision, flops: f64, t: Timed| part_row(md, out, name, p, flops, t);
    let mm = 2.0 * (r * bt * h * h) as f64;
    for &p in &spec.precisions {
        set_matmul_precision(p);
        let x = tensor3(random(r * bt * h, 21), [r, bt, h], plain); // activations [R, B, H]
        let w = tensor3(random(r * h * h, 22), [r, h, h], plain); // weights [R, H, H]
        let g = tensor3(random(r * bt * h, 23), [r, bt, h], plain); // output gradient [R, B, H]
        let read = |t: Tensor<3>| {
            let _ = to_vec(t.slice([0..1, 0..1, 0..1]));
        };
        let t = time_capped(spec.iters, spec.row_cap_s, || read(matmul(x.clone(), w.clone())));
        row(md, "matmul x·W [R,B,H]·[R,H,H]", p, mm, t)?;
        let t = time_capped(spec.iters, spec.row_cap_s, || read(matmul(x.clone().swap_dims(1, 2), g.clone())));
        row(md, "matmul xᵀ·g (weight gradient)", p, mm, t)?;
        let t = time_capped(spec.iters, spec.row_cap_s, || read(matmul(g.clone(), w.clone().swap_dims(1, 2))));
        row(md, "matmul g·Wᵀ (input gradient)", p, mm, t)?;
        if let Some(dt) = p.dtype() {
            let t = time_capped(spec.iters, spec.row_cap_s, || read(x.clone().cast(dt).cast(burn::tensor::FloatDType::F32)));
            row(md, "cast [R,B,H] there and back", p, 0.0, t)?;
        }

        let mut rngs: Vec<_> = (0..r as u64).map(|s| stream(s, Stream::Init, 0)).collect();
        let layer = BatchedLinear::new(h, h, Init::Orthogonal, &mut rngs, device);
        let xa = tensor3(random(r * bt * h, 21), [r, bt, h], device);
        let t = time_capped(spec.iters, spec.row_cap_s, || read(layer.forward(xa.clone())));
        row(md, "layer H→H forward (autodiff graph)", p, mm, t)?;
        let t = time_capped(spec.iters, spec.row_cap_s, || {
            let grads = layer.forward(xa.clone().require_grad()).sum().backward();
            read(layer.weight.grad(&grads).expect("weight gradient"));
        });
        row(md, "layer H→H forward + backward", p, 3.0 * mm, t)?;
        let q = BatchedMlp::new(spec.obs + spec.act, h, 2, 1, Activation::Relu, Init::Orthogonal, &mut rngs, device);
        let xq = tensor3(random(r * bt * (spec.obs + spec.act), 24), [r, bt, spec.obs + spec.act], device);
        let qflops = 3.0 * 2.0 * (r * bt * ((spec.obs + spec.act) * h + h * h + h)) as f64;
        let t = time_capped(spec.iters, spec.row_cap_s, || {
            let grads = q.forward(xq.clone()).square().mean().backward();
            read(q.layers[1].weight.grad(&grads).expect("weight gradient"));
        });
        row(md, "Q-network forward + backward (30→H→H→1)", p, qflops, t)?;

        let (critic_step, actor_step) = sac_step_flops(spec.obs, spec.act, h, 2, bt);
        // actor_update_freq = u64::MAX: the actor steps at the first (warm-up) update only
        for (name, freq, flops) in [("SAC critic step alone", u64::MAX, critic_step), ("SAC whole update", 1, critic_step + actor_step)] {
            let cfg = SacConfig { hidden_dim: h, batch_size: bt, actor_update_freq: freq, ..Default::default() };
            let t = time_sac_capped(spec, &cfg, r, device);
            row(md, name, p, flops * r as f64, t)?;
        }
    }
    Ok(())
}

/// The hand-written Adam kernel beside the generic ops it replaces, on the same device: one H×H layer
/// (weight and bias of R slots) stepped from the same start with the same gradients both ways, with slot
/// R − 1 sitting every step out and slot 0 every other one; the largest difference of the two results
/// (relative to the largest parameter) and whether the slot that sat out came back bit for bit; then the
/// step alone and the whole SAC update timed each way.
fn adam_kernel_rows(spec: &BenchSpec, device: &Device, p: MatmulPrecision, md: &mut String, out: Option<&Path>) -> Result<()> {
    use burn::optim::GradientsParams;
    use qpa_learn::nets::{BatchedLinear, Init, tensor3};
    use qpa_learn::params::{MaskedAdam, set_adam_kernel};
    let r = *spec.runs.iter().max().unwrap_or(&1);
    let (h, bt) = (spec.hidden, spec.batch);
    set_matmul_precision(p);
    let scale = qpa_learn::nets::loss_scale();
    let x = tensor3(random(r * bt * h, 31), [r, bt, h], device);
    let fresh = || {
        let mut rngs: Vec<_> = (0..r as u64).map(|s| stream(s, Stream::Init, 0)).collect();
        BatchedLinear::new(h, h, Init::Orthogonal, &mut rngs, device)
    };
    let grads_of =
        |layer: &BatchedLinear| GradientsParams::from_grads((layer.forward(x.clone()).square().mean() * scale).backward(), layer);
    let active = |k: usize| -> Vec<bool> { (0..r).map(|s| !((r > 1 && s == r - 1) || (s == 0 && k % 2 == 1))).collect() };
    let start = to_vec(fresh().weight.val());
    let stepped = |kernel: bool| -> Vec<f32> {
        set_adam_kernel(kernel);
        let (mut layer, mut opt) = (fresh(), MaskedAdam::new(r, 1e-3, 0.9, 0.999, 1e-8));
        for k in 0..10 {
            let grads = grads_of(&layer);
            layer = opt.step_unscaling(layer, grads, &active(k), scale);
        }
        to_vec(layer.weight.val())
    };
    let (generic, kernel) = (stepped(false), stepped(true));
    let largest = generic.iter().fold(0.0f32, |a, v| a.max(v.abs()));
    let diff = generic.iter().zip(&kernel).fold(0.0f32, |a, (g, k)| a.max((g - k).abs()));
    let per_slot = h * h;
    let out_slot = if r > 1 { (r - 1) * per_slot..r * per_slot } else { 0..0 };
    let sat_out_exact = kernel[out_slot.clone()] == start[out_slot.clone()] && generic[out_slot.clone()] == start[out_slot];
    let relative = diff / largest.max(f32::MIN_POSITIVE);
    writeln!(
        md,
        "\nAdam kernel (`kernels/`) against the generic ops, {} operands, 10 masked steps of an H×H layer from one start: \
         largest difference {diff:.2e} of the largest parameter {largest:.3e} (relative {relative:.2e}); the slot that sat out unchanged bit for bit: {sat_out_exact}\n",
        p.name(),
    )?;
    eprintln!("adam kernel {}: relative difference {relative:.2e}, sat-out slot exact: {sat_out_exact}", p.name());
    writeln!(md, "| part (R = {r}, hidden {h}, batch {bt}) | matmul | first call ms | ms per call | calls | TFLOP/s |")?;
    writeln!(md, "|---|---|---:|---:|---:|---:|")?;
    // generic, kernel, generic again: the first rows of a process still warm up, so the kernel's ratio is taken
    // against the generic row after it as well (generic then kernel alone gave 12 % that the generic update
    // measured right after did not keep: bench/results/2026-12-13-h100-adam-kernel-and-launches.md)
    let cfg = SacConfig { hidden_dim: h, batch_size: bt, ..Default::default() };
    let (critic_step, actor_step) = sac_step_flops(spec.obs, spec.act, h, 2, bt);
    let all = vec![true; r];
    for (pass, kernel) in [false, true, false].into_iter().enumerate() {
        set_adam_kernel(kernel);
        let (mut layer, mut opt) = (fresh(), MaskedAdam::new(r, 1e-3, 0.9, 0.999, 1e-8));
        let t = time_capped(spec.iters, spec.row_cap_s, || {
            let grads = grads_of(&layer);
            layer = opt.step_unscaling(layer.clone(), grads, &all, scale);
            let _ = to_vec(layer.bias.val().slice([0..1, 0..1, 0..1]));
        });
        let again = if pass > 0 { " (again)" } else { "" };
        let name = if kernel {
            "layer H→H forward + backward + Adam, kernel".to_string()
        } else {
            format!("layer H→H forward + backward + Adam, generic{again}")
        };
        part_row(md, out, &name, p, 3.0 * 2.0 * (r * bt * h * h) as f64, t)?;
        let t = time_sac_capped(spec, &cfg, r, device);
        let name = if kernel { "SAC whole update, Adam kernel".to_string() } else { format!("SAC whole update, generic Adam{again}") };
        part_row(md, out, &name, p, (critic_step + actor_step) * r as f64, t)?;
    }
    set_adam_kernel(false);
    Ok(())
}

/// One row of the parts table: `flops` per call (0: no TFLOP/s column).
fn part_row(md: &mut String, out: Option<&Path>, name: &str, p: MatmulPrecision, flops: f64, t: Timed) -> Result<()> {
    let (ms, tf) = match t.per_call_s {
        Some(s) => (format!("{:.3}", s * 1e3), if flops > 0.0 { format!("{:.2}", flops / s / 1e12) } else { "–".into() }),
        None => ("over the cap".into(), "–".into()),
    };
    writeln!(md, "| {name} | {} | {:.1} | {ms} | {} | {tf} |", p.name(), t.first_s * 1e3, t.calls)?;
    eprintln!("part {name} {}: first {:.1} ms, {ms} ms/call", p.name(), t.first_s * 1e3);
    save(out, md)
}

fn time_sac_capped(spec: &BenchSpec, cfg: &SacConfig, r: usize, device: &Device) -> Timed {
    time_capped(spec.iters, spec.row_cap_s, sac_update_call(spec, cfg, r, device))
}

/// One SAC update of `r` runs on a fixed random batch, ending with a read-back of the critic loss.
fn sac_update_call(spec: &BenchSpec, cfg: &SacConfig, r: usize, device: &Device) -> impl FnMut() + use<> {
    let mut queue = sac_update_queued(spec, cfg, r, device);
    move || {
        let _ = to_vec(queue());
    }
}

/// One SAC update of `r` runs on a fixed random batch (the host's part: packing, upload and the queued
/// work, as in training), its critic loss not read back.
fn sac_update_queued(spec: &BenchSpec, cfg: &SacConfig, r: usize, device: &Device) -> impl FnMut() -> Tensor<1> + use<> {
    let seeds: Vec<u64> = (0..r as u64).collect();
    let mut sac = Sac::new(cfg, spec.obs, spec.act, &seeds, device);
    let batch = random_batch(r, cfg.batch_size, spec.obs, spec.act, 3);
    let mut rng = stream(7, Stream::Act, 0);
    let noise: Vec<f32> = (0..r * cfg.batch_size * spec.act).map(|_| StandardNormal.sample(&mut rng)).collect();
    move || sac.update(&batch, noise.clone(), noise.clone()).critic_loss
}

/// Seconds per SAC update queued back to back: after warm-up updates read back one by one, up to
/// `spec.iters` updates (or `spec.row_cap_s` of queueing) with only the last one's loss read back, which
/// waits for all of them.
fn time_sac_pipelined(spec: &BenchSpec, cfg: &SacConfig, r: usize, device: &Device) -> f64 {
    let mut queue = sac_update_queued(spec, cfg, r, device);
    for _ in 0..3 {
        let _ = to_vec(queue());
    }
    let t0 = Instant::now();
    let mut calls = 0;
    let mut last = None;
    while calls < spec.iters.max(1) && (calls == 0 || t0.elapsed().as_secs_f64() < spec.row_cap_s) {
        last = Some(queue());
        calls += 1;
    }
    let _ = to_vec(last.expect("at least one update"));
    t0.elapsed().as_secs_f64() / calls as f64
}

/// Updates the kernel table observes, after the warm-up.
const OBSERVED_UPDATES: usize = 5;
/// The reward check's CPU control (one ulp moved) over this many minibatches: it sets the scale of a
/// rounding-sized difference, and a CPU step each costs the check what the reference's does.
const CONTROL_MINIBATCHES: usize = 3;
/// Kernels the table lists by name; the rest are one line.
const LISTED_KERNELS: usize = 15;

/// The kernels of one SAC update at the largest R, per precision, at paper sizes and at the op-overhead
/// floor's (hidden 64, batch 64): after the warm-up (which also times the update unobserved),
/// [`OBSERVED_UPDATES`] updates are watched, and each kernel's launches and device time are given per update.
/// Busy time is the union of the kernels' device windows; the rest of the wall-clock is the device waiting
/// for the host (launch cost), the part fewer, fused kernels would win back.
fn kernel_rows(spec: &BenchSpec, device: &Device, md: &mut String, out: Option<&Path>) -> Result<()> {
    use qpa_learn::kernel_profile::{by_phase, profile, summarize};
    let r = *spec.runs.iter().max().unwrap_or(&1);
    for &p in &spec.precisions {
        set_matmul_precision(p);
        for (h, bt) in [(spec.hidden, spec.batch), (64, 64)] {
            let cfg = SacConfig { hidden_dim: h, batch_size: bt, ..Default::default() };
            let mut call = sac_update_call(spec, &cfg, r, device);
            let timed = time_capped(spec.iters, spec.row_cap_s, &mut call);
            writeln!(md, "\n### Kernels of one SAC update (R = {r}, hidden {h}, batch {bt}, {} operands)\n", p.name())?;
            let Some(wall) = timed.per_call_s else {
                writeln!(md, "First call {:.1} s; a warm-up call over the {} s cap: not observed", timed.first_s, spec.row_cap_s)?;
                save(out, md)?;
                continue;
            };
            let ((), launches) = profile(false, || (0..OBSERVED_UPDATES).for_each(|_| call()))?;
            let s = summarize(&launches);
            let per = |x: f64| x / OBSERVED_UPDATES as f64;
            writeln!(
                md,
                "First call {:.1} s (compilation, tuning). Unobserved: **{:.2} ms** per update. Observed ({OBSERVED_UPDATES} updates, each launch timed on the device): \
                 **{:.0} launches** per update, {} of {} with a device window; device busy **{:.2} ms** per update \
                 ({:.0} % of the unobserved wall-clock), span {:.2} ms.\n",
                timed.first_s,
                wall * 1e3,
                per(s.launches as f64),
                s.timed,
                s.launches,
                per(s.busy_s) * 1e3,
                100.0 * per(s.busy_s) / wall,
                per(s.span_s) * 1e3
            )?;
            writeln!(md, "| kernel | launches per update | device ms per update | share of kernel time |")?;
            writeln!(md, "|---|---:|---:|---:|")?;
            let total: f64 = s.kernels.iter().map(|k| k.device_s).sum::<f64>().max(f64::MIN_POSITIVE);
            for k in s.kernels.iter().take(LISTED_KERNELS) {
                let name = k.kernel.replace('|', "\\|");
                writeln!(
                    md,
                    "| `{name}` | {:.1} | {:.3} | {:.1} % |",
                    per(k.launches as f64),
                    per(k.device_s) * 1e3,
                    100.0 * k.device_s / total
                )?;
            }
            let rest = &s.kernels[s.kernels.len().min(LISTED_KERNELS)..];
            if !rest.is_empty() {
                let (n, t): (usize, f64) = rest.iter().fold((0, 0.0), |(n, t), k| (n + k.launches, t + k.device_s));
                writeln!(md, "| {} other kernels | {:.1} | {:.3} | {:.1} % |", rest.len(), per(n as f64), per(t) * 1e3, 100.0 * t / total)?;
            }
            save(out, md)?;
            // the same updates again, with the update's phases marked (`Sac::update`)
            let ((), marked) = profile(true, || (0..OBSERVED_UPDATES).for_each(|_| call()))?;
            writeln!(
                md,
                "\nBy phase of the update (another {OBSERVED_UPDATES} observed updates, the device flushed at each phase's start, \
                 which splits fused kernels: {:.0} launches per update here):\n",
                per(marked.len() as f64)
            )?;
            writeln!(md, "| phase | launches per update | device ms per update |")?;
            writeln!(md, "|---|---:|---:|")?;
            for ph in by_phase(&marked) {
                let name = if ph.phase.is_empty() { "(before the first mark)" } else { ph.phase };
                writeln!(md, "| {name} | {:.1} | {:.3} |", per(ph.launches as f64), per(ph.device_s) * 1e3)?;
            }
            eprintln!(
                "kernels {} R={r} hidden={h}: {:.0} launches, busy {:.2} ms of {:.2} ms",
                p.name(),
                per(s.launches as f64),
                per(s.busy_s) * 1e3,
                wall * 1e3
            );
            save(out, md)?;
        }
    }
    Ok(())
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
        bonus: vec![],
    }
}

/// `max |a − b| / max |b|`: the error of `a` relative to the reference `b`'s scale; infinite where either side
/// has a NaN that the other does not (`f64::max` alone would pass over it).
pub fn rel_err(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    let scale = b.iter().fold(0f64, |m, x| m.max(x.abs() as f64)).max(f64::MIN_POSITIVE);
    let diff = |x: f32, y: f32| match (x.is_nan(), y.is_nan()) {
        (false, false) => (x as f64 - y as f64).abs(),
        (true, true) => 0.0,
        _ => f64::INFINITY,
    };
    a.iter().zip(b).fold(0f64, |m, (x, y)| m.max(diff(*x, *y))) / scale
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

/// The largest relative error over a check's updates, the first update where it reached 1e-4, and update
/// 0's.
#[derive(Default)]
struct Drift {
    max: f64,
    first_over: Option<usize>,
    /// how many updates were at ≥ 1e-4 (one kink of a leaky ReLU crossed is one update, not a trend)
    over: usize,
    at_first: f64,
}

impl Drift {
    fn see(&mut self, update: usize, err: f64) {
        if update == 0 {
            self.at_first = err;
        }
        if err >= 1e-4 {
            self.over += 1;
            self.first_over.get_or_insert(update);
        }
        self.max = self.max.max(err);
    }

    fn first(&self) -> String {
        self.first_over.map_or("none".to_string(), |u| u.to_string())
    }
}

/// A reward model's Adam first moments (from its optimizer state), every parameter's concatenated. After one step from the same state
/// they differ by (1 - β1) times the difference of the minibatch's gradients: a measure of "the same update"
/// that does not blow up rounding the way the step does (Adam moves a weight whose gradient is rounding-sized
/// by about ±lr, whichever sign the rounding gave it). It is not continuous either: where a rounding-sized
/// difference moves one pre-activation across a leaky ReLU's kink, that unit's slope on that row changes from
/// 1 to 0.01 and the layers below it get another gradient (the CPU's one-ulp control,
/// bench/results/2026-12-22-devbox-reward-check-minibatches.md: 1.59e-3 at one of 9 slots in one of 3
/// minibatches, the others at ≤ 7.1e-6).
fn first_moments(state: &qpa_learn::snapshot::AdamState) -> Vec<f32> {
    state.moments.iter().flatten().flat_map(|(m, _)| m.data.iter().copied()).collect()
}

/// The relative error of two learners' actors and critics (the larger of the two).
fn sac_params_err(x: &Sac, y: &Sac) -> f64 {
    rel_err(&params_host(&x.actor), &params_host(&y.actor)).max(rel_err(&params_host(&x.critic), &params_host(&y.critic)))
}

/// Same start, same minibatches, same noise on `device` and on the CPU backend: the largest relative
/// difference of the per-update losses, and of the parameters after the last update, along each side's own
/// trajectory; the same after one update (one minibatch) from the same state; and, as the control, the CPU
/// against itself with one ulp of difference in the first batch. SAC at obs 24, act 6, 256x2, batch 256,
/// R = 3, `updates` updates; the reward model over a sixth as many minibatches, at 3 members a run and at 1
/// ([`check_reward_against_cpu`]). The device's
/// SAC matmuls run at `precision`, the CPU's at f32: with a half precision this is the drift it costs (the
/// reward model keeps f32 operands at every precision).
/// (`out`: the SAC half is saved there before the reward model's half starts, and each 25th update's error
/// is printed with its time, so that a check cut by a time limit still says how far it got)
pub fn check_against_cpu(device: &Device, updates: usize, precision: MatmulPrecision, md: &mut String, out: Option<&Path>) -> Result<()> {
    /// `f` with the process's matmul precision set to `p` (and back after it: the rows after this check
    /// run at the bench's first precision whether or not it ran).
    fn at<T>(p: MatmulPrecision, f: impl FnOnce() -> T) -> T {
        let before = qpa_learn::nets::matmul_precision();
        set_matmul_precision(p);
        let out = f();
        set_matmul_precision(before);
        out
    }
    let f32 = MatmulPrecision::F32;
    let cpu = Device::flex().autodiff();
    let (r, bt, o, a) = (3usize, 256usize, 24usize, 6usize);
    let cfg = SacConfig { hidden_dim: 256, batch_size: bt, ..Default::default() };
    let seeds: Vec<u64> = (0..r as u64).collect();
    // the device and the CPU each along their own trajectory; the device re-started from the CPU's state
    // before every update (one update's error, without the drift before it); and a second CPU learner whose
    // first batch has every reward moved by one ulp: how far a rounding-sized difference grows in this
    // training by itself (the control for the first)
    let mut gpu_sac = Sac::new(&cfg, o, a, &seeds, device);
    let mut gpu_step = Sac::new(&cfg, o, a, &seeds, device);
    let mut cpu_sac = Sac::new(&cfg, o, a, &seeds, &cpu);
    let mut cpu_nudged = Sac::new(&cfg, o, a, &seeds, &cpu);
    let mut rng = stream(11, Stream::Act, 0);
    let (mut along, mut one, mut one_params, mut control) = (Drift::default(), Drift::default(), Drift::default(), Drift::default());
    let losses = |x: &HostMetrics, y: &HostMetrics| rel_err(&x.critic_loss, &y.critic_loss).max(rel_err(&x.actor_loss, &y.actor_loss));
    let t0 = Instant::now();
    for u in 0..updates {
        let batch = random_batch(r, bt, o, a, 100 + 4 * u as u64);
        let n1: Vec<f32> = (0..r * bt * a).map(|_| StandardNormal.sample(&mut rng)).collect();
        let n2: Vec<f32> = (0..r * bt * a).map(|_| StandardNormal.sample(&mut rng)).collect();
        let mut nudged = batch.clone();
        if u == 0 {
            nudged.reward.iter_mut().for_each(|x| *x *= 1.0 + f32::EPSILON);
        }
        gpu_step.restore(cpu_sac.snapshot())?;
        let g = at(precision, || gpu_sac.update(&batch, n1.clone(), n2.clone()).to_host());
        let s = at(precision, || gpu_step.update(&batch, n1.clone(), n2.clone()).to_host());
        let k = at(f32, || cpu_nudged.update(&nudged, n1.clone(), n2.clone()).to_host());
        let c = at(f32, || cpu_sac.update(&batch, n1, n2).to_host());
        along.see(u, losses(&g, &c));
        one.see(u, losses(&s, &c));
        one_params.see(u, sac_params_err(&gpu_step, &cpu_sac));
        control.see(u, losses(&k, &c));
        if u % 25 == 0 || u + 1 == updates {
            eprintln!(
                "check vs cpu: SAC update {u} at {:.1} s, max loss errors so far: along {:.2e}, one update {:.2e} (parameters {:.2e}), CPU control {:.2e}",
                t0.elapsed().as_secs_f64(),
                along.max,
                one.max,
                one_params.max,
                control.max
            );
        }
    }
    writeln!(
        md,
        "Device ({} matmuls) vs CPU backend (f32), same start and batches ({updates} SAC updates, R = {r}, 256x2, batch {bt}):",
        precision.name()
    )?;
    writeln!(
        md,
        "- SAC, one update from the same state (the device given the CPU's parameters and optimizer state before \
         each update): max relative error of the losses **{:.2e}**, of the updated parameters **{:.2e}** (first update \
         at ≥ 1e-4: {} and {})",
        one.max,
        one_params.max,
        one.first(),
        one_params.first()
    )?;
    writeln!(
        md,
        "- SAC, each along its own trajectory: max relative error of per-update losses **{:.2e}** (first update at ≥ \
         1e-4: {}; update 0: {:.2e}), of the final parameters **{:.2e}**",
        along.max,
        along.first(),
        along.at_first,
        sac_params_err(&gpu_sac, &cpu_sac)
    )?;
    writeln!(
        md,
        "- control, CPU against CPU with every reward of the first batch moved by one ulp: max relative error of \
         per-update losses **{:.2e}** (first update at ≥ 1e-4: {}; update 0: {:.2e}), of the final parameters **{:.2e}**",
        control.max,
        control.first(),
        control.at_first,
        sac_params_err(&cpu_nudged, &cpu_sac)
    )?;
    save(out, md)?;
    // (one reward minibatch for every 4 SAC updates: a 3-member minibatch costs the CPU side ~10 SAC updates)
    let minibatches = (updates / 4).max(1);
    eprintln!("check vs cpu: reward model, {minibatches} minibatches a run, at {:.1} s", t0.elapsed().as_secs_f64());
    let reward = check_reward_against_cpu(device, &cpu, minibatches, t0)?;
    md.push_str(&reward);
    save(out, md)?;
    eprintln!(
        "check vs cpu: SAC one update {:.2e}, along {:.2e}, control {:.2e}; reward model:\n{reward}",
        one.max, along.max, control.max
    );
    Ok(())
}

/// The reward model's half of [`check_against_cpu`]: R = 3 runs of 256 random labelled pairs (segments
/// of 50 steps), minibatches of 32 pairs, 3x256, predictions on 10k random rows; at 3 members a run (PEBBLE's
/// and SURF's ensembles) and at 1 (QPA's). Before each of `minibatches` minibatches the device's model is
/// given the CPU's parameters and Adam state; from there, one at a time: its predictions (the forward pass
/// alone; on the 10k rows and on their first 1k), the minibatch's loss, Adam's first moments (its gradient) and the parameters after its step and
/// the predictions after it, each against the CPU's (on the 10k rows at the first and last minibatch only: the
/// CPU side's predictions and steps are the check's cost). A second device model trains along its own trajectory
/// beside them. Separate stages, so that a difference says where it arises (the parameters at the start are
/// checked too: both sides draw them on the host from the same streams).
fn check_reward_against_cpu(device: &Device, cpu: &Device, minibatches: usize, t0: Instant) -> Result<String> {
    let (r, d) = (3usize, 30usize);
    let seeds: Vec<u64> = (0..r as u64).collect();
    // and, for the control, the same pairs with every input moved by one ulp, trained on the CPU from the
    // CPU's state (how far a rounding-sized difference in one minibatch's step reaches by itself: Adam's step
    // is ±lr for a weight whose gradient is tiny, whatever its size)
    let (mut prefs, mut nudged) = (PreferenceBuffer::new(50, d), PreferenceBuffer::new(50, d));
    let up = |x: &[f32]| x.iter().map(|v| v.next_up()).collect::<Vec<f32>>();
    for i in 0..256 {
        let (s0, s1, label) = (random(50 * d, 1000 + i), random(50 * d, 3000 + i), (i % 2) as f32);
        nudged.push(&up(&s0), &up(&s1), label);
        prefs.push(&s0, &s1, label);
    }
    // one minibatch a call (32 pairs: 24 GFLOP for 9 nets, where 128 made 97, of which the box's CPU side
    // did not finish 150 within 110 s on an H200 box: bench/results/2026-12-14-h200-device-vs-cpu-check.md)
    let spec = TrainSpec {
        schedule: RewardSchedule::Iterations,
        update: 1,
        batch_size: 32,
        early_stop: 1.01,
        windows: WindowSpec { rounds: 1, min_len: 50, max_len: 50 },
        semi: None,
        stop: None,
    };
    // The iterations schedule plans ceil(update x labelled / batch) minibatches a call: labelled = one batch makes
    // it one minibatch of 32 pairs drawn from the 256 (256 labelled would make each "minibatch" 8, and the
    // parameters "after one minibatch" would be compared after 8 steps)
    let labeled = spec.batch_size as u64;
    let data: Vec<RunData> = (0..r).map(|_| RunData { prefs: &prefs, labeled, unlabeled: None, train: true }).collect();
    let nudged_data: Vec<RunData> = (0..r).map(|_| RunData { prefs: &nudged, labeled, unlabeled: None, train: true }).collect();
    let rows = random(10_000 * d, 77);
    let refs: Vec<&[f32]> = (0..r).map(|_| rows.as_slice()).collect();
    // and the first 1k of them: fewer rows than a training minibatch's 3,200, another matmul shape (autotune
    // picks kernels by shape), so that a difference in only one of the two points at a kernel
    let few: Vec<&[f32]> = (0..r).map(|_| &rows[..1_000 * d]).collect();
    let pred_err = |x: &[Vec<f32>], y: &[Vec<f32>]| x.iter().zip(y).map(|(a, b)| rel_err(a, b)).fold(0f64, f64::max);
    let as_f32 = |x: &[f64]| x.iter().map(|&v| v as f32).collect::<Vec<f32>>();
    let mut md = String::new();
    for members in [3usize, 1] {
        let rcfg = RewardConfig { ensemble: members, ..Default::default() };
        let mut reference = RewardModel::new(&rcfg, d, &seeds, cpu);
        let mut step = RewardModel::new(&rcfg, d, &seeds, device);
        let mut along = RewardModel::new(&rcfg, d, &seeds, device);
        let mut control = RewardModel::new(&rcfg, d, &seeds, cpu);
        let start_params = rel_err(&params_host(step.mlp()), &params_host(reference.mlp()));
        let mut rc: Vec<_> = seeds.iter().map(|&s| stream(s, Stream::Feedback, 0)).collect();
        let (mut pc, mut pc_few) = (reference.predict(&refs), reference.predict(&few));
        let start_pred = pred_err(&step.predict(&refs), &pc);
        // op by op at the start, on the 1k rows: where the forward pass first differs
        let stages: Vec<String> = step
            .predict_stages(&few)
            .into_iter()
            .zip(reference.predict_stages(&few))
            .map(|((name, x), (_, y))| format!("{name} {:.2e}", rel_err(&x, &y)))
            .collect();
        let (mut same, mut same_few, mut loss, mut params, mut after, mut control_params) =
            (Drift::default(), Drift::default(), Drift::default(), Drift::default(), Drift::default(), Drift::default());
        let (mut moments, mut control_moments) = (Drift::default(), Drift::default());
        // The CPU side is the check's cost (82 s a 3-member minibatch on one core of an H200 box,
        // bench/results/2026-12-22-h200-f16-matmul-pieces.md): the 10k-row
        // predictions only where they are compared, at the first and the last minibatch (and after the last,
        // for the trajectories' end), the first 1k rows at every one; the control over the first
        // CONTROL_MINIBATCHES
        let full = |k: usize| k == 0 || k + 1 == minibatches;
        // the reference's state before each minibatch: its snapshot after the one before
        let mut before = reference.snapshot();
        for k in 0..minibatches {
            let (p, o) = before;
            step.restore(p.clone(), o.clone())?;
            if k < CONTROL_MINIBATCHES {
                control.restore(p, o)?;
                control.train(&nudged_data, &spec, &mut rc.clone());
            }
            if full(k) {
                same.see(k, pred_err(&step.predict(&refs), &pc));
            }
            same_few.see(k, pred_err(&step.predict(&few), &pc_few));
            let (mut rs, mut ra) = (rc.clone(), rc.clone());
            let ls = step.train(&data, &spec, &mut rs);
            along.train(&data, &spec, &mut ra);
            let lc = reference.train(&data, &spec, &mut rc);
            if lc.iterations.iter().chain(&ls.iterations).any(|&i| i != 1) {
                bail!(
                    "check vs cpu: a reward-model call trained {:?} (CPU) and {:?} (device) minibatches, not one",
                    lc.iterations,
                    ls.iterations
                );
            }
            loss.see(k, rel_err(&as_f32(&ls.loss), &as_f32(&lc.loss)));
            before = reference.snapshot();
            // (the snapshot's parameters, in the module's visiting order as `params_host` reads them: no second read)
            let p_ref: Vec<f32> = before.0.iter().flat_map(|t| t.data.iter().copied()).collect();
            let m_ref = first_moments(&before.1);
            params.see(k, rel_err(&params_host(step.mlp()), &p_ref));
            moments.see(k, rel_err(&first_moments(&step.optimizer_state()), &m_ref));
            if k < CONTROL_MINIBATCHES {
                control_params.see(k, rel_err(&params_host(control.mlp()), &p_ref));
                control_moments.see(k, rel_err(&first_moments(&control.optimizer_state()), &m_ref));
            }
            pc_few = reference.predict(&few);
            // the reference's 10k-row predictions where the next minibatch compares them, or the trajectories' end does
            if full(k + 1) || k + 1 == minibatches {
                pc = reference.predict(&refs);
                after.see(k, pred_err(&step.predict(&refs), &pc));
            } else {
                after.see(k, pred_err(&step.predict(&few), &pc_few));
            }
            // every minibatch: a check cut by its limit still reports how far it got
            eprintln!(
                "check vs cpu: reward model, {members} member(s), minibatch {k} at {:.1} s: max errors so far: predictions from the same parameters {:.2e} (1k rows {:.2e}), loss {:.2e}, Adam's first moments after one minibatch {:.2e}, parameters after it {:.2e}, predictions after it {:.2e}",
                t0.elapsed().as_secs_f64(),
                same.max,
                same_few.max,
                loss.max,
                moments.max,
                params.max,
                after.max
            );
        }
        let along_pred = pred_err(&along.predict(&refs), &pc);
        writeln!(
            md,
            "- reward model, {members} member(s) a run ({minibatches} minibatches of 32 pairs, 3x256; predicted rewards on \
             10k rows), from the same state before each minibatch: max relative error of the predictions from the same \
             parameters **{:.2e}** (on 10k rows at the first and last minibatch; on the first 1k rows, at every one, **{:.2e}**), of the minibatch's loss **{:.2e}**, of \
             Adam's first moments after its step (the minibatch's gradient, β1-weighted into the moments before it) **{:.2e}** ({} of the {minibatches} \
             at ≥ 1e-4), of the \
             parameters after its step **{:.2e}** and of the predictions after it **{:.2e}** (10k rows after the last two, 1k before) (first minibatch at ≥ 1e-4: {}, {}, {}, {}, {}, {}); at the start (parameters \
             drawn on the host) parameters {start_params:.2e}, predictions {start_pred:.2e}; along each side's own training, \
             predictions at the end **{along_pred:.2e}**; control (the first {CONTROL_MINIBATCHES} minibatches), CPU against CPU \
             with every input moved by one ulp, Adam's first moments after one minibatch **{:.2e}** ({} of the {CONTROL_MINIBATCHES} at ≥ 1e-4) and the parameters **{:.2e}**; op by op at the start on the 1k rows, each read back (unfused): \
             {}",
            same.max,
            same_few.max,
            loss.max,
            moments.max,
            moments.over,
            params.max,
            after.max,
            same.first(),
            same_few.first(),
            loss.first(),
            moments.first(),
            params.first(),
            after.first(),
            control_moments.max,
            control_moments.over,
            control_params.max,
            stages.join(", ")
        )?;
    }
    Ok(md)
}

/// `qpa bench --matmul-scan SxMxKxN,...`: for each shape, random `a` `[S, M, K]`, `b` `[S, K, N]` and output
/// weights `c` `[S, M, N]`; on the device `y = a · b` and the gradients of `Σ c ⊙ y` with respect to `a` and
/// `b`, at each precision and each [`MatmulWay`] (pieces only where it differs: over one piece's rows;
/// cuBLAS on a CUDA device under `QPA_MATMUL=cublas`, which loads it, also with `a` handed over as a
/// transposed view and with `b` one slot broadcast over `a`'s); against a float64 product on the host on
/// sampled rows (slots first, middle and last; 5 rows and 5 `k` of each). The largest relative error of
/// each, scaled by the float64 values' largest magnitude. Each row is saved (after `head`) as it comes.
fn matmul_scan(device: &Device, shapes: &[String], precisions: &[MatmulPrecision], head: &str, out: Option<&Path>) -> Result<String> {
    use burn::tensor::Int;
    use qpa_learn::nets::{MAX_MATMUL_ROWS, MatmulWay, cublas_runs_on, matmul_as, matmul_way};
    let mut md = String::from(
        "Batched matmuls on the device against float64 on the host, sampled rows (relative errors of y = a·b, of \
         ∂/∂a and ∂/∂b of Σ c⊙y):\n\n| S×M×K×N | S·M | precision | way | y | ∂a | ∂b | s |\n|---|---:|---|---|---:|---:|---:|---:|\n",
    );
    let cublas = cublas_runs_on(device) && matmul_way() == MatmulWay::Cublas;
    if cublas_runs_on(device) && !cublas {
        md.insert_str(0, "(cuBLAS's rows need `QPA_MATMUL=cublas`, which loads it.)\n\n");
    }
    let grad_device = device.clone().autodiff();
    for shape in shapes {
        let dims = shape_arg("--matmul-scan", shape, "SxMxKxN")?;
        let (sl, m, k, n) = (dims[0], dims[1], dims[2], dims[3]);
        let (ha, hb, hc) = (random(sl * m * k, 11), random(sl * k * n, 12), random(sl * m * n, 13));
        let slots: Vec<usize> = {
            let mut v = vec![0, sl / 2, sl - 1];
            v.dedup();
            v
        };
        let pick = |len: usize| -> Vec<usize> {
            let mut v = vec![0, 1.min(len - 1), len / 3, len / 2, len - 1];
            v.sort();
            v.dedup();
            v
        };
        let (rows, ks) = (pick(m), pick(k));
        // float64 on the host at the sampled places, `b` of `b_slots` slots (1: its first slot for every slot
        // of `a`, and its gradient the sum over all of them)
        let reference = |b_slots: usize| {
            let bs = |s: usize| if b_slots == 1 { 0 } else { s };
            let (mut y64, mut ga64, mut gb64) = (Vec::new(), Vec::new(), Vec::new());
            for &s in &slots {
                for &i in &rows {
                    for j in 0..n {
                        y64.push((0..k).map(|q| ha[(s * m + i) * k + q] as f64 * hb[(bs(s) * k + q) * n + j] as f64).sum::<f64>());
                    }
                    for &q in &ks {
                        ga64.push((0..n).map(|j| hc[(s * m + i) * n + j] as f64 * hb[(bs(s) * k + q) * n + j] as f64).sum::<f64>());
                    }
                }
            }
            let gb_slots: Vec<Vec<usize>> = if b_slots == 1 { vec![(0..sl).collect()] } else { slots.iter().map(|&s| vec![s]).collect() };
            for over in &gb_slots {
                for &q in &ks {
                    for j in 0..n {
                        gb64.push(
                            over.iter()
                                .map(|&s| (0..m).map(|i| ha[(s * m + i) * k + q] as f64 * hc[(s * m + i) * n + j] as f64).sum::<f64>())
                                .sum::<f64>(),
                        );
                    }
                }
            }
            (y64, ga64, gb64)
        };
        let (full, broadcast) = (reference(sl), if cublas { Some(reference(1)) } else { None });
        let err = |got: &[f32], want: &[f64]| {
            let scale = want.iter().fold(0f64, |a, x| a.max(x.abs())).max(f64::MIN_POSITIVE);
            got.iter().zip(want).fold(0f64, |a, (&g, &w)| if g.is_nan() { f64::INFINITY } else { a.max((g as f64 - w).abs()) }) / scale
        };
        // (way, `a` as the transposed view of its transpose, `b` one slot; cuBLAS first: burn's matmul
        // compiles and tunes its kernels for each new shape, minutes on a cold cache)
        let mut cases = Vec::new();
        if cublas {
            cases.extend([(MatmulWay::Cublas, false, false), (MatmulWay::Cublas, true, false), (MatmulWay::Cublas, false, true)]);
        }
        cases.push((MatmulWay::Burn, false, false));
        if sl * m > MAX_MATMUL_ROWS {
            cases.push((MatmulWay::Pieces, false, false));
        }
        for &p in precisions {
            for &(way, a_view, b_one) in &cases {
                let t = Instant::now();
                let a = if a_view {
                    // stored [S, K, M], read as its transpose: cuBLAS takes it as it lies (column-major)
                    let at: Vec<f32> = (0..sl * k * m).map(|idx| ha[(idx / (k * m) * m + idx % m) * k + idx / m % k]).collect();
                    Tensor::<3>::from_data(TensorData::new(at, [sl, k, m]), &grad_device).require_grad()
                } else {
                    Tensor::<3>::from_data(TensorData::new(ha.clone(), [sl, m, k]), &grad_device).require_grad()
                };
                let b = match b_one {
                    true => Tensor::<3>::from_data(TensorData::new(hb[..k * n].to_vec(), [1, k, n]), &grad_device),
                    false => Tensor::<3>::from_data(TensorData::new(hb.clone(), [sl, k, n]), &grad_device),
                }
                .require_grad();
                let c = Tensor::<3>::from_data(TensorData::new(hc.clone(), [sl, m, n]), &grad_device);
                let a_read = if a_view { a.clone().swap_dims(1, 2) } else { a.clone() };
                let y = matmul_as(a_read, b.clone(), p, way);
                let grads = (y.clone() * c).sum().backward();
                let (ga, gb) = (a.grad(&grads).context("no gradient for a")?, b.grad(&grads).context("no gradient for b")?);
                let ga = if a_view { ga.swap_dims(1, 2) } else { ga };
                let inner = device.clone();
                let idx = |v: &[usize]| {
                    Tensor::<1, Int>::from_data(TensorData::new(v.iter().map(|&x| x as i64).collect::<Vec<_>>(), [v.len()]), &inner)
                };
                let (si, ri, ki) = (idx(&slots), idx(&rows), idx(&ks));
                let y = to_vec(y.inner().select(0, si.clone()).select(1, ri.clone()));
                let ga = to_vec(ga.select(0, si.clone()).select(1, ri).select(2, ki.clone()));
                let gb = to_vec(if b_one { gb.select(1, ki) } else { gb.select(0, si).select(1, ki) });
                let (y64, ga64, gb64) = if b_one { broadcast.as_ref().expect("broadcast reference") } else { &full };
                let name = match (a_view, b_one) {
                    (true, _) => format!("{way:?}, a as aᵀ's view"),
                    (_, true) => format!("{way:?}, b one slot"),
                    _ => format!("{way:?}"),
                };
                let row = format!(
                    "| {shape} | {} | {} | {name} | {:.2e} | {:.2e} | {:.2e} | {:.2} |",
                    sl * m,
                    p.name(),
                    err(&y, y64),
                    err(&ga, ga64),
                    err(&gb, gb64),
                    t.elapsed().as_secs_f64()
                );
                eprintln!("matmul scan: {row}");
                writeln!(md, "{row}")?;
                save(out, &format!("{head}{md}"))?;
            }
        }
    }
    if cublas {
        writeln!(md, "\nAfter the rows{}", cublas_mapped())?;
    }
    Ok(md)
}

/// A scan's shape argument `shape` of `flag`: as many positive integers, `x`-separated, as `pattern` (e.g.
/// `SxMxKxN`) names; else an error naming the flag, the value and the pattern.
fn shape_arg(flag: &str, shape: &str, pattern: &str) -> Result<Vec<usize>> {
    let want = pattern.split('x').count();
    let words = ["one", "two", "three", "four", "five", "six"];
    shape
        .split('x')
        .map(|v| v.parse::<usize>())
        .collect::<std::result::Result<Vec<_>, _>>()
        .ok()
        .filter(|d| d.len() == want && d.iter().all(|&v| v > 0))
        .with_context(|| {
            format!("{flag} {shape:?}: expected {pattern}, {} positive integers", words.get(want - 1).copied().unwrap_or("several"))
        })
}

/// ReLU MLPs on the device with each way of running their hidden layers against burn's ops
/// ([`qpa_learn::nets::FusedRelu::Off`]) on the same device and precision: the largest difference of the
/// output, of the input's gradient and of the weights' and biases' (over all layers) of `Σ c ⊙ y`, each over
/// the reference's largest magnitude.
fn mlp_scan(device: &Device, shapes: &[String], precisions: &[MatmulPrecision], head: &str, out: Option<&Path>) -> Result<String> {
    use qpa_learn::nets::{Activation, BatchedMlp, FusedRelu, Init, fused_relu_on};
    let mut md = String::from(
        "ReLU MLPs against burn's ops on the same device (QPA_FUSED_RELU=0), largest difference over the reference's \
         largest magnitude, of y and of the gradients of Σ c⊙y:\n\n| S×M×I×H×L×O | precision | way | y | ∂x | ∂w | ∂b | s |\n\
         |---|---|---|---:|---:|---:|---:|---:|\n",
    );
    let parsed = shapes.iter().map(|shape| shape_arg("--mlp-scan", shape, "SxMxIxHxLxO")).collect::<Result<Vec<_>>>()?;
    if fused_relu_on(device) == FusedRelu::Off {
        md.insert_str(0, "(This device runs burn's ops only: the fused ways need cuda with QPA_MATMUL=cublas.)\n\n");
        return Ok(md);
    }
    let grad_device = device.clone().autodiff();
    for (shape, dims) in shapes.iter().zip(parsed) {
        let (sl, m, fan_in, hidden, layers, fan_out) = (dims[0], dims[1], dims[2], dims[3], dims[4], dims[5]);
        let mut rngs: Vec<_> = (0..sl).map(|s| stream(21 + s as u64, Stream::Init, 0)).collect();
        let mlp = BatchedMlp::new(fan_in, hidden, layers, fan_out, Activation::Relu, Init::TorchDefault, &mut rngs, &grad_device);
        let (hx, hc) = (random(sl * m * fan_in, 22), random(sl * m * fan_out, 23));
        for &p in precisions {
            set_matmul_precision(p);
            let run = |way: FusedRelu| -> Result<(f64, [Vec<f32>; 4])> {
                let t = Instant::now();
                let x = Tensor::<3>::from_data(TensorData::new(hx.clone(), [sl, m, fan_in]), &grad_device).require_grad();
                let c = Tensor::<3>::from_data(TensorData::new(hc.clone(), [sl, m, fan_out]), &grad_device);
                let y = mlp.forward_as(x.clone(), way);
                let grads = (y.clone() * c).sum().backward();
                let mut gw = Vec::new();
                let mut gb = Vec::new();
                for l in &mlp.layers {
                    gw.extend(to_vec(l.weight.grad(&grads).context("no gradient for a weight")?));
                    gb.extend(to_vec(l.bias.grad(&grads).context("no gradient for a bias")?));
                }
                let gx = to_vec(x.grad(&grads).context("no gradient for x")?);
                let parts = [to_vec(y.inner()), gx, gw, gb];
                Ok((t.elapsed().as_secs_f64(), parts))
            };
            let (_, want) = run(FusedRelu::Off)?;
            let err = |got: &[f32], want: &[f32]| {
                let scale = want.iter().fold(0f64, |a, &x| a.max(x.abs() as f64)).max(f64::MIN_POSITIVE);
                got.iter().zip(want).fold(0f64, |a, (&g, &w)| if g.is_nan() { f64::INFINITY } else { a.max((g as f64 - w as f64).abs()) })
                    / scale
            };
            for way in [FusedRelu::Off, FusedRelu::Kernel, FusedRelu::Epilogue, FusedRelu::Mlp] {
                let (secs, got) = run(way)?;
                let e: Vec<String> = got.iter().zip(&want).map(|(g, w)| format!("{:.2e}", err(g, w))).collect();
                let row = format!("| {shape} | {} | {way:?} | {} | {secs:.2} |", p.name(), e.join(" | "));
                eprintln!("mlp scan: {row}");
                writeln!(md, "{row}")?;
                save(out, &format!("{head}{md}"))?;
            }
        }
    }
    Ok(md)
}

/// `; cuBLAS mapped from PATH, ...`: the cuBLAS libraries this process has loaded (its memory map), one path
/// each: a second copy beside the located one would show here. Empty where none is loaded (or off Linux).
fn cublas_mapped() -> String {
    let maps = std::fs::read_to_string("/proc/self/maps").unwrap_or_default();
    let mut paths: Vec<&str> = maps.lines().filter_map(|l| l.split_whitespace().nth(5)).filter(|p| p.contains("libcublas")).collect();
    paths.sort();
    paths.dedup();
    if paths.is_empty() { String::new() } else { format!("; cuBLAS mapped from {}", paths.join(", ")) }
}

/// Where two outputs of the same shape `[slots, rows, cols]` first differ by more than 1e-3 of `b`'s largest
/// magnitude: the number of such elements and the first one's (slot, row, col), or "none".
fn first_difference(a: &[f32], b: &[f32], slots: usize, rows: usize) -> String {
    let scale = b.iter().fold(0f32, |m, x| m.max(x.abs())).max(f32::MIN_POSITIVE);
    let cols = a.len() / (slots * rows).max(1);
    // (a NaN on either side counts as a difference)
    let differs = |i: usize| {
        let d = (a[i] - b[i]).abs();
        d.is_nan() || d > 1e-3 * scale
    };
    let bad: Vec<usize> = (0..a.len()).filter(|&i| differs(i)).collect();
    match bad.first() {
        None => "none".into(),
        Some(&i) => format!("{} of {} from (slot {}, row {}, col {})", bad.len(), a.len(), i / (rows * cols), i / cols % rows, i % cols),
    }
}

/// `qpa bench --predict-scan N,...`: R = 3 runs' reward models (30 inputs, 3x256, 3 members a run and 1) on
/// the device and on the CPU backend from the same parameters, predicting the same random rows, at each row
/// count: whole ([`RewardModel::predict`]), op by op ([`RewardModel::predict_stages`], up to one chunk) and in
/// chunks of 1k, 2k and 4k rows. Says at which count, in which op and from which row the device first differs.
fn predict_scan(device: &Device, counts: &[usize]) -> Result<String> {
    let cpu = select(DeviceChoice::Cpu, false)?;
    let (r, d) = (3usize, 30usize);
    let seeds: Vec<u64> = (0..r as u64).collect();
    let longest = counts.iter().copied().max().unwrap_or(0);
    let rows = random(longest * d, 77);
    let mut md = String::from("Reward-model predictions, device vs CPU backend (f32), same parameters (R = 3, 30 inputs, 3x256):\n\n");
    writeln!(md, "| members | rows | whole: rel. error | rows off (of R·rows) | chunks of 1k / 2k / 4k | first op off (op by op) |")?;
    writeln!(md, "|---:|---:|---:|---|---|---|")?;
    for members in [3usize, 1] {
        let rcfg = RewardConfig { ensemble: members, ..Default::default() };
        let (reference, model) = (RewardModel::new(&rcfg, d, &seeds, &cpu), RewardModel::new(&rcfg, d, &seeds, device));
        // the CPU side once, at the longest count (the box's CPU backend is slow): each row's prediction and
        // each op's output per row do not depend on the other rows, so a shorter count's are a prefix per slot
        let all: Vec<&[f32]> = (0..r).map(|_| rows.as_slice()).collect();
        let want_all = reference.predict(&all);
        let staged = longest.min(16_384);
        let want_stages = reference.predict_stages(&(0..r).map(|_| &rows[..staged * d]).collect::<Vec<_>>());
        for &n in counts {
            let x: Vec<&[f32]> = (0..r).map(|_| &rows[..n * d]).collect();
            let want: Vec<f32> = want_all.iter().flat_map(|p| p[..n].iter().copied()).collect();
            let got = model.predict(&x).concat();
            let chunks: Vec<String> =
                [1024, 2048, 4096].iter().map(|&c| format!("{:.2e}", rel_err(&model.predict_in_chunks(&x, c).concat(), &want))).collect();
            let ops = if n <= staged {
                let mut first = "none".to_string();
                for ((name, a), (_, full)) in model.predict_stages(&x).into_iter().zip(&want_stages) {
                    let slots = if name == "mean over members" { r } else { r * members };
                    let cols = full.len() / (slots * staged);
                    let b: Vec<f32> = full.chunks(staged * cols).flat_map(|slot| slot[..n * cols].iter().copied()).collect();
                    let e = rel_err(&a, &b);
                    if e >= 1e-4 {
                        first = format!("{name} ({e:.2e}; {})", first_difference(&a, &b, slots, n));
                        break;
                    }
                }
                first
            } else {
                "– (over one chunk)".into()
            };
            writeln!(
                md,
                "| {members} | {n} | {:.2e} | {} | {} | {ops} |",
                rel_err(&got, &want),
                first_difference(&got, &want, r, n),
                chunks.join(" / ")
            )?;
            eprintln!("predict scan: {members} member(s), {n} rows done");
        }
    }
    Ok(md)
}

/// What the device's allocator holds (reserved pages, the figure that bounds how many runs fit), in GB.
fn memory_gb(device: &Device) -> String {
    match device.memory_pool_usage() {
        Some(u) => format!("{:.2}", u.bytes_reserved as f64 / 1e9),
        None => "–".into(),
    }
}

/// A whole training iteration (env step, act, SAC update, with the method's reward model) of the first
/// group `spec.iteration` expands to, all its runs batched, and the projected wall-clock of the config's
/// whole run. The group trains once, into a temporary folder, to `w + iteration_steps` steps per run, where
/// `w` is where preference learning starts (seed steps plus unsupervised pretraining), with its loop's
/// timing marked at `w + 10`: up to the mark is the warm-up (start-up, compilation, the first session, a
/// first evaluation), after it the steady per-step cost.
fn iteration_row(spec: &BenchSpec, device: &Device, md: &mut String) -> Result<()> {
    use qpa_core::config::Method;
    let sources = qpa_train::configs::read_sources(&spec.iteration)?;
    let plans: Vec<_> = qpa_train::configs::plans(&sources, &spec.iteration_sets)?.into_iter().map(|(_, p)| p).collect();
    let group = qpa_train::group_plans(plans).into_iter().next().context("--iteration: the configs expand to no run")?;
    let c = group[0].config.clone();
    if c.run.method == Method::Prefppo {
        anyhow::bail!("--iteration times the SAC loop; PrefPPO's iteration is a rollout and is not measured here");
    }
    if spec.iteration_steps <= 10 {
        anyhow::bail!("--iteration-steps must be more than 10 (the warm-up run's steps past the start of preference learning)");
    }
    let w = qpa_train::group::preference_start(&c);
    let tmp = std::env::temp_dir().join(format!("qpa-bench-iteration-{}", std::process::id()));
    // One training to w + N, its loop's timing marked at w + 10: before the mark are start-up, every
    // compilation, the first session and a first evaluation (which compiles the evaluation batch) — the
    // warm-up; after it the steady iteration, then the final evaluation, timed on its own.
    let (mark, steps) = (w + 10, w + spec.iteration_steps);
    let mut g = group.clone();
    for p in g.iter_mut() {
        p.config.run.total_steps = steps;
        p.config.run.eval_every = mark;
    }
    let dirs = qpa_train::create_run_dirs(&tmp, &g)?;
    let t0 = Instant::now();
    let s = qpa_train::train_group(
        &g,
        &dirs,
        device,
        &qpa_train::TrainOptions {
            mark_step: Some(mark),
            report_every: Some(250),
            overlap_env: qpa_train::overlap_env_requested(),
            ..Default::default()
        },
    );
    let wall = t0.elapsed().as_secs_f64();
    let _ = std::fs::remove_dir_all(&tmp);
    let s = s?;
    let (t, m) = (&s[0].timing, s[0].timing_at_mark.as_ref().context("--iteration: the training ended before its mark")?);
    eprintln!("iteration run to step {steps}, marked at {mark}: {wall:.1} s ({}); at the mark {:.1} s of the loop", t.line(), m.total);
    // the loop after the mark; its steady steps are that less its evaluations (the final one, and any
    // other N spans)
    let after = t.since(m);
    let evals_after = s[0].evals.iter().filter(|e| e.step > m.steps).count().max(1);
    let steady = after.total - after.eval;
    let per_step = steady / (steps - mark) as f64;
    let eval = after.eval / evals_after as f64; // one compiled evaluation
    // the warm-up: the process's wall-clock up to the mark (everything after it is in the loop's total)
    let w_wall = wall - after.total;
    let evals = c.run.total_steps.div_ceil(c.run.eval_every.max(1));
    let projected = w_wall + per_step * c.run.total_steps.saturating_sub(mark) as f64 + eval * evals.saturating_sub(1) as f64;
    // The later sessions' reward training, which the timed steps do not reach: their minibatches (an upper
    // bound: no early stop) at the cost of one minibatch of this config's reward model for these runs
    // (random pairs, the bench's --obs/--act dimensions; SURF's unlabelled pairs are not in it)
    let configs: Vec<&qpa_core::config::Config> = group.iter().map(|p| &p.config).collect();
    let later = if qpa_train::feedback::uses_preferences(&c) { later_session_minibatches(&configs, w) } else { 0 };
    let (later_cell, later_s) = if later > 0 {
        let (len, windows) = qpa_train::feedback::segment_windows(&c);
        let k = spec.iters.max(2) as u64;
        let (_, t_mb, _) = time_reward_minibatches(&c.reward, spec.obs + spec.act, group.len(), len, windows, k, device);
        let s = later as f64 * t_mb;
        (format!("≤ {later} minibatches × {:.2} ms = {}", t_mb * 1e3, clock(s)), s)
    } else {
        ("none".to_string(), 0.0)
    };
    // where the steady steps' time went
    let pct = |x: f64| 100.0 * x / steady.max(1e-9);
    let parts = [
        ("env", after.env),
        ("act", after.act),
        ("sample", after.sample),
        ("reward", after.reward),
        ("updates", after.updates),
        ("store", after.store),
        ("sessions", after.sessions),
    ];
    let named: f64 = parts.iter().map(|(_, t)| pct(*t)).sum();
    // (of act, the read-back; of updates, their preparation)
    let within = |name: &str| match name {
        "act" => format!(" (read {:.0} %)", pct(after.act_read)),
        "updates" => format!(" (prepare {:.0} %)", pct(after.update_prepare)),
        _ => String::new(),
    };
    let split = parts
        .iter()
        .map(|(name, t)| format!("{name} {:.0} %{}", pct(*t), within(name)))
        .chain([format!("other {:.0} %", 100.0 - named)])
        .collect::<Vec<_>>()
        .join(", ");
    writeln!(
        md,
        "| training iteration | matmul | runs × envs | warm-up run to step {} s | first session s | per step ms (all runs) | steady split | steps/s per run | run-updates/s | projected wall-clock of {} steps | later sessions' reward training | projected with it (at most) |",
        w + 10,
        c.run.total_steps
    )?;
    writeln!(md, "|---|---|---:|---:|---:|---:|---|---:|---:|---:|---:|---:|")?;
    writeln!(
        md,
        "| {} {} ({}) | {} | {} × {} | {w_wall:.1} | {:.1} | {:.2} | {split} | {:.1} | {:.0} | **{}** | {later_cell} | {} |\n",
        c.run.task,
        c.run.method.name(),
        spec.iteration.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(" "),
        qpa_learn::nets::matmul_precision().name(),
        group.len(),
        c.run.envs_per_run,
        m.sessions,
        per_step * 1e3,
        1.0 / per_step,
        group.len() as f64 * c.sac.updates_per_step as f64 / per_step,
        clock(projected),
        clock(projected + later_s)
    )?;
    writeln!(
        md,
        "One training to step {steps}: the warm-up is its wall-clock up to step {mark} (start-up, every compilation, the \
         first session, a first evaluation); the steady per-step cost is its loop's time from there to the end, \
         less the final evaluation. The projection: the warm-up, the steady cost for the rest of the steps, and the \
         final (second, compiled) evaluation's cost for each further `run.eval_every`; later preference sessions \
         are in it only as far as the {} timed steps span them, and the next column bounds their reward training \
         (every session's minibatches with no early stop, at the cost of one minibatch of this reward model timed \
         after the training; relabels are left out: 0.6 s for 15 runs × 500k transitions on an H200). The steady split is of the steady \
         steps' time (sample: the agent's minibatches drawn; reward: r̂ of each step's transitions; updates: the SAC \
         updates queued; store: the replay and query buffers; other: the loop's own checks. A GPU computes \
         asynchronously: the next read-back, usually `act` or `reward`, absorbs queued update work).\n",
        steps - mark
    )?;
    Ok(())
}

/// Time `k` reward-model minibatches of 128 labelled pairs of `len` steps (random data) for `runs` runs at
/// `rc`'s sizes, after as many warm-up minibatches (on a GPU the first calls of new shapes compile, and
/// fused kernels are built only once an op stream has repeated: on an H200, after 2 warm-up minibatches R = 1
/// still took 90 ms a minibatch where R = 5 then took 18, bench/results/2026-12-13-h200-f16-iteration-and-reward.md).
/// Gives the warm-up's seconds, the seconds per timed minibatch, and the trained model.
fn time_reward_minibatches(
    rc: &RewardConfig,
    d: usize,
    runs: usize,
    len: usize,
    windows: WindowSpec,
    k: u64,
    device: &Device,
) -> (f64, f64, RewardModel) {
    let seeds: Vec<u64> = (0..runs as u64).collect();
    let mut model = RewardModel::new(rc, d, &seeds, device);
    let mut prefs = PreferenceBuffer::new(len, d);
    for i in 0..128 {
        prefs.push(&random(len * d, 100 + i), &random(len * d, 300 + i), (i % 2) as f32);
    }
    let data: Vec<RunData> = (0..runs).map(|_| RunData { prefs: &prefs, labeled: 128, unlabeled: None, train: true }).collect();
    // ceil(update · 128 / 128) = `update` minibatches; never stops early
    let train_spec =
        TrainSpec { schedule: RewardSchedule::Iterations, update: k, batch_size: 128, early_stop: 1.01, windows, semi: None, stop: None };
    let mut rngs: Vec<_> = seeds.iter().map(|&s| stream(s, Stream::Feedback, 0)).collect();
    let t0 = Instant::now();
    model.train(&data, &train_spec, &mut rngs);
    let first = t0.elapsed().as_secs_f64();
    let t0 = Instant::now();
    model.train(&data, &train_spec, &mut rngs);
    (first, t0.elapsed().as_secs_f64() / k as f64, model)
}

/// Reward-model minibatches of the sessions after the first of a group's run, `configs` one per run (their
/// budgets may differ), the first session at step `start`: an upper bound, each session's whole schedule
/// with no early stop (`Iterations`: ceil(update · labelled / batch); `Epochs`: update · ceil(labelled /
/// batch)). A session comes every `query.every` steps while a run's budget is left and adds
/// `query.per_session` labels; the runs train in lockstep, so a session costs its largest run's count.
pub(crate) fn later_session_minibatches(configs: &[&qpa_core::config::Config], start: u64) -> u64 {
    let c = configs[0];
    let (q, every) = (c.query.per_session.max(1), c.query.every.max(1));
    let mut total = 0;
    for k in 2u64.. {
        if start + (k - 1) * every >= c.run.total_steps {
            break;
        }
        let session = configs
            .iter()
            .filter(|x| (k - 1) * q < x.query.max_feedback)
            .map(|x| {
                // every pair asked so far is stored and labelled
                let labelled = (k * q).min(x.query.max_feedback);
                planned_minibatches(x.reward.schedule, x.reward.update, labelled, labelled, x.reward.batch_size.max(1) as u64)
            })
            .max();
        match session {
            Some(m) => total += m,
            None => break,
        }
    }
    total
}

/// Seconds as minutes below two hours, else hours.
fn clock(s: f64) -> String {
    if s < 7200.0 { format!("{:.1} min", s / 60.0) } else { format!("{:.1} h", s / 3600.0) }
}

/// Write the table so far: a bench cut short keeps the rows it measured.
fn save(out: Option<&Path>, md: &str) -> Result<()> {
    if let Some(p) = out {
        std::fs::write(p, md).with_context(|| format!("cannot write {}", p.display()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timing_leaves_out_the_calls_that_are_still_getting_faster() {
        // a first call that compiles, then two that still speed up (fusion, autotune), then steady ones
        let slow = [0.2, 0.08, 0.04];
        let mut n = 0;
        let t = time_capped(5, 10.0, || {
            std::thread::sleep(std::time::Duration::from_secs_f64(slow.get(n).copied().unwrap_or(0.002)));
            n += 1;
        });
        assert!(t.first_s >= 0.2);
        let per_call = t.per_call_s.unwrap();
        assert!(per_call < 0.03, "the warm-up calls are not in the timing: {per_call}");
        assert_eq!(t.calls, 5);
        assert!(n >= 3 + 1 + 5, "first, the warm-up until no longer faster, then the timed calls: {n}");
    }

    #[test]
    fn a_nan_on_one_side_is_an_infinite_error_and_on_both_none() {
        assert_eq!(rel_err(&[1.0, 2.0], &[1.0, 4.0]), 0.5);
        assert_eq!(rel_err(&[1.0, f32::NAN], &[1.0, 4.0]), f64::INFINITY);
        assert_eq!(rel_err(&[1.0, 4.0], &[1.0, f32::NAN]), f64::INFINITY);
        assert_eq!(rel_err(&[1.0, f32::NAN], &[1.0, f32::NAN]), 0.0);
    }

    #[test]
    fn later_sessions_count_every_minibatch_of_the_largest_budget_left() {
        let base = qpa_core::config::parse(
            "[run]\ntask = \"nav2d\"\nmethod = \"qpa\"\ntotal_steps = 5000\n[query]\nmax_feedback = 8\nper_session = 1\nevery = 500\n\
             [reward]\nschedule = \"iterations\"\nupdate = 2000\nbatch_size = 128\n",
            &[],
        )
        .unwrap();
        // feedback sessions 2..8 at steps 700..3700 (< 5000), labelled 2..8: ceil(2000 · L / 128) each
        let by_hand: u64 = (2..=8u64).map(|l| (2000 * l).div_ceil(128)).sum();
        assert_eq!(by_hand, 32 + 47 + 63 + 79 + 94 + 110 + 125);
        assert_eq!(later_session_minibatches(&[&base], 200), by_hand);
        // a run with budget 3 beside it adds nothing (its sessions are never the largest), and alone its
        // sessions end when its budget is spent
        let mut small = base.clone();
        small.query.max_feedback = 3;
        assert_eq!(later_session_minibatches(&[&small, &base], 200), by_hand);
        assert_eq!(later_session_minibatches(&[&small], 200), 32 + 47);
        // the run ends before the third session: only the second counts
        let mut short = base.clone();
        short.run.total_steps = 1200;
        assert_eq!(later_session_minibatches(&[&short], 200), 32);
        // epochs: update · ceil(labelled / batch)
        let mut epochs = small.clone();
        epochs.reward.schedule = RewardSchedule::Epochs;
        epochs.reward.update = 50;
        assert_eq!(later_session_minibatches(&[&epochs], 200), 50 + 50);
    }

    #[test]
    fn a_row_whose_warm_call_is_over_the_cap_is_not_timed() {
        let t = time_capped(5, 0.01, || std::thread::sleep(std::time::Duration::from_millis(20)));
        assert_eq!((t.per_call_s, t.calls), (None, 0));
    }
}
