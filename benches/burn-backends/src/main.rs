//! Probe: which burn 0.22 backend trains a small MLP fastest on this machine.
//!
//! The MLP is the shape later reconstruction stages use (an SDF network: 3 inputs, four hidden
//! layers, softplus), fitted to the signed distance of a sphere with Adam. For each backend the
//! probe reports training steps per second and samples per second after a warm-up, plus the final
//! loss so a backend that computes garbage fast is caught.
//!
//! Run: `cargo run --release -- [flex] [wgpu] [--steps N] [--batch B] [--width W]`.
//! The CubeCL `cpu` backend is not probed: its build script downloads an LLVM bundle from the
//! internet, which this machine cannot reach.

use burn::nn::{Linear, LinearConfig};
use burn::optim::{AdamConfig, GradientsParams};
use burn::prelude::*;
use burn::tensor::activation::softplus;
use burn::tensor::{Distribution, DeviceKind};
use std::time::Instant;

#[derive(Module, Debug)]
struct SdfMlp {
    layers: Vec<Linear>,
    output: Linear,
}

impl SdfMlp {
    fn new(width: usize, hidden_layers: usize, device: &Device) -> Self {
        let mut layers = vec![LinearConfig::new(3, width).init(device)];
        for _ in 1..hidden_layers {
            layers.push(LinearConfig::new(width, width).init(device));
        }
        Self { layers, output: LinearConfig::new(width, 1).init(device) }
    }

    fn forward(&self, points: Tensor<2>) -> Tensor<2> {
        let mut x = points;
        for layer in &self.layers {
            x = softplus(layer.forward(x), 100.0);
        }
        self.output.forward(x)
    }
}

struct Figures {
    backend: String,
    init_s: f64,
    steps_per_s: f64,
    samples_per_s: f64,
    infer_points_per_s: f64,
    final_loss: f32,
}

fn probe(name: &str, device: Device, steps: usize, batch: usize, width: usize) -> Figures {
    let start = Instant::now();
    let device = device.autodiff();
    let mut model = SdfMlp::new(width, 4, &device);
    let mut optim = AdamConfig::new().init();
    let radius = 0.5f32;
    let mut step = |model: SdfMlp| -> (SdfMlp, f32) {
        let points = Tensor::<2>::random([batch, 3], Distribution::Uniform(-1.0, 1.0), &device);
        let target = points.clone().powi_scalar(2).sum_dim(1).sqrt().sub_scalar(radius);
        let loss = (model.forward(points) - target).powi_scalar(2).mean();
        let loss_value = loss.clone().into_scalar::<f32>();
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        (optim.step(1e-3, model, grads), loss_value)
    };
    // Warm-up: kernel compilation and autotuning happen here, not in the timed loop.
    for _ in 0..5 {
        model = step(model).0;
    }
    let init_s = start.elapsed().as_secs_f64();
    let timed = Instant::now();
    let mut loss = f32::NAN;
    for _ in 0..steps {
        let (next, value) = step(model);
        model = next;
        loss = value;
    }
    let elapsed = timed.elapsed().as_secs_f64();

    let inference = model.valid();
    let infer_batch = 65_536;
    let inner = device.clone();
    let points = Tensor::<2>::random([infer_batch, 3], Distribution::Uniform(-1.0, 1.0), &inner);
    let _ = inference.forward(points.clone()).sum().into_scalar::<f32>();
    let infer_start = Instant::now();
    let reps = 5;
    for _ in 0..reps {
        let _ = inference.forward(points.clone()).sum().into_scalar::<f32>();
    }
    let infer_s = infer_start.elapsed().as_secs_f64();

    Figures {
        backend: name.to_string(),
        init_s,
        steps_per_s: steps as f64 / elapsed,
        samples_per_s: (steps * batch) as f64 / elapsed,
        infer_points_per_s: (reps * infer_batch) as f64 / infer_s,
        final_loss: loss,
    }
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let value_of = |flag: &str, default: usize| {
        args.iter()
            .position(|a| a == flag)
            .and_then(|i| args.get(i + 1))
            .and_then(|v| v.parse().ok())
            .unwrap_or(default)
    };
    let steps = value_of("--steps", 200);
    let batch = value_of("--batch", 4096);
    let width = value_of("--width", 128);
    let mut backends: Vec<&str> = args
        .iter()
        .map(String::as_str)
        .filter(|a| matches!(*a, "flex" | "wgpu"))
        .collect();
    if backends.is_empty() {
        backends = vec!["flex", "wgpu"];
    }
    println!("MLP 3→{width}×4→1 softplus(β=100), Adam, batch {batch}, {steps} timed steps");
    println!("{:<6} {:>8} {:>10} {:>14} {:>16} {:>12}", "backend", "init_s", "steps/s", "samples/s", "infer pts/s", "final loss");
    for name in backends {
        let device = match name {
            "flex" => Device::flex(),
            _ => Device::wgpu(DeviceKind::DefaultDevice),
        };
        let f = probe(name, device, steps, batch, width);
        println!(
            "{:<6} {:>8.2} {:>10.1} {:>14.0} {:>16.0} {:>12.2e}",
            f.backend, f.init_s, f.steps_per_s, f.samples_per_s, f.infer_points_per_s, f.final_loss
        );
    }
}
