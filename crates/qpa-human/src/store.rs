//! The label log: one JSON object per line, appended and flushed to disk (`fsync`) before an answer is
//! acknowledged, so an acknowledged label survives a killed process. The same file is the export format
//! and what `teacher.kind = "replay"` reads back.
//!
//! A pair is known by the digest of its two segments' contents ([`pair_digest`]), not by its position in
//! a run, so a label applies wherever the same pair is asked again: after a restart, in a replay, or the
//! other way round (σ1, σ0), where the answer is mirrored. A line cut short by a crash (no trailing
//! newline) was never acknowledged; it is dropped when the file is opened for writing.

use std::collections::HashMap;
use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::{HumanError, Result};

/// What the person answered about a pair (σ0 shown left, σ1 right).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Choice {
    /// σ0 is better: y = 0.
    Left,
    /// σ1 is better: y = 1.
    Right,
    /// No preference given: the pair is not labelled and does not count against the budget.
    CantTell,
}

impl Choice {
    /// y = P[σ1 ≻ σ0], or `None` for can't-tell.
    pub fn label(self) -> Option<f32> {
        match self {
            Choice::Left => Some(0.0),
            Choice::Right => Some(1.0),
            Choice::CantTell => None,
        }
    }

    /// The same answer about the pair shown the other way round.
    pub fn mirrored(self) -> Choice {
        match self {
            Choice::Left => Choice::Right,
            Choice::Right => Choice::Left,
            Choice::CantTell => Choice::CantTell,
        }
    }
}

/// One line of the label log. Only `pair` and `choice` are needed to replay; the rest says where and when
/// the pair was asked.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Record {
    /// [`pair_digest`] of (σ0, σ1) as shown.
    pub pair: String,
    pub choice: Choice,
    /// y = P[σ1 ≻ σ0] (null for can't-tell), for readers that want the number.
    #[serde(default)]
    pub y: Option<f32>,
    /// The run directory's name.
    #[serde(default)]
    pub run: String,
    #[serde(default)]
    pub seed: u64,
    /// The run's feedback session (1 = first).
    #[serde(default)]
    pub session: u64,
    /// Index of the pair inside its session.
    #[serde(default)]
    pub query: usize,
    /// Environment step of the session.
    #[serde(default)]
    pub step: u64,
    /// Seconds since the Unix epoch when the answer was written.
    #[serde(default)]
    pub time: u64,
}

/// FNV-1a (128-bit) over the little-endian bytes of σ0's then σ1's rows, with their lengths: 32 hex digits.
/// Not cryptographic; it only has to tell apart pairs of one experiment.
pub fn pair_digest(sigma0: &[f32], sigma1: &[f32]) -> String {
    const OFFSET: u128 = 0x6c62272e07bb014262b821756295c58d;
    const PRIME: u128 = 0x0000000001000000000000000000013B;
    let mut h = OFFSET;
    let mut eat = |bytes: &[u8]| {
        for b in bytes {
            h ^= *b as u128;
            h = h.wrapping_mul(PRIME);
        }
    };
    for seg in [sigma0, sigma1] {
        eat(&(seg.len() as u64).to_le_bytes());
        for x in seg {
            eat(&x.to_le_bytes());
        }
    }
    format!("{h:032x}")
}

/// The label log of one file, loaded into memory, optionally open for appending.
#[derive(Debug)]
pub struct LabelStore {
    path: PathBuf,
    records: Vec<Record>,
    by_pair: HashMap<String, usize>,
    file: Option<File>,
}

