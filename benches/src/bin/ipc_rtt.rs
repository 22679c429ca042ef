//! IPC round trip of one OFT request (2 × 224 × 224 × 3 frame + the 768 B header) and its action
//! response (2312 B), model excluded: iceoryx2 with the cleangate schema types and the real client
//! library, against the same bytes over a Unix domain socket, in event and spin modes, in one run.
//!
//! Round trip = the controller copies its camera frame in (into the loaned shm sample / `write` into the
//! socket) → the response is in its hands. Servers run in a child process (this binary, `--role`) and
//! validate each header (as the service does) before answering. Clock: `Instant` in the client.
//!
//! Run: `cargo run --release -p cleangate-benches --bin ipc_rtt -- [--iters 20000] [--warmup 2000]`

use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use clap::Parser;
use cleangate_client::{Client, ClientOptions, WaitMode};
use cleangate_schema::{
    qos, request_wake_name, response_wake_name, validate, RequestHeader, RequestKind, Response, Status, ViewShape,
    RESPONSE_MAGIC,
};
use hdrhistogram::Histogram;
use iceoryx2::prelude::*;

const VIEW: usize = 224 * 224 * 3;
const PAYLOAD: usize = 2 * VIEW;
const HEADER: usize = std::mem::size_of::<RequestHeader>();
const RESPONSE: usize = std::mem::size_of::<Response>();

#[derive(Parser)]
struct Args {
    #[arg(long, default_value_t = 20_000)]
    iters: usize,
    #[arg(long, default_value_t = 2_000)]
    warmup: usize,
    /// Internal: run as a server (`iox` or `uds`) for the parent.
    #[arg(long, hide = true)]
    role: Option<String>,
    #[arg(long, hide = true, default_value = "event")]
    wait: String,
    #[arg(long, hide = true, default_value = "")]
    name: String,
}

fn main() -> anyhow::Result<()> {
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
    let args = Args::parse();
    let spin = args.wait == "spin";
    match args.role.as_deref() {
        Some("iox") => return iox_server(&args.name, spin),
        Some("uds") => return uds_server(&args.name, spin),
        Some(o) => bail!("unknown role {o}"),
        None => {}
    }
    let frame: Vec<u8> = (0..PAYLOAD).map(|i| (i * 31 % 251) as u8).collect();
    let mut rows = Vec::new();
    for mode in ["spin", "event"] {
        let iox = run_iox(&args, mode, &frame)?;
        let uds = run_uds(&args, mode, &frame)?;
        rows.push((mode, iox, uds));
    }
    println!(
        "IPC round trip, {} B request ({} B header + {} B views) -> {} B response, n = {}",
        HEADER + PAYLOAD,
        HEADER,
        PAYLOAD,
        RESPONSE,
        args.iters
    );
    println!("host: {} cores; client and server in separate processes, no pinning", num_cpus());
    println!("{:<6} {:<9} {:>8} {:>8} {:>8} {:>8}", "mode", "transport", "p50 us", "p99 us", "p99.9", "max");
    for (mode, iox, uds) in &rows {
        for (name, h) in [("iceoryx2", iox), ("uds", uds)] {
            println!(
                "{:<6} {:<9} {:>8.1} {:>8.1} {:>8.1} {:>8.1}",
                mode,
                name,
                q(h, 0.5),
                q(h, 0.99),
                q(h, 0.999),
                h.max() as f64 / 1e3
            );
        }
        println!(
            "{:<6} uds/iceoryx2 ratio: p50 {:.2}x  p99 {:.2}x",
            mode,
            q(uds, 0.5) / q(iox, 0.5),
            q(uds, 0.99) / q(iox, 0.99)
        );
    }
    Ok(())
}

fn num_cpus() -> usize {
    std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
}

fn q(h: &Histogram<u64>, quantile: f64) -> f64 {
    h.value_at_quantile(quantile) as f64 / 1e3
}

fn hist() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 60_000_000_000, 3).expect("constant bounds")
}

