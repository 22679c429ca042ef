//! The service restarted while a client waits: the client gets a typed error (never a hang), then
//! reconnects to the new server and is served.

#[path = "ipc_common/mod.rs"]
mod common;

use std::time::Duration;

use cleangate_client::{Client, ClientError};
use cleangate_schema::HealthState;
use common::*;

#[test]
fn server_killed_mid_request_gives_a_typed_error_then_reconnect_works() {
    watchdog(900);
    let service = unique_service("restart");
    let mut server = ServerProc::start(&service, &[]);
    let mut c = Client::connect(&service, options(3_000)).expect("connect");
    wait_for(&mut c, HealthState::Ready);
    infer_ok(&mut c, 1, true, 0);

    // Kill the server while our request is in flight (the serve takes far longer than 5 ms).
    let f = good_frame(&c, 1, false, 1);
    let pid = server.pid();
    let killer = std::thread::spawn(move || {
        std::thread::sleep(Duration::from_millis(5));
        // SAFETY: kill(2) on the server child's pid.
        unsafe { libc::kill(pid, libc::SIGKILL) };
    });
    let result = c.infer(f);
    killer.join().expect("killer");
    server.kill9();
    match result {
        // The usual case: no answer, then dead-node cleanup shows no server.
        Err(ClientError::ServiceGone { .. }) => {}
        // The serve finished in the 5 ms before the kill: fine, the next request must fail instead.
        Ok(_) => match c.infer(good_frame(&c, 1, false, 2)) {
            Err(ClientError::ServiceGone { .. }) => {}
            other => panic!("expected ServiceGone after the kill, got {other:?}"),
        },
        Err(e) => panic!("expected ServiceGone, got {e}"),
    }

    // Restart on the same name: reconnect and continue.
    let _server = ServerProc::start(&service, &[]);
    let mut c = c.reconnect().expect("reconnect");
    wait_for(&mut c, HealthState::Ready);
    let chunk = infer_ok(&mut c, 1, true, 3);
    assert_eq!(chunk.response.chunk_index, 0, "a new server starts a new session");
}

#[test]
fn connect_without_a_server_times_out_with_not_found() {
    watchdog(300);
    let service = unique_service("absent");
    let opts = cleangate_client::ClientOptions { connect_timeout: Duration::from_millis(300), ..options(300) };
    match Client::connect(&service, opts) {
        Err(ClientError::NotFound { .. }) => {}
        Err(e) => panic!("expected NotFound, got {e}"),
        Ok(_) => panic!("connected to a service nobody serves"),
    }
}