impl LabelStore {
    /// Open `path` for appending, creating it (and its directory) if needed. Existing lines are loaded; a
    /// torn last line is cut off. A line that does not parse is an error naming the file and line.
    pub fn open(path: &Path) -> Result<Self> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| HumanError::io(dir, e))?;
        }
        let mut file =
            OpenOptions::new().read(true).write(true).create(true).truncate(false).open(path).map_err(|e| HumanError::io(path, e))?;
        let mut text = String::new();
        file.read_to_string(&mut text).map_err(|e| HumanError::io(path, e))?;
        let whole = match text.rfind('\n') {
            Some(i) => i + 1,
            None => 0,
        };
        if whole < text.len() {
            file.set_len(whole as u64).map_err(|e| HumanError::io(path, e))?;
            file.sync_data().map_err(|e| HumanError::io(path, e))?;
        }
        file.seek(SeekFrom::End(0)).map_err(|e| HumanError::io(path, e))?;
        let mut store = Self::from_text(path, &text[..whole])?;
        store.file = Some(file);
        Ok(store)
    }

    /// Read `path` for lookups only (replay); it must exist. A torn last line is ignored.
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| HumanError::io(path, e))?;
        let whole = text.rfind('\n').map_or(0, |i| i + 1);
        Self::from_text(path, &text[..whole])
    }

    fn from_text(path: &Path, text: &str) -> Result<Self> {
        let mut store = LabelStore { path: path.to_path_buf(), records: vec![], by_pair: HashMap::new(), file: None };
        for (i, line) in text.lines().enumerate() {
            if line.trim().is_empty() {
                continue;
            }
            let r: Record = serde_json::from_str(line).map_err(|e| HumanError::BadLabels {
                path: path.to_path_buf(),
                line: i + 1,
                reason: e.to_string(),
            })?;
            store.index(r);
        }
        Ok(store)
    }

    fn index(&mut self, r: Record) {
        // a later answer about the same pair wins (an imported file may repeat pairs)
        self.by_pair.insert(r.pair.clone(), self.records.len());
        self.records.push(r);
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn records(&self) -> &[Record] {
        &self.records
    }

    /// The stored answer about (σ0, σ1) with digest `pair`, or about the mirrored pair `mirror` (flipped).
    pub fn lookup(&self, pair: &str, mirror: &str) -> Option<Choice> {
        if let Some(&i) = self.by_pair.get(pair) {
            return Some(self.records[i].choice);
        }
        self.by_pair.get(mirror).map(|&i| self.records[i].choice.mirrored())
    }

    /// Append one answer and flush it to the disk; only then is it in memory. On an error nothing changed.
    pub fn append(&mut self, r: Record) -> Result<()> {
        let file = self.file.as_mut().ok_or_else(|| HumanError::ReadOnly(self.path.clone()))?;
        let mut line = serde_json::to_string(&r).expect("a record always serialises");
        line.push('\n');
        let len = file.metadata().map_err(|e| HumanError::io(&self.path, e))?.len();
        let written = file.write_all(line.as_bytes()).and_then(|_| file.sync_data());
        if let Err(e) = written {
            // leave no half line behind for the next append to run into
            let _ = file.set_len(len);
            let _ = file.seek(SeekFrom::End(0));
            return Err(HumanError::io(&self.path, e));
        }
        self.index(r);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(pair: &str, choice: Choice) -> Record {
        Record { pair: pair.into(), choice, y: choice.label(), run: "r".into(), seed: 0, session: 1, query: 0, step: 0, time: 0 }
    }

    #[test]
    fn appended_labels_are_there_after_reopening() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sub/labels.jsonl");
        let mut s = LabelStore::open(&path).unwrap();
        s.append(record("a", Choice::Left)).unwrap();
        s.append(record("b", Choice::CantTell)).unwrap();
        drop(s);
        let s = LabelStore::open(&path).unwrap();
        assert_eq!(s.records().len(), 2);
        assert_eq!(s.lookup("a", "-"), Some(Choice::Left));
        assert_eq!(s.lookup("b", "-"), Some(Choice::CantTell));
        assert_eq!(s.lookup("c", "-"), None);
    }

    #[test]
    fn a_torn_last_line_is_dropped_and_appending_goes_on_cleanly() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("labels.jsonl");
        let good = serde_json::to_string(&record("a", Choice::Right)).unwrap();
        std::fs::write(&path, format!("{good}\n{{\"pair\":\"b\",\"cho")).unwrap();
        let mut s = LabelStore::open(&path).unwrap();
        assert_eq!(s.records().len(), 1);
        s.append(record("c", Choice::Left)).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert_eq!(text.lines().count(), 2);
        assert!(LabelStore::read(&path).unwrap().lookup("c", "-").is_some());
    }

    #[test]
    fn a_mirrored_pair_gets_the_mirrored_answer() {
        let (a, b) = ([1.0f32, 2.0], [3.0f32, 4.0]);
        let (ab, ba) = (pair_digest(&a, &b), pair_digest(&b, &a));
        assert_ne!(ab, ba);
        let dir = tempfile::tempdir().unwrap();
        let mut s = LabelStore::open(&dir.path().join("l.jsonl")).unwrap();
        s.append(record(&ab, Choice::Left)).unwrap();
        assert_eq!(s.lookup(&ba, &ab), Some(Choice::Right));
    }

    #[test]
    fn digests_tell_apart_pairs_that_differ_in_one_value_or_in_the_split() {
        let base = pair_digest(&[0.0, 1.0], &[2.0]);
        assert_eq!(base.len(), 32);
        assert_eq!(base, pair_digest(&[0.0, 1.0], &[2.0]));
        assert_ne!(base, pair_digest(&[0.0, 1.0], &[2.5]));
        assert_ne!(base, pair_digest(&[0.0], &[1.0, 2.0]));
    }

    #[test]
    fn a_line_that_is_not_a_record_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("l.jsonl");
        std::fs::write(&path, "{\"pair\":\"a\",\"choice\":\"left\"}\n{\"pair\":\"b\",\"choice\":\"up\"}\n").unwrap();
        let e = LabelStore::read(&path).unwrap_err().to_string();
        assert!(e.contains("l.jsonl") && e.contains("line 2"), "{e}");
    }
}