struct ChildGuard(Child);
impl ChildGuard {
    /// Waits up to 10 s for the server to exit by itself (clean iceoryx2 teardown).
    fn finish(mut self) {
        let start = Instant::now();
        while start.elapsed() < Duration::from_secs(10) {
            if let Ok(Some(_)) = self.0.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}
impl Drop for ChildGuard {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn spawn_server(role: &str, mode: &str, name: &str) -> anyhow::Result<ChildGuard> {
    let exe = std::env::current_exe()?;
    let child = Command::new(exe)
        .args(["--role", role, "--wait", mode, "--name", name])
        .env("IOX2_LOG_LEVEL", "Error")
        .spawn()?;
    Ok(ChildGuard(child))
}

fn header(seq: u64) -> RequestHeader {
    let mut h = RequestHeader { kind: RequestKind::Infer as u32, sequence: seq, ..RequestHeader::default() };
    h.set_views(&[ViewShape::rgb(224, 224), ViewShape::rgb(224, 224)]);
    h.set_proprio(&[0.0; 8]);
    h.set_instruction("put the bowl on the plate");
    h
}

// ---------------------------------------------------------------- iceoryx2

fn run_iox(args: &Args, mode: &str, frame: &[u8]) -> anyhow::Result<Histogram<u64>> {
    let name = format!("cleangate/bench-{}-{mode}/v{}", std::process::id(), cleangate_schema::SCHEMA_VERSION);
    let server = spawn_server("iox", mode, &name)?;
    let wait = if mode == "spin" { WaitMode::Spin } else { WaitMode::Event };
    let opts = ClientOptions {
        timeout: Duration::from_secs(5),
        connect_timeout: Duration::from_secs(10),
        wait,
        max_payload_bytes: PAYLOAD,
    };
    let mut client = Client::connect(&name, opts).context("connect")?;
    let shapes = [ViewShape::rgb(224, 224), ViewShape::rgb(224, 224)];
    let mut h = hist();
    for i in 0..args.warmup + args.iters {
        let t0 = Instant::now();
        let mut f = client.frame(&shapes)?;
        f.write_view(0, &frame[..VIEW])?.write_view(1, &frame[VIEW..])?;
        f.proprio(&[0.0; 8])?.instruction("put the bowl on the plate")?;
        let chunk = client.infer(f)?;
        let dt = t0.elapsed();
        if chunk.chunk_len() != 8 {
            bail!("bad response");
        }
        if i >= args.warmup {
            h.saturating_record(dt.as_nanos() as u64);
        }
    }
    // Quit message: a Health request with episode u64::MAX; the server answers and exits cleanly.
    let quit = RequestHeader { kind: RequestKind::Health as u32, episode_id: QUIT, ..RequestHeader::default() };
    let _ = client.send_raw(&quit, &[]);
    drop(client);
    server.finish();
    Ok(h)
}

const QUIT: u64 = u64::MAX;

/// The model-free server: receive, validate, answer 8×7 actions, wake event-mode clients.
fn iox_server(name: &str, spin: bool) -> anyhow::Result<()> {
    let node = NodeBuilder::new().signal_handling_mode(SignalHandlingMode::Disabled).create::<ipc::Service>()?;
    let sname: ServiceName = name.try_into()?;
    let service = node
        .service_builder(&sname)
        .request_response::<[u8], Response>()
        .request_user_header::<RequestHeader>()
        .max_clients(qos::MAX_CLIENTS)
        .max_servers(qos::MAX_SERVERS)
        .max_nodes(qos::MAX_NODES)
        .max_active_requests_per_client(qos::MAX_ACTIVE_REQUESTS_PER_CLIENT)
        .max_response_buffer_size(qos::MAX_RESPONSE_BUFFER)
        .open_or_create()?;
    let server = service.server_builder().max_loaned_responses_per_request(1).create()?;
    let event = |n: String| -> anyhow::Result<_> {
        let n: ServiceName = n.as_str().try_into()?;
        Ok(node
            .service_builder(&n)
            .event()
            .max_listeners(qos::MAX_LISTENERS)
            .max_notifiers(qos::MAX_NOTIFIERS)
            .max_nodes(qos::MAX_EVENT_NODES)
            .open_or_create()?)
    };
    let notifier = event(response_wake_name(name))?.notifier_builder().create()?;
    let listener = if spin { None } else { Some(event(request_wake_name(name))?.listener_builder().create()?) };
    let waitset = WaitSetBuilder::new().signal_handling_mode(SignalHandlingMode::Disabled).create::<ipc::Service>()?;
    let _guard = match &listener {
        Some(l) => Some(waitset.attach_notification(l)?),
        None => None,
    };
    loop {
        let mut any = false;
        while let Some(active) = server.receive()? {
            any = true;
            let hdr = active.user_header();
            let status = match validate(hdr, active.payload().len()) {
                Ok(_) => Status::Ok,
                Err(e) => e.status(),
            };
            let mut r = Response {
                status: status as u32,
                sequence: hdr.sequence,
                chunk_len: 8,
                action_dim: 7,
                ..Response::default()
            };
            r.actions[..56].iter_mut().enumerate().for_each(|(i, a)| *a = i as f32);
            active.loan_uninit()?.write_payload(r).send()?;
            let _ = notifier.notify();
            if hdr.kind == RequestKind::Health as u32 && hdr.episode_id == QUIT {
                return Ok(());
            }
        }
        if any {
            continue;
        }
        match &listener {
            Some(l) => {
                waitset.wait_and_process_once_with_timeout(
                    |_| {
                        let _ = l.try_wait(|_| {});
                        CallbackProgression::Continue
                    },
                    Duration::from_millis(100),
                )?;
            }
            None => std::hint::spin_loop(),
        }
    }
}

// ---------------------------------------------------------------- Unix domain socket

fn run_uds(args: &Args, mode: &str, frame: &[u8]) -> anyhow::Result<Histogram<u64>> {
    let path = std::env::temp_dir().join(format!("cleangate-bench-{}-{mode}.sock", std::process::id()));
    let _ = std::fs::remove_file(&path);
    let p = path.to_string_lossy().into_owned();
    let server = spawn_server("uds", mode, &p)?;
    let start = Instant::now();
    let mut stream = loop {
        match UnixStream::connect(&path) {
            Ok(s) => break s,
            Err(_) if start.elapsed() < Duration::from_secs(10) => std::thread::sleep(Duration::from_millis(5)),
            Err(e) => return Err(e).context("connect uds"),
        }
    };
    let spin = mode == "spin";
    stream.set_nonblocking(spin)?;
    let mut request = vec![0u8; HEADER + PAYLOAD];
    let mut response = vec![0u8; RESPONSE];
    let mut h = hist();
    for i in 0..args.warmup + args.iters {
        let t0 = Instant::now();
        let hdr = header(i as u64);
        // SAFETY: RequestHeader is repr(C) plain data without padding (asserted in the schema crate).
        let bytes = unsafe { std::slice::from_raw_parts(&hdr as *const RequestHeader as *const u8, HEADER) };
        request[..HEADER].copy_from_slice(bytes);
        request[HEADER..].copy_from_slice(frame);
        write_all(&mut stream, &request, spin)?;
        read_exact(&mut stream, &mut response, spin)?;
        let dt = t0.elapsed();
        // SAFETY: `response` holds RESPONSE bytes written by the server from a valid Response.
        let r: Response = unsafe { std::ptr::read_unaligned(response.as_ptr() as *const Response) };
        if r.sequence != i as u64 || r.magic != RESPONSE_MAGIC {
            bail!("bad uds response");
        }
        if i >= args.warmup {
            h.saturating_record(dt.as_nanos() as u64);
        }
    }
    drop(stream);
    server.finish();
    let _ = std::fs::remove_file(&path);
    Ok(h)
}

fn uds_server(path: &str, spin: bool) -> anyhow::Result<()> {
    let listener = UnixListener::bind(path)?;
    let (mut stream, _) = listener.accept()?;
    stream.set_nonblocking(spin)?;
    let mut request = vec![0u8; HEADER + PAYLOAD];
    loop {
        if read_exact(&mut stream, &mut request, spin).is_err() {
            return Ok(()); // client gone
        }
        // SAFETY: the buffer holds HEADER bytes of a RequestHeader (plain data, any bit pattern valid).
        let hdr: RequestHeader = unsafe { std::ptr::read_unaligned(request.as_ptr() as *const RequestHeader) };
        let status = match validate(&hdr, PAYLOAD) {
            Ok(_) => Status::Ok,
            Err(e) => e.status(),
        };
        let mut r = Response {
            status: status as u32,
            sequence: hdr.sequence,
            chunk_len: 8,
            action_dim: 7,
            ..Response::default()
        };
        r.actions[..56].iter_mut().enumerate().for_each(|(i, a)| *a = i as f32);
        // SAFETY: Response is repr(C) plain data without padding.
        let bytes = unsafe { std::slice::from_raw_parts(&r as *const Response as *const u8, RESPONSE) };
        if write_all(&mut stream, bytes, spin).is_err() {
            return Ok(());
        }
    }
}

fn write_all(s: &mut UnixStream, mut buf: &[u8], spin: bool) -> std::io::Result<()> {
    while !buf.is_empty() {
        match s.write(buf) {
            Ok(0) => return Err(std::io::ErrorKind::WriteZero.into()),
            Ok(n) => buf = &buf[n..],
            Err(e) if spin && e.kind() == std::io::ErrorKind::WouldBlock => std::hint::spin_loop(),
            Err(e) => return Err(e),
        }
    }
    Ok(())
}

fn read_exact(s: &mut UnixStream, buf: &mut [u8], spin: bool) -> std::io::Result<()> {
    let mut off = 0;
    while off < buf.len() {
        match s.read(&mut buf[off..]) {
            Ok(0) => return Err(std::io::ErrorKind::UnexpectedEof.into()),
            Ok(n) => off += n,
            Err(e) if spin && e.kind() == std::io::ErrorKind::WouldBlock => std::hint::spin_loop(),
            Err(e) => return Err(e),
        }
    }
    Ok(())
}
