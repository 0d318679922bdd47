//! The fuzz functions of the file formats, the link and `calibration.toml` (see `lib.rs`).

use std::path::Path;

/// Link bytes through the frame decoder, both message readers and the controller state machine
/// (which must answer garbage with errors, never panic or hang).
pub fn frame_decoder(data: &[u8]) {
    use firmware_protocol::{
        Controller, ControllerConfig, ControllerMessage, FrameDecoder, HostMessage, NoHook,
        decode_payload,
    };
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
}

/// A MAT-file (Level 5, compressed elements included), then what a reader does next with
/// each array.
pub fn mat(data: &[u8]) {
    if let Ok(arrays) = formats::matlab::read_mat(data) {
        for array in &arrays {
            let _ = array.to_matrix();
            let _ = array.get(&vec![0; array.dims.len()]);
        }
    }
}

/// PLY (even first byte) or OBJ (odd), then what callers do with a mesh they read: every
/// index a reader accepts must be in range.
pub fn mesh(data: &[u8]) {
    use formats::mesh::TriangleMesh;
    let Some((&selector, bytes)) = data.split_first() else {
        return;
    };
    let mesh = match selector % 2 {
        0 => TriangleMesh::parse_ply(bytes, Path::new("fuzz.ply")),
        _ => TriangleMesh::parse_obj(&String::from_utf8_lossy(bytes), Path::new("fuzz.obj")),
    };
    if let Ok(mut mesh) = mesh {
        let _ = mesh.bounds();
        let _ = mesh.vertex_normals();
        let _ = mesh.surface_area();
        mesh.remove_degenerate();
    }
}

/// The image loading path: a scan frame (even first byte; any format the decoder guesses,
/// checked against the width and height − 1 in the next two bytes before it is decoded, as the
/// scan store reads frames) or an `.npy` array (odd).
pub fn image(data: &[u8]) {
    let Some((&selector, rest)) = data.split_first() else {
        return;
    };
    match selector % 2 {
        0 => {
            let [width, height, bytes @ ..] = rest else {
                return;
            };
            let (width, height) = (u32::from(*width) + 1, u32::from(*height) + 1);
            if let Ok(image) = formats::png16::decode_sized(
                std::io::Cursor::new(bytes),
                Path::new("fuzz.png"),
                width,
                height,
            ) {
                assert_eq!((image.width(), image.height()), (width, height));
                let _ = formats::png16::to_mono16(&image);
            }
        }
        _ => {
            if let Ok((shape, values)) = formats::npy::parse_f32(rest, Path::new("fuzz.npy")) {
                assert_eq!(shape.iter().product::<usize>(), values.len());
            }
        }
    }
}

/// DiLiGenT's `light_directions.txt` / `light_intensities.txt`: rows of three finite numbers,
/// or an error naming the line.
pub fn diligent_text(data: &[u8]) {
    let text = String::from_utf8_lossy(data);
    if let Ok(rows) = formats::diligent::parse_rows(&text, Path::new("light_directions.txt")) {
        assert!(rows.iter().flatten().all(|v| v.is_finite()));
    }
}

/// `calibration.toml`: what the reader accepts must be valid and must survive the program's
/// own write and read back.
pub fn calibration_toml(data: &[u8]) {
    use calibration::file::CalibrationFile;
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let path = Path::new("calibration.toml");
    if let Ok(file) = CalibrationFile::from_toml(text, path) {
        assert!(file.validate().is_ok());
        let written = file.to_toml();
        if let Err(e) = CalibrationFile::from_toml(&written, path) {
            panic!("a file read as valid fails when written and read again: {e}\n{written}");
        }
    }
}
