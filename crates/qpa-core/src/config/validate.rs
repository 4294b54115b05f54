//! The checks typing alone cannot make: ranges and relations between keys, each error naming its key
//! (`query.segment_len: must be <= episode length (30)`).

use crate::config::{Backend, Config, EnvConfig, InitPart, KNOWN_TASKS, Method, QueryMethod, TeacherKind, is_host_task};
use crate::error::{CoreError, Result};

impl Config {
    /// Check values that typing alone cannot: ranges and relations between keys.
    pub fn validate(&self) -> Result<()> {
        let r = &self.run;
        let s = &self.sac;
        if !KNOWN_TASKS.contains(&r.task.as_str()) {
            return Err(CoreError::invalid("run.task", format!("unknown task `{}` (known: {})", r.task, KNOWN_TASKS.join(", "))));
        }
        positive("run.total_steps", r.total_steps as f64)?;
        positive("run.eval_every", r.eval_every as f64)?;
        positive("run.eval_episodes", r.eval_episodes as f64)?;
        positive("run.envs_per_run", r.envs_per_run as f64)?;
        if r.seed_steps > r.total_steps && r.method != Method::Prefppo {
            return Err(CoreError::invalid("run.seed_steps", format!("must be <= run.total_steps ({})", r.total_steps)));
        }
        positive("env.episode_len", self.env.episode_len as f64)?;
        self.validate_init()?;
        let backend = self.env.resolved_backend(&r.task);
        let fits = match r.task.as_str() {
            "nav2d" => backend == Backend::Native,
            t if is_host_task(t) => backend == Backend::Host,
            _ => matches!(backend, Backend::Mjx | Backend::Warp | Backend::Cpu),
        };
        if !fits {
            return Err(CoreError::invalid(
                "env.backend",
                format!(
                    "`{}` cannot run {} (nav2d is native; the DMC tasks run on mjx, warp or cpu; MetaWorld and gym on host)",
                    backend.name(),
                    r.task
                ),
            ));
        }
        self.validate_host()?;
        let may_be_cpu = self.env.backend == Backend::Cpu || (self.env.backend == Backend::Auto && backend == Backend::Mjx);
        if self.env.threads != EnvConfig::default().threads && !may_be_cpu {
            return Err(CoreError::invalid("env.threads", format!("only used by the cpu backend ({} runs on {})", r.task, backend.name())));
        }
        in_open_unit("sac.discount", s.discount, true)?;
        positive("sac.init_temperature", s.init_temperature)?;
        positive("sac.alpha_lr", s.alpha_lr)?;
        positive("sac.actor_lr", s.actor_lr)?;
        positive("sac.critic_lr", s.critic_lr)?;
        in_open_unit("sac.adam_beta1", s.adam_beta1, false)?;
        in_open_unit("sac.adam_beta2", s.adam_beta2, false)?;
        positive("sac.adam_eps", s.adam_eps)?;
        if !(s.grad_clip_norm >= 0.0 && s.grad_clip_norm.is_finite()) {
            return Err(CoreError::invalid("sac.grad_clip_norm", "must be >= 0 (0 disables clipping)"));
        }
        if !(s.critic_tau > 0.0 && s.critic_tau <= 1.0) {
            return Err(CoreError::invalid("sac.critic_tau", "must be in (0, 1]"));
        }
        positive("sac.critic_target_update_freq", s.critic_target_update_freq as f64)?;
        positive("sac.actor_update_freq", s.actor_update_freq as f64)?;
        positive("sac.batch_size", s.batch_size as f64)?;
        positive("sac.hidden_dim", s.hidden_dim as f64)?;
        positive("sac.hidden_layers", s.hidden_layers as f64)?;
        positive("sac.updates_per_step", s.updates_per_step as f64)?;
        if !(s.log_std_min.is_finite() && s.log_std_max.is_finite() && s.log_std_min < s.log_std_max) {
            return Err(CoreError::invalid("sac.log_std_min", "must be finite and < sac.log_std_max"));
        }
        if s.batch_size > s.replay_capacity {
            return Err(CoreError::invalid("sac.batch_size", format!("must be <= sac.replay_capacity ({})", s.replay_capacity)));
        }
        // Minibatches are drawn with replacement, as the reference does (1000 seed steps, batch 1024).
        if r.method != Method::Prefppo {
            positive("run.seed_steps", r.seed_steps as f64)?;
        }
        if r.method != Method::Sac {
            self.validate_preferences()?;
        }
        Ok(())
    }
}

