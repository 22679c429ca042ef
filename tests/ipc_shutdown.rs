//! Ctrl-C (SIGINT) on `cleangate serve`: queued requests are answered `ShuttingDown` (or served if
//! already in progress), the process exits 0, writes its metrics, and leaves no shared memory behind.

#[path = "ipc_common/mod.rs"]
mod common;

use std::collections::BTreeSet;
use std::sync::{Arc, Barrier};
use std::time::Duration;

use cleangate_client::ClientError;
use cleangate_schema::{HealthState, Status};
use common::*;

fn shm_files() -> BTreeSet<String> {
    std::fs::read_dir("/dev/shm")
        .map(|d| {
            d.filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.starts_with("iox2_"))
                .collect()
        })
        .unwrap_or_default()
}

#[test]
fn sigint_answers_queued_requests_flushes_metrics_and_removes_shared_memory() {
    watchdog(900);
    let before = shm_files();
    let service = unique_service("shutdown");
    let metrics = std::env::temp_dir().join(format!("cleangate-shutdown-{}.json", std::process::id()));
    let mut server = ServerProc::start(&service, &["--metrics-out", metrics.to_str().expect("utf-8 path")]);
    let mut probe = connect(&service);
    wait_for(&mut probe, HealthState::Ready);
    infer_ok(&mut probe, 1, true, 0);
    drop(probe);

    let barrier = Arc::new(Barrier::new(5));
    let handles: Vec<_> = (0..4)
        .map(|i| {
            let (service, barrier) = (service.clone(), barrier.clone());
            std::thread::spawn(move || {
                let mut c = cleangate_client::Client::connect(&service, options(5_000)).expect("connect");
                let f = good_frame(&c, 1, true, i);
                barrier.wait();
                match c.infer(f) {
                    Ok(_) => "ok",
                    Err(ClientError::Rejected { status: Status::ShuttingDown, .. }) => "shutting_down",
                    Err(ClientError::ServiceGone { .. }) => "gone",
                    Err(e) => panic!("unexpected {e}"),
                }
            })
        })
        .collect();
    barrier.wait();
    std::thread::sleep(Duration::from_millis(30));
    assert_eq!(server.stop(), Some(0), "serve must exit 0 on SIGINT");
    let outcomes: Vec<&str> = handles.into_iter().map(|h| h.join().expect("thread")).collect();
    assert!(outcomes.contains(&"shutting_down"), "{outcomes:?}");

    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&metrics).expect("metrics file")).expect("json");
    assert!(json["chunks"].as_u64().unwrap_or(0) >= 1, "{json}");
    assert!(json["errors"]["shutting_down"].as_u64().unwrap_or(0) >= 1, "{json}");
    assert_eq!(json["mechanism"], "dense");
    let _ = std::fs::remove_file(&metrics);

    // Everything this test created is gone (the clients dropped with their threads).
    let leftover: Vec<String> = shm_files().difference(&before).cloned().collect();
    assert!(leftover.is_empty(), "shared memory left behind: {leftover:?}");
}
