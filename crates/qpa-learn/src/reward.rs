//! The learned reward r̂_ψ(s, a) of every run, as an ensemble: `R` runs × `M` members are `R·M` slots of
//! one batched MLP (3×256 LeakyReLU, tanh output, B-Pref's `gen_net`), trained with the Bradley–Terry loss
//! on the run's own preference buffer, so one call trains all runs' ensembles.
//!
//! Training follows the references' two schedules or a fixed count (see `RewardSchedule`), in lockstep over runs: each run
//! walks its own permutations and stops on its own; a stopped slot sits out of [`MaskedAdam`] untouched.
//! QPA's snippets and SURF's crops are 0/1 windows over the stored segments, drawn afresh for every
//! member and minibatch; the summed reward is taken over the window only, its 0/1 mask made on the device
//! from the window's bounds. The runs' labelled pairs go to the device once a `train` call, and each
//! minibatch selects its rows there, unless they would take more than [`LABELLED_ON_DEVICE_MAX`]
//! (humanoid's 10,000 labels are 352 MB a run); then, and for SURF's unlabelled pool (up to 100 times the
//! labels), minibatches are gathered on the host.

use std::sync::OnceLock;

use burn::module::Module;
use burn::tensor::{Device, Int, Tensor, TensorData};
use rand::seq::SliceRandom;
use rayon::prelude::*;

use qpa_core::config::{RewardConfig, RewardSchedule};
use qpa_core::preference::PreferenceBuffer;
use qpa_core::rng::{Rng, Stream, stream};
use qpa_core::segments::{Window, paired_windows};

use crate::losses::{bradley_terry_ce, bradley_terry_loss};
use crate::nets::{Activation, BatchedMlp, HostMlp, Init, MatmulPrecision, PrecisionScope, tensor3, to_vec};
use crate::params::MaskedAdam;

/// Rows per chunk when predicting over a whole replay buffer.
const PREDICT_CHUNK: usize = 16_384;
/// Values of one run's part of a chunk from which the runs' parts are copied on several threads.
const PARALLEL_COPY: usize = 1 << 16;

/// The most multiply-adds [`RewardModel::predict_few`] computes on the host (over all slots); larger
/// forward passes go to the device. 15 runs of one 3 × 256 member at one row a run are 2.1 M; 2^24 is
/// ~10 ms on one core, and the slots spread over the host's cores.
const HOST_PREDICT_MACS: usize = 1 << 24;

/// Windows over stored segments: `rounds` per pair per minibatch, each pair's two windows sharing a length
/// in `[min_len, max_len]`. `rounds = 1, min = max = stored` is the whole segment (PEBBLE).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WindowSpec {
    pub rounds: usize,
    pub min_len: usize,
    pub max_len: usize,
}

/// SURF's pseudo-labelling.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SemiSupervised {
    /// Confidence needed for a pseudo-label.
    pub threshold: f64,
    /// Unlabelled batch ratio: an iteration takes `mu · batch_size` unlabelled pairs per member, walking a
    /// permutation of the run's pool (SURF's `u_total_batch_index`), fewer at the end of a pass.
    pub mu: usize,
    /// Loss weight λ_u.
    pub lambda: f64,
    /// The steps the teacher would label (the central 50 of 60): pseudo-labels are predicted there.
    pub label_window: Window,
}

/// How one reward update runs.
#[derive(Debug, Clone)]
pub struct TrainSpec {
    pub schedule: RewardSchedule,
    pub update: u64,
    pub batch_size: usize,
    /// Epochs: stop after a pass with accuracy above this. Iterations: stop once the running accuracy is at
    /// least this. Above 1 never stops early (SURF).
    pub early_stop: f64,
    pub windows: WindowSpec,
    pub semi: Option<SemiSupervised>,
    /// Asked before each minibatch: `true` ends the update there, with [`TrainStats::stopped`] set (a stop
    /// request inside a session whose caller checkpointed before it and will run it again on resume).
    pub stop: Option<fn() -> bool>,
}

/// One run's data for a reward update.
pub struct RunData<'a> {
    pub prefs: &'a PreferenceBuffer,
    /// Labels collected so far (sizes the iterations schedule).
    pub labeled: u64,
    /// SURF's unlabelled pairs `[n, 2, len, dim]`.
    pub unlabeled: Option<&'a [f32]>,
    /// Whether this run trains now (its session asked something).
    pub train: bool,
}

/// Per-run outcome of a reward update.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TrainStats {
    /// Training accuracy the stopping rule saw last (mean over members).
    pub accuracy: Vec<f64>,
    /// Mean loss of the last minibatch (mean over members).
    pub loss: Vec<f64>,
    /// Minibatches trained.
    pub iterations: Vec<u64>,
    /// [`TrainSpec::stop`] ended the update before its plan: the models are half-trained.
    pub stopped: bool,
}

/// Minibatches a reward update of one run plans (`Epochs` and `Iterations` may stop earlier on their
/// accuracy): `Epochs`, `update` passes over its `pairs` stored pairs; `Iterations`, ceil(update · labelled /
/// batch) (the references' two schedules); `Minibatches`, `update`.
pub fn planned_minibatches(schedule: RewardSchedule, update: u64, pairs: u64, labelled: u64, batch: u64) -> u64 {
    match schedule {
        RewardSchedule::Epochs => update * pairs.div_ceil(batch),
        RewardSchedule::Iterations => (update * labelled).div_ceil(batch),
        RewardSchedule::Minibatches => update,
    }
}

/// The reward ensembles of a batch of runs. Their matmuls keep f32 operands whatever the process's
/// precision (`--matmul-precision` is for SAC's and PPO's networks). On an H100 with f16 operands
/// (`results/walker_walk-100-h100-2026-12-13-paper-schedule/`), PrefPPO's reward loss went NaN in its fifth
/// session, and every SAC-family walker_walk group failed within an episode of a session. Our guess is that a
/// weight gradient summed over a minibatch's tens of thousands of steps left f16's range. The CPU backend's f16
/// did not reproduce it, so the cause is inferred, not shown. Sessions are a small share of a run's time.
pub struct RewardModel {
    mlp: BatchedMlp,
    /// The parameters on the host, read back at the first [`RewardModel::predict_few`] after they changed
    /// (every assignment to `mlp` clears it).
    host: OnceLock<HostMlp>,
    runs: usize,
    members: usize,
    dim: usize,
    opt: MaskedAdam,
}

impl RewardModel {
    /// Ensembles for one run per seed; `dim` = obs_dim + act_dim. Member m of a run draws its initial
    /// weights from its own sub-stream of the run's init stream.
    pub fn new(cfg: &RewardConfig, dim: usize, seeds: &[u64], device: &Device) -> Self {
        let m = cfg.ensemble;
        let mut rngs: Vec<Rng> = seeds.iter().flat_map(|&s| (0..m as u64).map(move |k| stream(s, Stream::Init, 1000 + k))).collect();
        let mlp = BatchedMlp::new(dim, cfg.hidden_dim, cfg.hidden_layers, 1, Activation::LeakyRelu, Init::TorchDefault, &mut rngs, device);
        let opt = MaskedAdam::new(seeds.len() * m, cfg.lr, 0.9, 0.999, 1e-8);
        RewardModel { mlp, host: OnceLock::new(), runs: seeds.len(), members: m, dim, opt }
    }

    /// The ensembles' network (`R·M` slots, slot `r·M + m` member m of run r).
    pub fn mlp(&self) -> &BatchedMlp {
        &self.mlp
    }

    /// Replace the network; the host's copy goes with the old one.
    fn set_mlp(&mut self, mlp: BatchedMlp) {
        self.mlp = mlp;
        self.host = OnceLock::new();
    }

    pub fn members(&self) -> usize {
        self.members
    }

    /// Parameters and optimizer state on the host (checkpoints).
    pub fn snapshot(&self) -> (Vec<crate::snapshot::HostTensor>, crate::snapshot::AdamState) {
        (crate::snapshot::module_to_host(&self.mlp), self.optimizer_state())
    }

