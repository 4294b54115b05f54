//! Typed TOML configs: one serde struct per table, unknown keys rejected, `--set table.key=value`
//! overrides applied on the TOML tree before typing, and a `[sweep]` table whose lists expand into runs.
//!
//! Two stages, as ripgrep separates low and high args: [`Config`] is what was parsed; [`RunPlan`] is one
//! resolved run with its derived counts, checked by [`Config::validate`] with errors that name the key.
//! This module does no I/O beyond what the caller hands it as strings.
//!
//! One module per table, beside the part of the code it configures: [`RunConfig`] (`run.rs`),
//! [`EnvConfig`] (`env.rs`), [`SacConfig`], [`QueryConfig`], [`RewardConfig`], [`TeacherConfig`],
//! [`PebbleConfig`], [`SurfConfig`], [`QpaConfig`], [`PpoConfig`], [`MrnConfig`] and [`RuneConfig`];
//! parsing and the sweep's expansion in `parse.rs`, the checks in `validate.rs`.

mod env;
mod mrn;
mod parse;
mod pebble;
mod ppo;
mod qpa;
mod query;
mod reward;
mod run;
mod rune;
mod sac;
mod surf;
mod teacher;
mod validate;

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

pub use env::{Backend, BackendChoice, EnvConfig, KNOWN_TASKS, SolverChoice, is_host_task};
pub use mrn::MrnConfig;
pub use parse::{apply_override, parse};
pub use pebble::PebbleConfig;
pub use ppo::PpoConfig;
pub use qpa::QpaConfig;
pub use query::{QueryConfig, QueryMethod};
pub use reward::{RewardConfig, RewardSchedule};
pub use run::{InitPart, RunConfig};
pub use rune::RuneConfig;
pub use sac::SacConfig;
pub use surf::SurfConfig;
pub use teacher::{TeacherConfig, TeacherKind, TieRule};

/// Which algorithm a run trains. Every method is SAC underneath except PrefPPO.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// SAC on the ground-truth reward: the upper bound.
    Sac,
    /// PEBBLE: unsupervised pretraining, ensemble reward model, relabelling.
    Pebble,
    /// SURF: PEBBLE plus pseudo-labels and temporal crops.
    Surf,
    /// QPA: PEBBLE with policy-aligned queries, hybrid replay and snippet augmentation, each its own switch
    /// (`query.method`, `qpa.hybrid_ratio`, `reward.snippets`; the method alone turns none on), which the
    /// QPA presets set, with one reward model.
    Qpa,
    /// PrefPPO (B-Pref): on-policy PPO on the learned reward, many environments per run (`[ppo]`).
    Prefppo,
    /// MRN (Liu et al. 2022): PEBBLE plus a bilevel reward update through one critic step (`[mrn]`).
    Mrn,
    /// RUNE (Liang et al. 2022): PEBBLE plus an exploration bonus from the ensemble's spread (`[rune]`).
    Rune,
}

impl Method {
    pub fn name(self) -> &'static str {
        match self {
            Method::Sac => "sac",
            Method::Pebble => "pebble",
            Method::Surf => "surf",
            Method::Qpa => "qpa",
            Method::Prefppo => "prefppo",
            Method::Mrn => "mrn",
            Method::Rune => "rune",
        }
    }
}

/// The whole config file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub run: RunConfig,
    #[serde(default)]
    pub env: EnvConfig,
    #[serde(default)]
    pub sac: SacConfig,
    #[serde(default)]
    pub query: QueryConfig,
    #[serde(default)]
    pub reward: RewardConfig,
    #[serde(default)]
    pub teacher: TeacherConfig,
    #[serde(default)]
    pub pebble: PebbleConfig,
    #[serde(default)]
    pub surf: SurfConfig,
    #[serde(default)]
    pub qpa: QpaConfig,
    #[serde(default)]
    pub ppo: PpoConfig,
    #[serde(default)]
    pub mrn: MrnConfig,
    #[serde(default)]
    pub rune: RuneConfig,
    /// Sweep grid: a TOML path (`"sac.actor_lr"`) mapped to a list of values. The cartesian product of all
    /// lists, times `run.seeds`, gives the runs. Runs whose networks have the same shapes train batched.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub sweep: BTreeMap<String, toml::Value>,
}

