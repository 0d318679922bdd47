//! Fuzz target: arbitrary bytes through the frame decoder, both message readers, and the
//! controller state machine (which must answer garbage with errors, never panic or hang).
//!
//! Run: `cd firmware-protocol/fuzz && RUSTC_BOOTSTRAP=1 cargo fuzz run decoder`
//! (`RUSTC_BOOTSTRAP` lets cargo-fuzz's nightly flags through on a stable toolchain).
#![no_main]

use firmware_protocol::{
    Controller, ControllerConfig, ControllerMessage, FrameDecoder, HostMessage, NoHook,
    decode_payload,
};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let mut decoder = FrameDecoder::new();
    for &byte in data {
        if let Some(Ok(payload)) = decoder.push(byte) {
            let _ = decode_payload::<HostMessage>(payload);
            let _ = decode_payload::<ControllerMessage>(payload);
        }
    }
    let _ = decoder.end_frame();

    let mut controller = Controller::new(ControllerConfig::default());
    // Split the input so frames also straddle receive calls, with time passing between them.
    let (first, second) = data.split_at(data.len() / 2);
    controller.receive(first, 1_000, &mut NoHook);
    controller.receive(second, 50_000, &mut NoHook);
    controller.tick(60_000_000);
    let mut out = [0u8; 2048];
    while controller.pop_output(&mut out) > 0 {}
});