    /// The optimizer's state alone on the host (its moments and step counts), without the parameters.
    pub fn optimizer_state(&self) -> crate::snapshot::AdamState {
        self.opt.state(&self.mlp)
    }

    /// Continue from a [`RewardModel::snapshot`] of a model of the same config and runs.
    pub fn restore(&mut self, params: Vec<crate::snapshot::HostTensor>, opt: crate::snapshot::AdamState) -> crate::Result<()> {
        let device = self.mlp.layers[0].weight.val().device();
        self.set_mlp(crate::snapshot::module_from_host(self.mlp.clone(), params)?);
        self.opt.load_state(&self.mlp, opt, &device)
    }

    /// Run `r`'s ensemble, named `reward.layers.{i}.{weight,bias}` `[M, ..]` (slot m is member m).
    pub fn run_members(&self, r: usize) -> Vec<(String, crate::snapshot::HostTensor)> {
        crate::snapshot::mlp_slots(&self.mlp, "reward", r * self.members, self.members)
    }

    /// Run `r`'s ensemble replaced by a saved one (the names and shapes of [`RewardModel::run_members`]); a
    /// missing tensor or one of other shapes (another member count included) is an error naming it. The
    /// optimizer's state is left as it is.
    pub fn load_run_members(&mut self, r: usize, get: &dyn Fn(&str) -> Option<crate::snapshot::HostTensor>) -> crate::Result<()> {
        if let Some(w) = get("reward.layers.0.weight")
            && w.shape.first() != Some(&self.members)
        {
            let why = format!("{} saved members, this ensemble has {} (reward.ensemble)", w.shape.first().unwrap_or(&0), self.members);
            return Err(crate::LearnError::Saved { name: "reward.layers.0.weight".into(), why });
        }
        self.set_mlp(crate::snapshot::set_mlp_slots(self.mlp.clone(), "reward", r * self.members, get)?);
        Ok(())
    }

    /// Per-step rewards of every slot: `[R·M, N, dim] -> [R·M, N, 1]`.
    fn step_rewards(mlp: &BatchedMlp, x: Tensor<3>) -> Tensor<3> {
        mlp.forward(x).tanh()
    }

    /// `[R, N, dim]` host rows to `[R·M, N, dim]` on `device`, each run's rows repeated for its members.
    fn per_slot(&self, rows: Vec<f32>, n: usize, device: &Device) -> Tensor<3> {
        let (r, m, d) = (self.runs, self.members, self.dim);
        let t: Tensor<4> = Tensor::from_data(TensorData::new(rows, [r, 1, n, d]), device);
        t.expand([r, m, n, d]).reshape([r * m, n, d])
    }

    /// r̂ averaged over each run's members for `rows[r]` (`[n_r, dim]`, lengths may differ).
    pub fn predict(&self, rows: &[&[f32]]) -> Vec<Vec<f32>> {
        self.predict_inner(rows, false, PREDICT_CHUNK).0
    }

    /// [`RewardModel::predict`] (and with `with_std` [`RewardModel::predict_with_std`]'s std; else empty) of a
    /// few rows a run, such as one step's transitions: on the host's copy of the parameters where that is at
    /// most [`HOST_PREDICT_MACS`] multiply-adds, else on the device. The host sums in another order, so the
    /// two agree to f32 rounding (~1e-6 relative) where the device's products are IEEE f32 (cuBLAS, the CPU
    /// backend), not bit for bit; cubecl's own CUDA matmul (`QPA_MATMUL=burn`) rounds its tiles to TF32.
    pub fn predict_few(&self, rows: &[&[f32]], with_std: bool) -> (Vec<Vec<f32>>, Vec<Vec<f32>>) {
        assert_eq!(rows.len(), self.runs);
        let (m, d) = (self.members, self.dim);
        let longest = rows.iter().map(|x| x.len() / d).max().unwrap_or(0);
        if longest == 0 {
            return (vec![Vec::new(); self.runs], vec![Vec::new(); self.runs]);
        }
        let macs: usize = self.mlp.layers.iter().map(|l| l.weight.val().dims()[1] * l.weight.val().dims()[2]).sum();
        if longest * self.runs * m * macs > HOST_PREDICT_MACS {
            return self.predict_inner(rows, with_std, PREDICT_CHUNK);
        }
        let host = self.host.get_or_init(|| HostMlp::of(&self.mlp.valid()));
        // every slot's per-step rewards after tanh, the slots spread over the host's threads
        let rew: Vec<Vec<f32>> =
            (0..self.runs * m).into_par_iter().map(|s| host.forward_slot(s, rows[s / m]).into_iter().map(f32::tanh).collect()).collect();
        let mut means = Vec::with_capacity(self.runs);
        let mut stds = Vec::with_capacity(self.runs);
        for (r, x) in rows.iter().enumerate() {
            let members = &rew[r * m..(r + 1) * m];
            let mean: Vec<f32> = (0..x.len() / d).map(|j| members.iter().map(|v| v[j]).sum::<f32>() / m as f32).collect();
            if with_std {
                let var = |j: usize| members.iter().map(|v| (v[j] - mean[j]).powi(2)).sum::<f32>() / m as f32;
                stds.push((0..mean.len()).map(|j| var(j).sqrt()).collect());
            } else {
                stds.push(Vec::new());
            }
            means.push(mean);
        }
        (means, stds)
    }

    /// [`RewardModel::predict`] with at most `chunk` rows of each run in one forward pass (for comparing
    /// backends at several matmul shapes).
    pub fn predict_in_chunks(&self, rows: &[&[f32]], chunk: usize) -> Vec<Vec<f32>> {
        assert!(chunk > 0, "predict_in_chunks: chunk must be positive");
        self.predict_inner(rows, false, chunk).0
    }

    /// The members' mean and their standard deviation (population std, as numpy's `np.std` in RUNE's
    /// reference: its exploration bonus before the β_t weight), per step of `rows[r]`.
    pub fn predict_with_std(&self, rows: &[&[f32]]) -> (Vec<Vec<f32>>, Vec<Vec<f32>>) {
        self.predict_inner(rows, true, PREDICT_CHUNK)
    }

    /// [`RewardModel::predict`]'s forward pass on `rows[r]` (every run's of one length, at most one chunk), op
    /// by op, each read back to the host before the next: the members' inputs `[R·M, n, dim]`, each layer's
    /// matmul, its bias added, its activation, the per-step rewards after tanh and their mean over members
    /// `[R, 1, n]`. For comparing two backends op by op; the read-backs keep the ops from being fused.
    pub fn predict_stages(&self, rows: &[&[f32]]) -> Vec<(String, Vec<f32>)> {
        let _f32 = PrecisionScope::enter(MatmulPrecision::F32);
        assert_eq!(rows.len(), self.runs);
        let mlp = self.mlp.valid();
        let device = mlp.layers[0].weight.val().device();
        let (r, m, d) = (self.runs, self.members, self.dim);
        let n = rows[0].len() / d;
        assert!(rows.iter().all(|x| x.len() == n * d) && n <= PREDICT_CHUNK, "predict_stages: every run's rows, one length, one chunk");
        let mut x = self.per_slot(rows.concat(), n, &device);
        let mut out = vec![("members' inputs".to_string(), to_vec(x.clone()))];
        let last = mlp.layers.len() - 1;
        for (i, layer) in mlp.layers.iter().enumerate() {
            let y = crate::nets::matmul(x, layer.weight.val());
            out.push((format!("layer {i} matmul"), to_vec(y.clone())));
            x = y + layer.bias.val();
            out.push((format!("layer {i} + bias"), to_vec(x.clone())));
            if i < last {
                x = mlp.activation(x);
                out.push((format!("layer {i} leaky_relu"), to_vec(x.clone())));
            }
        }
        let rew = x.tanh();
        out.push(("tanh".to_string(), to_vec(rew.clone())));
        out.push(("mean over members".to_string(), to_vec(rew.reshape([r, m, n]).mean_dim(1))));
        out
    }

