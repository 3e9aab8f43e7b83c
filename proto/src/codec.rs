//! The one encode/decode pair per encoding: JSON for public keys, a
//! versioned postcard frame for internal ones.
//!
//! An internal frame is `[PROTOCOL_VERSION, kind, postcard body...]`.
//! Decoding is strict: a wrong version or kind, a short or malformed body,
//! trailing bytes, or a message whose sizes disagree are all errors.

use serde::Serialize;
use serde::de::DeserializeOwned;

/// Version of the internal binary protocol; bumped on any incompatible change.
pub const PROTOCOL_VERSION: u8 = 3;

/// Zenoh encoding string of every public (JSON) message.
pub const JSON_ENCODING: &str = "application/json";

/// Zenoh encoding string of every internal (binary) message.
pub const BINARY_ENCODING: &str = "application/octet-stream";

/// Why bytes could not be read as a message.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum DecodeError {
    /// The frame is shorter than its two-byte header.
    #[error("frame of {0} bytes is shorter than the 2-byte header")]
    Truncated(usize),
    /// The frame carries another protocol version.
    #[error("protocol version {found}, expected {PROTOCOL_VERSION}")]
    Version {
        /// Version byte found.
        found: u8,
    },
    /// The frame carries another message kind.
    #[error("message kind {found}, expected {expected}")]
    Kind {
        /// Kind byte found.
        found: u8,
        /// Kind byte of the requested message.
        expected: u8,
    },
    /// The body is not a valid encoding of the message.
    #[error("malformed body: {0}")]
    Body(String),
    /// Bytes are left after the message.
    #[error("{0} trailing bytes after the message")]
    Trailing(usize),
    /// The message decoded but its contents are inconsistent.
    #[error("invalid message: {0}")]
    Invalid(String),
    /// The payload is larger than any valid message of its type.
    #[error("{len} bytes is more than the {max} a message of this type may have")]
    Oversized {
        /// Bytes received.
        len: usize,
        /// Most bytes allowed.
        max: usize,
    },
}

/// Tags of internal messages, the second byte of a frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
#[non_exhaustive]
pub enum MessageKind {
    /// [`crate::mapper_to_integrator::PolarRequest`].
    PolarRequest = 1,
    /// [`crate::mapper_to_integrator::PolarReply`].
    PolarReply = 2,
    /// [`crate::mapper_to_services::GraphDelta`].
    GraphDelta = 3,
    /// [`crate::mapper_to_services::GraphSnapshot`].
    GraphSnapshot = 4,
    /// [`crate::place_worker_to_aggregator::PlaceLikelihoods`].
    PlaceLikelihoods = 5,
    /// [`crate::aggregator_to_template_worker::PartBatch`].
    PartBatch = 6,
    /// [`crate::aggregator_to_template_worker::PartResults`].
    PartResults = 7,
}

/// A message sent on an internal `toponet/...` key.
pub trait Internal: Serialize + DeserializeOwned {
    /// Its tag.
    const KIND: MessageKind;
    /// Checks sizes and values beyond what the body's shape guarantees.
    fn validate(&self) -> Result<(), String>;
}

/// A message sent on a public key (`robot/...`, `semantic/...`) as JSON.
pub trait Public: Serialize + DeserializeOwned {
    /// Most bytes of JSON a valid message of this type can take; larger
    /// payloads are refused before parsing (unknown fields are ignored, so
    /// without a bound any size would parse).
    const MAX_BYTES: usize = usize::MAX;
    /// Checks values beyond what the JSON's shape guarantees. Every number
    /// of a message that passes is finite (JSON has no NaN or infinity:
    /// `serde_json` writes them as `null`, which [`decode_json`] refuses),
    /// so a publisher that checks before [`encode_json`] never sends what
    /// its readers refuse.
    fn validate(&self) -> Result<(), String>;
}

/// Encodes an internal message as a versioned binary frame.
pub fn encode<M: Internal>(message: &M) -> Vec<u8> {
    let mut out = vec![PROTOCOL_VERSION, M::KIND as u8];
    // Serialising plain data into a Vec cannot fail: no maps with non-string
    // keys, no unsized sequences.
    postcard::to_io(message, &mut out).expect("postcard into Vec");
    out
}

/// Decodes a binary frame as message `M`, strictly.
pub fn decode<M: Internal>(bytes: &[u8]) -> Result<M, DecodeError> {
    let [version, kind, body @ ..] = bytes else {
        return Err(DecodeError::Truncated(bytes.len()));
    };
    if *version != PROTOCOL_VERSION {
        return Err(DecodeError::Version { found: *version });
    }
    if *kind != M::KIND as u8 {
        return Err(DecodeError::Kind {
            found: *kind,
            expected: M::KIND as u8,
        });
    }
    let (message, rest) =
        postcard::take_from_bytes::<M>(body).map_err(|e| DecodeError::Body(e.to_string()))?;
    if !rest.is_empty() {
        return Err(DecodeError::Trailing(rest.len()));
    }
    message.validate().map_err(DecodeError::Invalid)?;
    Ok(message)
}

/// Encodes a public message as compact JSON.
pub fn encode_json<M: Public>(message: &M) -> Vec<u8> {
    // Our public types hold only strings, numbers, options and string-keyed maps.
    serde_json::to_vec(message).expect("JSON of a public message")
}

/// Decodes JSON as public message `M` (trailing non-whitespace is an
/// error, and so is a payload over [`Public::MAX_BYTES`]).
pub fn decode_json<M: Public>(bytes: &[u8]) -> Result<M, DecodeError> {
    if bytes.len() > M::MAX_BYTES {
        return Err(DecodeError::Oversized {
            len: bytes.len(),
            max: M::MAX_BYTES,
        });
    }
    let message: M = serde_json::from_slice(bytes).map_err(|e| DecodeError::Body(e.to_string()))?;
    message.validate().map_err(DecodeError::Invalid)?;
    Ok(message)
}

/// `Err(what)` unless every value is finite.
pub(crate) fn finite(what: &str, values: &[f64]) -> Result<(), String> {
    if values.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(format!("{what} must be finite"))
    }
}
