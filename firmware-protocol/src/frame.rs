//! Framing: how a message becomes bytes on the line and back.
//!
//! ```text
//! 0x00 | COBS( postcard(message) ‖ CRC-32/ISO-HDLC(postcard(message)) as little-endian ) | 0x00
//! ```
//!
//! COBS removes every `0x00` from the body, so `0x00` only ever delimits frames. A frame is sent
//! with a delimiter on *both* sides: whatever garbage preceded it (line noise, a half frame from
//! before a reconnect) is cut off by the leading delimiter, so the decoder loses at most the
//! garbage itself and the very next frame decodes. Empty frames (adjacent delimiters) are ignored.
//! The CRC-32 makes a corrupted frame that passes by chance a one-in-four-billion event, which
//! matters because a mis-read frame could move the turntable. COBS itself is the `cobs` crate
//! (already linked through postcard); the streaming decoder here only collects a frame's bytes
//! up to its delimiter within a fixed buffer, so it runs without allocation on the firmware.

use crate::message::ErrorCode;
use crc::{CRC_32_ISO_HDLC, Crc};
use serde::{Deserialize, Serialize};

/// Largest postcard payload of one message, bytes. Every message of this protocol fits with
/// room to spare (the largest, `Capabilities` with the controller's identity, is at most 63
/// bytes).
pub const MAX_PAYLOAD_LEN: usize = 88;

/// Largest frame on the wire, both delimiters included (64 in protocol version 1, before the
/// `Hello` answer carried the controller's identity).
pub const MAX_FRAME_LEN: usize = 96;

/// Bytes between the delimiters of the largest frame: COBS adds one byte per 254 bytes of input.
const MAX_ENCODED_LEN: usize = MAX_FRAME_LEN - 2;

const CRC_LEN: usize = 4;
const CRC32: Crc<u32> = Crc::<u32>::new(&CRC_32_ISO_HDLC);

// The largest payload plus its CRC must COBS-encode within one frame.
const _: () = assert!(MAX_PAYLOAD_LEN + CRC_LEN < MAX_ENCODED_LEN);

/// Why bytes could not be turned into a message, or a message into bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameError {
    /// More than [`MAX_FRAME_LEN`] bytes arrived without a delimiter.
    TooLong,
    /// The bytes between delimiters were not valid COBS.
    BadFraming,
    /// The CRC did not match the payload.
    BadCrc,
    /// The payload was intact but is not a valid message.
    Malformed,
    /// The message does not fit into [`MAX_PAYLOAD_LEN`] (a bug, not a line fault) or the output
    /// buffer is shorter than [`MAX_FRAME_LEN`].
    BufferTooSmall,
}

impl FrameError {
    /// The code the controller sends back for a frame it rejected.
    pub fn code(self) -> ErrorCode {
        match self {
            FrameError::TooLong | FrameError::BufferTooSmall => ErrorCode::FrameTooLong,
            FrameError::BadFraming => ErrorCode::BadFraming,
            FrameError::BadCrc => ErrorCode::BadCrc,
            FrameError::Malformed => ErrorCode::UnknownMessage,
        }
    }
}

impl core::fmt::Display for FrameError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(match self {
            FrameError::TooLong => "frame longer than the protocol's maximum",
            FrameError::BadFraming => "invalid COBS framing",
            FrameError::BadCrc => "CRC mismatch",
            FrameError::Malformed => "intact frame holding no valid message",
            FrameError::BufferTooSmall => "message too large for a frame",
        })
    }
}

/// Encodes `message` as one complete frame (both delimiters) into `out`, returning its length.
/// `out` must hold [`MAX_FRAME_LEN`] bytes.
pub fn encode_frame<T: Serialize>(message: &T, out: &mut [u8]) -> Result<usize, FrameError> {
    if out.len() < MAX_FRAME_LEN {
        return Err(FrameError::BufferTooSmall);
    }
    let mut body = [0u8; MAX_PAYLOAD_LEN + CRC_LEN];
    let payload_len = postcard::to_slice(message, &mut body[..MAX_PAYLOAD_LEN])
        .map_err(|_| FrameError::BufferTooSmall)?
        .len();
    let crc = CRC32.checksum(&body[..payload_len]);
    body[payload_len..payload_len + CRC_LEN].copy_from_slice(&crc.to_le_bytes());

    out[0] = 0;
    let encoded = cobs_encode(
        &body[..payload_len + CRC_LEN],
        &mut out[1..MAX_FRAME_LEN - 1],
    )
    .ok_or(FrameError::BufferTooSmall)?;
    out[1 + encoded] = 0;
    Ok(encoded + 2)
}

/// Reads a message from a payload the [`FrameDecoder`] produced. Trailing bytes are an error:
/// a payload that holds more than one message was not written by this protocol.
pub fn decode_payload<'a, T: Deserialize<'a>>(payload: &'a [u8]) -> Result<T, FrameError> {
    match postcard::take_from_bytes::<T>(payload) {
        Ok((message, [])) => Ok(message),
        _ => Err(FrameError::Malformed),
    }
}

