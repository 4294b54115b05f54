//! A replay buffer as a checkpoint stores it: each run's stored transitions only. A run that has not
//! filled its ring holds them in slots `0..len`, so a buffer of 1M transitions a run checkpointed at step
//! 50k writes 5 % of its arrays. Reading one back restores the full-capacity arrays, the unused slots zero
//! as at the start. Written as [`ReplayBuffer`]'s fields in order, each array as its runs' stored rows, and
//! read back through [`StoredReplay`] (postcard in the checkpoints of `qpa-train`).

use super::ReplayBuffer;

/// The rows `0..len[r]` of every run `r` of an array `[runs, capacity, width]`, as one sequence.
struct Stored<'a, T> {
    data: &'a [T],
    len: &'a [usize],
    capacity: usize,
    width: usize,
}

impl<T: serde::Serialize> serde::Serialize for Stored<'_, T> {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeSeq;
        let (c, w) = (self.capacity, self.width);
        let mut seq = s.serialize_seq(Some(if self.data.is_empty() { 0 } else { self.len.iter().sum::<usize>() * w }))?;
        if !self.data.is_empty() {
            for (r, &n) in self.len.iter().enumerate() {
                for x in &self.data[r * c * w..(r * c + n) * w] {
                    seq.serialize_element(x)?;
                }
            }
        }
        seq.end()
    }
}

/// The fields in [`ReplayBuffer`]'s order, each array as its runs' stored rows ([`Stored`]).
impl serde::Serialize for ReplayBuffer {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeStruct;
        let rows = |data, width| Stored { data, len: &self.len, capacity: self.capacity, width };
        let (o, a) = (self.obs_dim, self.act_dim);
        let mut st = s.serialize_struct("ReplayBuffer", 14)?;
        st.serialize_field("runs", &self.runs)?;
        st.serialize_field("capacity", &self.capacity)?;
        st.serialize_field("obs_dim", &o)?;
        st.serialize_field("act_dim", &a)?;
        st.serialize_field("obs", &rows(&self.obs, o))?;
        st.serialize_field("act", &rows(&self.act, a))?;
        st.serialize_field("reward", &rows(&self.reward, 1))?;
        st.serialize_field("true_reward", &rows(&self.true_reward, 1))?;
        st.serialize_field("next_obs", &rows(&self.next_obs, o))?;
        st.serialize_field("not_done", &rows(&self.not_done, 1))?;
        st.serialize_field("episode", &Stored { data: &self.episode, len: &self.len, capacity: self.capacity, width: 1 })?;
        st.serialize_field("bonus", &rows(&self.bonus, 1))?;
        st.serialize_field("len", &self.len)?;
        st.serialize_field("head", &self.head)?;
        st.end()
    }
}

/// A serialized buffer as it is read back: each array holds the stored rows of every run in turn.
#[derive(serde::Deserialize)]
struct StoredReplay {
    runs: usize,
    capacity: usize,
    obs_dim: usize,
    act_dim: usize,
    obs: Vec<f32>,
    act: Vec<f32>,
    reward: Vec<f32>,
    true_reward: Vec<f32>,
    next_obs: Vec<f32>,
    not_done: Vec<f32>,
    episode: Vec<u64>,
    bonus: Vec<f32>,
    len: Vec<usize>,
    head: Vec<usize>,
}

impl TryFrom<StoredReplay> for ReplayBuffer {
    type Error = String;