impl Config {
    fn validate_init(&self) -> Result<()> {
        let r = &self.run;
        if r.init_from.is_empty() {
            return Ok(());
        }
        if r.method == Method::Prefppo {
            return Err(CoreError::invalid("run.init_from", "PrefPPO runs keep no saved agent to start from (the SAC methods do)"));
        }
        if r.init_parts.is_empty() {
            return Err(CoreError::invalid("run.init_parts", "must name at least one of \"policy\", \"reward\" when run.init_from is set"));
        }
        if r.init_parts.contains(&InitPart::Reward) && r.method == Method::Sac {
            return Err(CoreError::invalid("run.init_parts", "`reward`: SAC on the true reward has no reward model to start from"));
        }
        Ok(())
    }

    fn validate_host(&self) -> Result<()> {
        let (task, env) = (self.run.task.as_str(), &self.env);
        if task == "gym" && env.gym_id.trim().is_empty() {
            return Err(CoreError::invalid("env.gym_id", "run.task = \"gym\" needs a Gymnasium id (e.g. \"Pendulum-v1\")"));
        }
        if task != "gym" && !env.gym_id.is_empty() {
            return Err(CoreError::invalid("env.gym_id", format!("only used with run.task = \"gym\" (run.task is {task})")));
        }
        if task != "gym" && !env.gym_kwargs.is_empty() {
            return Err(CoreError::invalid("env.gym_kwargs", format!("only used with run.task = \"gym\" (run.task is {task})")));
        }
        positive("env.worker_timeout", env.worker_timeout)?;
        Ok(())
    }

