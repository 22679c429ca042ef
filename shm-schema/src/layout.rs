//! `layout_json`: every wire type's name, size, alignment and fields (name, offset, size, type), plus the
//! limits and code tables. `cleangate schema --json` prints it; clients in other languages compare against it.

use core::mem::{align_of, offset_of, size_of};

use serde_json::{json, Value};

use crate::{
    Field, HealthState, Mechanism, Provenance, RequestHeader, RequestKind, Response, ServerTimings, Status, ViewShape,
};

/// One field: name, offset, size and a C-like type (`u32`, `f32[32]`, `CleangateViewShape[4]`).
macro_rules! fields {
    ($ty:ty { $($name:ident : $kind:expr),* $(,)? }) => {{
        // SAFETY: `MaybeUninit` only gives us a place to take field sizes from; nothing is read.
        let probe = core::mem::MaybeUninit::<$ty>::uninit();
        let base = probe.as_ptr();
        vec![$(
            json!({
                "name": stringify!($name),
                "offset": offset_of!($ty, $name),
                // SAFETY: `addr_of!` on a field of a live (uninitialised) allocation creates no reference.
                "size": size_of_pointee(unsafe { core::ptr::addr_of!((*base).$name) }),
                "type": $kind,
            })
        ),*]
    }};
}

fn size_of_pointee<T>(_: *const T) -> usize {
    size_of::<T>()
}

fn type_entry<T>(type_name: &str, fields: Vec<Value>) -> Value {
    json!({ "type_name": type_name, "size": size_of::<T>(), "align": align_of::<T>(), "fields": fields })
}

/// The whole wire layout as JSON (stable keys: `schema_version`, `request_magic`, `response_magic`,
/// `service_name_format`, `limits`, `types`, `status`, `field`, `health`, `kind`, `mechanism`, `provenance`).
pub fn layout_json() -> Value {
    let views = fields!(ViewShape { height: "u32", width: "u32", channels: "u32", reserved: "u32" });
    let request = fields!(RequestHeader {
        magic: "u32",
        schema_version: "u32",
        kind: "u32",
        flags: "u32",
        sequence: "u64",
        episode_id: "u64",
        send_time_ns: "u64",
        actuation_window_us: "u32",
        view_count: "u32",
        prev_round_trip_us: "u32",
        reserved: "u32",
        views: format!("CleangateViewShape[{}]", crate::MAX_VIEWS),
        proprio_len: "u32",
        proprio: format!("f32[{}]", crate::MAX_PROPRIO),
        instruction_len: "u32",
        instruction: format!("u8[{}]", crate::MAX_INSTRUCTION_BYTES),
    });
    let timings = fields!(ServerTimings {
        queue_us: "u32",
        serve_us: "u32",
        upload_us: "u32",
        vision_us: "u32",
        llm_us: "u32",
        head_us: "u32",
        refresh_wait_us: "u32",
        reserved: "u32",
    });
    let response = fields!(Response {
        magic: "u32",
        schema_version: "u32",
        status: "u32",
        error_field: "u32",
        sequence: "u64",
        episode_id: "u64",
        version: "u64",
        server_recv_ns: "u64",
        server_send_ns: "u64",
        kind: "u32",
        health: "u32",
        chunk_len: "u32",
        action_dim: "u32",
        kept_tokens: "u32",
        skippable_tokens: "u32",
        mechanism: "u32",
        provenance: "u32",
        sessions: "u32",
        clients: "u32",
        load_permille: "u32",
        chunk_index: "u32",
        detail_len: "u32",
        pending: "u32",
        timings: "CleangateServerTimings",
        actions: format!("f32[{}]", crate::MAX_ACTION_VALUES),
        detail: format!("u8[{}]", crate::MAX_DETAIL_BYTES),
    });
    let codes = |pairs: Vec<(&str, u32)>| -> Value {
        Value::Object(pairs.into_iter().map(|(k, v)| (k.to_string(), json!(v))).collect())
    };
    json!({
        "schema_version": crate::SCHEMA_VERSION,
        "request_magic": crate::REQUEST_MAGIC,
        "response_magic": crate::RESPONSE_MAGIC,
        "service_name_format": format!("{}/<policy>/v{}", crate::SERVICE_PREFIX, crate::SCHEMA_VERSION),
        "request_payload": { "type_name": "u8", "variant": "dynamic", "content": "views back to back, HWC RGB u8" },
        "request_wake_suffix": "/request-wake",
        "response_wake_suffix": "/response-wake",
        "limits": {
            "max_views": crate::MAX_VIEWS, "max_view_dim": crate::MAX_VIEW_DIM, "view_channels": crate::VIEW_CHANNELS,
            "max_proprio": crate::MAX_PROPRIO, "max_instruction_bytes": crate::MAX_INSTRUCTION_BYTES,
            "max_chunk_len": crate::MAX_CHUNK_LEN, "max_action_dim": crate::MAX_ACTION_DIM,
            "max_action_values": crate::MAX_ACTION_VALUES, "max_detail_bytes": crate::MAX_DETAIL_BYTES,
            "max_active_requests_per_client": crate::qos::MAX_ACTIVE_REQUESTS_PER_CLIENT,
            "request_flag_reset": crate::REQUEST_FLAG_RESET,
        },
        "types": {
            "CleangateViewShape": type_entry::<ViewShape>("CleangateViewShape", views),
            "CleangateRequestHeader": type_entry::<RequestHeader>("CleangateRequestHeader", request),
            "CleangateServerTimings": type_entry::<ServerTimings>("CleangateServerTimings", timings),
            "CleangateResponse": type_entry::<Response>("CleangateResponse", response),
        },
        "status": codes(Status::ALL.iter().map(|s| (s.name(), s.code())).collect()),
        "field": codes(Field::ALL.iter().map(|f| (f.name(), *f as u32)).collect()),
        "kind": codes(vec![("infer", RequestKind::Infer as u32), ("health", RequestKind::Health as u32)]),
        "health": codes([HealthState::Loading, HealthState::Warming, HealthState::Ready, HealthState::ShuttingDown, HealthState::Failed]
            .iter().map(|h| (h.name(), *h as u32)).collect()),
        "mechanism": codes([Mechanism::Dense, Mechanism::Reuse, Mechanism::Delete].iter().map(|m| (m.name(), *m as u32)).collect()),
        "provenance": codes([Provenance::None, Provenance::Clean, Provenance::SelfHarvested, Provenance::Anchor, Provenance::Trigger]
            .iter().map(|p| (p.name(), *p as u32)).collect()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Fields tile each type exactly: no gaps (no implicit padding), no overlap, sizes sum to the type's.
    #[test]
    fn fields_tile_every_type_without_padding() {
        let layout = layout_json();
        for (name, ty) in layout["types"].as_object().expect("types") {
            let mut next = 0u64;
            for f in ty["fields"].as_array().expect("fields") {
                assert_eq!(f["offset"].as_u64(), Some(next), "{name}.{} has a gap before it", f["name"]);
                next += f["size"].as_u64().expect("size");
            }
            assert_eq!(Some(next), ty["size"].as_u64(), "{name} has trailing padding");
        }
    }
}
