//! `validate`: checks a received header against the payload rules of the crate doc and returns a typed
//! view of it, or a `RequestError` naming the field. Never panics on any header or payload length.

use crate::{
    Field, RequestHeader, RequestKind, Status, ViewShape, MAX_INSTRUCTION_BYTES, MAX_PROPRIO, MAX_VIEWS, MAX_VIEW_DIM,
    REQUEST_FLAG_RESET, REQUEST_MAGIC, SCHEMA_VERSION, VIEW_CHANNELS,
};

/// Why a request was refused. Small and `Copy`: fine on the hot path; `Display` is the response detail.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum RequestError {
    #[error("magic is {found:#010x}, expected {:#010x}", REQUEST_MAGIC)]
    BadMagic { found: u32 },
    #[error("schema_version is {found}, this service speaks {expected}")]
    BadSchemaVersion { found: u32, expected: u32 },
    #[error("kind {found} is not a request kind (1 infer, 2 health)")]
    BadRequestKind { found: u32 },
    #[error("view_count is {count}, expected {min}..={max}")]
    BadViewCount { count: u32, min: u32, max: u32 },
    #[error("views[{view}] is {height}x{width}x{channels}, expected 1..={max_dim} x 1..={max_dim} x 3")]
    BadViewShape { view: u32, height: u32, width: u32, channels: u32, max_dim: u32 },
    #[error("payload is {found} bytes, the view shapes need {expected}")]
    BadPayloadLength { expected: usize, found: usize },
    #[error("proprio_len is {len}, expected {min}..={max}")]
    BadProprioLen { len: u32, min: u32, max: u32 },
    #[error("proprio[{index}] is not finite")]
    NonFiniteProprio { index: u32 },
    #[error("instruction_len is {len}, at most {max}")]
    InstructionTooLong { len: u32, max: u32 },
    #[error("instruction is not UTF-8 (valid up to byte {valid_up_to})")]
    InstructionNotUtf8 { valid_up_to: u32 },
}

impl RequestError {
    /// The status code this error is answered with.
    pub fn status(&self) -> Status {
        match self {
            RequestError::BadMagic { .. } => Status::BadMagic,
            RequestError::BadSchemaVersion { .. } => Status::BadSchemaVersion,
            RequestError::BadRequestKind { .. } => Status::BadRequestKind,
            RequestError::BadViewCount { .. } => Status::BadViewCount,
            RequestError::BadViewShape { .. } => Status::BadViewShape,
            RequestError::BadPayloadLength { .. } => Status::BadPayloadLength,
            RequestError::BadProprioLen { .. } | RequestError::NonFiniteProprio { .. } => Status::BadProprio,
            RequestError::InstructionTooLong { .. } | RequestError::InstructionNotUtf8 { .. } => Status::BadInstruction,
        }
    }

    /// The request field at fault.
    pub fn field(&self) -> Field {
        match self {
            RequestError::BadMagic { .. } => Field::Magic,
            RequestError::BadSchemaVersion { .. } => Field::SchemaVersion,
            RequestError::BadRequestKind { .. } => Field::Kind,
            RequestError::BadViewCount { .. } => Field::ViewCount,
            RequestError::BadViewShape { .. } => Field::Views,
            RequestError::BadPayloadLength { .. } => Field::Payload,
            RequestError::BadProprioLen { .. } => Field::ProprioLen,
            RequestError::NonFiniteProprio { .. } => Field::Proprio,
            RequestError::InstructionTooLong { .. } => Field::InstructionLen,
            RequestError::InstructionNotUtf8 { .. } => Field::Instruction,
        }
    }
}

/// A request that passed [`validate`]: borrowed views into the header, typed fields.
#[derive(Debug, Clone, Copy)]
pub struct ValidatedRequest<'a> {
    pub kind: RequestKind,
    pub sequence: u64,
    pub episode_id: u64,
    pub reset: bool,
    pub send_time_ns: u64,
    pub actuation_window_us: u32,
    /// `view_count` shapes (empty for Health).
    pub views: &'a [ViewShape],
    /// `proprio_len` finite floats (empty for Health).
    pub proprio: &'a [f32],
    /// The instruction (empty for Health).
    pub instruction: &'a str,
}

impl<'a> ValidatedRequest<'a> {
    /// Splits the payload into one slice per view, in header order. `payload.len()` must be the length
    /// that was validated; a shorter one yields fewer slices rather than panicking.
    pub fn split_views<'p>(&self, payload: &'p [u8]) -> SplitViews<'a, 'p> {
        SplitViews { shapes: self.views, payload, offset: 0 }
    }
}

/// Iterator over `(shape, bytes)` of each view in a payload; see [`ValidatedRequest::split_views`].
pub struct SplitViews<'a, 'p> {
    shapes: &'a [ViewShape],
    payload: &'p [u8],
    offset: usize,
}

impl<'a, 'p> Iterator for SplitViews<'a, 'p> {
    type Item = (ViewShape, &'p [u8]);
    fn next(&mut self) -> Option<Self::Item> {
        let (shape, rest) = self.shapes.split_first()?;
        self.shapes = rest;
        let end = self.offset.checked_add(shape.bytes())?;
        let slice = self.payload.get(self.offset..end)?;
        self.offset = end;
        Some((*shape, slice))
    }
}

/// Checks `header` (and the payload's length) against the payload rules. Health requests are checked
/// only for magic, version and kind.
pub fn validate(header: &RequestHeader, payload_len: usize) -> Result<ValidatedRequest<'_>, RequestError> {
    if header.magic != REQUEST_MAGIC {
        return Err(RequestError::BadMagic { found: header.magic });
    }
    if header.schema_version != SCHEMA_VERSION {
        return Err(RequestError::BadSchemaVersion { found: header.schema_version, expected: SCHEMA_VERSION });
    }
    let kind = RequestKind::from_code(header.kind).ok_or(RequestError::BadRequestKind { found: header.kind })?;
    let mut request = ValidatedRequest {
        kind,
        sequence: header.sequence,
        episode_id: header.episode_id,
        reset: header.flags & REQUEST_FLAG_RESET != 0,
        send_time_ns: header.send_time_ns,
        actuation_window_us: header.actuation_window_us,
        views: &[],
        proprio: &[],
        instruction: "",
    };
    if kind == RequestKind::Health {
        return Ok(request);
    }

