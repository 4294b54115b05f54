//! Teachers that are not scripted: a person on the labelling page (`teacher.kind = "human"`) or a label log
//! played back (`"replay"`). A feedback session calls [`Labellers::answer`] where the scripted teacher
//! would label; it publishes every human run's pairs at once on the process's one page and blocks until
//! they are answered. Can't-tell answers come back as [`Answer::Skipped`] and, as in the seed's human
//! experiments, do not count against the budget.
//!
//! What the page draws: nav2d's positions (the observation × 10) and the position the segment's last
//! action leads to, on a canvas; for the DMC tasks, frames rendered by MuJoCo (`jax_env/render.py`) from
//! the physics states the query buffer keeps for human runs (each step's frame shows the state its action
//! led to), written as one PNG strip per segment under `<run dir>/media/`.

use std::collections::HashMap;
use std::net::IpAddr;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use crate::bail;
use crate::error::Result;

use qpa_core::config::{RunPlan, TeacherKind};
use qpa_core::query::Budget;
use qpa_core::segments::{Segments, Window};
use qpa_core::teacher::Answer;
use qpa_env::nav2d::{self, Nav2d};
use qpa_human::hub::{Clip, Hub, Pair, SessionRequest, labels_path, replay};
use qpa_human::{Choice, LabelStore, PageServer};

/// The page of this process: started by the first human session, kept until the process ends.
struct Page {
    hub: Arc<Hub>,
    server: PageServer,
    bind: IpAddr,
    port: u16,
}

static PAGE: Mutex<Option<Page>> = Mutex::new(None);

/// The labelling page's address (with its token), once a human session has started it.
pub fn page_url() -> Option<String> {
    PAGE.lock().unwrap_or_else(|p| p.into_inner()).as_ref().map(|p| p.server.url())
}

fn page(bind: IpAddr, port: u16) -> Result<Arc<Hub>> {
    let mut page = PAGE.lock().unwrap_or_else(|p| p.into_inner());
    if let Some(p) = page.as_ref() {
        if p.bind != bind || (p.port != port && port != 0) {
            bail!(
                "teacher.port: the human-labelled runs of one process share one page, which listens on {}:{} (this run asks for {bind}:{port})",
                p.bind,
                p.server.addr().port()
            );
        }
        return Ok(p.hub.clone());
    }
    let hub = Arc::new(Hub::new());
    let server = PageServer::start(bind, port, hub.clone()).map_err(|e| crate::err!("teacher.bind/teacher.port: {e}"))?;
    eprintln!("labelling page: {}  (training waits for each feedback session)", server.url());
    eprintln!("labelling page: open that address as it is: the page refuses requests without its token");
    *page = Some(Page { hub: hub.clone(), server, bind, port });
    Ok(hub)
}

/// Checks that need the file system, made before any run directory is written: replay logs exist and
/// parse, human teachers are on a task the page can draw.
pub fn check(plans: &[RunPlan]) -> Result<()> {
    for p in plans {
        let t = &p.config.teacher;
        match t.kind {
            TeacherKind::Human if p.config.run.task != "nav2d" => {
                let task = &p.config.run.task;
                if !cfg!(feature = "python") {
                    bail!("teacher.kind: `human` on {task} renders frames through jax_env, which needs a build with the `python` feature");
                }
                let gl = std::env::var("MUJOCO_GL").unwrap_or_default().to_lowercase();
                if ["disable", "disabled", "off", "false", "0"].contains(&gl.as_str()) {
                    bail!(
                        "teacher.kind: `human` on {task} renders frames with MuJoCo: set MUJOCO_GL=osmesa (CPU, libosmesa6) or egl (GPU), not `{gl}`"
                    );
                }
            }
            TeacherKind::Replay => {
                LabelStore::read(std::path::Path::new(&t.labels)).map_err(|e| crate::err!("teacher.labels: {e}"))?;
            }
            _ => {}
        }
    }
    Ok(())
}

/// Per run of a group: who answers, and where the labels go or come from.
pub struct Labellers {
    kinds: Vec<TeacherKind>,
    labels: Vec<PathBuf>,
    names: Vec<String>,
    seeds: Vec<u64>,
    dirs: Vec<PathBuf>,
    bind: Vec<(IpAddr, u16)>,
    task: String,
    replays: HashMap<PathBuf, LabelStore>,
}

