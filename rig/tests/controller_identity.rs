//! What the host driver does with the controller's identity: a controller of another protocol
//! version is refused with both versions named, a version 1 controller (which only refused) too,
//! and the first connect waits for a board that answers late (one that resets on open).
//!
//! The controller here is a scripted fake on a pseudo-terminal that speaks the real framing:
//! these are the answers of firmware this program was not built with.

use firmware_protocol::{
    ControllerConfig, ControllerMessage, ErrorCode, FrameDecoder, HostMessage, MAX_FRAME_LEN,
    Request, Response, decode_payload, encode_frame,
};
use rig::{ControllerError, ControllerOptions, SerialController};
use serialport::{SerialPort, TTYPort};
use std::io::{Read, Write};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// A fake controller answering each `Hello` with `answer(request)`, silent for `deaf_for`.
struct Fake {
    path: PathBuf,
    stop: Arc<AtomicBool>,
    _slave: TTYPort,
}

impl Fake {
    fn start(deaf_for: Duration, answer: impl Fn(Request) -> Response + Send + 'static) -> Fake {
        let (mut master, slave) = TTYPort::pair().expect("a pty pair");
        master.set_timeout(Duration::from_millis(5)).unwrap();
        let path = PathBuf::from(slave.name().expect("pty name"));
        let stop = Arc::new(AtomicBool::new(false));
        let thread_stop = Arc::clone(&stop);
        std::thread::spawn(move || {
            let started = Instant::now();
            let mut decoder = FrameDecoder::new();
            let mut buf = [0u8; 256];
            while !thread_stop.load(Ordering::SeqCst) {
                let n = master.read(&mut buf).unwrap_or(0);
                if started.elapsed() < deaf_for {
                    continue; // still "booting": the bytes are lost
                }
                for &byte in &buf[..n] {
                    let Some(Ok(payload)) = decoder.push(byte) else {
                        continue;
                    };
                    let Ok(message) = decode_payload::<HostMessage>(payload) else {
                        continue;
                    };
                    let reply = ControllerMessage::Reply {
                        seq: message.seq,
                        response: answer(message.request),
                    };
                    let mut frame = [0u8; MAX_FRAME_LEN];
                    let len = encode_frame(&reply, &mut frame).unwrap();
                    let _ = master.write_all(&frame[..len]);
                }
            }
        });
        Fake {
            path,
            stop,
            _slave: slave,
        }
    }
}

impl Drop for Fake {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
    }
}

async fn connect(
    fake: &Fake,
    connect_timeout: Duration,
) -> Result<SerialController, ControllerError> {
    let port = fake.path.to_str().unwrap().parse().unwrap();
    SerialController::connect(
        port,
        ControllerOptions {
            connect_timeout,
            ..ControllerOptions::default()
        },
    )
    .await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_controller_of_another_protocol_version_is_refused_naming_both_versions() {
    let fake = Fake::start(Duration::ZERO, |_| Response::ProtocolMismatch {
        protocol_version: 3,
    });
    let error = connect(&fake, Duration::from_secs(2)).await.err().unwrap();
    assert!(
        matches!(
            error,
            ControllerError::ProtocolMismatch {
                host_version: 2,
                ..
            }
        ),
        "{error:?}"
    );
    let message = error.to_string();
    assert!(
        message.contains("protocol version 3") && message.contains("version 2"),
        "{message}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_version_1_controller_that_only_refuses_is_named_as_such() {
    let fake = Fake::start(Duration::ZERO, |_| {
        Response::Error(ErrorCode::VersionMismatch)
    });
    let message = connect(&fake, Duration::from_secs(2))
        .await
        .err()
        .unwrap()
        .to_string();
    assert!(message.contains("protocol version 1"), "{message}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_first_connect_waits_for_a_board_that_resets_when_its_port_opens() {
    let caps = |request| match request {
        Request::Hello { .. } => Response::Capabilities(ControllerConfig::default().capabilities()),
        _ => Response::Ack,
    };
    // Deaf for 1.5 s: longer than one Hello's 10 × 100 ms of attempts.
    let fake = Fake::start(Duration::from_millis(1500), caps);
    let started = Instant::now();
    let rig = connect(&fake, Duration::from_secs(5))
        .await
        .expect("the driver keeps greeting until the board answers");
    assert!(started.elapsed() >= Duration::from_millis(1400));
    assert_eq!(rig.capabilities().led_count, 96);

    let fake = Fake::start(Duration::from_secs(60), caps);
    let started = Instant::now();
    let error = connect(&fake, Duration::from_secs(2)).await.err().unwrap();
    assert!(
        matches!(error, ControllerError::NoAnswer { .. }),
        "{error:?}"
    );
    assert!(
        started.elapsed() < Duration::from_secs(4),
        "gave up at connect_timeout"
    );
}
