//! Prints the byte-level examples of PROTOCOL.md (run `cargo run -p firmware-protocol --example vectors`).
use firmware_protocol::*;

fn show<T: serde::Serialize + core::fmt::Debug>(m: &T) {
    let mut out = [0u8; MAX_FRAME_LEN];
    let n = encode_frame(m, &mut out).unwrap();
    let mut payload = [0u8; 64];
    let p = postcard::to_slice(m, &mut payload).unwrap().len();
    let hex = |b: &[u8]| {
        b.iter()
            .map(|x| format!("{x:02X}"))
            .collect::<Vec<_>>()
            .join(" ")
    };
    println!(
        "{m:?}\n  payload: {}\n  frame:   {}",
        hex(&payload[..p]),
        hex(&out[..n])
    );
}

fn main() {
    show(&HostMessage {
        seq: 1,
        request: Request::Hello {
            protocol_version: PROTOCOL_VERSION,
            session: 0x12345678,
        },
    });
    show(&HostMessage {
        seq: 2,
        request: Request::Home,
    });
    show(&HostMessage {
        seq: 3,
        request: Request::MoveTo {
            position_steps: 8000,
        },
    });
    show(&HostMessage {
        seq: 4,
        request: Request::SetLight {
            led: 17,
            level: 4095,
        },
    });
    show(&HostMessage {
        seq: 300,
        request: Request::QueryStatus,
    });
    show(&ControllerMessage::Reply {
        seq: 1,
        response: Response::Capabilities(ControllerConfig::default().capabilities()),
    });
    show(&ControllerMessage::Reply {
        seq: 3,
        response: Response::Ack,
    });
    show(&ControllerMessage::Reply {
        seq: 3,
        response: Response::Error(ErrorCode::NotHomed),
    });
    show(&ControllerMessage::Event(Event::MotionDone {
        position: 8000,
    }));
    show(&ControllerMessage::Reply {
        seq: 300,
        response: Response::Status(Status {
            position: 8000,
            target: 8000,
            moving: false,
            homed: true,
            lit: Some(17),
            lit_count: 1,
            faults: Faults(0),
        }),
    });
    show(&ControllerMessage::FrameError(ErrorCode::BadCrc));
}
