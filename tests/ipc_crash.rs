//! A controller process killed with SIGKILL in the middle of its requests: the other controllers keep
//! being served, and the service reclaims the dead one's session and client slot (dead-node cleanup).

#[path = "ipc_common/mod.rs"]
mod common;

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use cleangate_schema::HealthState;
use common::*;

fn spawn_controller(service: &str) -> std::process::Child {
    Command::new(BIN)
        .args(["controller", "--service", service, "--chunks", "100000", "--pace", "asap", "--timeout-ms", "60000"])
        .env("IOX2_LOG_LEVEL", "Error")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn controller")
}

#[test]
fn sigkilled_controller_is_reclaimed_while_others_keep_being_served() {
    watchdog(900);
    let service = unique_service("crash");
    let _server = ServerProc::start(&service, &[]);
    let mut me = connect(&service);
    wait_for(&mut me, HealthState::Ready);
    let mut victim = spawn_controller(&service);
    let mut survivor = spawn_controller(&service);

    // Both controllers and this test hold a session.
    infer_ok(&mut me, 7, true, 0);
    let start = Instant::now();
    while me.health().expect("health").sessions < 3 {
        assert!(start.elapsed() < Duration::from_secs(120), "controllers never started serving");
        std::thread::sleep(Duration::from_millis(20));
    }
    let before = me.health().expect("health");
    assert_eq!(before.clients, 3, "{before:?}"); // two controllers and this test's client
                                                 // The victim runs back to back, so it is waiting on a request when it dies.
    victim.kill().expect("SIGKILL");
    victim.wait().expect("reap");

    // Serving goes on for us and for the survivor.
    for t in 1..4 {
        let chunk = infer_ok(&mut me, 7, false, t);
        assert_eq!(chunk.response.chunk_index as u64, t);
    }
    assert!(survivor.try_wait().expect("survivor").is_none(), "the survivor died too");

    // The dead controller's session and client slot are reclaimed.
    let start = Instant::now();
    loop {
        let h = me.health().expect("health");
        if h.sessions == 2 && h.clients == before.clients - 1 {
            break;
        }
        assert!(start.elapsed() < Duration::from_secs(120), "never reclaimed: {h:?}");
        std::thread::sleep(Duration::from_millis(50));
    }
    survivor.kill().expect("kill survivor");
    survivor.wait().expect("reap survivor");
}
