//! `cleangate demo` end to end (service in-process, controller as a child process) and
//! `cleangate schema --json`.

#[path = "ipc_common/mod.rs"]
mod common;

use std::process::Command;

use common::*;

/// Runs `cleangate demo` on the CPU with `args` (6 chunks, back to back, quiet) and returns its stdout and metrics
/// JSON, after checking it exited 0.
fn run_demo(tag: &str, args: &[&str]) -> (String, serde_json::Value) {
    let metrics = std::env::temp_dir().join(format!("cleangate-demo-{tag}-{}.json", std::process::id()));
    let out = Command::new(BIN)
        .args(["demo", "--chunks", "6", "--pace", "asap", "--status-interval-s", "0", "--device", "cpu"])
        .args(args)
        .arg("--metrics-out")
        .arg(&metrics)
        .env("IOX2_LOG_LEVEL", "Error")
        .output()
        .expect("run demo");
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(out.status.success(), "demo failed: {stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    let json = serde_json::from_str(&std::fs::read_to_string(&metrics).expect("metrics")).expect("json");
    let _ = std::fs::remove_file(&metrics);
    (stdout, json)
}

#[test]
fn demo_runs_the_chunks_prints_the_table_and_exits_zero() {
    watchdog(900);
    let (stdout, json) = run_demo("test", &["--episodes", "2"]);
    for row in ["round_trip", "queue", "serve", "vision", "llm", "head", "p50", "p95", "p99"] {
        assert!(stdout.contains(row), "no `{row}` in:\n{stdout}");
    }
    assert_eq!(json["chunks"], 6);
    assert_eq!(json["serve_us"]["count"], 6);
    assert_eq!(json["provenance"], "none");
}

#[test]
fn demo_serves_frames_of_another_size_through_the_vla_cache_gate() {
    // A robot whose cameras are not 224 × 224 (LIBERO renders 256): the service resizes the views, and the
    // VLA-Cache gate's pixel term compares the resized, cropped views; every chunk is served, none rejected.
    watchdog(900);
    let (stdout, json) = run_demo("256", &["--episodes", "1", "--preset", "vc+refresh", "--frame-size", "256"]);
    assert!(stdout.contains("kept 26/256"), "no kept count in:\n{stdout}");
    assert_eq!(json["chunks"], 6);
    assert_eq!(json["serve_us"]["count"], 6);
    assert_eq!(json["mechanism"], "reuse");
}

#[test]
fn schema_json_describes_the_wire_types() {
    let out = Command::new(BIN).args(["schema", "--json"]).output().expect("schema");
    assert!(out.status.success());
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    assert_eq!(json["types"]["CleangateRequestHeader"]["size"], 768);
    assert_eq!(json["types"]["CleangateResponse"]["size"], 2312);
    assert_eq!(json["schema_version"], cleangate_schema::SCHEMA_VERSION);
}