/// Streaming frame decoder: feed it every received byte; it yields each frame's verified
/// payload (CRC checked and stripped).
///
/// It never panics and never needs more memory than one maximum-length frame. After garbage or
/// an over-long run without a delimiter it reports one error at the next delimiter and is back in
/// step for the frame after it.
#[derive(Clone)]
pub struct FrameDecoder {
    buf: [u8; MAX_ENCODED_LEN],
    len: usize,
    overflowed: bool,
}

impl Default for FrameDecoder {
    fn default() -> Self {
        Self::new()
    }
}

impl FrameDecoder {
    /// An empty decoder.
    pub const fn new() -> Self {
        Self {
            buf: [0; MAX_ENCODED_LEN],
            len: 0,
            overflowed: false,
        }
    }

    /// Forgets any partial frame (after a reconnect, say).
    pub fn reset(&mut self) {
        self.len = 0;
        self.overflowed = false;
    }

    /// Whether a frame has started but not ended.
    pub fn in_frame(&self) -> bool {
        self.len > 0 || self.overflowed
    }

    /// Ends the current frame as if a delimiter had arrived. Call it when the line has been
    /// idle for a while mid-frame: a frame whose closing delimiter was lost on the line is then
    /// still delivered (its CRC decides whether it is intact) instead of waiting for the next
    /// frame to close it.
    pub fn end_frame(&mut self) -> Option<Result<&[u8], FrameError>> {
        self.push(0)
    }

    /// Feeds one byte. Returns `None` mid-frame, or at a delimiter the frame's outcome: its
    /// payload, or why it was rejected.
    pub fn push(&mut self, byte: u8) -> Option<Result<&[u8], FrameError>> {
        if byte != 0 {
            if self.len < self.buf.len() {
                self.buf[self.len] = byte;
                self.len += 1;
            } else {
                self.overflowed = true;
            }
            return None;
        }
        let encoded_len = core::mem::take(&mut self.len);
        if core::mem::take(&mut self.overflowed) {
            return Some(Err(FrameError::TooLong));
        }
        if encoded_len == 0 {
            return None;
        }
        Some(self.finish(encoded_len))
    }

    fn finish(&mut self, encoded_len: usize) -> Result<&[u8], FrameError> {
        let decoded_len =
            cobs_decode_in_place(&mut self.buf[..encoded_len]).ok_or(FrameError::BadFraming)?;
        if decoded_len < CRC_LEN {
            return Err(FrameError::BadCrc);
        }
        let (payload, crc) = self.buf[..decoded_len].split_at(decoded_len - CRC_LEN);
        let expected = u32::from_le_bytes([crc[0], crc[1], crc[2], crc[3]]);
        if CRC32.checksum(payload) != expected {
            return Err(FrameError::BadCrc);
        }
        Ok(payload)
    }
}

/// COBS-encodes `input` into `out` (no delimiters), returning the encoded length, or `None`
/// when `out` is too short. The `cobs` crate (postcard's own framing) does the encoding.
fn cobs_encode(input: &[u8], out: &mut [u8]) -> Option<usize> {
    cobs::try_encode(input, out).ok()
}

/// Decodes COBS in place, returning the decoded length, or `None` for invalid input. The
/// bytes between two delimiters never hold a `0x00`; one here means a corrupted frame, which
/// the crate would instead read as a shorter frame ending there, so it is refused first.
fn cobs_decode_in_place(buf: &mut [u8]) -> Option<usize> {
    if buf.contains(&0) {
        return None;
    }
    cobs::decode_in_place(buf).ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cobs_round_trip(input: &[u8]) {
        let mut encoded = [0u8; 600];
        let n = cobs_encode(input, &mut encoded).unwrap();
        assert!(
            !encoded[..n].contains(&0),
            "COBS output must hold no zero byte"
        );
        let decoded = cobs_decode_in_place(&mut encoded[..n]).unwrap();
        assert_eq!(&encoded[..decoded], input);
    }

    #[test]
    fn cobs_handles_zeros_runs_and_long_blocks() {
        // (No empty input: a frame always carries at least its CRC.)
        cobs_round_trip(&[0]);
        cobs_round_trip(&[0, 0, 0]);
        cobs_round_trip(&[1, 2, 0, 3]);
        let long: [u8; 254] = core::array::from_fn(|i| (i % 255 + 1) as u8);
        cobs_round_trip(&long);
        let longer: [u8; 300] = core::array::from_fn(|i| (i % 7) as u8);
        cobs_round_trip(&longer);
    }

    #[test]
    fn cobs_rejects_a_block_running_past_the_end() {
        assert_eq!(cobs_decode_in_place(&mut [5, 1, 2]), None);
        assert_eq!(cobs_decode_in_place(&mut [0, 1]), None);
    }
}
