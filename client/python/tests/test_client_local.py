"""Client behaviour that needs no Rust binary: a Python stand-in server (fake_server.py) answers, or not."""

import time

import numpy as np
import pytest

import cleangate
from cleangate import errors
from cleangate.schema import Field, Status

VIEWS = [np.zeros((224, 224, 3), np.uint8), np.full((224, 224, 3), 7, np.uint8)]


def test_no_server_raises_service_unavailable_within_connect_timeout(unique_service):
    t0 = time.monotonic()
    with pytest.raises(cleangate.ServiceUnavailable):
        cleangate.Client(unique_service, timeout_ms=300)
    assert time.monotonic() - t0 < 10  # bounded, not a hang (generous: not a speed assertion)


def test_round_trip_against_stand_in(fake_server):
    service, start = fake_server
    start("ok")
    with cleangate.Client(service, timeout_ms=3000) as c:
        assert c.health().ready
        r = c.infer(VIEWS, np.zeros(8), "pick up the bowl", episode=3, reset=True, actuation_ms=400)
        assert r.actions.shape == (8, 7) and r.actions.dtype == np.float32
        assert r.actions[1, 0] == 7.0
        assert r.status == Status.OK and r.episode_id == 3


def test_silent_server_raises_timeout(fake_server):
    service, start = fake_server
    start("silent")
    with cleangate.Client(service, timeout_ms=3000) as c:
        t0 = time.monotonic()
        with pytest.raises(cleangate.TimeoutError) as e:
            c.infer(VIEWS, np.zeros(8), "x", timeout_ms=200)
        assert isinstance(e.value, TimeoutError)  # also the builtin
        assert time.monotonic() - t0 < 10


def test_unencodable_inputs_raise_value_error(fake_server):
    service, start = fake_server
    start("ok")
    with cleangate.Client(service, timeout_ms=3000) as c:
        with pytest.raises(ValueError):
            c.infer([VIEWS[0]] * 5, np.zeros(8), "x")
        with pytest.raises(ValueError):
            c.infer([VIEWS[0].astype(np.float32)], np.zeros(8), "x")
        with pytest.raises(ValueError):
            c.infer(VIEWS, np.zeros(33), "x")
        with pytest.raises(ValueError):
            c.infer(VIEWS, np.zeros(8), "é" * 300)


def test_every_status_has_its_own_exception_class():
    classes = set()
    for s in Status:
        if s == Status.OK:
            continue
        e = errors.error_for(int(s), int(Field.VIEWS), "detail")
        assert isinstance(e, cleangate.StatusError) and isinstance(e, cleangate.CleangateError)
        assert e.status == s and e.field == Field.VIEWS
        assert type(e) is not cleangate.StatusError
        classes.add(type(e))
    assert len(classes) == len(Status) - 1