    fn predict_inner(&self, rows: &[&[f32]], with_std: bool, chunk: usize) -> (Vec<Vec<f32>>, Vec<Vec<f32>>) {
        let _f32 = PrecisionScope::enter(MatmulPrecision::F32);
        assert_eq!(rows.len(), self.runs);
        let mlp = self.mlp.valid();
        let device = mlp.layers[0].weight.val().device();
        let (r, m, d) = (self.runs, self.members, self.dim);
        let lens: Vec<usize> = rows.iter().map(|x| x.len() / d).collect();
        let longest = lens.iter().copied().max().unwrap_or(0);
        // Every chunk is queued before any is read back: the device computes one while the host packs the
        // next, and the reads are one per output instead of one per chunk.
        let (mut means, mut stds) = (Vec::new(), Vec::new());
        let mut at = 0;
        while at < longest {
            let c = chunk.min(longest - at);
            // (each run's rows copied on its own thread: a relabel's chunk is ~29 MB for 15 runs, and one
            // thread copying 31 of them kept the device waiting)
            let mut host = vec![0f32; r * c * d];
            let copy = |(k, part): (usize, &mut [f32])| {
                let hi = lens[k].min(at + c);
                if hi > at {
                    part[..(hi - at) * d].copy_from_slice(&rows[k][at * d..hi * d]);
                }
            };
            if c * d >= PARALLEL_COPY && r > 1 {
                host.par_chunks_mut(c * d).enumerate().for_each(copy);
            } else if c * d > 0 {
                host.chunks_mut(c * d).enumerate().for_each(copy);
            }
            let rew = Self::step_rewards(&mlp, self.per_slot(host, c, &device)).reshape([r, m, c]); // [R, M, c]
            let mean_t = rew.clone().mean_dim(1); // [R, 1, c]
            if with_std {
                stds.push((rew - mean_t.clone()).square().mean_dim(1).sqrt()); // [R, 1, c]
            }
            means.push(mean_t);
            at += c;
        }
        // [R, 1, longest] each, on the host; run k's first lens[k] values are its rows'
        let per_run = |parts: Vec<Tensor<3>>| -> Vec<Vec<f32>> {
            if parts.is_empty() {
                return lens.iter().map(|_| Vec::new()).collect();
            }
            let all = to_vec(Tensor::cat(parts, 2));
            lens.iter().enumerate().map(|(k, &n)| all[k * longest..k * longest + n].to_vec()).collect()
        };
        let out = per_run(means);
        let out_std = if with_std { per_run(stds) } else { lens.iter().map(|_| Vec::new()).collect() };
        (out, out_std)
    }

    /// One optimizer step of the runs with `active[r]` on `Σ_j c_j r̂(x_j)`, r̂ the members' mean, for
    /// `rows` `[R, n, dim]` and fixed weights `c` `[R, n]` (MRN's outer gradient, see `mrn.rs`). Uses the
    /// same Adam state as [`RewardModel::train`], as the reference steps `reward_model.opt`.
    pub fn step_weighted(&mut self, rows: Vec<f32>, c: Vec<f32>, n: usize, active: &[bool]) {
        let _f32 = PrecisionScope::enter(MatmulPrecision::F32);
        let (r, m) = (self.runs, self.members);
        assert_eq!(active.len(), r);
        let device = self.mlp.layers[0].weight.val().device();
        let rew = Self::step_rewards(&self.mlp, self.per_slot(rows, n, &device)).reshape([r, m, n]); // [R, M, n]
        let c = Tensor::<3>::from_data(TensorData::new(c, [r, 1, n]), &device);
        let loss = (rew.mean_dim(1) * c).sum();
        let grads = crate::params::loss_grads(loss, &self.mlp);
        let slot_active: Vec<bool> = (0..r * m).map(|s| active[s / m]).collect();
        let mlp = self.opt.step(self.mlp.clone(), grads, &slot_active);
        self.set_mlp(mlp);
    }

    /// P_m[σ1 ≻ σ0] of every member for each run's `n` candidate pairs `pairs[r]` (`[n, 2, len, dim]`):
    /// returns per run `[M, n]`.
    pub fn preference_probs(&self, pairs: &[Vec<f32>], n: usize, len: usize) -> Vec<Vec<f32>> {
        let _f32 = PrecisionScope::enter(MatmulPrecision::F32);
        let mlp = self.mlp.valid();
        let device = mlp.layers[0].weight.val().device();
        let (r, m) = (self.runs, self.members);
        let host: Vec<f32> = pairs.iter().flat_map(|p| p.iter().copied()).collect();
        let rew = Self::step_rewards(&mlp, self.per_slot(host, n * 2 * len, &device)); // [R·M, n·2·len, 1]
        let sums: Tensor<3> = rew.reshape([r * m, n * 2, len]).sum_dim(2).reshape([r * m, n, 2]);
        let z = sums.clone().narrow(2, 1, 1) - sums.narrow(2, 0, 1); // [R·M, n, 1]
        let p = to_vec(burn::tensor::activation::sigmoid(z));
        p.chunks(m * n).map(|c| c.to_vec()).collect()
    }

    /// One reward update of every run with `data[r].train`. `rngs[r]` is run r's feedback stream.
    pub fn train(&mut self, data: &[RunData], spec: &TrainSpec, rngs: &mut [Rng]) -> TrainStats {
        self.train_within(data, spec, rngs, LABELLED_ON_DEVICE_MAX)
    }