    fn validate_preferences(&self) -> Result<()> {
        let (q, w, t, p, s, a) = (&self.query, &self.reward, &self.teacher, &self.pebble, &self.surf, &self.qpa);
        let ep = self.env.episode_len;
        positive("query.max_feedback", q.max_feedback as f64)?;
        positive("query.per_session", q.per_session as f64)?;
        positive("query.every", q.every as f64)?;
        positive("query.segment_len", q.segment_len as f64)?;
        positive("query.buffer_episodes", q.buffer_episodes as f64)?;
        positive("query.large_batch", q.large_batch as f64)?;
        if q.segment_len > ep {
            return Err(CoreError::invalid("query.segment_len", format!("must be <= episode length ({ep})")));
        }
        positive("reward.ensemble", w.ensemble as f64)?;
        positive("reward.hidden_dim", w.hidden_dim as f64)?;
        positive("reward.hidden_layers", w.hidden_layers as f64)?;
        positive("reward.lr", w.lr)?;
        positive("reward.batch_size", w.batch_size as f64)?;
        positive("reward.update", w.update as f64)?;
        positive("reward.early_stop_accuracy", w.early_stop_accuracy)?;
        if q.method.uses_ensemble_scores() && w.ensemble < 2 {
            return Err(CoreError::invalid(
                "query.method",
                format!("`{:?}` scores by the ensemble and needs reward.ensemble >= 2 (got {})", q.method, w.ensemble),
            ));
        }
        if w.snippets > 0 && !(w.snippet_min >= 1 && w.snippet_min <= w.snippet_max && w.snippet_max <= q.segment_len) {
            return Err(CoreError::invalid(
                "reward.snippet_max",
                format!(
                    "snippets need 1 <= reward.snippet_min ({}) <= reward.snippet_max ({}) <= query.segment_len ({})",
                    w.snippet_min, w.snippet_max, q.segment_len
                ),
            ));
        }
        if !(t.gamma > 0.0 && t.gamma <= 1.0) {
            return Err(CoreError::invalid("teacher.gamma", format!("must be in (0, 1] (got {})", t.gamma)));
        }
        for (key, v) in [("teacher.eps_mistake", t.eps_mistake), ("teacher.eps_skip", t.eps_skip), ("teacher.eps_equal", t.eps_equal)] {
            if !(0.0..=1.0).contains(&v) {
                return Err(CoreError::invalid(key, format!("must be in [0, 1] (got {v})")));
            }
        }
        if t.kind == TeacherKind::Replay && t.labels.trim().is_empty() {
            return Err(CoreError::invalid("teacher.labels", "teacher.kind = \"replay\" needs the JSON-lines label file to play back"));
        }
        if t.kind == TeacherKind::Human && t.bind.parse::<std::net::IpAddr>().is_err() {
            return Err(CoreError::invalid("teacher.bind", format!("`{}` is not an IP address (e.g. 127.0.0.1 or 0.0.0.0)", t.bind)));
        }
        positive("pebble.knn_k", p.knn_k as f64)?;
        if self.run.method == Method::Surf {
            if s.stored_len < q.segment_len || s.stored_len > ep {
                return Err(CoreError::invalid(
                    "surf.stored_len",
                    format!("must be in [query.segment_len ({}), episode length ({ep})]", q.segment_len),
                ));
            }
            if !(s.crop_min >= 1 && s.crop_min <= s.crop_max && s.crop_max <= s.stored_len) {
                return Err(CoreError::invalid(
                    "surf.crop_max",
                    format!("crops need 1 <= surf.crop_min <= surf.crop_max <= surf.stored_len ({})", s.stored_len),
                ));
            }
            if !(s.threshold_u > 0.5 && s.threshold_u <= 1.0) {
                return Err(CoreError::invalid("surf.threshold_u", format!("must be in (0.5, 1] (got {})", s.threshold_u)));
            }
            positive("surf.inv_label_ratio", s.inv_label_ratio as f64)?;
            positive("surf.mu", s.mu as f64)?;
            positive("surf.unlabeled_capacity", s.unlabeled_capacity as f64)?;
        }
        match self.run.method {
            Method::Prefppo => self.validate_ppo()?,
            Method::Mrn => {
                positive("mrn.num_meta_steps", self.mrn.num_meta_steps as f64)?;
                positive("mrn.outer_weight", self.mrn.outer_weight)?;
            }
            Method::Rune => {
                let b = &self.rune;
                if !(b.beta_init >= 0.0 && b.beta_init.is_finite()) {
                    return Err(CoreError::invalid("rune.beta_init", format!("must be >= 0 (got {})", b.beta_init)));
                }
                if !(0.0..1.0).contains(&b.beta_decay) {
                    return Err(CoreError::invalid("rune.beta_decay", format!("must be in [0, 1) (got {})", b.beta_decay)));
                }
                if w.ensemble < 2 {
                    return Err(CoreError::invalid(
                        "reward.ensemble",
                        format!("RUNE's bonus is the ensemble's std and needs reward.ensemble >= 2 (got {})", w.ensemble),
                    ));
                }
            }
            _ => {}
        }
        if !(0.0..=1.0).contains(&a.hybrid_ratio) {
            return Err(CoreError::invalid("qpa.hybrid_ratio", format!("must be in [0, 1] (got {})", a.hybrid_ratio)));
        }
        if !(0.0..=1.0).contains(&a.explore_fraction) {
            return Err(CoreError::invalid("qpa.explore_fraction", format!("must be in [0, 1] (got {})", a.explore_fraction)));
        }
        if q.method == QueryMethod::PolicyAligned {
            positive("qpa.policy_aligned_episodes", a.policy_aligned_episodes as f64)?;
            if q.buffer_episodes < a.policy_aligned_episodes {
                return Err(CoreError::invalid(
                    "query.buffer_episodes",
                    format!("must be >= qpa.policy_aligned_episodes ({})", a.policy_aligned_episodes),
                ));
            }
        }
        Ok(())
    }
}

