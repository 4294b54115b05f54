//! One batched SAC update at the seed paper's sizes (obs 24, act 6 as walker; 1024x2 ReLU; batch 1024) for
//! R = 1, 4, 16 runs on the CPU backend (flex). Each iteration reads the critic loss back, so the timer
//! stops only after the device finished. `cargo bench -p qpa-learn --bench sac_update`.

use burn::tensor::Device;
use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use rand::Rng as _;
use rand_distr::{Distribution, StandardNormal};

use qpa_core::config::SacConfig;
use qpa_core::replay::Batch;
use qpa_core::rng::{Stream, stream};
use qpa_learn::sac::Sac;

const OBS: usize = 24;
const ACT: usize = 6;

fn batch(runs: usize, b: usize) -> Batch {
    let mut rng = stream(0, Stream::Replay, 0);
    let mut v = |n: usize| (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect::<Vec<_>>();
    Batch {
        runs,
        batch: b,
        obs: v(runs * b * OBS),
        act: v(runs * b * ACT),
        reward: v(runs * b),
        next_obs: v(runs * b * OBS),
        not_done: vec![1.0; runs * b],
        bonus: vec![],
    }
}

fn cpu_sac_update(c: &mut Criterion) {
    let cfg = SacConfig::default();
    let device = Device::flex().autodiff();
    let mut group = c.benchmark_group("cpu_sac_update_paper_size");
    group.sample_size(10);
    for runs in [1usize, 4, 16] {
        let seeds: Vec<u64> = (0..runs as u64).collect();
        let mut sac = Sac::new(&cfg, OBS, ACT, &seeds, &device);
        let data = batch(runs, cfg.batch_size);
        let mut rng = stream(1, Stream::Act, 0);
        let noise: Vec<f32> = (0..runs * cfg.batch_size * ACT).map(|_| StandardNormal.sample(&mut rng)).collect();
        group.throughput(Throughput::Elements(runs as u64)); // run-updates
        group.bench_with_input(BenchmarkId::from_parameter(runs), &runs, |bench, _| {
            bench.iter(|| {
                let m = sac.update(&data, noise.clone(), noise.clone());
                std::hint::black_box(m.to_host().critic_loss);
            })
        });
    }
    group.finish();
}

criterion_group!(benches, cpu_sac_update);
criterion_main!(benches);
