//! The request user header: who sends (sequence, episode), when (controller clock, actuation window), what
//! (view shapes, proprio, instruction). The views themselves are the `[u8]` payload (crate doc).

use iceoryx2::prelude::ZeroCopySend;

use crate::{MAX_INSTRUCTION_BYTES, MAX_PROPRIO, MAX_VIEWS, REQUEST_MAGIC, SCHEMA_VERSION};

/// `flags` bit: start a new episode for this controller (clears its session) before serving.
pub const REQUEST_FLAG_RESET: u32 = 1;

/// What a request asks for (`RequestHeader::kind`).
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RequestKind {
    /// Serve one action chunk from the views, proprio and instruction.
    Infer = 1,
    /// Report the service's state (loading, warming, ready...) and its sessions; no model work.
    Health = 2,
}

impl RequestKind {
    pub fn from_code(code: u32) -> Option<RequestKind> {
        match code {
            1 => Some(RequestKind::Infer),
            2 => Some(RequestKind::Health),
            _ => None,
        }
    }
}

/// Shape of one camera view in the payload: `height × width × channels` bytes, HWC RGB u8.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("CleangateViewShape")]
pub struct ViewShape {
    pub height: u32,   // 224
    pub width: u32,    // 224
    pub channels: u32, // 3
    pub reserved: u32, // 0
}

impl ViewShape {
    pub const fn rgb(height: u32, width: u32) -> ViewShape {
        ViewShape { height, width, channels: 3, reserved: 0 }
    }

    /// Bytes of this view in the payload (saturating; validation bounds the dims first).
    pub fn bytes(&self) -> usize {
        (self.height as usize).saturating_mul(self.width as usize).saturating_mul(self.channels as usize)
    }
}

/// The request user header (768 bytes, align 8, no implicit padding).
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("CleangateRequestHeader")]
pub struct RequestHeader {
    pub magic: u32,               // REQUEST_MAGIC
    pub schema_version: u32,      // SCHEMA_VERSION
    pub kind: u32,                // RequestKind
    pub flags: u32,               // REQUEST_FLAG_RESET | 0
    pub sequence: u64,            // per client, echoed in the response
    pub episode_id: u64,          // the controller's episode; a new id starts a new session
    pub send_time_ns: u64,        // controller CLOCK_MONOTONIC just before send
    pub actuation_window_us: u32, // W: time until the next request; 0 = server default
    pub view_count: u32,          // 2 for OFT LIBERO
    pub prev_round_trip_us: u32,  // the controller's measured round trip of its previous request (0: none)
    pub reserved: u32,            // 0
    pub views: [ViewShape; MAX_VIEWS],
    pub proprio_len: u32, // 8 for OFT LIBERO
    pub proprio: [f32; MAX_PROPRIO],
    pub instruction_len: u32,
    pub instruction: [u8; MAX_INSTRUCTION_BYTES],
}

impl Default for RequestHeader {
    fn default() -> Self {
        RequestHeader {
            magic: REQUEST_MAGIC,
            schema_version: SCHEMA_VERSION,
            kind: RequestKind::Health as u32,
            flags: 0,
            sequence: 0,
            episode_id: 0,
            send_time_ns: 0,
            actuation_window_us: 0,
            view_count: 0,
            prev_round_trip_us: 0,
            reserved: 0,
            views: [ViewShape::default(); MAX_VIEWS],
            proprio_len: 0,
            proprio: [0.0; MAX_PROPRIO],
            instruction_len: 0,
            instruction: [0; MAX_INSTRUCTION_BYTES],
        }
    }
}

impl RequestHeader {
    /// Copies `text` into `instruction`, truncating at a UTF-8 boundary if longer than the field.
    /// Returns false if it had to truncate.
    pub fn set_instruction(&mut self, text: &str) -> bool {
        let mut n = text.len().min(MAX_INSTRUCTION_BYTES);
        while !text.is_char_boundary(n) {
            n -= 1;
        }
        self.instruction[..n].copy_from_slice(&text.as_bytes()[..n]);
        self.instruction_len = n as u32;
        n == text.len()
    }

    /// Copies `values` into `proprio` (at most `MAX_PROPRIO`). Returns false if it had to truncate.
    pub fn set_proprio(&mut self, values: &[f32]) -> bool {
        let n = values.len().min(MAX_PROPRIO);
        self.proprio[..n].copy_from_slice(&values[..n]);
        self.proprio_len = n as u32;
        n == values.len()
    }

    /// Sets the view shapes (at most `MAX_VIEWS`). Returns false if there were more.
    pub fn set_views(&mut self, shapes: &[ViewShape]) -> bool {
        let n = shapes.len().min(MAX_VIEWS);
        self.views[..n].copy_from_slice(&shapes[..n]);
        self.view_count = n as u32;
        n == shapes.len()
    }
}

const _: () = {
    assert!(core::mem::size_of::<ViewShape>() == 16);
    assert!(core::mem::align_of::<ViewShape>() == 4);
    assert!(core::mem::size_of::<RequestHeader>() == 768);
    assert!(core::mem::align_of::<RequestHeader>() == 8);
    assert!(core::mem::offset_of!(RequestHeader, sequence) == 16);
    assert!(core::mem::offset_of!(RequestHeader, views) == 56);
    assert!(core::mem::offset_of!(RequestHeader, proprio) == 124);
    assert!(core::mem::offset_of!(RequestHeader, instruction) == 256);
};
