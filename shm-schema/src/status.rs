//! Status codes of a response and the request field an error names.

/// Outcome of one request (`Response::status`). Codes are stable: append, never renumber.
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Status {
    Ok = 0,
    BadMagic = 1,
    BadSchemaVersion = 2,
    BadRequestKind = 3,
    BadViewCount = 4,
    BadViewShape = 5,
    BadPayloadLength = 6,
    BadProprio = 7,
    BadInstruction = 8,
    /// The model is still loading or warming up; ask Health, retry later.
    NotReady = 9,
    /// The serve queue is full; the request was not served.
    Overloaded = 10,
    /// The service is stopping; the request was not served.
    ShuttingDown = 11,
    /// The policy failed on valid input (the detail says why); the session is kept.
    InternalError = 12,
    /// The model failed to load; the service answers but cannot serve.
    LoadFailed = 13,
}

impl Status {
    pub const ALL: [Status; 14] = [
        Status::Ok,
        Status::BadMagic,
        Status::BadSchemaVersion,
        Status::BadRequestKind,
        Status::BadViewCount,
        Status::BadViewShape,
        Status::BadPayloadLength,
        Status::BadProprio,
        Status::BadInstruction,
        Status::NotReady,
        Status::Overloaded,
        Status::ShuttingDown,
        Status::InternalError,
        Status::LoadFailed,
    ];

    pub fn from_code(code: u32) -> Option<Status> {
        Status::ALL.get(code as usize).copied()
    }

    pub fn code(self) -> u32 {
        self as u32
    }

    /// The snake_case name used in logs and the metrics JSON (`errors.<name>`).
    pub fn name(self) -> &'static str {
        match self {
            Status::Ok => "ok",
            Status::BadMagic => "bad_magic",
            Status::BadSchemaVersion => "bad_schema_version",
            Status::BadRequestKind => "bad_request_kind",
            Status::BadViewCount => "bad_view_count",
            Status::BadViewShape => "bad_view_shape",
            Status::BadPayloadLength => "bad_payload_length",
            Status::BadProprio => "bad_proprio",
            Status::BadInstruction => "bad_instruction",
            Status::NotReady => "not_ready",
            Status::Overloaded => "overloaded",
            Status::ShuttingDown => "shutting_down",
            Status::InternalError => "internal_error",
            Status::LoadFailed => "load_failed",
        }
    }
}

impl std::fmt::Display for Status {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The request field an error is about (`Response::error_field`).
#[repr(u32)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Field {
    None = 0,
    Magic = 1,
    SchemaVersion = 2,
    Kind = 3,
    ViewCount = 4,
    Views = 5,
    Payload = 6,
    ProprioLen = 7,
    Proprio = 8,
    InstructionLen = 9,
    Instruction = 10,
}

impl Field {
    pub const ALL: [Field; 11] = [
        Field::None,
        Field::Magic,
        Field::SchemaVersion,
        Field::Kind,
        Field::ViewCount,
        Field::Views,
        Field::Payload,
        Field::ProprioLen,
        Field::Proprio,
        Field::InstructionLen,
        Field::Instruction,
    ];

    pub fn from_code(code: u32) -> Option<Field> {
        Field::ALL.get(code as usize).copied()
    }

    /// The header field's name as in `RequestHeader` (`payload` for the `[u8]` payload).
    pub fn name(self) -> &'static str {
        match self {
            Field::None => "none",
            Field::Magic => "magic",
            Field::SchemaVersion => "schema_version",
            Field::Kind => "kind",
            Field::ViewCount => "view_count",
            Field::Views => "views",
            Field::Payload => "payload",
            Field::ProprioLen => "proprio_len",
            Field::Proprio => "proprio",
            Field::InstructionLen => "instruction_len",
            Field::Instruction => "instruction",
        }
    }
}

impl std::fmt::Display for Field {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_round_trip() {
        for s in Status::ALL {
            assert_eq!(Status::from_code(s.code()), Some(s));
        }
        for f in Field::ALL {
            assert_eq!(Field::from_code(f as u32), Some(f));
        }
        assert_eq!(Status::from_code(99), None);
    }
}
