//! The first stage: TOML text and `--set table.key=value` overrides (applied on the TOML tree before
//! typing) to a [`Config`], and a config's seeds × `[sweep]` grid expanded into checked [`RunPlan`]s.

use crate::config::{Config, RunPlan};
use crate::error::{CoreError, Result};

/// Parse a config from TOML text, apply `--set` overrides, and type it.
pub fn parse(text: &str, overrides: &[String]) -> Result<Config> {
    let mut value: toml::Value = toml::from_str(text).map_err(|e| CoreError::Toml(one_line(&e.to_string())))?;
    for o in overrides {
        apply_override(&mut value, o)?;
    }
    typed(value)
}

fn typed(value: toml::Value) -> Result<Config> {
    serde_path_to_error::deserialize::<_, Config>(value).map_err(|e| {
        let path = e.path().to_string();
        let msg = one_line(&e.inner().to_string());
        if path == "." || path.is_empty() {
            CoreError::Config { key: "config".into(), reason: msg }
        } else {
            CoreError::Config { key: path, reason: msg }
        }
    })
}

fn one_line(s: &str) -> String {
    s.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// Apply one `table.key=value` override. The value is read as TOML (`0.01`, `true`, `[1, 2]`, `"x"`);
/// anything that is not valid TOML is taken as a bare string (`run.task=nav2d`).
pub fn apply_override(root: &mut toml::Value, spec: &str) -> Result<()> {
    let (path, raw) =
        spec.split_once('=').ok_or_else(|| CoreError::Override { spec: spec.into(), reason: "expected table.key=value".into() })?;
    let path = path.trim();
    let raw = raw.trim();
    let parts: Vec<&str> = match path.split_once('.') {
        // Sweep keys are themselves dotted paths: `sweep.sac.actor_lr=[1e-4, 5e-4]` (or TOML's quoted
        // `sweep."sac.actor_lr"=...`).
        Some(("sweep", rest)) => vec!["sweep", rest.strip_prefix('"').and_then(|r| r.strip_suffix('"')).unwrap_or(rest)],
        _ => path.split('.').collect(),
    };
    if parts.iter().any(|p| p.is_empty()) {
        return Err(CoreError::Override { spec: spec.into(), reason: "empty key in path".into() });
    }
    let value = parse_scalar(raw).map_err(|reason| CoreError::Override { spec: spec.into(), reason })?;
    set_path(root, &parts, value).map_err(|reason| CoreError::Override { spec: spec.into(), reason })
}

/// The value of a `--set`: TOML, or a bare string where it is not TOML (`run.task=nav2d`). A value that
/// opens a TOML array, table or quoted string and does not parse is an error, not a string: `[0,` is a
/// typo in a list, not the text `[0,`.
fn parse_scalar(raw: &str) -> std::result::Result<toml::Value, String> {
    let doc = format!("v = {raw}");
    match toml::from_str::<toml::Table>(&doc) {
        Ok(mut t) => Ok(t.remove("v").expect("key v was just written")),
        Err(e) if raw.starts_with(['[', '{', '"', '\'']) => Err(format!("`{raw}` is not valid TOML: {}", one_line(e.message()))),
        Err(_) => Ok(toml::Value::String(raw.to_string())),
    }
}

fn set_path(root: &mut toml::Value, parts: &[&str], value: toml::Value) -> std::result::Result<(), String> {
    let mut cur = root;
    for (i, p) in parts.iter().enumerate() {
        let table = cur.as_table_mut().ok_or_else(|| format!("`{}` is not a table", parts[..i].join(".")))?;
        if i + 1 == parts.len() {
            table.insert((*p).to_string(), value);
            return Ok(());
        }
        cur = table.entry((*p).to_string()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
    }
    unreachable!("parts is non-empty")
}

impl Config {
    /// Expand seeds × sweep grid into runs, each checked. Errors name the key and the reason; nothing is
    /// returned unless every run is valid, so a bad grid point never leaves half a sweep behind.
    pub fn expand(&self) -> Result<Vec<RunPlan>> {
        if self.run.seeds.is_empty() {
            return Err(CoreError::invalid("run.seeds", "must list at least one seed"));
        }
        let mut seen = std::collections::BTreeSet::new();
        for s in &self.run.seeds {
            if !seen.insert(*s) {
                return Err(CoreError::invalid("run.seeds", format!("seed {s} is listed twice")));
            }
        }
        // Grid points: each a list of (key, value) assignments.
        let mut points: Vec<Vec<(String, toml::Value)>> = vec![vec![]];
        for (key, values) in &self.sweep {
            let key_name = format!("sweep.\"{key}\"");
            let list = values.as_array().ok_or_else(|| CoreError::invalid(&key_name, "must be a list of values"))?;
            if list.is_empty() {
                return Err(CoreError::invalid(&key_name, "must list at least one value"));
            }
            if key.split('.').any(|p| p.trim().is_empty()) {
                return Err(CoreError::invalid(&key_name, "is not a config key path (table.key)"));
            }
            if key == "run.seeds" || key.starts_with("sweep") {
                return Err(CoreError::invalid(&key_name, "seeds are listed in run.seeds, not swept"));
            }
            let mut next = Vec::with_capacity(points.len() * list.len());
            for p in &points {
                for v in list {
                    let mut q = p.clone();
                    q.push((key.clone(), v.clone()));
                    next.push(q);
                }
            }
            points = next;
        }
        let mut base = self.clone();
        base.sweep.clear();
        let base_value = toml::Value::try_from(&base).expect("a config always serialises");
        let mut plans = Vec::new();
        for point in points {
            let mut value = base_value.clone();
            let mut swept = Vec::new();
            for (key, v) in &point {
                let parts: Vec<&str> = key.split('.').collect();
                set_path(&mut value, &parts, v.clone()).map_err(|r| CoreError::invalid(&format!("sweep.\"{key}\""), r))?;
                swept.push((key.clone(), display_value(v)));
            }
            let config = typed(value)?;
            config.validate()?;
            for &seed in &self.run.seeds {
                let mut c = config.clone();
                c.run.seeds = vec![seed];
                plans.push(RunPlan { config: c, seed, swept: swept.clone() });
            }
        }
        Ok(plans)
    }
}

fn display_value(v: &toml::Value) -> String {
    match v {
        toml::Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use crate::config::testing::{MIN, err};
    use crate::config::*;
    /// Leaf paths of a config's TOML tree.
    fn leaf_paths(v: &toml::Value, prefix: &str, out: &mut Vec<String>) {
        match v.as_table() {
            Some(t) => {
                for (k, v) in t {
                    let p = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                    leaf_paths(v, &p, out);
                }
            }
            None => out.push(prefix.to_string()),
        }
    }

    #[test]
    fn unknown_key_is_named() {
        let e = err(&format!("{MIN}[sac]\nbatchsize = 3\n"), &[]);
        assert!(e.contains("sac") && e.contains("batchsize"), "{e}");
    }

    #[test]
    fn wrong_type_is_named_with_its_path() {
        let e = err(&format!("{MIN}[sac]\ndiscount = \"high\"\n"), &[]);
        assert!(e.starts_with("sac.discount:"), "{e}");
    }

    #[test]
    fn negative_steps_are_rejected_by_type() {
        let e = err(MIN, &["run.total_steps=-5"]);
        assert!(e.starts_with("run.total_steps:"), "{e}");
    }

    #[test]
    fn malformed_override_names_the_spec() {
        let e = err(MIN, &["sac.tau"]);
        assert_eq!(e, "--set sac.tau: expected table.key=value");
    }

    #[test]
    fn a_list_or_table_that_does_not_parse_is_a_toml_error_not_a_string() {
        let e = err(MIN, &["run.seeds=[0,"]);
        assert!(e.starts_with("--set run.seeds=[0,: `[0,` is not valid TOML"), "{e}");
        let e = err(MIN, &["sac.hidden_dim={a = "]);
        assert!(e.contains("is not valid TOML"), "{e}");
        // a bare word is still a string
        assert_eq!(parse(MIN, &["run.task=nav2d".into()]).unwrap().run.task, "nav2d");
    }

    #[test]
    fn a_very_long_key_is_cut_in_the_error_with_its_length() {
        let long = "a".repeat(10_000);
        for spec in [format!("run.{long}=1"), format!("{long}=1"), format!("sweep.\"{long}\"=[1]")] {
            let e = err(MIN, &[spec.as_str()]);
            assert!(e.len() < 600, "{} characters: {}", e.len(), &e[..200]);
            assert!(e.contains("(10000 characters)"), "{e}");
        }
    }

    #[test]
    fn override_sets_typed_values() {
        let c = parse(MIN, &["sac.critic_tau=0.01".into(), "run.seeds=[3, 4]".into()]).unwrap();
        assert_eq!(c.sac.critic_tau, 0.01);
        assert_eq!(c.run.seeds, vec![3, 4]);
    }

    #[test]
    fn sweep_expands_to_the_cartesian_product_times_seeds() {
        let text = format!("{MIN}seeds = [1, 2]\n[sweep]\n\"sac.actor_lr\" = [1e-4, 5e-4]\n\"sac.critic_tau\" = [0.005, 0.01, 0.02]\n");
        let plans = parse(&text, &[]).unwrap().expand().unwrap();
        assert_eq!(plans.len(), 2 * 3 * 2);
        let dirs: std::collections::BTreeSet<_> = plans.iter().map(|p| p.dir_name()).collect();
        assert_eq!(dirs.len(), plans.len(), "run directories must be distinct");
        assert!(plans.iter().any(|p| p.config.sac.actor_lr == 5e-4 && p.config.sac.critic_tau == 0.02 && p.seed == 2));
    }

    #[test]
    fn sweep_over_an_unknown_key_is_named() {
        let e = err(&format!("{MIN}[sweep]\n\"sac.nope\" = [1, 2]\n"), &[]);
        assert!(e.starts_with("sac.nope:") || e.contains("nope"), "{e}");
    }

    #[test]
    fn a_sweep_key_with_an_empty_part_is_rejected_by_name() {
        let e = err(MIN, &["sweep..=[1, 2]"]);
        assert_eq!(e, "sweep.\".\": is not a config key path (table.key)");
    }

    #[test]
    fn duplicate_seed_is_rejected() {
        let e = err(MIN, &["run.seeds=[1, 1]"]);
        assert_eq!(e, "run.seeds: seed 1 is listed twice");
    }

    /// Property test over the parser and resolver: random `--set` overrides (known and unknown keys,
    /// values of every TOML type, broken syntax, extreme numbers) and random sweeps never panic, and every
    /// rejection is one line that names a key, a `--set` spec or the TOML syntax.
    #[test]
    fn random_overrides_never_panic_and_every_rejection_names_a_key() {
        use rand::{Rng as _, SeedableRng};
        let base = format!("{MIN}method = \"qpa\"\n[reward]\nensemble = 1\n[query]\nmethod = \"policy_aligned\"\n");
        let mut paths = vec![];
        leaf_paths(&toml::Value::try_from(parse(&base, &[]).unwrap()).unwrap(), "", &mut paths);
        paths.extend(["sac.nope".into(), "nope.x".into(), "run".into(), "run.seeds.x".into(), "sweep".into(), ".".into()]);
        let values = [
            "0",
            "-1",
            "1",
            "3",
            "0.5",
            "1.5",
            "-0.0",
            "1e308",
            "-1e308",
            "nan",
            "inf",
            "-inf",
            "18446744073709551615",
            "99999999999999999999",
            "true",
            "\"x\"",
            "\"\"",
            "[]",
            "[1, 2]",
            "[\"uniform\", \"disagreement\"]",
            "{ a = 1 }",
            "[[1]]",
            "\"qpa\"",
            "\"surf\"",
            "\"pebble\"",
            "\"cpu\"",
            "\"mjx\"",
            "\"walker_walk\"",
            "1979-05-27",
            "[",
            "\"",
            "= =",
            "0x10",
            "1_000",
            "50",
            "60",
            "45",
            "55",
        ];
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let (mut accepted, mut rejected) = (0, 0);
        for _ in 0..3000 {
            let n = rng.random_range(1..4);
            let sets: Vec<String> = (0..n)
                .map(|_| {
                    let p = &paths[rng.random_range(0..paths.len())];
                    let v = values[rng.random_range(0..values.len())];
                    match rng.random_range(0..10) {
                        0 => format!("sweep.{p}=[{v}, {v}]"),
                        1 => p.clone(), // no '='
                        _ => format!("{p}={v}"),
                    }
                })
                .collect();
            let result = std::panic::catch_unwind(|| parse(&base, &sets).and_then(|c| c.expand().map(|p| p.len())));
            let result = result.unwrap_or_else(|_| panic!("panicked on --set {sets:?}"));
            match result {
                Ok(_) => accepted += 1,
                Err(e) => {
                    rejected += 1;
                    let msg = e.to_string();
                    assert!(!msg.contains('\n'), "one line: {msg:?} for {sets:?}");
                    assert!(!msg.contains("unknown field ``"), "an empty key is no name: {msg:?} for {sets:?}");
                    let head = msg.split(": ").next().unwrap_or("");
                    assert!(
                        msg.starts_with("--set ") || msg.starts_with("TOML syntax") || (!head.is_empty() && msg.len() > head.len() + 2),
                        "names no key: {msg:?} for {sets:?}"
                    );
                }
            }
        }
        assert!(accepted > 50 && rejected > 50, "the generator exercises both paths ({accepted} accepted, {rejected} rejected)");
    }
}
