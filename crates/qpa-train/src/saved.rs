//! A run's saved agent: its own slots of the group's batched networks, the config that made them and what
//! replays its final evaluation, in one [safetensors](https://github.com/huggingface/safetensors) file in
//! the run's directory: `agent.safetensors` (the final networks, always) and `agent-<step>.safetensors`
//! (every `run.save_every` steps). This module knows the file; the networks' names and slots are
//! `qpa-learn`'s ([`Sac::run_networks`], [`RewardModel::run_members`]).
//!
//! The layout, version [`VERSION`] (safetensors: an 8-byte little-endian header length, a JSON header, the
//! raw little-endian tensors). The header's metadata, all strings:
//! - `format` = `qpa-agent`, `version`, `task`, `method`, `seed`, `step` (environment steps at the save),
//!   `obs_dim`, `act_dim`;
//! - `config`: the run's resolved `config.toml`;
//! - `checksum`: FNV-1a (64 bits, hex) over every F32 tensor's bytes, tensors in name order, then the bytes
//!   of `eval_env.state`.
//!
//! The tensors, F32, each with the run's slots as its leading dimension:
//! - `actor.layers.{i}.weight` `[1, in, out]` and `actor.layers.{i}.bias` `[1, 1, out]`;
//! - `critic.layers.{i}.*` and `critic_target.layers.{i}.*` `[2, ..]` (slot q is Q_{q+1});
//! - `log_alpha` `[1, 1, 1]`;
//! - `reward.layers.{i}.*` `[M, ..]`, the M members of the reward ensemble (the methods that learn one);
//! - `eval_env.state` (U8, final saves only, where the backend can save part of a batch): the run's
//!   evaluation environments as its final evaluation began, which `qpa eval` replays.
//!
//! Optimizer states are not kept (a run started from a saved agent starts its optimizers afresh); the
//! group's checkpoint (`checkpoint.rs`) is what continues a run as if never stopped.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use crate::bail;
use crate::err;
use crate::error::{Context, Result};
use safetensors::tensor::{Dtype, SafeTensors};

use burn::tensor::Device;
use qpa_core::config::{Config, InitPart, Method, RunPlan};
use qpa_learn::reward::RewardModel;
use qpa_learn::sac::Sac;
use qpa_learn::snapshot::HostTensor;

/// Bumped whenever the layout changes: a file of another layout is refused by its number, not misread.
pub const VERSION: u32 = 1;
/// The `format` metadata of an agent file.
const FORMAT: &str = "qpa-agent";
/// The name of a run's final agent in its directory.
pub const FINAL: &str = "agent.safetensors";
const EVAL_STATE: &str = "eval_env.state";

/// The file of a run's agent saved at `step` by `run.save_every`.
pub fn periodic_path(dir: &Path, step: u64) -> PathBuf {
    dir.join(format!("agent-{step}.safetensors"))
}

/// One run's saved agent, as written or read back.
#[derive(Debug, Clone, PartialEq)]
pub struct SavedAgent {
    pub config: Config,
    pub seed: u64,
    pub step: u64,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// Every network tensor by name (the module header lists them).
    pub tensors: BTreeMap<String, HostTensor>,
    /// The run's evaluation environments as its final evaluation began ([`qpa_env::BatchEnv::save_state_of`]).
    pub eval_state: Option<Vec<u8>>,
}

impl SavedAgent {
    /// Run `r`'s slots of `sac` and (for the methods that learn one) `reward`, with its `config`.
    pub fn of_run(config: &Config, step: u64, dims: (usize, usize), sac: &Sac, reward: Option<&RewardModel>, r: usize) -> Self {
        let mut tensors: BTreeMap<String, HostTensor> = sac.run_networks(r).into_iter().collect();
        if let Some(m) = reward {
            tensors.extend(m.run_members(r));
        }
        SavedAgent { config: config.clone(), seed: config.run.seeds[0], step, obs_dim: dims.0, act_dim: dims.1, tensors, eval_state: None }
    }

    /// Whether the agent has a reward ensemble.
    pub fn has_reward(&self) -> bool {
        self.tensors.contains_key("reward.layers.0.weight")
    }

