//! The SAC update with its inputs and state in buffers that stay put, so that a CUDA graph can record it
//! once and replay it as one dispatch (qpa-kernels' `graph`).
//!
//! A graph replays its kernels against the buffers they were recorded with. So here:
//! - the minibatch and both noise draws of an update go into one packed input buffer, and the step's
//!   coefficients (each optimizer's per-slot `(lr, ε, keep)` rows and the Polyak pair) into another; both
//!   are refreshed in place before each update ([`crate::params::refresh`]);
//! - the parameters, target networks and Adam moments are written in place by the step
//!   ([`crate::params::MaskedAdam::step_stable`], [`crate::params::polyak_stable`]), each in a buffer of its
//!   own ([`crate::params::own_buffers`]);
//! - the updates that skip the target's averaging run the same kernels with the coefficients `(1, 0)`,
//!   which leave it bit for bit; the actor steps at every update (`sac.actor_update_freq = 1`, the
//!   reference's; other values take the eager update).
//!
//! Off a CUDA device the same step runs without a graph, with the generic ops: the CPU tests compare it,
//! bit for bit, with the eager update.

use std::sync::atomic::{AtomicUsize, Ordering};

use burn::tensor::{Device, Tensor, TensorData};
use qpa_core::replay::Batch;

use crate::params::AdamCoefficients;

/// Which way [`crate::sac::Sac::update`] runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum UpdateWay {
    /// Each op launched as the update reaches it, state replaced by new tensors.
    Eager,
    /// Stable buffers; on a CUDA device recorded into a graph once and replayed, elsewhere run directly.
    Stable,
}

/// The environment variable that picks the update's way on a CUDA device: `0` for [`UpdateWay::Eager`];
/// unset, or anything else, [`UpdateWay::Stable`] with a CUDA graph (on an H100, 1.15x batched PyTorch TF32
/// at R = 15 where the eager update is 0.81x: `bench/results/2026-12-24-h100-cuda-graph-sac.md`).
pub const CUDA_GRAPH_VAR: &str = "QPA_CUDA_GRAPH";

/// The way a new learner on `device` takes: [`UpdateWay::Stable`] on a CUDA device unless [`CUDA_GRAPH_VAR`]
/// is `0`; [`UpdateWay::Eager`] everywhere else.
pub fn default_way(#[allow(unused)] device: &Device) -> UpdateWay {
    #[cfg(feature = "cuda")]
    if qpa_kernels::graph::runs_on(device) && !std::env::var(CUDA_GRAPH_VAR).is_ok_and(|v| v.trim() == "0") {
        return UpdateWay::Stable;
    }
    UpdateWay::Eager
}

/// The environment variable that records the policy's forward pass as a CUDA graph (`1`; see
/// [`crate::sac::Sac::act_queued`]); unset or anything else, the training step launches its ops as they
/// come. Off by default: in the walker_walk QPA iteration on an H200 the step took 9.12 ms with the graph and
/// 7.54 ms without it, one process after the other in one call
/// (`bench/results/2026-12-25-h200-act-graph-and-relu-mask-probe.md`).
pub const ACT_GRAPH_VAR: &str = "QPA_ACT_GRAPH";

/// Whether [`crate::sac::Sac::act_queued`] may record the policy's forward pass ([`ACT_GRAPH_VAR`] is `1`).
pub fn act_graph_allowed() -> bool {
    std::env::var(ACT_GRAPH_VAR).is_ok_and(|v| v.trim() == "1")
}

/// A process's graph recordings of one kind: those that succeeded and those refused.
struct Recordings {
    recorded: AtomicUsize,
    refused: AtomicUsize,
}

impl Recordings {
    const fn new() -> Self {
        Recordings { recorded: AtomicUsize::new(0), refused: AtomicUsize::new(0) }
    }

    #[cfg(feature = "cuda")]
    fn count(&self, ok: bool) {
        let c = if ok { &self.recorded } else { &self.refused };
        c.fetch_add(1, Ordering::Relaxed);
    }

    fn counts(&self) -> (usize, usize) {
        (self.recorded.load(Ordering::Relaxed), self.refused.load(Ordering::Relaxed))
    }
}

static UPDATE_GRAPHS: Recordings = Recordings::new();
static ACT_GRAPHS: Recordings = Recordings::new();

/// Count a recording of the update's graph that succeeded (`true`) or was refused.
#[cfg(feature = "cuda")]
pub(crate) fn count_recording(ok: bool) {
    UPDATE_GRAPHS.count(ok);
}

