//! The benchmark's arguments: `qpa bench ...` and the `qpa-bench` binary take the same ones.

use std::path::PathBuf;

use qpa_learn::device::DeviceChoice;
use qpa_learn::nets::MatmulPrecision;

use crate::BenchSpec;

fn parse_precision(s: &str) -> Result<MatmulPrecision, String> {
    MatmulPrecision::parse(s).ok_or_else(|| format!("unknown matmul precision `{s}` (expected f32, tf32, bf16 or f16)"))
}

/// Time fixed workloads on a device: matmul peak, batched SAC updates at paper sizes, reward-model
/// training and whole-buffer relabelling. Writes a markdown table.
#[derive(clap::Args, Debug, Clone)]
pub struct BenchArgs {
    /// Compute device: cpu (flex), or in GPU builds cuda (NVIDIA), vulkan or wgpu.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Run counts R to time the SAC update at.
    #[arg(long, value_delimiter = ',', default_value = "1,5,15,45")]
    pub runs: Vec<usize>,
    /// Network and batch sizes (the paper's walker sizes by default).
    #[arg(long, default_value_t = 24)]
    pub obs: usize,
    #[arg(long, default_value_t = 6)]
    pub act: usize,
    #[arg(long, default_value_t = 1024)]
    pub hidden: usize,
    #[arg(long, default_value_t = 1024)]
    pub batch: usize,
    /// Timed iterations per row (after warm-up).
    #[arg(long, default_value_t = 20)]
    pub iters: usize,
    /// Transitions per run to relabel.
    #[arg(long, default_value_t = 500_000)]
    pub relabel: usize,
    /// Matmul size for the peak row.
    #[arg(long, default_value_t = 8192)]
    pub matmul: usize,
    /// Matmul operand precisions to time (peak and SAC rows), comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "f32", value_parser = parse_precision)]
    pub precision: Vec<MatmulPrecision>,
    /// Also run this many updates on the device and on the CPU backend from the same start and compare.
    #[arg(long, default_value_t = 0)]
    pub check_cpu: usize,
    /// Skip the reward-model and relabel rows.
    #[arg(long)]
    pub no_reward: bool,
    /// Skip the SAC rows (and --micro): the matmul peak, then the reward-model and relabel rows.
    #[arg(long, conflicts_with = "no_reward")]
    pub no_sac: bool,
    /// Also time the parts of an update at the largest R (matmul layouts, one layer, one Q-network,
    /// the critic step alone).
    #[arg(long)]
    pub micro: bool,
    /// Also time each SAC row pipelined: its updates queued back to back with one read-back at the end (as
    /// training queues them), beside the row that reads each update's loss back before the next.
    #[arg(long, conflicts_with = "no_sac")]
    pub pipelined: bool,
    /// Also list the kernels of one SAC update at the largest R (paper sizes and hidden 64, batch 64):
    /// launches, device time per kernel, the device's idle time between them. GPU builds only.
    #[arg(long, conflicts_with = "no_sac")]
    pub kernels: bool,
    /// Also run the hand-written Adam kernel (kernels/) beside burn's generic ops at the largest R: how far
    /// apart they end after 10 masked steps, and a layer step and the SAC update timed each way. GPU
    /// builds only.
    #[arg(long, conflicts_with = "no_sac")]
    pub adam_kernel: bool,
    /// Seconds any one row may spend timing after its first call.
    #[arg(long, default_value_t = 20.0)]
    pub row_cap_s: f64,
    /// A training config (repeatable, like `train --config`): time a whole training iteration of its
    /// first group (all runs batched) and project the wall-clock of its whole run.
    #[arg(long)]
    pub iteration: Vec<PathBuf>,
    /// Overrides for the `--iteration` configs (`KEY=VALUE`, as `train --set`; sweeps expand).
    #[arg(long = "iteration-set")]
    pub iteration_set: Vec<String>,
    /// Steps per run the iteration row times beyond its warm-up.
    #[arg(long, default_value_t = 500)]
    pub iteration_steps: u64,
    /// Instead of the rows: the reward model's predictions on the device against the CPU backend's at
    /// these row counts (comma-separated), whole and op by op.
    #[arg(long, value_delimiter = ',')]
    pub predict_scan: Vec<usize>,
    /// Instead of the rows: batched matmuls SxMxKxN (comma-separated) and their gradients on the device
    /// against float64 on the host, on sampled rows, at each --precision (with QPA_MATMUL=cublas on cuda,
    /// cuBLAS's too).
    #[arg(long, value_delimiter = ',')]
    pub matmul_scan: Vec<String>,
    /// Instead of the rows: ReLU MLPs SxMxIxHxLxO (slots, rows, inputs, hidden width, hidden layers, outputs;
    /// comma-separated), their output and every gradient with each way of running the hidden layers
    /// (QPA_FUSED_RELU's) against burn's ops on the same device, at each --precision.
    #[arg(long, value_delimiter = ',')]
    pub mlp_scan: Vec<String>,
    /// Markdown file to write (also printed).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

impl BenchArgs {
    /// The workloads these arguments name.
    pub fn spec(&self) -> BenchSpec {
        BenchSpec {
            runs: self.runs.clone(),
            obs: self.obs,
            act: self.act,
            hidden: self.hidden,
            batch: self.batch,
            iters: self.iters,
            relabel: self.relabel,
            matmul: self.matmul,
            precisions: self.precision.clone(),
            check_cpu: self.check_cpu,
            no_reward: self.no_reward,
            no_sac: self.no_sac,
            micro: self.micro,
            pipelined: self.pipelined,
            kernels: self.kernels,
            adam_kernel: self.adam_kernel,
            row_cap_s: self.row_cap_s,
            iteration: self.iteration.clone(),
            iteration_sets: self.iteration_set.clone(),
            iteration_steps: self.iteration_steps,
            predict_scan: self.predict_scan.clone(),
            matmul_scan: self.matmul_scan.clone(),
            mlp_scan: self.mlp_scan.clone(),
        }
    }

    /// Time the workloads on `--device` and write the table (printed, and to `--out`).
    pub fn run(&self) -> anyhow::Result<()> {
        let device = self.device.parse::<DeviceChoice>()?;
        crate::run(device, &self.spec(), self.out.as_deref())
    }
}
