"""The ctypes mirror of the wire types equals the Rust layout printed by `cleangate schema --json`:
every field's name, order, offset, size and type, every type's size and alignment, the type names
iceoryx2 compares, the constants and the code tables. Fails when the two sides diverge."""

import json
import subprocess

import pytest

from cleangate import schema


@pytest.fixture(scope="module")
def layout(request):
    from conftest import cleangate_bin

    binary = cleangate_bin()
    if not binary.exists():
        pytest.fail(f"cleangate binary not found at {binary}: build it or set CLEANGATE_BIN")
    out = subprocess.run([str(binary), "schema", "--json"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def test_every_rust_type_is_mirrored_with_the_same_fields(layout):
    rust_types = layout["types"]
    py_types = {t.type_name(): t for t in schema.WIRE_TYPES}
    assert set(rust_types) == set(py_types), "wire types differ between Rust and Python"
    for name, rust in rust_types.items():
        py = schema.layout_of(py_types[name])
        assert py["type_name"] == rust["type_name"] == name
        assert (py["size"], py["align"]) == (rust["size"], rust["align"]), f"{name}: size/align"
        rust_fields = [(f["name"], f["offset"], f["size"], f["type"]) for f in rust["fields"]]
        py_fields = [(f["name"], f["offset"], f["size"], f["type"]) for f in py["fields"]]
        assert py_fields == rust_fields, f"{name}: fields differ"


def test_constants_and_payload_type_match(layout):
    assert layout["schema_version"] == schema.SCHEMA_VERSION
    assert layout["request_magic"] == schema.REQUEST_MAGIC
    assert layout["response_magic"] == schema.RESPONSE_MAGIC
    assert layout["service_name_format"] == f"{schema.SERVICE_PREFIX}/<policy>/v{schema.SCHEMA_VERSION}"
    assert layout["request_payload"]["type_name"] == schema.REQUEST_PAYLOAD_TYPE_NAME
    assert layout["request_payload"]["variant"] == "dynamic"
    assert layout["request_wake_suffix"] == schema.REQUEST_WAKE_SUFFIX
    assert layout["response_wake_suffix"] == schema.RESPONSE_WAKE_SUFFIX
    lim = layout["limits"]
    assert lim["max_views"] == schema.MAX_VIEWS
    assert lim["max_view_dim"] == schema.MAX_VIEW_DIM
    assert lim["view_channels"] == schema.VIEW_CHANNELS
    assert lim["max_proprio"] == schema.MAX_PROPRIO
    assert lim["max_instruction_bytes"] == schema.MAX_INSTRUCTION_BYTES
    assert lim["max_chunk_len"] == schema.MAX_CHUNK_LEN
    assert lim["max_action_dim"] == schema.MAX_ACTION_DIM
    assert lim["max_action_values"] == schema.MAX_ACTION_VALUES
    assert lim["max_detail_bytes"] == schema.MAX_DETAIL_BYTES
    assert lim["max_active_requests_per_client"] == schema.Qos.MAX_ACTIVE_REQUESTS_PER_CLIENT
    assert lim["request_flag_reset"] == schema.REQUEST_FLAG_RESET


@pytest.mark.parametrize(
    "key,enum_cls",
    [
        ("status", schema.Status),
        ("field", schema.Field),
        ("health", schema.HealthState),
        ("kind", schema.RequestKind),
        ("mechanism", schema.Mechanism),
        ("provenance", schema.Provenance),
    ],
)
def test_code_tables_match(layout, key, enum_cls):
    py = {m.name.lower(): int(m) for m in enum_cls}
    assert layout[key] == py, f"{key} codes differ"


def test_layout_comparison_detects_a_divergence(layout):
    """The comparison itself bites: a header with two fields swapped does not pass."""
    import ctypes

    fields = list(schema.RequestHeader._fields_)
    fields[4], fields[5] = fields[5], fields[4]  # sequence <-> episode_id: same sizes, different order
    Swapped = type("Swapped", (ctypes.Structure,), {"_fields_": fields,
                                                    "type_name": staticmethod(lambda: "CleangateRequestHeader")})
    rust = layout["types"]["CleangateRequestHeader"]
    py = schema.layout_of(Swapped)
    assert [(f["name"], f["offset"]) for f in py["fields"]] != [(f["name"], f["offset"]) for f in rust["fields"]]