/// The update graphs this process recorded and those refused (each refusal also says why on stderr).
pub fn recordings() -> (usize, usize) {
    UPDATE_GRAPHS.counts()
}

/// Count a recording of the policy's forward pass ([`crate::sac::Sac::act_queued`]) that succeeded or not.
#[cfg(feature = "cuda")]
pub(crate) fn count_act_recording(ok: bool) {
    ACT_GRAPHS.count(ok);
}

/// The policy's forward-pass graphs this process recorded and those refused (each refusal says why on
/// stderr; a refused learner acts without one from then on).
pub fn act_recordings() -> (usize, usize) {
    ACT_GRAPHS.counts()
}

/// The shapes of one update's packed buffers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Packing {
    pub runs: usize,
    pub batch: usize,
    pub obs: usize,
    pub act: usize,
}

/// One update's inputs, `[R, B, ·]` each.
pub struct Inputs {
    pub obs: Tensor<3>,
    pub act: Tensor<3>,
    pub reward: Tensor<3>,
    pub next_obs: Tensor<3>,
    pub not_done: Tensor<3>,
    pub eps_next: Tensor<3>,
    pub eps_pi: Tensor<3>,
}

/// One step's coefficients on the device: Adam rows `[slots, 3]` per optimizer, the Polyak pair `[2]`.
pub struct Coefficients {
    pub critic: Tensor<2>,
    pub actor: Tensor<2>,
    pub temperature: Tensor<2>,
    pub polyak: Tensor<1>,
}

impl Inputs {
    /// The batch and noise uploaded as they are (the eager update).
    pub fn upload(batch: &Batch, noise_next: Vec<f32>, noise_pi: Vec<f32>, obs: usize, act: usize, device: &Device) -> Self {
        let (r, b) = (batch.runs, batch.batch);
        let t = |v: Vec<f32>, d: usize| Tensor::from_data(TensorData::new(v, [r, b, d]), device);
        Inputs {
            obs: t(batch.obs.clone(), obs),
            act: t(batch.act.clone(), act),
            reward: t(batch.reward.clone(), 1),
            next_obs: t(batch.next_obs.clone(), obs),
            not_done: t(batch.not_done.clone(), 1),
            eps_next: t(noise_next, act),
            eps_pi: t(noise_pi, act),
        }
    }
}

impl Packing {
    /// The widths of the packed inputs, in order: obs, act, reward, next_obs, not_done, eps_next, eps_pi.
    fn widths(&self) -> [usize; 7] {
        let (o, a) = (self.obs, self.act);
        [o, a, 1, o, 1, a, a]
    }

    pub fn input_len(&self) -> usize {
        self.runs * self.batch * self.widths().iter().sum::<usize>()
    }

    /// The batch and noise, concatenated in [`Packing::widths`]' order (the parts copied on the host's
    /// threads: 4 MB an update at paper sizes and R = 15, on the training step's path).
    pub fn pack_inputs(&self, batch: &Batch, noise_next: &[f32], noise_pi: &[f32]) -> Vec<f32> {
        use rayon::prelude::*;
        let parts: [&[f32]; 7] = [&batch.obs, &batch.act, &batch.reward, &batch.next_obs, &batch.not_done, noise_next, noise_pi];
        for (part, w) in parts.iter().zip(self.widths()) {
            assert_eq!(
                part.len(),
                self.runs * self.batch * w,
                "an input of {} values where [{}, {}, {w}] was expected",
                part.len(),
                self.runs,
                self.batch
            );
        }
        let mut out = vec![0f32; self.input_len()];
        let mut dst: Vec<&mut [f32]> = Vec::with_capacity(parts.len());
        let mut rest = out.as_mut_slice();
        for part in &parts {
            let (head, tail) = rest.split_at_mut(part.len());
            dst.push(head);
            rest = tail;
        }
        dst.into_par_iter().zip(parts).for_each(|(d, p)| d.copy_from_slice(p));
        out
    }

    /// The inputs as views of the packed buffer `buf`.
    pub fn inputs(&self, buf: &Tensor<1>) -> Inputs {
        let (r, b) = (self.runs, self.batch);
        let mut at = 0;
        let mut next = |w: usize| {
            let n = r * b * w;
            let t = Tensor::from_inner(buf.clone().slice([at..at + n]).reshape([r, b, w]));
            at += n;
            t
        };
        let [o, a, _, _, _, _, _] = self.widths();
        Inputs { obs: next(o), act: next(a), reward: next(1), next_obs: next(o), not_done: next(1), eps_next: next(a), eps_pi: next(a) }
    }

