//! Health states end to end: a client can ask while the model loads (Loading, with progress), Infer
//! is answered `NotReady` meanwhile, then the service turns Ready and serves.

#[path = "ipc_common/mod.rs"]
mod common;

use cleangate_client::ClientError;
use cleangate_schema::{HealthState, Status};
use common::*;

#[test]
fn health_goes_loading_then_ready_and_infer_is_not_ready_meanwhile() {
    watchdog(600);
    let service = unique_service("health");
    let _server = ServerProc::start(&service, &["--load-delay-ms", "3000"]);
    let mut c = connect(&service);
    let h = c.health().expect("health while loading");
    assert_eq!(h.state, HealthState::Loading, "{h:?}");
    let f = good_frame(&c, 1, true, 0);
    match c.infer(f) {
        Err(ClientError::Rejected { status: Status::NotReady, detail, .. }) => {
            assert!(detail.contains("loading"), "{detail}")
        }
        other => panic!("expected NotReady, got {other:?}"),
    }
    let ready = wait_for(&mut c, HealthState::Ready);
    assert_eq!(ready.load_permille, 1000);
    let chunk = infer_ok(&mut c, 1, true, 0);
    assert_eq!(chunk.chunk_len(), 8);
    assert_eq!(c.health().expect("health").sessions, 1);
}

#[test]
fn health_is_answered_while_a_serve_runs() {
    watchdog(600);
    let service = unique_service("health-busy");
    let _server = ServerProc::start(&service, &[]);
    let mut c = connect(&service);
    wait_for(&mut c, HealthState::Ready);
    for _attempt in 0..10 {
        let done = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let (svc, d) = (service.clone(), done.clone());
        let t = std::thread::spawn(move || {
            let mut other = connect(&svc);
            infer_ok(&mut other, 1, true, 0);
            d.store(true, std::sync::atomic::Ordering::SeqCst);
        });
        // Ask until the other controller's serve is in flight; Health must come back before it ends.
        let mut answered_during_serve = false;
        while !done.load(std::sync::atomic::Ordering::SeqCst) {
            let h = c.health().expect("health during a serve");
            if h.pending >= 1 {
                answered_during_serve = true;
            }
        }
        t.join().expect("infer thread");
        if answered_during_serve {
            return;
        }
    }
    panic!("Health was never answered while a serve was running");
}