    /// The tensor named `name`, copied (what `qpa-learn`'s loaders ask for).
    pub fn tensor(&self, name: &str) -> Option<HostTensor> {
        self.tensors.get(name).cloned()
    }

    /// Write the file at `path` atomically: `path.tmp`, then renamed over `path`. The same agent always
    /// gives the same bytes: metadata and tensors in name order (the evaluation state last).
    pub fn save(&self, path: &Path) -> Result<()> {
        let config = toml::to_string(&self.config).context("serialising the run's config")?;
        let meta: BTreeMap<&str, String> = [
            ("format", FORMAT.to_string()),
            ("version", VERSION.to_string()),
            ("task", self.config.run.task.clone()),
            ("method", self.config.run.method.name().to_string()),
            ("seed", self.seed.to_string()),
            ("step", self.step.to_string()),
            ("obs_dim", self.obs_dim.to_string()),
            ("act_dim", self.act_dim.to_string()),
            ("config", config),
            ("checksum", format!("{:016x}", checksum(&self.tensors, self.eval_state.as_deref()))),
        ]
        .into_iter()
        .collect();
        let mut parts: Vec<(&str, &str, Vec<usize>, Vec<u8>)> = self
            .tensors
            .iter()
            .map(|(n, t)| (n.as_str(), "F32", t.shape.clone(), t.data.iter().flat_map(|x| x.to_le_bytes()).collect()))
            .collect();
        if let Some(st) = &self.eval_state {
            parts.push((EVAL_STATE, "U8", vec![st.len()], st.clone()));
        }
        let tmp = path.with_extension("tmp");
        std::fs::write(&tmp, safetensors_bytes(&meta, &parts)).with_context(|| format!("cannot write {}", tmp.display()))?;
        std::fs::rename(&tmp, path).with_context(|| format!("cannot move {} to {}", tmp.display(), path.display()))
    }