    /// Rows of the critic's optimizer (two slots a run), the actor's and the temperature's (one), then the
    /// Polyak pair.
    pub fn coef_len(&self) -> usize {
        3 * (2 * self.runs + self.runs + self.runs) + 2
    }

    /// The coefficients of one step in [`Packing::coef_len`]'s order.
    pub fn pack_coefficients(
        &self,
        critic: &AdamCoefficients,
        actor: &AdamCoefficients,
        temperature: &AdamCoefficients,
        polyak: [f32; 2],
    ) -> Vec<f32> {
        let mut out = critic.rows();
        out.extend(actor.rows());
        out.extend(temperature.rows());
        out.extend(polyak);
        assert_eq!(out.len(), self.coef_len(), "coefficients for {} runs", self.runs);
        out
    }

    /// Coefficients of a step that changes nothing: every Adam slot sits out, the target is not averaged.
    pub fn idle_coefficients(&self) -> Vec<f32> {
        let mut out = AdamCoefficients::idle_rows(2 * self.runs);
        out.extend(AdamCoefficients::idle_rows(self.runs));
        out.extend(AdamCoefficients::idle_rows(self.runs));
        out.extend([1.0, 0.0]);
        out
    }

    /// The coefficients as views of the packed buffer `buf`.
    pub fn coefficients(&self, buf: &Tensor<1>) -> Coefficients {
        let r = self.runs;
        let rows = |from: usize, slots: usize| buf.clone().slice([3 * from..3 * (from + slots)]).reshape([slots, 3]);
        let polyak_at = 3 * 4 * r;
        Coefficients {
            critic: rows(0, 2 * r),
            actor: rows(2 * r, r),
            temperature: rows(3 * r, r),
            polyak: buf.clone().slice([polyak_at..polyak_at + 2]),
        }
    }
}

/// A learner's packed buffers (and, on a CUDA device, the graph recorded over them with its packed
/// metrics `[6 R]`: critic loss, actor loss, α loss, α, entropy, batch reward).
pub struct StableBuffers {
    pub packing: Packing,
    pub inputs: Tensor<1>,
    pub coef: Tensor<1>,
    #[cfg(feature = "cuda")]
    pub graph: Option<(qpa_kernels::graph::Captured, Tensor<1>)>,
    /// The policy's sampling forward pass recorded over the state `graph` writes in place (it goes with
    /// these buffers: whatever replaces the networks drops both).
    #[cfg(feature = "cuda")]
    pub act: Option<ActGraph>,
}

/// The policy's sampling forward pass as a CUDA graph for `n` environments a run: its packed input
/// (observations `[R, n, obs]`, then noise `[R, n, act]`) and the actions `[R, n, act]` it writes.
#[cfg(feature = "cuda")]
pub struct ActGraph {
    pub n: usize,
    pub input: Tensor<1>,
    pub graph: qpa_kernels::graph::Captured,
    pub out: Tensor<3>,
}

#[cfg(feature = "cuda")]
impl ActGraph {
    /// A buffer of its own holding `packed` (observations, then noise), to record over.
    pub fn input_buffer(packed: Vec<f32>, device: &Device) -> Tensor<1> {
        crate::params::own_buffer(upload(packed, &device.clone().inner()))
    }

    /// Write a step's observations and noise, packed, into the input buffer.
    pub fn write_input(&mut self, packed: Vec<f32>) {
        self.input = crate::params::refresh(self.input.clone(), upload(packed, &self.input.device()));
    }
}

impl StableBuffers {
    pub fn new(packing: Packing, device: &Device) -> Self {
        let inner = device.clone().inner();
        StableBuffers {
            packing,
            inputs: Tensor::zeros([packing.input_len()], &inner),
            coef: Tensor::zeros([packing.coef_len()], &inner),
            #[cfg(feature = "cuda")]
            graph: None,
            #[cfg(feature = "cuda")]
            act: None,
        }
    }

    /// Write an update's packed inputs ([`Packing::pack_inputs`]) into the input buffer.
    pub fn write_inputs(&mut self, inputs: Vec<f32>) {
        self.inputs = crate::params::refresh(self.inputs.clone(), upload(inputs, &self.inputs.device()));
    }

    /// Write a step's packed coefficients ([`Packing::pack_coefficients`]) into the coefficient buffer.
    pub fn write_coefficients(&mut self, coef: Vec<f32>) {
        self.coef = crate::params::refresh(self.coef.clone(), upload(coef, &self.coef.device()));
    }
}

fn upload(v: Vec<f32>, device: &Device) -> Tensor<1> {
    let n = v.len();
    Tensor::from_data(TensorData::new(v, [n]), device)
}
