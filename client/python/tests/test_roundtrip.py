"""Python client <-> `cleangate serve --model synthetic:oft-tiny` (the Rust server) end to end: ready via
health(), frames in, (8, 7) chunks out with status Ok, a rejected request raises its typed exception and
the server keeps serving, then SIGINT stops the server with exit code 0."""

import signal
import subprocess
import time

import numpy as np
import pytest

import cleangate
from cleangate.schema import Field, Status

from conftest import stop


@pytest.fixture
def server(binary, unique_service, tmp_path):
    log = open(tmp_path / "serve.log", "w")
    proc = subprocess.Popen(
        [str(binary), "serve", "--model", "synthetic:oft-tiny", "--service-name", unique_service,
         "--status-interval-s", "0"],
        stdout=log, stderr=subprocess.STDOUT,
    )
    try:
        yield unique_service, proc, tmp_path / "serve.log"
    finally:
        stop(proc)
        log.close()


def wait_ready(service, proc, log_path, timeout_s=300.0):
    """Connects and polls health() until ready (the model loads in the background)."""
    deadline = time.monotonic() + timeout_s
    client = None
    while time.monotonic() < deadline:
        assert proc.poll() is None, f"server exited {proc.returncode}:\n{log_path.read_text()[-3000:]}"
        try:
            if client is None:
                client = cleangate.Client(service, timeout_ms=5000, connect_timeout_ms=1000)
            h = client.health()
            assert h.state != "failed", h.detail
            if h.ready:
                return client, h
        except (cleangate.ServiceUnavailable, cleangate.TimeoutError):
            pass
        time.sleep(0.1)
    pytest.fail(f"server not ready after {timeout_s} s:\n{log_path.read_text()[-3000:]}")


def frames(step, size=224):
    """Two views that change from step to step like a moving arm."""
    yy, xx = np.mgrid[0:size, 0:size]
    primary = np.stack([(xx + 3 * step) % 256, yy % 256, np.full_like(xx, 80)], -1).astype(np.uint8)
    wrist = np.stack([yy % 256, (xx * 2 + step) % 256, np.full_like(xx, 160)], -1).astype(np.uint8)
    return [primary, wrist]


def test_round_trip_typed_rejection_and_clean_shutdown(server):
    service, proc, log_path = server
    client, health = wait_ready(service, proc, log_path)
    with client:
        assert health.ready and health.state == "ready", health
        proprio = np.linspace(-0.5, 0.5, 8).astype(np.float32)
        chunks = []
        for step in range(4):
            r = client.infer(frames(step), proprio, "pick up the black bowl and place it on the plate",
                             episode=7, reset=step == 0, actuation_ms=400)
            assert r.status == Status.OK
            assert r.actions.shape == (8, 7) and r.actions.dtype == np.float32
            assert np.isfinite(r.actions).all()
            assert r.episode_id == 7 and r.chunk_index == step
            assert r.timings.round_trip_us > 0
            chunks.append(r.actions)
        assert not np.array_equal(chunks[0], chunks[1]), "different frames gave the same chunk"

        # Rejected: a non-finite proprio value names the proprio field.
        bad = proprio.copy()
        bad[3] = np.nan
        with pytest.raises(cleangate.BadProprio) as e:
            client.infer(frames(0), bad, "x", episode=7)
        assert e.value.status == Status.BAD_PROPRIO and e.value.field == Field.PROPRIO
        assert isinstance(e.value, cleangate.StatusError) and isinstance(e.value, cleangate.CleangateError)

        # Rejected: 4 channels per pixel is not an RGB view.
        with pytest.raises(cleangate.BadViewShape) as e:
            client.infer([np.zeros((224, 224, 4), np.uint8), frames(0)[1]], proprio, "x", episode=7)
        assert e.value.field == Field.VIEWS

        # ... and the server keeps serving.
        r = client.infer(frames(5), proprio, "pick up the black bowl", episode=7)
        assert r.status == Status.OK and r.actions.shape == (8, 7)

    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=60) == 0, log_path.read_text()[-3000:]
