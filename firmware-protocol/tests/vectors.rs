//! The byte-level examples of PROTOCOL.md, checked in both directions: each message encodes to
//! exactly the documented bytes, and the documented bytes decode to the message.

use firmware_protocol::*;

fn bytes(hex: &str) -> Vec<u8> {
    hex.split_whitespace()
        .map(|b| u8::from_str_radix(b, 16).unwrap())
        .collect()
}

fn decode_all<T: for<'a> serde::Deserialize<'a>>(wire: &[u8]) -> Vec<T> {
    let mut decoder = FrameDecoder::new();
    wire.iter()
        .filter_map(|&b| {
            decoder
                .push(b)
                .map(|r| decode_payload::<T>(r.unwrap()).unwrap())
        })
        .collect()
}

fn check<T>(message: T, frame_hex: &str)
where
    T: serde::Serialize + for<'a> serde::Deserialize<'a> + PartialEq + std::fmt::Debug,
{
    let mut out = [0u8; MAX_FRAME_LEN];
    let n = encode_frame(&message, &mut out).unwrap();
    let hex = out[..n]
        .iter()
        .map(|b| format!("{b:02X}"))
        .collect::<Vec<_>>()
        .join(" ");
    assert_eq!(
        hex, frame_hex,
        "encoding of {message:?} differs from PROTOCOL.md"
    );
    assert_eq!(decode_all::<T>(&bytes(frame_hex)), vec![message]);
}

/// The controller of PROTOCOL.md's `Capabilities` example: the default rig, firmware 0.2.0
/// build 1a2b3c4d on board E661410403 5A2B31, third boot.
fn example_config() -> ControllerConfig {
    ControllerConfig {
        identity: Identity {
            firmware_version: [0, 2, 0],
            build_id: 0x1a2b_3c4d,
            board_serial: [0xE6, 0x61, 0x41, 0x04, 0x03, 0x5A, 0x2B, 0x31],
            boot_count: 3,
        },
        ..ControllerConfig::default()
    }
}

#[test]
fn host_examples_match_protocol_md() {
    let host = |seq, request| HostMessage { seq, request };
    check(
        host(
            1,
            Request::Hello {
                protocol_version: 2,
                session: 0x1234_5678,
            },
        ),
        "00 02 01 0B 02 F8 AC D1 91 01 17 17 AF 08 00",
    );
    check(host(2, Request::Home), "00 07 02 01 EB 40 E8 04 00");
    check(
        host(
            3,
            Request::MoveTo {
                position_steps: 8000,
            },
        ),
        "00 09 03 02 80 7D 56 31 42 25 00",
    );
    check(
        host(
            4,
            Request::SetLight {
                led: 17,
                level: 4095,
            },
        ),
        "00 0A 04 06 11 FF 1F C1 37 01 15 00",
    );
    check(
        host(300, Request::QueryStatus),
        "00 08 AC 02 05 1B EB 7F 6D 00",
    );
}

#[test]
fn controller_examples_match_protocol_md() {
    let reply = |seq, response| ControllerMessage::Reply { seq, response };
    check(
        reply(
            1,
            Response::Capabilities(Capabilities {
                session_resumed: true,
                ..example_config().capabilities()
            }),
        ),
        "00 01 13 01 01 02 60 80 FA 01 FF 1F 01 60 A0 1F C0 3E B0 EA 01 02 02 14 CD F8 AC D1 01 E6 61 41 04 03 5A 2B 31 03 01 80 55 E2 C6 00",
    );
    check(
        reply(
            1,
            Response::ProtocolMismatch {
                protocol_version: 2,
            },
        ),
        "00 01 08 01 05 02 42 20 FF B3 00",
    );
    check(
        ControllerMessage::Event(Event::Fault {
            code: FaultCode::IndexNotFound,
        }),
        "00 08 01 01 05 EB 76 F2 97 00",
    );
    check(reply(3, Response::Ack), "00 01 02 03 05 D1 8A 6C D4 00");
    check(
        reply(3, Response::Error(ErrorCode::NotHomed)),
        "00 01 08 03 04 03 FB F5 67 DE 00",
    );
    check(
        ControllerMessage::Event(Event::MotionDone { position: 8000 }),
        "00 02 01 07 80 7D B3 2D CF 8C 00",
    );
    let status = Status {
        position: 8000,
        target: 8000,
        moving: false,
        homed: true,
        lit: Some(17),
        lit_count: 1,
        faults: Faults(0),
    };
    check(
        reply(300, Response::Status(status)),
        "00 01 08 AC 02 02 80 7D 80 7D 05 01 01 11 01 05 E1 26 0C 54 00",
    );
    check(
        ControllerMessage::FrameError(ErrorCode::BadCrc),
        "00 07 02 01 EB 40 E8 04 00",
    );
}