    let count = header.view_count;
    if count == 0 || count as usize > MAX_VIEWS {
        return Err(RequestError::BadViewCount { count, min: 1, max: MAX_VIEWS as u32 });
    }
    let views = &header.views[..count as usize];
    let mut expected = 0usize;
    for (i, v) in views.iter().enumerate() {
        let dims_ok = (1..=MAX_VIEW_DIM).contains(&v.height) && (1..=MAX_VIEW_DIM).contains(&v.width);
        if !dims_ok || v.channels != VIEW_CHANNELS {
            return Err(RequestError::BadViewShape {
                view: i as u32,
                height: v.height,
                width: v.width,
                channels: v.channels,
                max_dim: MAX_VIEW_DIM,
            });
        }
        expected += v.bytes();
    }
    if payload_len != expected {
        return Err(RequestError::BadPayloadLength { expected, found: payload_len });
    }

    let plen = header.proprio_len;
    if plen as usize > MAX_PROPRIO {
        return Err(RequestError::BadProprioLen { len: plen, min: 0, max: MAX_PROPRIO as u32 });
    }
    let proprio = &header.proprio[..plen as usize];
    if let Some(index) = proprio.iter().position(|x| !x.is_finite()) {
        return Err(RequestError::NonFiniteProprio { index: index as u32 });
    }

    let ilen = header.instruction_len;
    if ilen as usize > MAX_INSTRUCTION_BYTES {
        return Err(RequestError::InstructionTooLong { len: ilen, max: MAX_INSTRUCTION_BYTES as u32 });
    }
    let instruction = std::str::from_utf8(&header.instruction[..ilen as usize])
        .map_err(|e| RequestError::InstructionNotUtf8 { valid_up_to: e.valid_up_to() as u32 })?;

    request.views = views;
    request.proprio = proprio;
    request.instruction = instruction;
    Ok(request)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn good() -> (RequestHeader, usize) {
        let mut h = RequestHeader { kind: RequestKind::Infer as u32, ..RequestHeader::default() };
        h.set_views(&[ViewShape::rgb(224, 224), ViewShape::rgb(224, 224)]);
        h.set_proprio(&[0.5; 8]);
        h.set_instruction("put the bowl on the plate");
        (h, 2 * 224 * 224 * 3)
    }

    #[test]
    fn accepts_a_good_request_and_splits_views() {
        let (h, len) = good();
        let v = validate(&h, len).expect("valid");
        assert_eq!(v.views.len(), 2);
        assert_eq!(v.proprio.len(), 8);
        assert_eq!(v.instruction, "put the bowl on the plate");
        let payload = vec![0u8; len];
        let parts: Vec<_> = v.split_views(&payload).collect();
        assert_eq!(parts.len(), 2);
        assert_eq!(parts[1].1.len(), 224 * 224 * 3);
    }

    #[test]
    fn names_the_field_of_each_error() {
        let (h, len) = good();
        let cases: Vec<(RequestHeader, usize, Status, Field)> = vec![
            (RequestHeader { magic: 7, ..h }, len, Status::BadMagic, Field::Magic),
            (RequestHeader { schema_version: 99, ..h }, len, Status::BadSchemaVersion, Field::SchemaVersion),
            (RequestHeader { kind: 9, ..h }, len, Status::BadRequestKind, Field::Kind),
            (RequestHeader { view_count: 0, ..h }, len, Status::BadViewCount, Field::ViewCount),
            (RequestHeader { view_count: 5, ..h }, len, Status::BadViewCount, Field::ViewCount),
            (h, len - 1, Status::BadPayloadLength, Field::Payload),
            (RequestHeader { proprio_len: 33, ..h }, len, Status::BadProprio, Field::ProprioLen),
            (RequestHeader { instruction_len: 513, ..h }, len, Status::BadInstruction, Field::InstructionLen),
        ];
        for (hdr, plen, status, field) in cases {
            let e = validate(&hdr, plen).expect_err("must fail");
            assert_eq!((e.status(), e.field()), (status, field), "{e}");
        }
        let mut bad = h;
        bad.views[1].channels = 4;
        assert_eq!(validate(&bad, len).unwrap_err().status(), Status::BadViewShape);
        bad = h;
        bad.views[0].height = MAX_VIEW_DIM + 1;
        assert!(matches!(validate(&bad, len), Err(RequestError::BadViewShape { view: 0, .. })));
        bad = h;
        bad.proprio[3] = f32::NAN;
        assert_eq!(validate(&bad, len).unwrap_err(), RequestError::NonFiniteProprio { index: 3 });
        bad = h;
        bad.instruction[2] = 0xff;
        assert_eq!(validate(&bad, len).unwrap_err(), RequestError::InstructionNotUtf8 { valid_up_to: 2 });
    }

    #[test]
    fn health_ignores_the_rest() {
        let h = RequestHeader { view_count: 99, proprio_len: 1000, ..RequestHeader::default() };
        assert_eq!(validate(&h, 12345).expect("health").kind, RequestKind::Health);
    }
}