    fn try_from(s: StoredReplay) -> Result<Self, String> {
        let (runs, cap) = (s.runs, s.capacity);
        if runs == 0 || cap == 0 || s.len.len() != runs || s.head.len() != runs {
            return Err(format!("replay buffer of {runs} runs x {cap} with {} lengths and {} heads", s.len.len(), s.head.len()));
        }
        if let Some(r) = (0..runs).find(|&r| s.len[r] > cap || s.head[r] >= cap || (s.len[r] < cap && s.head[r] != s.len[r])) {
            return Err(format!("replay buffer run {r}: {} transitions, head at {}, capacity {cap}", s.len[r], s.head[r]));
        }
        let stored: usize = s.len.iter().sum();
        fn expand<T: Copy + Default>(
            name: &str,
            rows: Vec<T>,
            len: &[usize],
            cap: usize,
            width: usize,
            stored: usize,
        ) -> Result<Vec<T>, String> {
            if rows.len() != stored * width {
                return Err(format!("replay buffer `{name}` has {} values, its {stored} transitions need {}", rows.len(), stored * width));
            }
            let mut out = vec![T::default(); len.len() * cap * width];
            let mut at = 0;
            for (r, &n) in len.iter().enumerate() {
                out[r * cap * width..(r * cap + n) * width].copy_from_slice(&rows[at..at + n * width]);
                at += n * width;
            }
            Ok(out)
        }
        let (o, a, len) = (s.obs_dim, s.act_dim, &s.len);
        let bonus = if s.bonus.is_empty() { vec![] } else { expand("bonus", s.bonus, len, cap, 1, stored)? };
        Ok(ReplayBuffer {
            runs,
            capacity: cap,
            obs_dim: o,
            act_dim: a,
            obs: expand("obs", s.obs, len, cap, o, stored)?,
            act: expand("act", s.act, len, cap, a, stored)?,
            reward: expand("reward", s.reward, len, cap, 1, stored)?,
            true_reward: expand("true_reward", s.true_reward, len, cap, 1, stored)?,
            next_obs: expand("next_obs", s.next_obs, len, cap, o, stored)?,
            not_done: expand("not_done", s.not_done, len, cap, 1, stored)?,
            episode: expand("episode", s.episode, len, cap, 1, stored)?,
            bonus,
            len: s.len,
            head: s.head,
        })
    }
}

impl<'de> serde::Deserialize<'de> for ReplayBuffer {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        ReplayBuffer::try_from(<StoredReplay as serde::Deserialize>::deserialize(d)?).map_err(serde::de::Error::custom)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::replay::filled;

    #[test]
    fn a_buffer_saved_and_read_back_is_the_same_and_saves_only_its_stored_transitions() {
        // run 0 wrapped its ring (8 pushes into 5 slots), run 1 holds 3 of 5, run 2 none; with RUNE's bonus
        let mut b = ReplayBuffer::new(3, 5, 2, 1);
        b.enable_bonus();
        for (r, n) in [(0, 8), (1, 3)] {
            for t in 0..n {
                let v = (r * 100 + t) as f32;
                b.push(r, &[v, -v], &[v], v, 2.0 * v, &[v + 1.0, 0.5], t == 2, t as u64);
                b.set_last_bonus(r, v / 10.0);
            }
        }
        let bytes = postcard::to_stdvec(&b).unwrap();
        let back: ReplayBuffer = postcard::from_bytes(&bytes).unwrap();
        assert_eq!(format!("{back:?}"), format!("{b:?}"), "every array, counter and unused slot as before");

        // 8 stored transitions: one more pushed to run 2 adds one transition's values, not a capacity's
        let mut more = b.clone();
        more.push(2, &[1.0, 1.0], &[1.0], 1.0, 1.0, &[1.0, 1.0], false, 0);
        let grown = postcard::to_stdvec(&more).unwrap().len() - bytes.len();
        assert!(grown < 40, "{grown} more bytes for one transition of 2 + 1 + 2 floats and 5 scalars");
        let big = ReplayBuffer::new(3, 1_000_000, 2, 1);
        assert!(postcard::to_stdvec(&big).unwrap().len() < 100, "an empty buffer of 3M slots saves its counters alone");
    }

    #[test]
    fn a_damaged_buffer_is_refused_with_what_does_not_fit() {
        let b = filled(2, 4, 3);
        let mut bytes = postcard::to_stdvec(&b).unwrap();
        bytes.truncate(bytes.len() - 3);
        assert!(postcard::from_bytes::<ReplayBuffer>(&bytes).is_err());
        let stored = StoredReplay {
            runs: 1,
            capacity: 4,
            obs_dim: 2,
            act_dim: 1,
            obs: vec![0.0; 4],
            act: vec![0.0; 3],
            reward: vec![0.0; 3],
            true_reward: vec![0.0; 3],
            next_obs: vec![0.0; 6],
            not_done: vec![0.0; 3],
            episode: vec![0; 3],
            bonus: vec![],
            len: vec![3],
            head: vec![3],
        };
        assert_eq!(ReplayBuffer::try_from(stored).unwrap_err(), "replay buffer `obs` has 4 values, its 3 transitions need 6");
    }
}