    /// Read the file at `path`: one that is not an agent file of this layout, is cut short or whose tensors
    /// do not match its checksum is an error naming the file and why.
    pub fn load(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).with_context(|| format!("cannot read agent file {}", path.display()))?;
        let (_, header) = SafeTensors::read_metadata(&bytes)
            .map_err(|e| err!("{} is not a whole agent file ({e}): truncated, damaged or not a safetensors file", path.display()))?;
        let empty = HashMap::new();
        let meta = header.metadata().as_ref().unwrap_or(&empty);
        let field = |k: &str| meta.get(k).ok_or_else(|| err!("{} is not a qpa agent file: its metadata has no `{k}`", path.display()));
        if field("format")? != FORMAT {
            bail!("{} is not a qpa agent file (format `{}`)", path.display(), field("format")?);
        }
        let version = field("version")?;
        if version != &VERSION.to_string() {
            bail!("agent file {} has layout version {version}, this qpa reads {VERSION}", path.display());
        }
        let number = |k: &str| -> Result<u64> {
            let v = field(k)?;
            v.parse().map_err(|_| err!("agent file {} is damaged: `{k}` = {v:?} is not a number", path.display()))
        };
        let config =
            qpa_core::config::parse(field("config")?, &[]).with_context(|| format!("agent file {}: its config", path.display()))?;
        let st = SafeTensors::deserialize(&bytes)
            .map_err(|e| err!("{} is not a whole agent file ({e}): truncated or damaged", path.display()))?;
        let (mut tensors, mut eval_state) = (BTreeMap::new(), None);
        for (name, view) in st.iter() {
            match (name, view.dtype()) {
                (EVAL_STATE, Dtype::U8) => eval_state = Some(view.data().to_vec()),
                (_, Dtype::F32) => {
                    let data = view.data().chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes"))).collect();
                    tensors.insert(name.to_string(), HostTensor { shape: view.shape().to_vec(), data });
                }
                (_, d) => bail!("agent file {} is damaged: tensor `{name}` is {d:?}, not F32", path.display()),
            }
        }
        let want = field("checksum")?;
        let got = format!("{:016x}", checksum(&tensors, eval_state.as_deref()));
        if &got != want {
            bail!("agent file {} is damaged: its tensors' checksum is {got}, its header says {want}", path.display());
        }
        let agent = SavedAgent {
            seed: number("seed")?,
            step: number("step")?,
            obs_dim: number("obs_dim")? as usize,
            act_dim: number("act_dim")? as usize,
            config,
            tensors,
            eval_state,
        };
        if agent.config.run.seeds != [agent.seed] || agent.config.run.method == Method::Prefppo {
            bail!("agent file {} is damaged: its config is not one SAC-family run of seed {}", path.display(), agent.seed);
        }
        Ok(agent)
    }

    /// The agent of a run directory (its [`FINAL`] file) or of an agent file itself.
    pub fn load_from(path: &Path) -> Result<(Self, PathBuf)> {
        let file = if path.is_dir() { path.join(FINAL) } else { path.to_path_buf() };
        if path.is_dir() && !file.exists() {
            bail!("{} has no saved agent ({FINAL}): runs keep one once they finish (PrefPPO runs keep none)", path.display());
        }
        Ok((Self::load(&file)?, file))
    }

    /// Refuse, naming `path`, an agent made for other observation and action dimensions than `task`'s.
    pub fn check_dims(&self, path: &Path, task: &str, obs_dim: usize, act_dim: usize) -> Result<()> {
        if (self.obs_dim, self.act_dim) != (obs_dim, act_dim) {
            bail!(
                "agent file {} was saved for {} (obs_dim {}, act_dim {}); {task} has obs_dim {obs_dim}, act_dim {act_dim}",
                path.display(),
                self.config.run.task,
                self.obs_dim,
                self.act_dim
            );
        }
        Ok(())
    }

    /// Every tensor name of the agent is one that `expected` (a network's own names) has: a file with more
    /// layers than the network is refused, naming the first tensor the network has no place for.
    pub fn check_names(&self, path: &Path, prefix: &str, expected: &[(String, HostTensor)]) -> Result<()> {
        let mine: std::collections::BTreeSet<&str> = expected.iter().map(|(n, _)| n.as_str()).collect();
        if let Some(extra) = self.tensors.keys().find(|n| n.starts_with(prefix) && !mine.contains(n.as_str())) {
            bail!("agent file {}: tensor `{extra}` has no place in this run's network (more layers than it has?)", path.display());
        }
        Ok(())
    }
}

impl SavedAgent {
    /// A learner of one run holding this agent's SAC networks (`file` names it in errors), on `device`
    /// (with autodiff, as the loops' learners).
    pub fn sac(&self, file: &Path, device: &Device) -> Result<Sac> {
        let mut sac = Sac::new(&self.config.sac, self.obs_dim, self.act_dim, &[self.seed], device);
        self.load_policy(file, &mut sac, 0)?;
        Ok(sac)
    }

    /// Its reward ensemble as a model of one run on `device`, `None` where it has none.
    pub fn reward_model(&self, file: &Path, device: &Device) -> Result<Option<RewardModel>> {
        if !self.has_reward() {
            return Ok(None);
        }
        let mut m = RewardModel::new(&self.config.reward, self.obs_dim + self.act_dim, &[self.seed], device);
        self.load_reward(file, &mut m, 0)?;
        Ok(Some(m))
    }

    /// The parts of this agent `parts` names into every run's slots of a group's networks (`run.init_from`),
    /// whose task has `obs_dim` and `act_dim`: shapes that differ are an error naming the file and tensor.
    pub fn load_into(&self, file: &Path, parts: &[InitPart], sac: &mut Sac, mut reward: Option<&mut RewardModel>) -> Result<()> {
        for part in parts {
            for r in 0..sac.runs() {
                match (part, reward.as_deref_mut()) {
                    (InitPart::Policy, _) => self.load_policy(file, sac, r)?,
                    (InitPart::Reward, Some(m)) => self.load_reward(file, m, r)?,
                    (InitPart::Reward, None) => bail!("run.init_parts = [\"reward\"]: this run learns no reward model"),
                }
            }
        }
        Ok(())
    }