impl Config {
    fn validate_ppo(&self) -> Result<()> {
        let p = &self.ppo;
        positive("ppo.lr", p.lr)?;
        positive("ppo.adam_eps", p.adam_eps)?;
        positive("ppo.n_steps", p.n_steps as f64)?;
        positive("ppo.batch_size", p.batch_size as f64)?;
        positive("ppo.n_epochs", p.n_epochs as f64)?;
        in_open_unit("ppo.gamma", p.gamma, true)?;
        if !(0.0..=1.0).contains(&p.gae_lambda) {
            return Err(CoreError::invalid("ppo.gae_lambda", format!("must be in [0, 1] (got {})", p.gae_lambda)));
        }
        positive("ppo.clip_init", p.clip_init)?;
        for (key, v) in [("ppo.ent_coef", p.ent_coef), ("ppo.vf_coef", p.vf_coef)] {
            if !(v >= 0.0 && v.is_finite()) {
                return Err(CoreError::invalid(key, format!("must be >= 0 (got {v})")));
            }
        }
        positive("ppo.max_grad_norm", p.max_grad_norm)?;
        positive("ppo.hidden_dim", p.hidden_dim as f64)?;
        positive("ppo.hidden_layers", p.hidden_layers as f64)?;
        if p.use_sde {
            positive("ppo.sde_freq", p.sde_freq as f64)?;
        }
        if !p.log_std_init.is_finite() {
            return Err(CoreError::invalid("ppo.log_std_init", "must be finite"));
        }
        if p.unsup_steps > 0 {
            positive("ppo.unsup_epochs", p.unsup_epochs as f64)?;
        }
        let rollout = p.n_steps * self.run.envs_per_run;
        if p.batch_size > rollout {
            return Err(CoreError::invalid("ppo.batch_size", format!("must be <= ppo.n_steps x run.envs_per_run ({rollout})")));
        }
        Ok(())
    }
}

fn positive(key: &str, v: f64) -> Result<()> {
    if v > 0.0 && v.is_finite() { Ok(()) } else { Err(CoreError::invalid(key, format!("must be > 0 (got {v})"))) }
}

fn in_open_unit(key: &str, v: f64, allow_one: bool) -> Result<()> {
    let ok = v > 0.0 && (v < 1.0 || (allow_one && v == 1.0));
    if ok { Ok(()) } else { Err(CoreError::invalid(key, format!("must be in (0, 1{} (got {v})", if allow_one { "]" } else { ")" }))) }
}

#[cfg(test)]
mod tests {
    use crate::config::testing::{MIN, err};
    use crate::config::*;

    #[test]
    fn batch_larger_than_buffer_is_rejected() {
        let e = err(MIN, &["sac.batch_size=2048", "sac.replay_capacity=1000", "run.seed_steps=2048"]);
        assert_eq!(e, "sac.batch_size: must be <= sac.replay_capacity (1000)");
    }

    #[test]
    fn unknown_task_lists_the_known_ones() {
        let e = err(MIN, &["run.task=walker"]);
        assert!(e.starts_with("run.task: unknown task `walker` (known: nav2d, walker_walk,"), "{e}");
    }

    #[test]
    fn starting_from_a_saved_agent_needs_parts_its_method_has() {
        let from = "run.init_from=\"runs/x\"";
        assert_eq!(
            err(MIN, &[from, "run.init_parts=[]"]),
            "run.init_parts: must name at least one of \"policy\", \"reward\" when run.init_from is set"
        );
        assert!(err(MIN, &[from, "run.init_parts=[\"reward\"]"]).starts_with("run.init_parts: `reward`: SAC on the true reward"));
        assert!(err(MIN, &[from, "run.method=\"prefppo\""]).starts_with("run.init_from: PrefPPO runs keep no saved agent"));
        assert!(err(MIN, &[from, "run.init_parts=[\"value\"]"]).contains("run.init_parts"));
        let ok = parse(MIN, &[from.into(), "run.method=\"pebble\"".into(), "run.init_parts=[\"policy\", \"reward\"]".into()]);
        assert_eq!(ok.unwrap().expand().unwrap()[0].config.run.init_parts, vec![InitPart::Policy, InitPart::Reward]);
    }