impl Labellers {
    /// Check every run's teacher keys and read the replay logs now, so a bad path fails before training.
    pub fn new(plans: &[RunPlan], dirs: &[PathBuf]) -> Result<Self> {
        let task = plans[0].config.run.task.clone();
        let mut replays = HashMap::new();
        let mut out = Labellers {
            kinds: vec![],
            labels: vec![],
            names: vec![],
            seeds: vec![],
            dirs: dirs.to_vec(),
            bind: vec![],
            task: task.clone(),
            replays: HashMap::new(),
        };
        for (p, d) in plans.iter().zip(dirs) {
            let t = &p.config.teacher;
            let path = labels_path(&t.labels, d);
            match t.kind {
                TeacherKind::Replay if !replays.contains_key(&path) => {
                    let store = LabelStore::read(&path).map_err(|e| crate::err!("teacher.labels: {e}"))?;
                    replays.insert(path.clone(), store);
                }
                _ => {}
            }
            out.kinds.push(t.kind);
            out.labels.push(path);
            out.names.push(p.dir_name());
            out.seeds.push(p.seed);
            out.bind.push((t.bind.parse().map_err(|_| crate::err!("teacher.bind: `{}` is not an IP address", t.bind))?, t.port));
        }
        out.replays = replays;
        let human: Vec<(IpAddr, u16)> = (0..plans.len()).filter(|&r| out.kinds[r] == TeacherKind::Human).map(|r| out.bind[r]).collect();
        if let Some(other) = human.iter().find(|b| **b != human[0]) {
            bail!(
                "teacher.port: the human-labelled runs of one process share one page (runs ask for {}:{} and {}:{})",
                human[0].0,
                human[0].1,
                other.0,
                other.1
            );
        }
        Ok(out)
    }

    /// Whether run `r`'s query buffer must keep physics states (a human teacher on a rendered task).
    pub fn renders_states(&self, r: usize) -> bool {
        self.kinds[r] == TeacherKind::Human && self.task != "nav2d"
    }

    /// Whether run `r` is labelled by the scripted teacher (whose skipped queries count against the budget).
    pub fn scripted(&self, r: usize) -> bool {
        self.kinds[r] == TeacherKind::Scripted
    }

    /// The answers of every human or replay run that asks something now (`None` for the others), in
    /// query order. Human runs are shown together and this returns once all of them are answered.
    pub fn answer(
        &mut self,
        selected: &[Option<(Segments, Segments)>],
        window: Window,
        obs_dim: usize,
        step: u64,
        budgets: &[Budget],
    ) -> Result<Vec<Option<Vec<Answer>>>> {
        let mut out: Vec<Option<Vec<Answer>>> = vec![None; selected.len()];
        let mut asks = vec![];
        let mut requests = vec![];
        for (r, sel) in selected.iter().enumerate() {
            let Some((s0, s1)) = sel else { continue };
            let session = budgets[r].sessions + 1;
            match self.kinds[r] {
                TeacherKind::Scripted => {}
                TeacherKind::Replay => {
                    let rows: Vec<(&[f32], &[f32])> = (0..s0.n).map(|q| (segment(s0, q), segment(s1, q))).collect();
                    let choices = replay(&self.replays[&self.labels[r]], &self.names[r], session, &rows)
                        .map_err(|e| crate::err!("teacher.labels: {e}"))?;
                    out[r] = Some(choices.into_iter().map(to_answer).collect());
                }
                TeacherKind::Human => {
                    let (left, right) = if self.task == "nav2d" {
                        (
                            (0..s0.n).map(|q| nav2d_clip(window_rows(s0, q, window), s0.dim, obs_dim)).collect(),
                            (0..s0.n).map(|q| nav2d_clip(window_rows(s1, q, window), s1.dim, obs_dim)).collect(),
                        )
                    } else {
                        self.render(r, session, s0, s1, window)?
                    };
                    let pairs = left
                        .into_iter()
                        .zip(right)
                        .enumerate()
                        .map(|(q, (left, right))| Pair { sigma0: segment(s0, q).to_vec(), sigma1: segment(s1, q).to_vec(), left, right })
                        .collect();
                    asks.push(r);
                    requests.push(SessionRequest {
                        run: self.names[r].clone(),
                        seed: self.seeds[r],
                        run_dir: self.dirs[r].clone(),
                        labels: self.labels[r].clone(),
                        session,
                        step,
                        budget_used: budgets[r].total,
                        budget_max: budgets[r].max,
                        pairs,
                    });
                }
            }
        }
        if !requests.is_empty() {
            let (bind, port) = self.bind[asks[0]];
            // a SIGINT/SIGTERM while the page waits withdraws the session and stops the run
            let withdraw = || crate::stop::requested().is_some();
            let Some(choices) = page(bind, port)?.ask_until(requests, &withdraw)? else {
                let signal = crate::stop::requested().expect("withdrawn on a stop request");
                return Err(crate::stop::Stopped { signal, step: Some(step), checkpoint: None, labelling: true }.into());
            };
            for (r, c) in asks.into_iter().zip(choices) {
                out[r] = Some(c.into_iter().map(to_answer).collect());
            }
        }
        Ok(out)
    }