    fn load_policy(&self, file: &Path, sac: &mut Sac, r: usize) -> Result<()> {
        let mine = sac.run_networks(r);
        for prefix in ["actor.", "critic.", "critic_target.", "log_alpha"] {
            self.check_names(file, prefix, &mine)?;
        }
        sac.load_run_networks(r, &|n| self.tensor(n))
            .map_err(|e| err!("agent file {}: {e} (another [sac] than this run's?)", file.display()))
    }

    fn load_reward(&self, file: &Path, m: &mut RewardModel, r: usize) -> Result<()> {
        if !self.has_reward() {
            bail!("agent file {} has no reward model (its run trained {})", file.display(), self.config.run.method.name());
        }
        self.check_names(file, "reward.", &m.run_members(r))?;
        m.load_run_members(r, &|n| self.tensor(n))
            .map_err(|e| err!("agent file {}: {e} (another [reward] than this run's?)", file.display()))
    }
}

/// Check, before anything is written, that every `run.init_from` of `plans` names a readable agent whose
/// networks fit the plan's: the parts it names, of the shapes the plan's `[sac]` and `[reward]` give (its
/// observation and action dimensions are checked against the task when the group builds its environments).
pub fn check_init_from(plans: &[RunPlan]) -> Result<()> {
    let device = Device::flex().autodiff();
    let mut seen = std::collections::BTreeSet::new();
    for p in plans.iter().filter(|p| !p.config.run.init_from.is_empty()) {
        let c = &p.config;
        if !seen.insert((c.run.init_from.clone(), p.batch_key())) {
            continue;
        }
        let (agent, file) = SavedAgent::load_from(Path::new(&c.run.init_from)).context("run.init_from")?;
        let (o, a) = (agent.obs_dim, agent.act_dim);
        let mut sac = Sac::new(&c.sac, o, a, &[p.seed], &device);
        let mut reward = crate::feedback::uses_preferences(c).then(|| RewardModel::new(&c.reward, o + a, &[p.seed], &device));
        agent.load_into(&file, &c.run.init_parts, &mut sac, reward.as_mut()).context("run.init_from")?;
    }
    Ok(())
}

/// The safetensors layout of `meta` and `tensors` (name, dtype, shape, little-endian bytes), in the given
/// order: the 8-byte header length, the JSON header padded with spaces to a multiple of 8 bytes, the data.
/// (Written here rather than by `safetensors::serialize`, whose metadata map comes out in hash order, so
/// that equal agents give equal files; the reader checks the layout.)
fn safetensors_bytes(meta: &BTreeMap<&str, String>, tensors: &[(&str, &str, Vec<usize>, Vec<u8>)]) -> Vec<u8> {
    let json = |s: &str| serde_json::to_string(s).expect("a string serialises");
    let fields: Vec<String> = meta.iter().map(|(k, v)| format!("{}:{}", json(k), json(v))).collect();
    let mut header = format!("{{\"__metadata__\":{{{}}}", fields.join(","));
    let mut offset = 0;
    for (name, dtype, shape, bytes) in tensors {
        let dims: Vec<String> = shape.iter().map(usize::to_string).collect();
        let end = offset + bytes.len();
        header.push_str(&format!(
            ",{}:{{\"dtype\":\"{dtype}\",\"shape\":[{}],\"data_offsets\":[{offset},{end}]}}",
            json(name),
            dims.join(",")
        ));
        offset = end;
    }
    header.push('}');
    while header.len() % 8 != 0 {
        header.push(' ');
    }
    let mut out = Vec::with_capacity(8 + header.len() + offset);
    out.extend((header.len() as u64).to_le_bytes());
    out.extend(header.as_bytes());
    for (_, _, _, bytes) in tensors {
        out.extend(bytes);
    }
    out
}

