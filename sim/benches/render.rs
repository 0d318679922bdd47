//! Benchmark (not a test): time to render synthetic scans — the full 20 views × 96 LEDs at
//! 612×512 and the small scans CI uses — split into tracing, shading and sensor exposure.
//!
//! Run: `cargo bench -p sim --bench render [-- --quick]`. Prints figures; asserts nothing.

use sim::material::Material;
use sim::synthetic::{SyntheticScan, SyntheticScanConfig};
use std::time::Instant;

fn measure(label: &str, config: SyntheticScanConfig) {
    let started = Instant::now();
    let scan = SyntheticScan::new(&config).expect("scene");
    let setup = started.elapsed().as_secs_f64();
    let (mut trace_s, mut shade_s, mut expose_s) = (0.0, 0.0, 0.0);
    for view in 0..config.views {
        let t = Instant::now();
        let trace = scan.trace(view);
        trace_s += t.elapsed().as_secs_f64();
        for led in 0..config.lights {
            let t = Instant::now();
            let radiance = scan.radiance(&trace, led);
            shade_s += t.elapsed().as_secs_f64();
            let t = Instant::now();
            std::hint::black_box(
                scan.sensor
                    .expose(&radiance, (view * config.lights + led) as u64),
            );
            expose_s += t.elapsed().as_secs_f64();
        }
    }
    let total = started.elapsed().as_secs_f64();
    let frames = config.views * config.lights;
    println!(
        "{label:<44} {:>6.2} s total | setup {setup:.2} s, trace {:.3} s/view, shade {:.1} ms/frame, expose {:.1} ms/frame | {:.1} frames/s",
        total,
        trace_s / config.views as f64,
        shade_s / frames as f64 * 1e3,
        expose_s / frames as f64 * 1e3,
        frames as f64 / total,
    );
}

fn main() {
    let quick = std::env::args().any(|a| a == "--quick");
    println!("threads: {}", rayon::current_num_threads());
    let small = SyntheticScanConfig {
        views: 4,
        lights: 8,
        width: 64,
        height: 48,
        ..SyntheticScanConfig::default()
    };
    measure("CI scan: 4 views × 8 LEDs, 64×48, demo", small.clone());
    measure(
        "CI scan, glossy + 8-sample bounce",
        SyntheticScanConfig {
            material: Material::preset("glossy").unwrap(),
            shading: sim::render::ShadeOptions {
                shadows: true,
                interreflection_samples: 8,
            },
            ..small
        },
    );
    let reduced = SyntheticScanConfig {
        views: 12,
        lights: 24,
        width: 200,
        height: 160,
        ..SyntheticScanConfig::default()
    };
    measure("reduced: 12 views × 24 LEDs, 200×160, demo", reduced);
    if !quick {
        measure(
            "full: 20 views × 96 LEDs, 612×512, demo, diffuse",
            SyntheticScanConfig::default(),
        );
        measure(
            "full: 20 views × 96 LEDs, 612×512, demo, anisotropic",
            SyntheticScanConfig {
                material: Material::preset("anisotropic").unwrap(),
                ..SyntheticScanConfig::default()
            },
        );
    }
}
