//! Framing properties: every message survives a round trip; random bytes and random corruption
//! never panic the decoder or the controller, never get a bad-CRC frame accepted, and the
//! decoder is back in step by the next frame.

use firmware_protocol::*;
use proptest::prelude::*;

fn encode<T: serde::Serialize>(message: &T) -> Vec<u8> {
    let mut out = [0u8; MAX_FRAME_LEN];
    let n = encode_frame(message, &mut out).expect("every protocol message fits a frame");
    out[..n].to_vec()
}

/// Everything the decoder yields for `wire`: Ok(payload) or the frame error.
fn decode_stream(wire: &[u8]) -> Vec<Result<Vec<u8>, FrameError>> {
    let mut decoder = FrameDecoder::new();
    wire.iter()
        .filter_map(|&b| decoder.push(b).map(|r| r.map(<[u8]>::to_vec)))
        .collect()
}

fn arb_request() -> impl Strategy<Value = Request> {
    prop_oneof![
        (any::<u16>(), any::<u32>()).prop_map(|(protocol_version, session)| Request::Hello {
            protocol_version,
            session
        }),
        Just(Request::Home),
        any::<i32>().prop_map(|position_steps| Request::MoveTo { position_steps }),
        Just(Request::Stop),
        Just(Request::EmergencyStop),
        Just(Request::QueryStatus),
        (any::<u16>(), any::<u16>()).prop_map(|(led, level)| Request::SetLight { led, level }),
        Just(Request::AllLightsOff),
        (any::<u16>(), any::<u16>(), any::<u32>()).prop_map(|(led, level, duration_us)| {
            Request::Strobe {
                led,
                level,
                duration_us,
            }
        }),
        Just(Request::Ping),
        Just(Request::ClearFaults),
    ]
}

fn arb_error_code() -> impl Strategy<Value = ErrorCode> {
    prop_oneof![
        Just(ErrorCode::UnknownMessage),
        Just(ErrorCode::BadCrc),
        Just(ErrorCode::OutOfRange),
        Just(ErrorCode::NotHomed),
        Just(ErrorCode::Busy),
        Just(ErrorCode::Fault),
        Just(ErrorCode::FrameTooLong),
        Just(ErrorCode::NotGreeted),
        Just(ErrorCode::BadFraming),
        Just(ErrorCode::VersionMismatch),
        Just(ErrorCode::Unsupported),
    ]
}

fn arb_fault_code() -> impl Strategy<Value = FaultCode> {
    prop_oneof![
        Just(FaultCode::Stall),
        Just(FaultCode::Endstop),
        Just(FaultCode::OverCurrent),
        Just(FaultCode::EmergencyStop),
        Just(FaultCode::HostSilent),
        Just(FaultCode::IndexNotFound),
    ]
}

prop_compose! {
    fn arb_capabilities()(
        protocol_version in any::<u16>(), led_count in any::<u16>(), steps_per_rev in any::<u32>(),
        max_led_level in any::<u16>(), has_trigger in any::<bool>(), max_frame in any::<u16>(),
        max_speed_steps_per_s in any::<u32>(), accel_steps_per_s2 in any::<u32>(),
        safety_timeout_ms in any::<u32>(), firmware_version in any::<[u8; 3]>(),
        build_id in any::<u32>(), board_serial in any::<[u8; 8]>(), boot_count in any::<u32>(),
        session_resumed in any::<bool>(),
    ) -> Capabilities {
        Capabilities {
            protocol_version, led_count, steps_per_rev, max_led_level, has_trigger, max_frame,
            max_speed_steps_per_s, accel_steps_per_s2, safety_timeout_ms,
            identity: Identity { firmware_version, build_id, board_serial, boot_count },
            session_resumed,
        }
    }
}

prop_compose! {
    fn arb_status()(
        position in any::<i32>(), target in any::<i32>(), moving in any::<bool>(),
        homed in any::<bool>(), lit in any::<Option<u16>>(), lit_count in any::<u16>(),
        faults in any::<u8>(),
    ) -> Status {
        Status { position, target, moving, homed, lit, lit_count, faults: Faults(faults) }
    }
}

fn arb_response() -> impl Strategy<Value = Response> {
    prop_oneof![
        Just(Response::Ack),
        arb_capabilities().prop_map(Response::Capabilities),
        arb_status().prop_map(Response::Status),
        Just(Response::Pong),
        arb_error_code().prop_map(Response::Error),
        any::<u16>().prop_map(|protocol_version| Response::ProtocolMismatch { protocol_version }),
    ]
}

fn arb_controller_message() -> impl Strategy<Value = ControllerMessage> {
    prop_oneof![
        (any::<u16>(), arb_response())
            .prop_map(|(seq, response)| ControllerMessage::Reply { seq, response }),
        any::<i32>().prop_map(|position| ControllerMessage::Event(Event::MotionDone { position })),
        arb_fault_code().prop_map(|code| ControllerMessage::Event(Event::Fault { code })),
        arb_error_code().prop_map(ControllerMessage::FrameError),
    ]
}