/// FNV-1a, 64 bits, over every network tensor's little-endian bytes, tensors in name order, then the
/// evaluation environments' state.
fn checksum(tensors: &BTreeMap<String, HostTensor>, eval_state: Option<&[u8]>) -> u64 {
    let floats = tensors.values().flat_map(|t| t.data.iter().flat_map(|x| x.to_le_bytes()));
    let state = eval_state.into_iter().flatten().copied();
    floats.chain(state).fold(0xcbf2_9ce4_8422_2325, |h, b| (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn agent() -> SavedAgent {
        let text = "[run]\ntask = \"nav2d\"\nmethod = \"pebble\"\nseeds = [3]\ntotal_steps = 500\n[sac]\nhidden_dim = 8\n[reward]\nhidden_dim = 4\nensemble = 2\n";
        let config = qpa_core::config::parse(text, &[]).unwrap();
        let device = Device::flex().autodiff();
        let sac = Sac::new(&config.sac, 2, 2, &[1, 3], &device);
        let reward = RewardModel::new(&config.reward, 4, &[1, 3], &device);
        SavedAgent { eval_state: Some(vec![7, 0, 255]), ..SavedAgent::of_run(&config, 400, (2, 2), &sac, Some(&reward), 1) }
    }

    #[test]
    fn an_agent_file_reads_back_as_written_with_every_network_of_the_run() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join(FINAL);
        let a = agent();
        a.save(&path).unwrap();
        let back = SavedAgent::load(&path).unwrap();
        assert_eq!(back, a);
        assert!(back.has_reward());
        assert_eq!(back.tensors["reward.layers.0.weight"].shape, vec![2, 4, 4], "the run's 2 members");
        assert_eq!(back.tensors["critic_target.layers.2.weight"].shape, vec![2, 8, 1], "the run's twin critics");
        assert_eq!(back.tensors["log_alpha"].shape, vec![1, 1, 1]);
        // a plain safetensors reader sees the layout the header documents
        let bytes = std::fs::read(&path).unwrap();
        let (_, meta) = SafeTensors::read_metadata(&bytes).unwrap();
        let meta = meta.metadata().clone().unwrap();
        assert_eq!((meta["format"].as_str(), meta["version"].as_str(), meta["step"].as_str()), ("qpa-agent", "1", "400"));
        assert!(meta["config"].contains("seeds = [3]"));
        // the same agent, the same bytes
        let again = tmp.path().join("again.safetensors");
        a.save(&again).unwrap();
        assert!(std::fs::read(&again).unwrap() == bytes);
    }

    #[test]
    fn a_truncated_damaged_or_foreign_agent_file_is_refused_naming_the_file_and_why() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join(FINAL);
        agent().save(&path).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let refuse = |b: &[u8], why: &str| {
            let p = tmp.path().join("bad.safetensors");
            std::fs::write(&p, b).unwrap();
            let e = format!("{:#}", SavedAgent::load(&p).unwrap_err());
            assert!(e.contains(&p.display().to_string()) && e.contains(why), "`{why}` not in: {e}");
        };
        refuse(&bytes[..bytes.len() - 10], "truncated");
        refuse(&bytes[..5], "truncated");
        // one bit of a weight flipped
        let mut flipped = bytes.clone();
        let last = flipped.len() - 20;
        flipped[last] ^= 0x10;
        refuse(&flipped, "checksum");
        // (the evaluation state's bytes come last)
        let mut flipped = bytes.clone();
        let last = flipped.len() - 1;
        flipped[last] ^= 0x01;
        refuse(&flipped, "checksum");
        // another layout version, and another format, in place (the header keeps its length)
        let replaced = |from: &str, to: &str| {
            let at = bytes.windows(from.len()).position(|w| w == from.as_bytes()).expect("in the header");
            let mut b = bytes.clone();
            b[at..at + to.len()].copy_from_slice(to.as_bytes());
            b
        };
        refuse(&replaced("\"version\":\"1\"", "\"version\":\"7\""), "layout version 7, this qpa reads 1");
        refuse(&replaced("qpa-agent", "qpa-other"), "not a qpa agent file");
        let foreign = safetensors::serialize(Vec::<(String, safetensors::tensor::TensorView)>::new(), None).unwrap();
        refuse(&foreign, "metadata has no `format`");
    }
}