/// One resolved run: a config with a single seed and no sweep left, plus what was swept to get it.
#[derive(Debug, Clone, PartialEq)]
pub struct RunPlan {
    pub config: Config,
    pub seed: u64,
    /// The swept keys and the values this run took, in key order (empty without a sweep).
    pub swept: Vec<(String, String)>,
}

impl RunPlan {
    /// `runs/<task>__<method>__<budget>__<seed>` plus `__key-value` for each swept key (no `=`: some tools
    /// and file transfers refuse it in names); a `gym` task is
    /// named `gym_<env.gym_id>`.
    pub fn dir_name(&self) -> String {
        let task = match self.config.run.task.as_str() {
            "gym" => format!("gym_{}", self.config.env.gym_id.replace(':', "_")),
            t => t.to_string(),
        };
        let mut name = format!("{}__{}__{}__{}", task, self.config.run.method.name(), self.budget(), self.seed);
        for (k, v) in &self.swept {
            name.push_str(&format!("__{k}-{v}"));
        }
        name.replace(['/', ' ', '"'], "_")
    }

    /// Feedback budget (0 for ground-truth SAC).
    pub fn budget(&self) -> u64 {
        if self.config.run.method == Method::Sac { 0 } else { self.config.query.max_feedback }
    }

    /// Runs with equal keys here can share one batch. What may differ inside a batch is what each run
    /// keeps to itself on the host: its seed, feedback budget, teacher, query scheme and QPA's
    /// explore fraction. Everything that shapes tensors or the shared schedule must agree.
    pub fn batch_key(&self) -> String {
        let mut c = self.config.clone();
        c.run.seeds.clear();
        c.query.max_feedback = 0;
        c.query.method = QueryMethod::Uniform;
        c.teacher = TeacherConfig::default();
        c.qpa.explore_fraction = 0.0;
        toml::to_string(&c).expect("a config always serialises")
    }
}

/// What the tests of every config module share.
#[cfg(test)]
pub(crate) mod testing {
    use super::parse;

    /// The error a config with `sets` gives, parsed and expanded.
    pub fn err(text: &str, sets: &[&str]) -> String {
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        match parse(text, &sets).and_then(|c| c.expand()) {
            Ok(_) => panic!("expected an error"),
            Err(e) => e.to_string(),
        }
    }

    pub const MIN: &str = "[run]\ntask = \"nav2d\"\ntotal_steps = 5000\n";
}

#[cfg(test)]
mod tests {
    use super::testing::MIN;
    use super::*;

    #[test]
    fn runs_differing_only_in_seed_share_a_batch_key() {
        let text = format!("{MIN}seeds = [1, 2]\n[sweep]\n\"sac.actor_lr\" = [1e-4, 5e-4]\n");
        let plans = parse(&text, &[]).unwrap().expand().unwrap();
        let keys: std::collections::BTreeSet<_> = plans.iter().map(|p| p.batch_key()).collect();
        assert_eq!(keys.len(), 2);
    }

    #[test]
    fn budgets_and_teachers_batch_together_but_ensembles_do_not() {
        let text = format!("{MIN}method = \"pebble\"\n[sweep]\n\"query.max_feedback\" = [50, 100]\n\"teacher.eps_mistake\" = [0.0, 0.1]\n");
        let plans = parse(&text, &[]).unwrap().expand().unwrap();
        let keys: std::collections::BTreeSet<_> = plans.iter().map(|p| p.batch_key()).collect();
        assert_eq!((plans.len(), keys.len()), (4, 1));
        assert!(plans.iter().any(|p| p.dir_name().starts_with("nav2d__pebble__50__0")));
        let other = parse(&text, &["reward.ensemble=1".into(), "query.method=\"uniform\"".into()]).unwrap().expand().unwrap();
        assert_ne!(other[0].batch_key(), plans[0].batch_key());
    }

    #[test]
    fn resolved_config_round_trips_through_toml() {
        let plans = parse(MIN, &[]).unwrap().expand().unwrap();
        let text = toml::to_string(&plans[0].config).unwrap();
        let back = parse(&text, &[]).unwrap();
        assert_eq!(back, plans[0].config);
    }
}