    /// [`RewardModel::train`] with the labelled pairs on the device while they take at most `on_device_max`
    /// bytes (see [`Labelled`]).
    fn train_within(&mut self, data: &[RunData], spec: &TrainSpec, rngs: &mut [Rng], on_device_max: usize) -> TrainStats {
        let _f32 = PrecisionScope::enter(MatmulPrecision::F32);
        let (r_n, m_n, d) = (self.runs, self.members, self.dim);
        assert_eq!(data.len(), r_n);
        let slots = r_n * m_n;
        let len = data.iter().map(|x| x.prefs.segment_len()).max().unwrap_or(0);
        let device = self.mlp.layers[0].weight.val().device();
        let n: Vec<usize> = data.iter().map(|x| x.prefs.len()).collect();
        let b = spec.batch_size;

        // Per-run plans and per-slot permutations.
        let mut active: Vec<bool> = (0..r_n).map(|r| data[r].train && n[r] > 0).collect();
        let planned: Vec<u64> =
            (0..r_n).map(|r| planned_minibatches(spec.schedule, spec.update, n[r] as u64, data[r].labeled, b as u64)).collect();
        let mut perm: Vec<Vec<usize>> = (0..slots).map(|s| shuffled(n[s / m_n], &mut rngs[s / m_n])).collect();
        let mut pos = vec![0usize; slots];
        // SURF: each member walks its own permutation of the run's unlabelled pool
        let pair_w = 2 * len * d;
        let nu: Vec<usize> = data.iter().map(|x| x.unlabeled.map_or(0, |u| u.len() / pair_w.max(1))).collect();
        let mut u_walk: Vec<Walk> = match spec.semi {
            // a run that does not train now draws nothing (its stream must not depend on the batch)
            Some(_) => (0..slots).map(|s| Walk::new(if active[s / m_n] { nu[s / m_n] } else { 0 }, &mut rngs[s / m_n])).collect(),
            None => vec![],
        };
        // (only the runs that train now: the others ask for the padding row alone)
        let training: Vec<usize> = (0..r_n).map(|r| if active[r] { n[r] } else { 0 }).collect();
        let pairs = Labelled::new(data, &training, len, d, on_device_max, &device);
        let mut correct = vec![0f64; slots];
        let mut seen = vec![0f64; slots];
        let mut stats = TrainStats { accuracy: vec![0.0; r_n], loss: vec![0.0; r_n], iterations: vec![0; r_n], stopped: false };

        while active.iter().any(|a| *a) {
            if spec.stop.is_some_and(|stop| stop()) {
                stats.stopped = true;
                break;
            }
            // This minibatch's rows per slot.
            let mut rows: Vec<Vec<usize>> = vec![vec![]; slots];
            for s in 0..slots {
                let r = s / m_n;
                if !active[r] {
                    continue;
                }
                let take = match spec.schedule {
                    RewardSchedule::Epochs => b.min(n[r] - pos[s]),
                    RewardSchedule::Iterations | RewardSchedule::Minibatches => {
                        if pos[s] + b.min(n[r]) > n[r] {
                            perm[s] = shuffled(n[r], &mut rngs[r]);
                            pos[s] = 0;
                        }
                        b.min(n[r])
                    }
                };
                rows[s] = perm[s][pos[s]..pos[s] + take].to_vec();
                pos[s] += take;
            }
            let bmax = rows.iter().map(|x| x.len()).max().unwrap();
            let batch = self.gather_labeled(data, &pairs, &rows, bmax, len, spec.windows, rngs);
            let tau = spec.windows.rounds;
            let sa = pairs.rows(data, batch.rows, &device).reshape([slots, bmax * 2 * len, d]);
            let rew = Self::step_rewards(&self.mlp, sa);
            let (s0, s1) = windowed_sums(rew, batch.bounds, slots, tau * bmax, len, &device);
            let y = t2(batch.y, [slots, tau * bmax], &device);
            // the pairs each slot counts: the host's 0/1 weights
            let counts: Vec<f32> = batch.w.chunks(tau * bmax).map(|c| c.iter().sum()).collect();
            let w = t2(batch.w, [slots, tau * bmax], &device);
            let mut loss = bradley_terry_loss(s0.clone(), s1.clone(), y.clone(), w.clone()); // [S]
            if let Some(semi) = spec.semi {
                let mut u_rows: Vec<Vec<usize>> = vec![vec![]; slots];
                for s in 0..slots {
                    let r = s / m_n;
                    if active[r] && nu[r] > 0 {
                        u_rows[s] = u_walk[s].next(semi.mu * b, &mut rngs[r]);
                    }
                }
                if u_rows.iter().any(|u| !u.is_empty()) {
                    loss = loss + self.pseudo_label_loss(data, &u_rows, len, spec.windows, semi, rngs, &device);
                }
            }
            // accuracy: predicted σ1 ≻ σ0 against y > ½ (a ½ label counts as σ0, as B-Pref's soft training)
            let hit = s1.greater(s0).float().equal(y.greater_elem(0.5).float()).float() * w;
            let grads = crate::params::loss_grads(loss.clone().sum(), &self.mlp);
            let slot_active: Vec<bool> = (0..slots).map(|s| active[s / m_n]).collect();
            let mlp = self.opt.step(self.mlp.clone(), grads, &slot_active);
            self.set_mlp(mlp);
            // one read-back a minibatch, after the step is queued: each slot's hits and loss (`[S, 2]`)
            let hit_loss = to_vec(Tensor::cat(vec![hit.sum_dim(1).detach(), loss.detach().reshape([slots, 1])], 1));
            let (hits, losses): (Vec<f32>, Vec<f32>) = hit_loss.chunks(2).map(|x| (x[0], x[1])).unzip();

            for r in 0..r_n {
                if !active[r] {
                    continue;
                }
                stats.iterations[r] += 1;
                stats.loss[r] = (0..m_n).map(|m| losses[r * m_n + m] as f64).sum::<f64>() / m_n as f64;
                for m in 0..m_n {
                    correct[r * m_n + m] += hits[r * m_n + m] as f64;
                    seen[r * m_n + m] += counts[r * m_n + m] as f64;
                }
                let acc = |c: &[f64], s: &[f64]| (0..m_n).map(|m| c[r * m_n + m] / s[r * m_n + m].max(1.0)).sum::<f64>() / m_n as f64;
                match spec.schedule {
                    RewardSchedule::Epochs => {
                        if pos[r * m_n] >= n[r] {
                            // a pass ended: B-Pref's `total_acc > 0.97` check, then fresh permutations
                            let a = acc(&correct, &seen);
                            stats.accuracy[r] = a;
                            for m in 0..m_n {
                                let s = r * m_n + m;
                                correct[s] = 0.0;
                                seen[s] = 0.0;
                                pos[s] = 0;
                                perm[s] = shuffled(n[r], &mut rngs[r]);
                            }
                            if a > spec.early_stop || stats.iterations[r] >= planned[r] {
                                active[r] = false;
                            }
                        }
                    }
                    RewardSchedule::Iterations => {
                        let a = acc(&correct, &seen);
                        stats.accuracy[r] = a;
                        if a >= spec.early_stop || stats.iterations[r] >= planned[r] {
                            active[r] = false;
                        }
                    }
                    RewardSchedule::Minibatches => {
                        stats.accuracy[r] = acc(&correct, &seen);
                        if stats.iterations[r] >= planned[r] {
                            active[r] = false;
                        }
                    }
                }
            }
        }
        stats
    }

    /// Host minibatch of labelled pairs (their rows, see [`Labelled`]) with their windows.
    fn gather_labeled(
        &self,
        data: &[RunData],
        pairs: &Labelled,
        rows: &[Vec<usize>],
        bmax: usize,
        len: usize,
        windows: WindowSpec,
        rngs: &mut [Rng],
    ) -> HostBatch {
        let m_n = self.members;
        let mut out = HostBatch::with_capacity(rows.len(), windows.rounds, bmax);
        for (s, idx) in rows.iter().enumerate() {
            let prefs = data[s / m_n].prefs;
            out.rows.extend((0..bmax).map(|k| pairs.row(s / m_n, idx.get(k).copied())));
            for _ in 0..windows.rounds {
                for k in 0..bmax {
                    // padding rows draw nothing: a run's stream must not depend on the other runs' sizes
                    let (w0, w1) = if k < idx.len() {
                        paired_windows(len, windows.min_len, windows.max_len, &mut rngs[s / m_n])
                    } else {
                        (Window::full(len), Window::full(len))
                    };
                    w0.bounds_into(&mut out.bounds);
                    w1.bounds_into(&mut out.bounds);
                    match idx.get(k) {
                        Some(&i) => {
                            out.y.push(prefs.labels()[i]);
                            out.w.push(1.0);
                        }
                        None => {
                            out.y.push(0.0);
                            out.w.push(0.0);
                        }
                    }
                }
            }
        }
        out
    }

