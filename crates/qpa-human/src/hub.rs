//! Where the trainer and the page meet. The trainer publishes each run's queried pairs (with what the page
//! needs to draw them) and blocks in [`Hub::ask`] until every pair is answered; the page reads
//! [`Hub::view`] and sends answers to [`Hub::answer`], which writes each to the run's label log before it
//! counts. Pairs the log already answers are never shown. No HTTP here (that is `server.rs`).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Condvar, Mutex, MutexGuard};

use serde::Serialize;

use crate::store::{Choice, LabelStore, Record, pair_digest};
use crate::{HumanError, Result};

/// How the page draws one segment.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Clip {
    /// A point moving in a plane (nav2d): its position at every step, drawn on a canvas inside
    /// `bounds` = [x_min, x_max, y_min, y_max], with the goal region if there is one.
    Path2d { points: Vec<[f32; 2]>, bounds: [f32; 4], goal: Option<[f32; 2]>, goal_radius: f32 },
    /// Rendered frames: one image under the run directory (`file`, relative) holding `frames` frames of
    /// `width` × `height` pixels side by side.
    Strip { file: String, frames: usize, width: u32, height: u32 },
}

/// One queried pair: its contents (for the digest) and its two clips.
#[derive(Debug, Clone)]
pub struct Pair {
    /// σ0's rows as the learner stores them (any layout; only hashed).
    pub sigma0: Vec<f32>,
    pub sigma1: Vec<f32>,
    pub left: Clip,
    pub right: Clip,
}

/// One run's session: its pairs and where it is.
#[derive(Debug, Clone)]
pub struct SessionRequest {
    /// The run directory's name, shown on the page and written with each label.
    pub run: String,
    pub seed: u64,
    /// What media paths of this run resolve under (`Clip::Strip::file`).
    pub run_dir: PathBuf,
    /// The run's label log.
    pub labels: PathBuf,
    /// The run's feedback session, 1 = first.
    pub session: u64,
    /// Environment step of the session.
    pub step: u64,
    /// Feedback already spent and the run's whole budget.
    pub budget_used: u64,
    pub budget_max: u64,
    pub pairs: Vec<Pair>,
}

struct OpenPair {
    id: String,
    digest: String,
    left: Clip,
    right: Clip,
    answer: Option<Choice>,
    /// Answered from the log before the session was shown.
    reused: bool,
}

struct Open {
    ticket: u64,
    req: SessionRequest,
    pairs: Vec<OpenPair>,
}

#[derive(Default)]
struct State {
    stores: HashMap<PathBuf, LabelStore>,
    open: Vec<Open>,
    next_ticket: u64,
    /// Media roots by run name (runs whose sessions were ever shown).
    run_dirs: HashMap<String, PathBuf>,
    /// Ids of the pairs of sessions already handed back (a late second answer is a duplicate, not a stranger).
    closed: std::collections::HashSet<String>,
    answered: u64,
}

/// Why an answer was refused (the page gets a 4xx, nothing changes).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Refusal {
    /// No open session has a pair with this id.
    UnknownPair,
    /// The pair was answered already.
    Duplicate,
}

/// The state shared by the trainer and the page's server.
#[derive(Default)]
pub struct Hub {
    state: Mutex<State>,
    changed: Condvar,
}

