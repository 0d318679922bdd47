//! Benchmark (not a test): round-trip latency and command throughput of the real serial driver
//! against the simulated controller over a pseudo-terminal, on a clean and on a noisy line.
//!
//! Run: `cargo bench -p sim --bench controller_link`. Prints figures; asserts nothing.

use firmware_protocol::ControllerConfig;
use rig::{ControllerOptions, SerialController};
use sim::{FaultInjection, SimController, SimControllerConfig};
use std::time::{Duration, Instant};

const PINGS: usize = 5_000;
const COMMANDS: usize = 10_000;

fn percentile(sorted: &[Duration], p: f64) -> f64 {
    let index = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[index].as_secs_f64() * 1e6
}

async fn measure(label: &str, faults: FaultInjection) {
    let sim = SimController::start(SimControllerConfig {
        controller: ControllerConfig::default(),
        faults,
        link_dir: None,
    })
    .expect("pty");
    let port = sim.path().to_str().unwrap().parse().unwrap();
    let rig = SerialController::connect(port, ControllerOptions::default())
        .await
        .expect("connect");

    let mut rtts = Vec::with_capacity(PINGS);
    for _ in 0..PINGS {
        rtts.push(rig.ping().await.expect("ping"));
    }
    rtts.sort();

    let started = Instant::now();
    for i in 0..COMMANDS {
        let led = (i % 96) as u16;
        rig.set_led(led, if i % 2 == 0 { 1000 } else { 0 })
            .await
            .expect("set_led");
    }
    let elapsed = started.elapsed().as_secs_f64();
    let stats = rig.stats();
    println!(
        "{label:<28} RTT µs: p50 {:>6.0}  p90 {:>6.0}  p99 {:>7.0}  max {:>7.0} | {:>6.0} commands/s | {} retransmits",
        percentile(&rtts, 0.5),
        percentile(&rtts, 0.9),
        percentile(&rtts, 0.99),
        percentile(&rtts, 1.0),
        COMMANDS as f64 / elapsed,
        stats.retransmits,
    );
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() {
    println!("{PINGS} pings, then {COMMANDS} SetLight commands, one in flight, over a pty");
    measure("clean line", FaultInjection::default()).await;
    measure(
        "1 % corrupt + 1 % dropped",
        FaultInjection {
            corrupt_rate: 0.01,
            drop_rate: 0.01,
            seed: 7,
            ..Default::default()
        },
    )
    .await;
}
