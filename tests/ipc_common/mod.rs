//! Shared helpers of the multi-process IPC tests: a unique service name per test, a `cleangate serve`
//! child process that is stopped (SIGINT, then SIGKILL) in `Drop`, a watchdog that fails the test
//! binary instead of hanging, and frame builders.
#![allow(dead_code)]

use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

use cleangate_client::{Client, ClientError, ClientOptions, Frame, Health, WaitMode};
use cleangate_schema::{HealthState, ViewShape};

pub const BIN: &str = env!("CARGO_BIN_EXE_cleangate");

/// `cleangate/test-<tag>-<pid>-<n>/v1`: unique across tests and concurrent test binaries.
pub fn unique_service(tag: &str) -> String {
    static N: AtomicU32 = AtomicU32::new(0);
    let n = N.fetch_add(1, Ordering::Relaxed);
    format!("cleangate/test-{tag}-{}-{n}/v{}", std::process::id(), cleangate_schema::SCHEMA_VERSION)
}

/// Fails the whole test binary (exit 101) if it is still running after `secs`: a safety net against
/// deadlocks, not a speed assertion.
pub fn watchdog(secs: u64) {
    std::thread::spawn(move || {
        std::thread::sleep(Duration::from_secs(secs));
        eprintln!("watchdog: test still running after {secs} s; aborting");
        std::process::exit(101);
    });
}

pub struct ServerProc {
    pub child: Option<Child>,
    pub service: String,
}

impl ServerProc {
    pub fn start(service: &str, extra: &[&str]) -> ServerProc {
        let child = Command::new(BIN)
            .args(["serve", "--service-name", service, "--status-interval-s", "0", "--device", "cpu"])
            .args(extra)
            .env("IOX2_LOG_LEVEL", "Error")
            .stdout(Stdio::null())
            .stderr(if std::env::var_os("CLEANGATE_TEST_VERBOSE").is_some() { Stdio::inherit() } else { Stdio::null() })
            .spawn()
            .expect("spawn cleangate serve");
        ServerProc { child: Some(child), service: service.to_string() }
    }

    pub fn pid(&self) -> i32 {
        self.child.as_ref().map(|c| c.id() as i32).unwrap_or(0)
    }

    pub fn signal(&self, sig: i32) {
        if self.pid() > 0 {
            // SAFETY: plain kill(2) on our own child's pid.
            unsafe { libc::kill(self.pid(), sig) };
        }
    }

    /// SIGINT, then wait for the exit; returns its exit code.
    pub fn stop(&mut self) -> Option<i32> {
        self.signal(libc::SIGINT);
        let mut child = self.child.take()?;
        let start = Instant::now();
        while start.elapsed() < Duration::from_secs(30) {
            if let Ok(Some(st)) = child.try_wait() {
                return st.code();
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = child.kill();
        let _ = child.wait();
        None
    }

    /// SIGKILL: the server dies holding whatever it holds.
    pub fn kill9(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

impl Drop for ServerProc {
    fn drop(&mut self) {
        self.stop();
    }
}

pub fn options(timeout_ms: u64) -> ClientOptions {
    ClientOptions {
        timeout: Duration::from_millis(timeout_ms),
        connect_timeout: Duration::from_secs(60),
        wait: WaitMode::Event,
        ..ClientOptions::default()
    }
}

pub fn connect(service: &str) -> Client {
    Client::connect(service, options(60_000)).expect("connect")
}

/// Polls health until `state` (or panics after a generous 120 s: the model loads in well under that).
pub fn wait_for(client: &mut Client, state: HealthState) -> Health {
    let start = Instant::now();
    loop {
        let h = client.health().expect("health");
        if h.state == state {
            return h;
        }
        assert!(start.elapsed() < Duration::from_secs(120), "never reached {state:?}, last {:?}", h.state);
        std::thread::sleep(Duration::from_millis(20));
    }
}

pub const VIEWS: [ViewShape; 2] = [ViewShape::rgb(224, 224), ViewShape::rgb(224, 224)];

/// A valid two-view frame whose pixels depend on `t`.
pub fn good_frame(client: &Client, episode: u64, reset: bool, t: u64) -> Frame {
    let mut f = client.frame(&VIEWS).expect("frame");
    for v in 0..2 {
        f.fill_view(v, |y, x| [(x as u64 + t) as u8, (y as u64 * 2 + v as u64) as u8, (t * 7) as u8]).expect("fill");
    }
    f.proprio(&[0.1; 8]).expect("proprio").instruction("pick up the red cube").expect("instruction");
    f.episode(episode, reset);
    f
}

pub fn infer_ok(client: &mut Client, episode: u64, reset: bool, t: u64) -> cleangate_client::ActionChunk {
    let f = good_frame(client, episode, reset, t);
    client.infer(f).expect("infer")
}

pub fn rejected_status(e: &ClientError) -> Option<cleangate_schema::Status> {
    e.status()
}
