"""Shared fixtures: unique service names, the cleangate binary, subprocess servers that are always stopped."""

import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[3]
HERE = Path(__file__).resolve().parent


def cleangate_bin() -> Path:
    """`CLEANGATE_BIN`, default target/release/cleangate under the repo root."""
    p = Path(os.environ.get("CLEANGATE_BIN", REPO / "target" / "release" / "cleangate"))
    return p if p.is_absolute() else REPO / p


@pytest.fixture
def unique_service():
    return f"cleangate-test/py-{os.getpid()}-{uuid.uuid4().hex[:10]}/v1"


@pytest.fixture
def binary():
    p = cleangate_bin()
    if not p.exists():
        pytest.fail(f"cleangate binary not found at {p}: build it (cargo build --release) or set CLEANGATE_BIN")
    return p


def stop(proc: subprocess.Popen, sig=signal.SIGINT, timeout=15.0):
    """Stops a server subprocess with `sig`; SIGKILL after `timeout`. Returns its exit code."""
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)
    return proc.returncode


@pytest.fixture
def fake_server(unique_service):
    """Starts tests/fake_server.py on a unique service; yields (service, start(mode))."""
    procs = []

    def start(mode="ok"):
        p = subprocess.Popen(
            [sys.executable, str(HERE / "fake_server.py"), unique_service, "--mode", mode],
            stdout=subprocess.PIPE, text=True,
        )
        procs.append(p)
        deadline = time.monotonic() + 20
        line = p.stdout.readline()
        assert line.strip() == "ready" and time.monotonic() < deadline, f"fake server did not start: {line!r}"
        return p

    yield unique_service, start
    for p in procs:
        stop(p, signal.SIGTERM)
