//! Detects a chessboard in each image given on the command line and prints what it found:
//! `cargo run -p calibration --example detect_images --release -- 9x6 images/*.jpg`.

use calibration::GrayImage;
use calibration::chessboard::{ChessboardPattern, detect_chessboard};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let pattern: ChessboardPattern = args.next().ok_or("usage: PATTERN IMAGE...")?.parse()?;
    for path in args {
        let image = image::open(&path)?.to_luma32f();
        let gray = GrayImage::new(image.width(), image.height(), image.into_raw());
        let started = std::time::Instant::now();
        match detect_chessboard(&gray, pattern) {
            Ok(d) => println!(
                "{path}: found, corner0 ({:.2}, {:.2}), residual {:.3} px, {:?}",
                d.corners[0].x,
                d.corners[0].y,
                d.refinement_residual_px,
                started.elapsed()
            ),
            Err(e) => println!("{path}: {e}"),
        }
    }
    Ok(())
}