fn arb_host_message() -> impl Strategy<Value = HostMessage> {
    (any::<u16>(), arb_request()).prop_map(|(seq, request)| HostMessage { seq, request })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]

    #[test]
    fn host_messages_round_trip(message in arb_host_message()) {
        let frames = decode_stream(&encode(&message));
        prop_assert_eq!(frames.len(), 1);
        let payload = frames[0].clone().unwrap();
        prop_assert_eq!(decode_payload::<HostMessage>(&payload).unwrap(), message);
    }

    #[test]
    fn controller_messages_round_trip(message in arb_controller_message()) {
        let frames = decode_stream(&encode(&message));
        prop_assert_eq!(frames.len(), 1);
        let payload = frames[0].clone().unwrap();
        prop_assert_eq!(decode_payload::<ControllerMessage>(&payload).unwrap(), message);
    }

    #[test]
    fn random_bytes_never_panic(garbage in proptest::collection::vec(any::<u8>(), 0..600)) {
        for result in decode_stream(&garbage).into_iter().flatten() {
            // Whatever passes the CRC by chance must still be rejected or read without panicking.
            let _ = decode_payload::<HostMessage>(&result);
            let _ = decode_payload::<ControllerMessage>(&result);
        }
        let mut controller = Controller::new(ControllerConfig::default());
        controller.receive(&garbage, 1_000, &mut NoHook);
        controller.tick(2_000_000);
        let mut out = [0u8; 4096];
        controller.pop_output(&mut out);
    }

    #[test]
    fn corrupted_frames_are_never_accepted(
        message in arb_host_message(),
        corruptions in proptest::collection::vec((any::<prop::sample::Index>(), 1u8..=255), 1..4),
    ) {
        let mut wire = encode(&message);
        let interior = wire.len() - 2;
        for (index, xor) in corruptions {
            let at = 1 + index.index(interior);
            wire[at] ^= xor;
        }
        prop_assume!(wire != encode(&message));
        for frame in decode_stream(&wire) {
            prop_assert!(frame.is_err(), "a corrupted frame was accepted: {:?}", frame);
        }
    }

    #[test]
    fn decoder_resynchronises_by_the_next_frame(
        garbage in proptest::collection::vec(any::<u8>(), 0..200),
        message in arb_host_message(),
    ) {
        let mut wire = garbage;
        wire.extend(encode(&message));
        let frames = decode_stream(&wire);
        let last = frames.last().cloned().expect("the frame ends in a delimiter");
        prop_assert_eq!(decode_payload::<HostMessage>(&last.unwrap()).unwrap(), message);
    }

    #[test]
    fn dropped_bytes_lose_at_most_the_damaged_frame(
        messages in proptest::collection::vec(arb_host_message(), 2..6),
        drop_at in any::<prop::sample::Index>(),
    ) {
        let mut wire: Vec<u8> = messages.iter().flat_map(encode).collect();
        wire.remove(drop_at.index(wire.len()));
        let decoded: Vec<HostMessage> = decode_stream(&wire)
            .into_iter()
            .filter_map(|f| f.ok().and_then(|p| decode_payload(&p).ok()))
            .collect();
        prop_assert!(decoded.len() >= messages.len() - 1);
        for message in decoded {
            prop_assert!(messages.contains(&message));
        }
    }
}

#[test]
fn over_long_frames_are_rejected_and_the_next_one_decodes() {
    let mut wire = vec![0x11u8; 500];
    let message = HostMessage {
        seq: 9,
        request: Request::Ping,
    };
    wire.extend(encode(&message));
    let frames = decode_stream(&wire);
    assert_eq!(frames[0], Err(FrameError::TooLong));
    assert_eq!(
        decode_payload::<HostMessage>(frames[1].as_ref().unwrap()).unwrap(),
        message
    );
}

#[test]
fn the_largest_message_fits_with_room_to_spare() {
    let worst = ControllerMessage::Reply {
        seq: u16::MAX,
        response: Response::Capabilities(Capabilities {
            protocol_version: u16::MAX,
            led_count: u16::MAX,
            steps_per_rev: u32::MAX,
            max_led_level: u16::MAX,
            has_trigger: true,
            max_frame: u16::MAX,
            max_speed_steps_per_s: u32::MAX,
            accel_steps_per_s2: u32::MAX,
            safety_timeout_ms: u32::MAX,
            identity: Identity {
                firmware_version: [u8::MAX; 3],
                build_id: u32::MAX,
                board_serial: [u8::MAX; 8],
                boot_count: u32::MAX,
            },
            session_resumed: true,
        }),
    };
    let mut payload = [0u8; 128];
    let len = postcard::to_slice(&worst, &mut payload).unwrap().len();
    assert!(len <= 63, "worst-case payload is {len} bytes");
    assert!(len <= MAX_PAYLOAD_LEN);
    assert!(encode(&worst).len() <= MAX_FRAME_LEN);
}