    /// SURF's unlabelled term on the pool rows `u_rows` of each slot: pseudo-labels predicted (no gradient)
    /// on the label window, the loss taken on cropped windows, `λ_u · mean(CE · confident)` over all of the
    /// slot's unlabelled rows: `[S]` (0 for a slot without rows).
    fn pseudo_label_loss(
        &self,
        data: &[RunData],
        u_rows: &[Vec<usize>],
        len: usize,
        windows: WindowSpec,
        semi: SemiSupervised,
        rngs: &mut [Rng],
        device: &Device,
    ) -> Tensor<1> {
        let (d, m_n) = (self.dim, self.members);
        let slots = u_rows.len();
        let bu = u_rows.iter().map(|u| u.len()).max().unwrap_or(0);
        let pair_w = 2 * len * d;
        let mut sa = Vec::with_capacity(slots * bu * pair_w);
        let mut crop = Vec::with_capacity(slots * bu * 4);
        let mut label_bounds = Vec::with_capacity(slots * bu * 4);
        let mut w = Vec::with_capacity(slots * bu);
        for (s, idx) in u_rows.iter().enumerate() {
            let r = s / m_n;
            let pool = data[r].unlabeled.unwrap_or(&[]);
            for q in 0..bu {
                // padding rows (a slot with fewer rows than the largest) draw nothing
                let live = q < idx.len();
                if live {
                    let i = idx[q];
                    sa.extend_from_slice(&pool[i * pair_w..(i + 1) * pair_w]);
                } else {
                    sa.extend(std::iter::repeat_n(0.0, pair_w));
                }
                let (w0, w1) = if live {
                    paired_windows(len, windows.min_len, windows.max_len, &mut rngs[r])
                } else {
                    (Window::full(len), Window::full(len))
                };
                w0.bounds_into(&mut crop);
                w1.bounds_into(&mut crop);
                semi.label_window.bounds_into(&mut label_bounds);
                semi.label_window.bounds_into(&mut label_bounds);
                w.push(if live { 1.0 } else { 0.0 });
            }
        }
        let rew = Self::step_rewards(&self.mlp, tensor3(sa, [slots, bu * 2 * len, d], device));
        let (c0, c1) = windowed_sums(rew.clone().detach(), label_bounds, slots, bu, len, device);
        let p1 = burn::tensor::activation::sigmoid(c1 - c0); // [S, bu]
        let pseudo = p1.clone().greater_elem(0.5).float();
        let confident = p1.clone().max_pair(p1.neg() + 1.0).greater_equal_elem(semi.threshold).float();
        let (u0, u1) = windowed_sums(rew, crop, slots, bu, len, device);
        let w = t2(w, [slots, bu], device);
        // mean over every unlabelled row (unconfident ones count in the denominator: SURF's `mean(ce * mask)`)
        let ce = bradley_terry_ce(u0, u1, pseudo) * confident * w.clone();
        (ce.sum_dim(1) / w.sum_dim(1).clamp_min(1.0)).flatten(0, 1) * semi.lambda
    }
}

/// The most bytes of labelled pairs a `train` call puts on the device for the whole call (1 GiB).
pub const LABELLED_ON_DEVICE_MAX: usize = 1 << 30;

/// Where a `train` call's minibatches read the labelled pairs. A pair is named by its row: run `r`'s pair
/// `i` is row `r·N + i`, with N the largest run's count, and row `R·N` is a padding row of zeros.
struct Labelled {
    /// N
    most: usize,
    /// R
    runs: usize,
    /// floats a pair: `2·len·dim`
    pair_w: usize,
    /// Every run's pairs, `[R·N + 1, 2·len·dim]`, uploaded once: a minibatch then uploads only its rows'
    /// numbers (at R = 15, 128 pairs of 50 steps and dim 30, 23 MB fewer a minibatch). `None` over
    /// [`LABELLED_ON_DEVICE_MAX`]: each minibatch's pairs are gathered on the host and uploaded.
    on_device: Option<Tensor<2>>,
}

impl Labelled {
    fn new(data: &[RunData], n: &[usize], len: usize, d: usize, max_bytes: usize, device: &Device) -> Self {
        let (pair_w, most, runs) = (2 * len * d, n.iter().copied().max().unwrap_or(0), data.len());
        let rows = runs * most + 1;
        let on_device = (rows * pair_w * size_of::<f32>() <= max_bytes).then(|| {
            let mut host = Vec::with_capacity(rows * pair_w);
            for (x, &k) in data.iter().zip(n) {
                host.extend_from_slice(&x.prefs.pairs()[..k * pair_w]);
                host.extend(std::iter::repeat_n(0.0, (most - k) * pair_w));
            }
            host.extend(std::iter::repeat_n(0.0, pair_w));
            Tensor::from_data(TensorData::new(host, [rows, pair_w]), device)
        });
        Labelled { most, runs, pair_w, on_device }
    }

    /// The row of run `r`'s pair `i`, or of the padding row for `None`.
    fn row(&self, r: usize, i: Option<usize>) -> i64 {
        i.map_or(self.runs * self.most, |i| r * self.most + i) as i64
    }

    /// The pairs of `rows`, `[rows.len(), 2·len·dim]`.
    fn rows(&self, data: &[RunData], rows: Vec<i64>, device: &Device) -> Tensor<2> {
        let k = rows.len();
        if let Some(pairs) = &self.on_device {
            return pairs.clone().select(0, Tensor::<1, Int>::from_data(TensorData::new(rows, [k]), device));
        }
        let pair_w = self.pair_w;
        let mut sa = Vec::with_capacity(k * pair_w);
        for row in rows.into_iter().map(|x| x as usize) {
            if row == self.runs * self.most {
                sa.extend(std::iter::repeat_n(0.0, pair_w));
            } else {
                let i = row % self.most;
                sa.extend_from_slice(&data[row / self.most].prefs.pairs()[i * pair_w..(i + 1) * pair_w]);
            }
        }
        Tensor::from_data(TensorData::new(sa, [k, pair_w]), device)
    }
}

/// Host arrays of one labelled minibatch.
struct HostBatch {
    /// `[S, B]`: each pair's row (see [`Labelled`])
    rows: Vec<i64>,
    /// `[S, rounds, B, 2, 2]`: each window's `[start, end)`
    bounds: Vec<f32>,
    /// `[S, rounds, B]`
    y: Vec<f32>,
    /// `[S, rounds, B]`
    w: Vec<f32>,
}

impl HostBatch {
    fn with_capacity(slots: usize, rounds: usize, b: usize) -> Self {
        HostBatch {
            rows: Vec::with_capacity(slots * b),
            bounds: Vec::with_capacity(slots * rounds * b * 4),
            y: Vec::with_capacity(slots * rounds * b),
            w: Vec::with_capacity(slots * rounds * b),
        }
    }
}

/// Sum per-step rewards `[S, B·2·len, 1]` over windows given by their bounds `[S, K, B, 2, 2]` (K windows
/// per pair, each `[start, end)`, see [`Window::bounds_into`]): returns (Σ σ0, Σ σ1), each `[S, K·B]`.
/// `kb` = K·B. The 0/1 masks are made on the device from the bounds, so a minibatch uploads two numbers a
/// window rather than one a stored step (15 MB at R = 15 with QPA's 20 snippets).
fn windowed_sums(rew: Tensor<3>, bounds: Vec<f32>, slots: usize, kb: usize, len: usize, device: &Device) -> (Tensor<2>, Tensor<2>) {
    let b = rew.dims()[1] / (2 * len);
    let k = kb / b;
    let rew: Tensor<4> = rew.reshape([slots, 1, b * 2, len]); // [S, 1, B·2, len]
    let shape = [slots, k, b * 2, len];
    let bounds: Tensor<4> = Tensor::from_data(TensorData::new(bounds, [slots, k, b * 2, 2]), device);
    let (start, end) = (bounds.clone().narrow(3, 0, 1).expand(shape), bounds.narrow(3, 1, 1).expand(shape));
    let t: Tensor<4> = Tensor::<1, Int>::arange(0..len as i64, device).float().reshape([1, 1, 1, len]).expand(shape);
    let mask = t.clone().greater_equal(start).bool_and(t.lower(end)).float();
    let sums: Tensor<3> = (rew * mask).sum_dim(3).reshape([slots, kb, 2]); // [S, K·B, 2]
    let s0 = sums.clone().narrow(2, 0, 1).reshape([slots, kb]);
    let s1 = sums.narrow(2, 1, 1).reshape([slots, kb]);
    (s0, s1)
}

fn t2(v: Vec<f32>, shape: [usize; 2], device: &Device) -> Tensor<2> {
    Tensor::from_data(TensorData::new(v, shape), device)
}

/// Batches from a permutation of `0..n`, walked in order (SURF's unlabelled batches): each `next(k)` is the
/// next `k` indices, fewer where the pass ends, after which a fresh permutation starts.
struct Walk {
    perm: Vec<usize>,
    pos: usize,
}

impl Walk {
    fn new(n: usize, rng: &mut Rng) -> Self {
        Walk { perm: shuffled(n, rng), pos: 0 }
    }

    fn next(&mut self, k: usize, rng: &mut Rng) -> Vec<usize> {
        let n = self.perm.len();
        let take = k.min(n - self.pos);
        let out = self.perm[self.pos..self.pos + take].to_vec();
        self.pos += take;
        if self.pos == n {
            self.perm = shuffled(n, rng);
            self.pos = 0;
        }
        out
    }
}

