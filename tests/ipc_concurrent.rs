//! Four controllers at once, each in its own session: every chunk is served, each session counts its
//! own chunks, and one controller's reset or bad input leaves the others' sessions untouched.

#[path = "ipc_common/mod.rs"]
mod common;

use std::sync::{Arc, Barrier};

use cleangate_schema::{HealthState, RequestHeader, Status};
use common::*;

#[test]
fn four_concurrent_controllers_keep_their_own_sessions() {
    watchdog(900);
    let service = unique_service("four");
    let _server = ServerProc::start(&service, &[]);
    let mut probe = connect(&service);
    wait_for(&mut probe, HealthState::Ready);

    let barrier = Arc::new(Barrier::new(4));
    let handles: Vec<_> = (0..4u64)
        .map(|id| {
            let (service, barrier) = (service.clone(), barrier.clone());
            std::thread::spawn(move || {
                let mut c = connect(&service);
                barrier.wait();
                let episode = 100 + id;
                let mut indices = Vec::new();
                for t in 0..6u64 {
                    if id == 1 && t == 3 {
                        // Controller 1 sends garbage, then resets its episode.
                        let bad = RequestHeader { magic: 1, ..RequestHeader::default() };
                        let r = c.send_raw(&bad, &[]).expect("bad request answered");
                        assert_eq!(r.status(), Some(Status::BadMagic));
                    }
                    let reset = t == 0 || (id == 1 && t == 3);
                    let chunk = infer_ok(&mut c, episode, reset, t);
                    assert_eq!(chunk.response.episode_id, episode);
                    assert_eq!(chunk.actions().len(), 8 * 7);
                    indices.push(chunk.response.chunk_index);
                }
                (id, indices)
            })
        })
        .collect();
    for h in handles {
        let (id, indices) = h.join().expect("controller thread");
        let expected: Vec<u32> = if id == 1 { vec![0, 1, 2, 0, 1, 2] } else { vec![0, 1, 2, 3, 4, 5] };
        assert_eq!(indices, expected, "controller {id}");
    }
    // The four sessions are gone once their clients disconnected (the probe never inferred).
    let start = std::time::Instant::now();
    while probe.health().expect("health").sessions != 0 {
        assert!(start.elapsed() < std::time::Duration::from_secs(60), "sessions never reclaimed");
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
}