    /// Frames of the label window of every query of run `r`'s session, as PNG strips in its directory.
    #[cfg(feature = "python")]
    fn render(&self, r: usize, session: u64, s0: &Segments, s1: &Segments, w: Window) -> Result<(Vec<Clip>, Vec<Clip>)> {
        let k = s0.state_dim;
        if k == 0 || s1.state_dim != k {
            bail!("teacher.kind: the query buffer of {} kept no physics states to render", self.names[r]);
        }
        let (mut states, mut files) = (vec![], vec![]);
        for (s, side) in [(s0, "left"), (s1, "right")] {
            for q in 0..s.n {
                let rows = &s.state[(q * s.len + w.start) * k..(q * s.len + w.start + w.len) * k];
                states.extend_from_slice(rows);
                files.push(format!("media/session-{session}/pair-{q}-{side}.png"));
            }
        }
        let paths: Vec<String> = files.iter().map(|f| self.dirs[r].join(f).display().to_string()).collect();
        qpa_env::python::render_strips(&crate::envs::python_path(), &self.task, &states, w.len, k, &paths, FRAME_W, FRAME_H)?;
        let mut clips: Vec<Clip> =
            files.into_iter().map(|file| Clip::Strip { file, frames: w.len, width: FRAME_W, height: FRAME_H }).collect();
        let right = clips.split_off(s0.n);
        Ok((clips, right))
    }

    #[cfg(not(feature = "python"))]
    fn render(&self, _r: usize, _session: u64, _s0: &Segments, _s1: &Segments, _w: Window) -> Result<(Vec<Clip>, Vec<Clip>)> {
        bail!("teacher.kind: `human` on {} needs a build with the `python` feature", self.task)
    }
}

/// Size of a rendered frame, in pixels.
#[cfg(feature = "python")]
const FRAME_W: u32 = 200;
#[cfg(feature = "python")]
const FRAME_H: u32 = 150;

/// The label window's rows of query `q`.
fn window_rows(s: &Segments, q: usize, w: Window) -> &[f32] {
    &segment(s, q)[w.start * s.dim..(w.start + w.len) * s.dim]
}

/// Query `q`'s rows `[len, dim]`.
fn segment(s: &Segments, q: usize) -> &[f32] {
    let w = s.len * s.dim;
    &s.sa[q * w..(q + 1) * w]
}

fn to_answer(c: Choice) -> Answer {
    c.label().map_or(Answer::Skipped, Answer::Label)
}

/// nav2d rows `[len, dim]` (observation (x, y)/10, then the action) as positions: one per step, plus where
/// the last action leads.
pub fn nav2d_clip(rows: &[f32], dim: usize, obs_dim: usize) -> Clip {
    debug_assert_eq!(obs_dim, 2);
    let mut points: Vec<[f32; 2]> = rows.chunks(dim).map(|r| [r[0] * nav2d::BOUND, r[1] * nav2d::BOUND]).collect();
    if let (Some(last), Some(row)) = (points.last().copied(), rows.chunks(dim).last()) {
        points.push(Nav2d::next_position(last, [row[obs_dim], row[obs_dim + 1]]));
    }
    let b = nav2d::BOUND;
    Clip::Path2d { points, bounds: [-b, b, -b, b], goal: Some(nav2d::GOAL), goal_radius: 1.0 }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_nav2d_segment_is_drawn_as_its_positions_and_where_the_last_action_leads() {
        // two steps at (1, 1) and (2, 1.5); the last action (1, 5) moves to (3, 2.5) (y clipped to ±1 per step)
        let rows = [0.1, 0.1, 1.0, 0.5, 0.2, 0.15, 1.0, 5.0];
        let Clip::Path2d { points, goal, .. } = nav2d_clip(&rows, 4, 2) else { panic!("nav2d is a path") };
        let want = [[1.0, 1.0], [2.0, 1.5], [3.0, 2.5]];
        for (p, w) in points.iter().zip(want) {
            assert!((p[0] - w[0]).abs() < 1e-5 && (p[1] - w[1]).abs() < 1e-5, "{points:?}");
        }
        assert_eq!((points.len(), goal), (3, Some(nav2d::GOAL)));
    }
}