fn shuffled(n: usize, rng: &mut Rng) -> Vec<usize> {
    let mut p: Vec<usize> = (0..n).collect();
    p.shuffle(rng);
    p
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng as _;

    #[test]
    fn window_sums_made_from_bounds_on_the_device_are_the_rewards_inside_each_window() {
        let device = Device::flex();
        let (slots, k, b, len) = (2, 3, 4, 7);
        let mut rng = stream(5, Stream::Feedback, 0);
        let rew: Vec<f32> = (0..slots * b * 2 * len).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        let mut bounds = vec![];
        let mut want = vec![[0f32; 2]; slots * k * b];
        for s in 0..slots {
            for kk in 0..k {
                for j in 0..b {
                    let (w0, w1) = paired_windows(len, 2, 5, &mut rng);
                    for (side, w) in [w0, w1].into_iter().enumerate() {
                        w.bounds_into(&mut bounds);
                        let at = (s * b + j) * 2 * len + side * len;
                        want[(s * k + kk) * b + j][side] = rew[at + w.start..at + w.start + w.len].iter().sum();
                    }
                }
            }
        }
        let rew = tensor3(rew, [slots, b * 2 * len, 1], &device);
        let (s0, s1) = windowed_sums(rew, bounds, slots, k * b, len, &device);
        let (s0, s1) = (to_vec(s0), to_vec(s1));
        for (i, w) in want.iter().enumerate() {
            assert!((s0[i] - w[0]).abs() < 1e-5 && (s1[i] - w[1]).abs() < 1e-5, "window {i}: {} {} against {w:?}", s0[i], s1[i]);
        }
    }

    #[test]
    fn a_few_rows_predicted_on_the_host_match_the_devices_prediction() {
        let mut rng = stream(9, Stream::Feedback, 0);
        for members in [1, 3] {
            let model = RewardModel::new(&cfg(members), 4, &[0, 1, 2], &Device::flex());
            // runs of 2, 1 and 0 rows
            let rows: Vec<Vec<f32>> = [2, 1, 0].iter().map(|&n| (0..n * 4).map(|_| rng.random_range(-2.0f32..2.0)).collect()).collect();
            let refs: Vec<&[f32]> = rows.iter().map(|x| x.as_slice()).collect();
            let (mean, std) = model.predict_with_std(&refs);
            let (host_mean, host_std) = model.predict_few(&refs, true);
            let (plain, empty) = model.predict_few(&refs, false);
            assert_eq!(host_mean, plain, "{members} members");
            assert!(empty.iter().all(|v| v.is_empty()), "no std asked for");
            for r in 0..3 {
                assert_eq!(host_mean[r].len(), rows[r].len() / 4, "run {r}'s rows");
                for (j, (a, b)) in mean[r].iter().zip(&host_mean[r]).enumerate() {
                    assert!((a - b).abs() <= 1e-6 * (1.0 + a.abs()), "{members} members, run {r}, row {j}: mean {b} against {a}");
                }
                for (j, (a, b)) in std[r].iter().zip(&host_std[r]).enumerate() {
                    assert!((a - b).abs() <= 1e-5, "{members} members, run {r}, row {j}: std {b} against {a}");
                }
            }
        }
    }

    #[test]
    fn the_hosts_copy_of_the_reward_model_follows_its_training() {
        let device = Device::flex().autodiff();
        let mut model = RewardModel::new(&cfg(2), 4, &[0, 1], &device);
        let rows: Vec<Vec<f32>> = (0..2).map(|r| (0..3 * 4).map(|i| ((i + r) as f32 * 0.41).sin()).collect()).collect();
        let refs: Vec<&[f32]> = rows.iter().map(|x| x.as_slice()).collect();
        let before = model.predict_few(&refs, false).0;
        // a weighted step of run 0 alone (MRN's outer step), then a checkpoint restored
        model.step_weighted(rows.concat(), vec![1.0; 6], 3, &[true, false]);
        let after = model.predict_few(&refs, false).0;
        let device_after = model.predict(&refs);
        assert!(after[0].iter().zip(&before[0]).any(|(a, b)| a != b), "run 0's r̂ moved on the host too");
        assert_eq!(after[1], before[1], "run 1 sat out");
        for (a, b) in after[0].iter().zip(&device_after[0]) {
            assert!((a - b).abs() <= 1e-6 * (1.0 + a.abs()), "host {a} against the device's {b} after the step");
        }
        let (params, opt) = model.snapshot();
        let fresh = RewardModel::new(&cfg(2), 4, &[0, 1], &device);
        let mut restored = RewardModel::new(&cfg(2), 4, &[0, 1], &device);
        assert_eq!(restored.predict_few(&refs, false).0, fresh.predict_few(&refs, false).0);
        restored.restore(params, opt).unwrap();
        assert_eq!(restored.predict_few(&refs, false).0, after, "a restored model predicts with the restored weights");
    }

    #[test]
    fn the_op_by_op_forward_pass_ends_where_predict_does() {
        let model = RewardModel::new(&cfg(3), 4, &[0, 1], &Device::flex());
        let mut rng = stream(8, Stream::Feedback, 0);
        let rows: Vec<Vec<f32>> = (0..2).map(|_| (0..5 * 4).map(|_| rng.random_range(-1.0f32..1.0)).collect()).collect();
        let refs: Vec<&[f32]> = rows.iter().map(|x| x.as_slice()).collect();
        let stages = model.predict_stages(&refs);
        let names: Vec<&str> = stages.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(names.first(), Some(&"members' inputs"));
        assert_eq!(names.len(), 1 + 3 * 3 + 2 + 2, "inputs, 4 layers (matmul, + bias; leaky_relu but the last), tanh, mean: {names:?}");
        // each run's rows fed to its 3 members
        assert_eq!(stages[0].1.len(), 2 * 3 * 5 * 4);
        assert_eq!(&stages[0].1[5 * 4..2 * 5 * 4], rows[0].as_slice());
        assert_eq!(&stages[0].1[3 * 5 * 4..4 * 5 * 4], rows[1].as_slice());
        let want: Vec<f32> = model.predict(&refs).concat();
        let got = &stages.last().unwrap().1;
        assert!(got.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-6), "{got:?} against {want:?}");
    }

    #[test]
    fn predictions_in_chunks_are_the_rows_own_whatever_the_chunk_and_the_runs_lengths() {
        let model = RewardModel::new(&cfg(3), 4, &[0, 1], &Device::flex());
        let mut rng = stream(9, Stream::Feedback, 0);
        // run 0 has 7 rows, run 1 has 2: the shorter run's chunks are padded past its end
        let rows: Vec<Vec<f32>> = [7, 2].iter().map(|&n| (0..n * 4).map(|_| rng.random_range(-1.0f32..1.0)).collect()).collect();
        let refs: Vec<&[f32]> = rows.iter().map(|x| x.as_slice()).collect();
        // each row alone, as the one row of its run
        let alone: Vec<Vec<f32>> = (0..2)
            .map(|k| {
                (0..rows[k].len() / 4)
                    .map(|i| {
                        let one: Vec<Vec<f32>> = (0..2).map(|j| if j == k { rows[k][i * 4..i * 4 + 4].to_vec() } else { vec![] }).collect();
                        model.predict(&one.iter().map(|x| x.as_slice()).collect::<Vec<_>>())[k][0]
                    })
                    .collect()
            })
            .collect();
        for chunk in [1, 3, 7, 1000] {
            let got = model.predict_in_chunks(&refs, chunk);
            assert_eq!(got.iter().map(|x| x.len()).collect::<Vec<_>>(), vec![7, 2], "chunk {chunk}");
            for k in 0..2 {
                assert!(
                    got[k].iter().zip(&alone[k]).all(|(a, b)| (a - b).abs() < 1e-6),
                    "chunk {chunk}, run {k}: {:?} against {:?}",
                    got[k],
                    alone[k]
                );
            }
        }
        let (mean, std) = model.predict_with_std(&refs);
        assert_eq!(mean, model.predict(&refs));
        assert_eq!(std.iter().map(|x| x.len()).collect::<Vec<_>>(), vec![7, 2]);
        assert!(std.concat().iter().all(|s| *s >= 0.0 && s.is_finite()));
        // chunks large enough for the runs' rows to be copied on several threads give each run its own rows'
        let rows: Vec<Vec<f32>> =
            [PARALLEL_COPY / 4 + 5, 3].iter().map(|&n| (0..n * 4).map(|_| rng.random_range(-1.0f32..1.0)).collect()).collect();
        let refs: Vec<&[f32]> = rows.iter().map(|x| x.as_slice()).collect();
        let (parallel, serial) = (model.predict_in_chunks(&refs, PARALLEL_COPY / 4), model.predict_in_chunks(&refs, 1000));
        assert_eq!(parallel.iter().map(|x| x.len()).collect::<Vec<_>>(), vec![PARALLEL_COPY / 4 + 5, 3]);
        for k in 0..2 {
            assert!(parallel[k].iter().zip(&serial[k]).all(|(a, b)| (a - b).abs() < 1e-6), "run {k}");
        }
    }

    #[test]
    fn a_runs_saved_ensemble_predicts_in_another_model_as_it_did() {
        let device = Device::flex();
        let trained = RewardModel::new(&cfg(3), 4, &[0, 1], &device);
        let saved: std::collections::BTreeMap<_, _> = trained.run_members(1).into_iter().collect();
        assert_eq!(saved["reward.layers.0.weight"].shape[0], 3, "one slot per member");
        let mut alone = RewardModel::new(&cfg(3), 4, &[5], &device);
        alone.load_run_members(0, &|n| saved.get(n).cloned()).unwrap();
        let rows: Vec<f32> = (0..6 * 4).map(|i| (i as f32 * 0.3).cos()).collect();
        assert_eq!(alone.predict(&[&rows]), trained.predict(&[&rows, &rows])[1..]);
        // another member count is named as such
        let mut one = RewardModel::new(&cfg(1), 4, &[5], &device);
        let err = one.load_run_members(0, &|n| saved.get(n).cloned()).unwrap_err().to_string();
        assert!(err.contains("3 saved members, this ensemble has 1"), "{err}");
    }

    #[test]
    fn unlabelled_batches_walk_a_permutation_and_end_each_pass_short() {
        let mut rng = qpa_core::rng::stream(3, qpa_core::rng::Stream::Feedback, 0);
        let mut walk = Walk::new(10, &mut rng);
        let sizes: Vec<usize> = (0..6).map(|_| walk.next(4, &mut rng).len()).collect();
        assert_eq!(sizes, vec![4, 4, 2, 4, 4, 2]);
        // one pass holds every pool row once
        let mut walk = Walk::new(10, &mut rng);
        let mut pass: Vec<usize> = (0..3).flat_map(|_| walk.next(4, &mut rng)).collect();
        pass.sort();
        assert_eq!(pass, (0..10).collect::<Vec<_>>());
    }
    use qpa_core::config::RewardConfig;

    /// Pairs of random segments labelled by a known reward r(x) = x₀ − x₁ (perfectly rational teacher).
    fn synthetic(n: usize, len: usize, dim: usize, seed: u64) -> PreferenceBuffer {
        let mut rng = stream(seed, Stream::Feedback, 9);
        let mut b = PreferenceBuffer::new(len, dim);
        for _ in 0..n {
            let s0: Vec<f32> = (0..len * dim).map(|_| rng.random_range(-1.0f32..1.0)).collect();
            let s1: Vec<f32> = (0..len * dim).map(|_| rng.random_range(-1.0f32..1.0)).collect();
            let ret = |s: &[f32]| s.chunks(dim).map(|x| x[0] - x[1]).sum::<f32>();
            b.push(&s0, &s1, if ret(&s0) < ret(&s1) { 1.0 } else { 0.0 });
        }
        b
    }

    fn cfg(ensemble: usize) -> RewardConfig {
        RewardConfig { ensemble, hidden_dim: 32, batch_size: 16, ..Default::default() }
    }

    fn spec(schedule: RewardSchedule, update: u64, early_stop: f64, windows: WindowSpec) -> TrainSpec {
        TrainSpec { schedule, update, batch_size: 16, early_stop, windows, semi: None, stop: None }
    }

    #[test]
    fn bradley_terry_training_recovers_a_linear_reward() {
        let device = Device::flex().autodiff();
        let prefs = synthetic(64, 5, 3, 0);
        let mut model = RewardModel::new(&cfg(2), 3, &[0], &device);
        let spec = spec(RewardSchedule::Epochs, 200, 0.99, WindowSpec { rounds: 1, min_len: 5, max_len: 5 });
        let data = [RunData { prefs: &prefs, labeled: 64, unlabeled: None, train: true }];
        let stats = model.train(&data, &spec, &mut [stream(0, Stream::Feedback, 0)]);
        assert!(stats.accuracy[0] > 0.9, "{stats:?}");
        // Held-out pairs are ranked right too.
        let test = synthetic(50, 5, 3, 1);
        let p = model.preference_probs(&[test.pairs().to_vec()], 50, 5);
        let right = (0..50).filter(|&i| (p[0][i] > 0.5) == (test.labels()[i] > 0.5)).count();
        assert!(right >= 40, "{right}/50 held-out pairs ranked right");
    }

    #[test]
    fn a_run_trained_alone_equals_the_same_run_in_a_batch_and_idle_runs_stay_put() {
        let device = Device::flex().autodiff();
        let (a, b) = (synthetic(20, 4, 2, 2), synthetic(40, 4, 2, 3));
        let spec = spec(RewardSchedule::Iterations, 30, 0.98, WindowSpec { rounds: 3, min_len: 2, max_len: 3 });
        let mut alone = RewardModel::new(&cfg(2), 2, &[5], &device);
        let sa =
            alone.train(&[RunData { prefs: &a, labeled: 20, unlabeled: None, train: true }], &spec, &mut [stream(5, Stream::Feedback, 0)]);

        let mut batch = RewardModel::new(&cfg(2), 2, &[7, 5, 8], &device);
        let idle_before = to_vec(batch.mlp.layers[0].weight.val());
        let data = [
            RunData { prefs: &b, labeled: 40, unlabeled: None, train: true },
            RunData { prefs: &a, labeled: 20, unlabeled: None, train: true },
            RunData { prefs: &b, labeled: 40, unlabeled: None, train: false },
        ];
        let mut rngs = vec![stream(7, Stream::Feedback, 0), stream(5, Stream::Feedback, 0), stream(8, Stream::Feedback, 0)];
        let sb = batch.train(&data, &spec, &mut rngs);
        assert_eq!(sa.iterations[0], sb.iterations[1]);
        assert!((sa.accuracy[0] - sb.accuracy[1]).abs() < 1e-9 && (sa.loss[0] - sb.loss[1]).abs() < 1e-5 * sa.loss[0].abs().max(1e-3));
        let (wa, wb) = (to_vec(alone.mlp.layers[0].weight.val()), to_vec(batch.mlp.layers[0].weight.val()));
        let per_slot = wa.len() / 2;
        for i in 0..wa.len() {
            assert!((wa[i] - wb[2 * per_slot + i]).abs() <= 1e-5 * wa[i].abs().max(1e-3), "weight {i}");
        }
        // run 2 did not train: its two member slots are exactly as initialised
        assert_eq!(&wb[4 * per_slot..], &idle_before[4 * per_slot..]);
        assert_eq!(sb.iterations[2], 0);
    }

    #[test]
    fn labelled_pairs_kept_on_the_device_train_exactly_as_pairs_gathered_on_the_host() {
        let device = Device::flex().autodiff();
        let (a, b, c) = (synthetic(20, 4, 2, 2), synthetic(35, 4, 2, 3), synthetic(50, 4, 2, 4));
        let spec = spec(RewardSchedule::Iterations, 30, 1.01, WindowSpec { rounds: 3, min_len: 2, max_len: 3 });
        // (the third run, the largest, does not train in this call)
        let data = [
            RunData { prefs: &a, labeled: 20, unlabeled: None, train: true },
            RunData { prefs: &b, labeled: 35, unlabeled: None, train: true },
            RunData { prefs: &c, labeled: 50, unlabeled: None, train: false },
        ];
        let trained = |max_bytes: usize| {
            let mut m = RewardModel::new(&cfg(2), 2, &[4, 9, 6], &device);
            let mut rngs = vec![stream(4, Stream::Feedback, 0), stream(9, Stream::Feedback, 0), stream(6, Stream::Feedback, 0)];
            let stats = m.train_within(&data, &spec, &mut rngs, max_bytes);
            (stats.loss, stats.accuracy, stats.iterations, to_vec(m.mlp.layers[0].weight.val()))
        };
        // usize::MAX: every pair on the device; 0: every minibatch gathered on the host
        let (on_device, on_host) = (trained(usize::MAX), trained(0));
        assert!(on_device.2[..2].iter().all(|&i| i > 0) && on_device.2[2] == 0, "{:?}", on_device.2);
        assert_eq!(on_device, on_host);
    }

    #[test]
    fn the_reward_model_keeps_f32_operands_when_the_networks_use_f16() {
        let device = Device::flex().autodiff();
        let prefs = synthetic(24, 4, 2, 6);
        let spec = spec(RewardSchedule::Iterations, 20, 1.01, WindowSpec { rounds: 2, min_len: 3, max_len: 4 });
        let test = synthetic(10, 4, 2, 7);
        let trained = |f16: bool| {
            let _scope = f16.then(|| PrecisionScope::enter(MatmulPrecision::F16));
            assert_eq!(crate::nets::matmul_precision(), if f16 { MatmulPrecision::F16 } else { MatmulPrecision::F32 });
            let mut model = RewardModel::new(&cfg(2), 2, &[3], &device);
            let data = [RunData { prefs: &prefs, labeled: 24, unlabeled: None, train: true }];
            let stats = model.train(&data, &spec, &mut [stream(3, Stream::Feedback, 0)]);
            let rows = test.pairs().to_vec();
            (
                stats.loss,
                model.predict(&[&rows]),
                model.preference_probs(std::slice::from_ref(&rows), 10, 4),
                to_vec(model.mlp.layers[0].weight.val()),
            )
        };
        let (plain, under_f16) = (trained(false), trained(true));
        assert_eq!(plain, under_f16, "the same numbers, bit for bit");
        // the scope ended with the closure: this thread is back at the process's precision
        assert_eq!(crate::nets::matmul_precision(), MatmulPrecision::F32);
        // and under an f16 scope a network's matmul does round its operands (so the equality above means something)
        let _f16 = PrecisionScope::enter(MatmulPrecision::F16);
        let a = Tensor::<2>::from_data(TensorData::new(vec![1.0f32 + 1e-4, 3.0, 0.1, 7.0], [2, 2]), &device);
        let exact = to_vec(crate::nets::matmul_at(a.clone(), a.clone(), MatmulPrecision::F32));
        assert_ne!(to_vec(crate::nets::matmul(a.clone(), a)), exact);
    }

    /// Minibatches one member trains on `n` synthetic labelled pairs (4 steps, dim 2) without early stop.
    fn iterations_trained(schedule: RewardSchedule, update: u64, n: usize) -> Vec<u64> {
        iterations_trained_stopping_at(schedule, update, n, 1.01)
    }

    /// [`iterations_trained`] with the early stop at `early_stop`.
    fn iterations_trained_stopping_at(schedule: RewardSchedule, update: u64, n: usize, early_stop: f64) -> Vec<u64> {
        let prefs = synthetic(n, 4, 2, 4);
        let mut model = RewardModel::new(&cfg(1), 2, &[0], &Device::flex().autodiff());
        let spec = spec(schedule, update, early_stop, WindowSpec { rounds: 1, min_len: 4, max_len: 4 });
        let data = [RunData { prefs: &prefs, labeled: n as u64, unlabeled: None, train: true }];
        model.train(&data, &spec, &mut [stream(0, Stream::Feedback, 0)]).iterations
    }

    #[test]
    fn iterations_schedule_runs_ceil_update_times_labels_over_batch() {
        // ceil(7 · 10 / 16) = 5 minibatches
        assert_eq!(iterations_trained(RewardSchedule::Iterations, 7, 10), vec![5]);
    }

    #[test]
    fn minibatches_schedule_runs_update_minibatches_whatever_the_accuracy() {
        // an accuracy of 0 already meets the stop rule: the iterations schedule stops after one minibatch,
        // the minibatches schedule trains its 12 on 3 labels (reshuffling as the labels run out)
        assert_eq!(iterations_trained_stopping_at(RewardSchedule::Iterations, 200, 3, 0.0), vec![1]);
        assert_eq!(iterations_trained_stopping_at(RewardSchedule::Minibatches, 12, 3, 0.0), vec![12]);
        assert_eq!(iterations_trained(RewardSchedule::Minibatches, 12, 40), vec![12]);
    }

    #[test]
    fn epochs_schedule_runs_whole_passes() {
        // 3 passes of ceil(40 / 16) = 3 minibatches
        assert_eq!(iterations_trained(RewardSchedule::Epochs, 3, 40), vec![9]);
    }

    #[test]
    fn rune_bonus_is_the_members_population_std() {
        let device = Device::flex().autodiff();
        let model = RewardModel::new(&cfg(3), 2, &[4], &device);
        let x = vec![0.3f32, -0.8, 0.9, 0.1];
        let mean = model.predict(&[&x]);
        let (mean2, std) = model.predict_with_std(&[&x]);
        assert_eq!(mean, mean2);
        // the members one by one, their std written out (ddof 0)
        let mlp = model.mlp.valid();
        let d = mlp.layers[0].weight.val().device();
        for row in 0..2 {
            let xr = Tensor::<3>::from_data(TensorData::new(x[2 * row..2 * row + 2].repeat(3), [3, 1, 2]), &d);
            let each: Vec<f64> = to_vec(RewardModel::step_rewards(&mlp, xr)).iter().map(|&v| v as f64).collect();
            let mu = each.iter().sum::<f64>() / 3.0;
            let sd = (each.iter().map(|v| (v - mu).powi(2)).sum::<f64>() / 3.0).sqrt();
            assert!(sd > 1e-3, "members disagree at init");
            assert!((mean[0][row] as f64 - mu).abs() < 1e-6);
            assert!((std[0][row] as f64 - sd).abs() < 1e-5, "{} vs {sd}", std[0][row]);
        }
    }

    #[test]
    fn predict_averages_members_and_handles_ragged_runs() {
        let device = Device::flex().autodiff();
        let model = RewardModel::new(&cfg(3), 2, &[0, 1], &device);
        let x0 = vec![0.1f32, 0.2, 0.3, 0.4, 0.5, 0.6];
        let x1 = vec![0.7f32, 0.8];
        let out = model.predict(&[&x0, &x1]);
        assert_eq!((out[0].len(), out[1].len()), (3, 1));
        // the first row of run 0 equals the members' mean computed one by one
        let mlp = model.mlp.valid();
        let d = mlp.layers[0].weight.val().device();
        let x = Tensor::<3>::from_data(TensorData::new([0.1f32, 0.2].repeat(6), [6, 1, 2]), &d);
        let each = to_vec(RewardModel::step_rewards(&mlp, x)); // slots (run, member)
        let mean0 = (each[0] + each[1] + each[2]) / 3.0;
        assert!((out[0][0] - mean0).abs() < 1e-6);
        assert!(out.iter().flatten().all(|r| r.abs() <= 1.0), "tanh output");
    }
}
