//! Sessions: one per controller (keyed by its iceoryx2 client id), holding the episode it is in and the
//! per-episode serving state. A new episode id or the reset flag starts the session afresh; a client that
//! disconnects (or is reaped after a crash) loses its session. Issue 7 adds the active/shadow products here.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Instant;

use super::refresh::ShadowSlot;
use crate::skip::serve::SkipSession;

/// The key of a session: the client's system-wide unique id (`UniqueClientId::value()`).
pub type ClientKey = u128;

/// One controller's episode: its skipping state (the **active** products), its **shadow** slot (written
/// only by the refresh worker) and the refresh it is waiting for.
pub struct Session {
    pub episode_id: u64,
    /// Chunks served in this episode.
    pub chunks: u64,
    /// Version of the gate/KV products the next serve reads (0 = none yet; dense serves keep 0).
    pub version: u64,
    pub started: Instant,
    pub last_seen: Instant,
    pub skip: SkipSession,
    pub shadow: Arc<ShadowSlot>,
    /// The chunk whose refresh was queued last and has not been swapped in.
    pub pending_refresh: Option<u64>,
}

impl Session {
    fn new(episode_id: u64) -> Session {
        let now = Instant::now();
        Session {
            episode_id,
            chunks: 0,
            version: 0,
            started: now,
            last_seen: now,
            skip: SkipSession::default(),
            // A new slot per episode: a refresh still queued for the old episode writes into the old slot,
            // which nobody reads any more.
            shadow: Arc::new(ShadowSlot::default()),
            pending_refresh: None,
        }
    }
}

#[derive(Default)]
pub struct SessionTable {
    sessions: HashMap<ClientKey, Session>,
    /// Sessions started afresh (new episode or reset) and removed (client gone), for tests and logs.
    pub resets: u64,
    pub reclaimed: u64,
}

impl SessionTable {
    /// The session of `client` for `episode_id`; started afresh when new, on another episode, or on reset.
    pub fn enter(&mut self, client: ClientKey, episode_id: u64, reset: bool) -> &mut Session {
        let fresh = match self.sessions.get(&client) {
            Some(s) => reset || s.episode_id != episode_id,
            None => true,
        };
        if fresh {
            if self.sessions.contains_key(&client) {
                self.resets += 1;
            }
            self.sessions.insert(client, Session::new(episode_id));
        }
        let s = self.sessions.entry(client).or_insert_with(|| Session::new(episode_id));
        s.last_seen = Instant::now();
        s
    }

    /// Drops the sessions of clients not in `alive`; returns how many.
    pub fn retain_clients(&mut self, alive: &dyn Fn(ClientKey) -> bool) -> usize {
        let before = self.sessions.len();
        self.sessions.retain(|k, _| alive(*k));
        let n = before - self.sessions.len();
        self.reclaimed += n as u64;
        n
    }

    pub fn len(&self) -> usize {
        self.sessions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.sessions.is_empty()
    }

    pub fn get(&self, client: ClientKey) -> Option<&Session> {
        self.sessions.get(&client)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reset_and_new_episode_start_afresh_without_touching_others() {
        let mut t = SessionTable::default();
        t.enter(1, 10, true).chunks = 5;
        t.enter(2, 10, true).chunks = 7;
        assert_eq!(t.enter(1, 10, false).chunks, 5);
        assert_eq!(t.enter(1, 11, false).chunks, 0); // new episode
        t.enter(1, 11, false).chunks = 3;
        assert_eq!(t.enter(1, 11, true).chunks, 0); // reset
        assert_eq!(t.get(2).map(|s| s.chunks), Some(7));
        assert_eq!(t.retain_clients(&|k| k == 2), 1);
        assert_eq!(t.len(), 1);
    }
}