    #[test]
    fn zero_eval_interval_is_rejected() {
        let e = err(MIN, &["run.eval_every=0"]);
        assert_eq!(e, "run.eval_every: must be > 0 (got 0)");
    }

    #[test]
    fn disagreement_with_one_member_is_rejected() {
        let e = err(MIN, &["run.method=\"qpa\"", "reward.ensemble=1", "query.method=\"disagreement\""]);
        assert_eq!(e, "query.method: `Disagreement` scores by the ensemble and needs reward.ensemble >= 2 (got 1)");
    }

    #[test]
    fn segment_longer_than_an_episode_is_rejected() {
        let e = err(MIN, &["run.method=\"pebble\"", "env.episode_len=30", "query.segment_len=50"]);
        assert_eq!(e, "query.segment_len: must be <= episode length (30)");
    }

    #[test]
    fn snippets_longer_than_the_segment_are_rejected() {
        let e = err(
            MIN,
            &["run.method=\"qpa\"", "reward.ensemble=1", "query.method=\"policy_aligned\"", "reward.snippets=20", "query.segment_len=30"],
        );
        assert!(e.starts_with("reward.snippet_max: snippets need"), "{e}");
    }

    #[test]
    fn teacher_kinds_are_checked_by_key() {
        let e = err(MIN, &["run.method=\"pebble\"", "teacher.kind=\"replay\""]);
        assert!(e.starts_with("teacher.labels: teacher.kind = \"replay\" needs"), "{e}");
        let e = err(MIN, &["run.method=\"pebble\"", "teacher.kind=\"human\"", "teacher.bind=\"localhost:80\""]);
        assert_eq!(e, "teacher.bind: `localhost:80` is not an IP address (e.g. 127.0.0.1 or 0.0.0.0)");
        let e = err(MIN, &["teacher.kind=\"person\""]);
        assert!(e.starts_with("teacher.kind:"), "{e}");
        let e = err(MIN, &["teacher.port=70000"]);
        assert!(e.starts_with("teacher.port:"), "{e}");
        let e = err(MIN, &["teacher.ties=\"half\""]);
        assert!(e.starts_with("teacher.ties:") && e.contains("skip"), "{e}");
        let ties = parse(MIN, &["run.method=\"pebble\"".into(), "teacher.ties=\"skip\"".into()]).unwrap();
        assert_eq!(ties.teacher.ties, crate::config::TieRule::Skip);
        let ok = parse(MIN, &["run.method=\"pebble\"".into(), "teacher.kind=\"human\"".into(), "teacher.port=0".into()]).unwrap();
        assert_eq!((ok.teacher.kind, ok.teacher.port), (TeacherKind::Human, 0));
    }

    #[test]
    fn a_ppo_minibatch_larger_than_a_rollout_is_rejected() {
        let e = err(MIN, &["run.method=\"prefppo\"", "run.envs_per_run=4", "ppo.n_steps=10", "ppo.batch_size=64"]);
        assert_eq!(e, "ppo.batch_size: must be <= ppo.n_steps x run.envs_per_run (40)");
        let e = err(MIN, &["run.method=\"prefppo\"", "ppo.gae_lambda=1.5"]);
        assert_eq!(e, "ppo.gae_lambda: must be in [0, 1] (got 1.5)");
    }

    #[test]
    fn rune_needs_an_ensemble_and_a_decay_below_one() {
        let e = err(MIN, &["run.method=\"rune\"", "reward.ensemble=1", "query.method=\"uniform\""]);
        assert_eq!(e, "reward.ensemble: RUNE's bonus is the ensemble's std and needs reward.ensemble >= 2 (got 1)");
        let e = err(MIN, &["run.method=\"rune\"", "rune.beta_decay=1.0"]);
        assert_eq!(e, "rune.beta_decay: must be in [0, 1) (got 1)");
        let e = err(MIN, &["run.method=\"mrn\"", "mrn.num_meta_steps=0"]);
        assert_eq!(e, "mrn.num_meta_steps: must be > 0 (got 0)");
    }
}