/// What the page shows: every open session's progress and the next pair to answer.
#[derive(Debug, Clone, Serialize)]
pub struct View {
    pub sessions: Vec<SessionView>,
    pub next: Option<PairView>,
    /// Answers acknowledged by this server since it started.
    pub answered: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct SessionView {
    pub run: String,
    pub seed: u64,
    pub session: u64,
    pub step: u64,
    pub budget_used: u64,
    pub budget_max: u64,
    /// Pairs in the session, those answered (now or from the log), and can't-tells among them.
    pub pairs: usize,
    pub answered: usize,
    pub cant_tell: usize,
    /// Answered from the label log without asking.
    pub reused: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct PairView {
    pub id: String,
    pub run: String,
    pub seed: u64,
    pub session: u64,
    /// Position in its session (0-based) and the session's size.
    pub query: usize,
    pub of: usize,
    pub left: Clip,
    pub right: Clip,
}

impl Hub {
    pub fn new() -> Self {
        Self::default()
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        // a panicked server thread leaves data that is still consistent (every change is one assignment)
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Publish every run's session at once and wait until all their pairs are answered; answers per request,
    /// in pair order. Pairs the run's label log already answers are not shown.
    pub fn ask(&self, requests: Vec<SessionRequest>) -> Result<Vec<Vec<Choice>>> {
        Ok(self.ask_until(requests, &|| false)?.expect("never withdrawn"))
    }

    /// [`Hub::ask`], looking at `withdraw` a few times a second while it waits: once that says so, the
    /// sessions are taken off the page (an answer to one of their pairs is refused as unknown from then
    /// on) and `None` is returned. Answers given before stay in the label log, so asking the same pairs
    /// again shows only those still open.
    pub fn ask_until(&self, requests: Vec<SessionRequest>, withdraw: &dyn Fn() -> bool) -> Result<Option<Vec<Vec<Choice>>>> {
        let mut st = self.lock();
        let mut tickets = Vec::with_capacity(requests.len());
        for req in requests {
            if !st.stores.contains_key(&req.labels) {
                let store = LabelStore::open(&req.labels)?;
                st.stores.insert(req.labels.clone(), store);
            }
            let ticket = st.next_ticket;
            st.next_ticket += 1;
            let store = &st.stores[&req.labels];
            let pairs: Vec<OpenPair> = req
                .pairs
                .iter()
                .enumerate()
                .map(|(q, p)| {
                    let digest = pair_digest(&p.sigma0, &p.sigma1);
                    let mirror = pair_digest(&p.sigma1, &p.sigma0);
                    let answer = store.lookup(&digest, &mirror);
                    OpenPair {
                        id: format!("{ticket}-{q}"),
                        digest,
                        left: p.left.clone(),
                        right: p.right.clone(),
                        answer,
                        reused: answer.is_some(),
                    }
                })
                .collect();
            st.run_dirs.insert(req.run.clone(), req.run_dir.clone());
            st.open.push(Open { ticket, req: SessionRequest { pairs: vec![], ..req }, pairs });
            tickets.push(ticket);
        }
        self.changed.notify_all();
        loop {
            let done =
                tickets.iter().all(|t| st.open.iter().find(|o| o.ticket == *t).is_none_or(|o| o.pairs.iter().all(|p| p.answer.is_some())));
            if done {
                break;
            }
            if withdraw() {
                st.open.retain(|o| !tickets.contains(&o.ticket));
                drop(st);
                self.changed.notify_all();
                return Ok(None);
            }
            st = self.changed.wait_timeout(st, std::time::Duration::from_millis(200)).unwrap_or_else(|p| p.into_inner()).0;
        }
        let mut out = Vec::with_capacity(tickets.len());
        for t in tickets {
            let i = st.open.iter().position(|o| o.ticket == t).expect("only ask removes sessions");
            let o = st.open.remove(i);
            st.closed.extend(o.pairs.iter().map(|p| p.id.clone()));
            out.push(o.pairs.iter().map(|p| p.answer.expect("all answered")).collect());
        }
        Ok(Some(out))
    }

    /// Record `choice` for pair `id`: written and flushed to the label log first, then counted.
    pub fn answer(&self, id: &str, choice: Choice) -> Result<std::result::Result<(), Refusal>> {
        let mut st = self.lock();
        let Some((o, q)) = st.open.iter().enumerate().find_map(|(o, s)| s.pairs.iter().position(|p| p.id == id).map(|q| (o, q))) else {
            return Ok(Err(if st.closed.contains(id) { Refusal::Duplicate } else { Refusal::UnknownPair }));
        };
        if st.open[o].pairs[q].answer.is_some() {
            return Ok(Err(Refusal::Duplicate));
        }
        let open = &st.open[o];
        let pair = &open.pairs[q];
        let record = Record {
            pair: pair.digest.clone(),
            choice,
            y: choice.label(),
            run: open.req.run.clone(),
            seed: open.req.seed,
            session: open.req.session,
            query: q,
            step: open.req.step,
            time: std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs()),
        };
        let path = open.req.labels.clone();
        st.stores.get_mut(&path).expect("opened in ask").append(record)?;
        st.open[o].pairs[q].answer = Some(choice);
        st.answered += 1;
        drop(st);
        self.changed.notify_all();
        Ok(Ok(()))
    }

    /// Every open session and the first pair still to answer (oldest session first).
    pub fn view(&self) -> View {
        let st = self.lock();
        let sessions = st
            .open
            .iter()
            .map(|o| SessionView {
                run: o.req.run.clone(),
                seed: o.req.seed,
                session: o.req.session,
                step: o.req.step,
                budget_used: o.req.budget_used,
                budget_max: o.req.budget_max,
                pairs: o.pairs.len(),
                answered: o.pairs.iter().filter(|p| p.answer.is_some()).count(),
                cant_tell: o.pairs.iter().filter(|p| p.answer == Some(Choice::CantTell)).count(),
                reused: o.pairs.iter().filter(|p| p.reused).count(),
            })
            .collect();
        let next = st.open.iter().find_map(|o| {
            o.pairs.iter().enumerate().find(|(_, p)| p.answer.is_none()).map(|(q, p)| PairView {
                id: p.id.clone(),
                run: o.req.run.clone(),
                seed: o.req.seed,
                session: o.req.session,
                query: q,
                of: o.pairs.len(),
                left: p.left.clone(),
                right: p.right.clone(),
            })
        });
        View { sessions, next, answered: st.answered }
    }

    /// The clip of side `left` or `right` of open pair `id`, with its run's name.
    pub fn clip(&self, id: &str, side: &str) -> Option<(String, Clip)> {
        let st = self.lock();
        let (o, p) = st.open.iter().find_map(|o| o.pairs.iter().find(|p| p.id == id).map(|p| (o, p)))?;
        let clip = match side {
            "left" => p.left.clone(),
            "right" => p.right.clone(),
            _ => return None,
        };
        Some((o.req.run.clone(), clip))
    }

    /// The media root of run `run`, if a session of it was shown.
    pub fn run_dir(&self, run: &str) -> Option<PathBuf> {
        self.lock().run_dirs.get(run).cloned()
    }
}

/// Answers for `pairs` from the label log at `path` (`teacher.kind = "replay"`); a pair it does not hold
/// is an error naming the file, the run, the session and the pair.
pub fn replay(store: &LabelStore, run: &str, session: u64, pairs: &[(&[f32], &[f32])]) -> Result<Vec<Choice>> {
    pairs
        .iter()
        .enumerate()
        .map(|(q, (a, b))| {
            let (d, m) = (pair_digest(a, b), pair_digest(b, a));
            store.lookup(&d, &m).ok_or_else(|| HumanError::NotInLog {
                path: store.path().to_path_buf(),
                run: run.into(),
                session,
                query: q,
                pair: d,
            })
        })
        .collect()
}

/// Where `labels` (a config value, "" = default) puts a run's log.
pub fn labels_path(labels: &str, run_dir: &Path) -> PathBuf {
    if labels.trim().is_empty() { run_dir.join("labels.jsonl") } else { PathBuf::from(labels) }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    fn clip() -> Clip {
        Clip::Path2d { points: vec![[0.0, 0.0]], bounds: [-1.0, 1.0, -1.0, 1.0], goal: None, goal_radius: 0.0 }
    }

    fn request(dir: &Path, n: usize, salt: f32) -> SessionRequest {
        SessionRequest {
            run: "run_a".into(),
            seed: 3,
            run_dir: dir.to_path_buf(),
            labels: dir.join("labels.jsonl"),
            session: 1,
            step: 100,
            budget_used: 0,
            budget_max: 10,
            pairs: (0..n)
                .map(|q| Pair { sigma0: vec![q as f32, salt], sigma1: vec![-(q as f32), salt], left: clip(), right: clip() })
                .collect(),
        }
    }

    fn wait_for_next(hub: &Hub) -> PairView {
        for _ in 0..500 {
            if let Some(p) = hub.view().next {
                return p;
            }
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        panic!("no pair was published")
    }

    #[test]
    fn ask_returns_once_every_pair_is_answered_and_refuses_duplicates_and_strangers() {
        let dir = tempfile::tempdir().unwrap();
        let hub = Arc::new(Hub::new());
        let h = hub.clone();
        let req = request(dir.path(), 3, 0.0);
        let asker = std::thread::spawn(move || h.ask(vec![req]).unwrap());
        let mut given = vec![];
        for c in [Choice::Left, Choice::CantTell, Choice::Right] {
            let p = wait_for_next(&hub);
            assert_eq!(hub.answer(&p.id, c).unwrap(), Ok(()));
            assert_eq!(hub.answer(&p.id, c).unwrap(), Err(Refusal::Duplicate));
            given.push(c);
            if given.len() < 3 {
                assert_eq!(hub.view().sessions[0].answered, given.len());
            }
        }
        assert_eq!(hub.answer("99-0", Choice::Left).unwrap(), Err(Refusal::UnknownPair));
        assert_eq!(asker.join().unwrap(), vec![given]);
        assert!(hub.view().sessions.is_empty() && hub.view().next.is_none());
        assert_eq!(LabelStore::read(&dir.path().join("labels.jsonl")).unwrap().records().len(), 3);
    }

    #[test]
    fn a_withdrawn_session_leaves_the_page_keeps_its_answers_and_is_asked_again_without_them() {
        let dir = tempfile::tempdir().unwrap();
        let hub = Arc::new(Hub::new());
        let withdraw = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let (h, w) = (hub.clone(), withdraw.clone());
        let req = request(dir.path(), 3, 0.0);
        let asker = std::thread::spawn(move || h.ask_until(vec![req], &|| w.load(std::sync::atomic::Ordering::SeqCst)).unwrap());
        let first = wait_for_next(&hub);
        assert_eq!(hub.answer(&first.id, Choice::Left).unwrap(), Ok(()));
        let second = wait_for_next(&hub);
        withdraw.store(true, std::sync::atomic::Ordering::SeqCst);
        assert_eq!(asker.join().unwrap(), None, "withdrawn, not answered");
        assert!(hub.view().sessions.is_empty() && hub.view().next.is_none(), "off the page");
        assert_eq!(hub.answer(&second.id, Choice::Right).unwrap(), Err(Refusal::UnknownPair));
        // the same session again (a resumed run): the answered pair is not shown, the other two are
        let h = hub.clone();
        let req = request(dir.path(), 3, 0.0);
        let asker = std::thread::spawn(move || h.ask(vec![req]).unwrap());
        for _ in 0..2 {
            let p = wait_for_next(&hub);
            assert_eq!(hub.answer(&p.id, Choice::Right).unwrap(), Ok(()));
        }
        assert_eq!(asker.join().unwrap(), vec![vec![Choice::Left, Choice::Right, Choice::Right]]);
        assert_eq!(LabelStore::read(&dir.path().join("labels.jsonl")).unwrap().records().len(), 3);
    }

    #[test]
    fn pairs_the_log_already_answers_are_not_asked_again() {
        let dir = tempfile::tempdir().unwrap();
        {
            let hub = Arc::new(Hub::new());
            let h = hub.clone();
            let req = request(dir.path(), 2, 1.0);
            let t = std::thread::spawn(move || {
                let _ = h.ask(vec![req]);
            });
            let p = wait_for_next(&hub);
            hub.answer(&p.id, Choice::Right).unwrap().unwrap();
            // the trainer "dies" here: its thread stays blocked; a new hub reads the same log
            drop(t);
        }
        let hub = Arc::new(Hub::new());
        let h = hub.clone();
        let req = request(dir.path(), 2, 1.0);
        let asker = std::thread::spawn(move || h.ask(vec![req]).unwrap());
        let p = wait_for_next(&hub);
        assert_eq!(p.query, 1, "the answered first pair is skipped");
        assert_eq!(hub.view().sessions[0].reused, 1);
        hub.answer(&p.id, Choice::Left).unwrap().unwrap();
        assert_eq!(asker.join().unwrap(), vec![vec![Choice::Right, Choice::Left]]);
    }

    #[test]
    fn replay_answers_from_the_log_and_names_a_missing_pair() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("l.jsonl");
        let mut s = LabelStore::open(&path).unwrap();
        let d = pair_digest(&[1.0], &[2.0]);
        s.append(Record {
            pair: d,
            choice: Choice::Left,
            y: Some(0.0),
            run: String::new(),
            seed: 0,
            session: 1,
            query: 0,
            step: 0,
            time: 0,
        })
        .unwrap();
        let got = replay(&s, "r", 1, &[(&[2.0], &[1.0])]).unwrap();
        assert_eq!(got, vec![Choice::Right], "mirrored pair");
        let e = replay(&s, "r", 2, &[(&[1.0], &[2.0]), (&[5.0], &[6.0])]).unwrap_err().to_string();
        assert!(e.contains("l.jsonl") && e.contains("session 2") && e.contains("pair 1"), "{e}");
    }
}
