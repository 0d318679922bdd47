//! `rig train-ps`: trains the learned photometric-stereo prior (CNN-PS) from scratch on
//! synthetic observation maps and saves its weights with burn's recorder, plus a sidecar
//! `.txt` that records the command, seed, steps, training time and final figures, so the
//! committed weights can be reproduced.

use super::args::ComputeDeviceArg;
use crate::training::Synthesizer;
use anyhow::{Context, Result, bail};
use clap::Args;
use reconstruction::priors::cnn::{ComputeDevice, TrainConfig, TrainLoss, TrainProgress, train};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Arguments of `rig train-ps`.
#[derive(Debug, Args)]
#[command(after_help = "\
The training data are made on the fly from the seed alone: random normals facing the camera
(up to 89° from the view axis, half of them spread as an object's pixels have them),
DiLiGenT-like light sets (72–96 lights within 35–60° of the view axis) and the rig's dome
(16–96 LEDs: the full dome and the subsets a scan may light),
Lambertian / GGX isotropic and anisotropic / metal / mixed BRDFs (the simulator's), cast
shadows (small cones about a light and wide walls along the surface's horizon), inter-
reflection, sensor noise and saturation. Weights are saved every --report-every steps, so an
interrupted run leaves its latest checkpoint.

The committed models/cnn-ps.bin, in four runs (models/cnn-ps.txt records them all):
  cargo run --release -- train-ps --out models/cnn-ps.bin --seed 1 --steps 24000 --batch 256 \
      --learning-rate 0.002 --weight-decay 0.00001 --loss cosine --device cpu
  (3221 s on 2 CPU cores, partly shared, before the horizon walls were in the data and before
  the network was told the robust fit), then
  cargo run --release -- train-ps --init models/cnn-ps.bin --out models/cnn-ps.bin --seed 3 \
      --steps 4000 --learning-rate 0.0005 --loss cosine --device cpu
  (868 s on 2 CPU cores, shared with a reconstruction), then, told the fit,
  cargo run --release -- train-ps --init models/cnn-ps.bin --out models/cnn-ps.bin --seed 6 \
      --steps 6000 --learning-rate 0.001 --loss cosine --device cpu
  (692 s), and with the chord loss
  cargo run --release -- train-ps --init models/cnn-ps.bin --out models/cnn-ps.bin --seed 7 \
      --steps 6000 --learning-rate 0.001 --device cpu
  (758 s)")]
pub struct TrainPsArgs {
    /// Where to write the weights (burnpack); a `.txt` beside it records how they were made.
    #[arg(long, default_value = reconstruction::priors::cnn::COMMITTED_WEIGHTS)]
    pub out: PathBuf,
    /// Seed of the initialisation and of the synthetic data (with --init, of the data only).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Optimiser steps (the committed weights' 24 000: validation was still falling at 4 000).
    #[arg(long, default_value_t = 24_000)]
    pub steps: usize,
    /// Pixels per step.
    #[arg(long, default_value_t = 256)]
    pub batch: usize,
    /// Adam's initial learning rate (cosine decay to a tenth).
    #[arg(long, default_value_t = 2e-3)]
    pub learning_rate: f64,
    /// L2 penalty on the weights (Adam weight decay; the paper's eq. 4).
    #[arg(long, default_value_t = 1e-5)]
    pub weight_decay: f32,
    /// Where to train: cpu (burn's flex backend) or wgpu.
    #[arg(long, value_enum, default_value_t = ComputeDeviceArg::Cpu)]
    pub device: ComputeDeviceArg,
    /// Start from these weights instead of a fresh initialisation (train a network further;
    /// it may be --out itself). Their `.txt` record, where there is one, is kept in the new one.
    #[arg(long, value_name = "WEIGHTS")]
    pub init: Option<PathBuf>,
    /// What is minimised: the chord between predicted and true normal (nearly their angle),
    /// or 1 − cos of it (the angle squared, halved; the committed weights' first three runs).
    #[arg(long, value_enum, default_value_t = LossArg::Chord)]
    pub loss: LossArg,
    /// Print progress and save a checkpoint every this many steps.
    #[arg(long, default_value_t = 100)]
    pub report_every: usize,
}

/// `--loss`: [`TrainLoss`] on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum LossArg {
    /// |n̂ − n| = 2 sin(θ/2).
    Chord,
    /// 1 − cos θ.
    Cosine,
}

impl LossArg {
    fn name(self) -> &'static str {
        match self {
            LossArg::Chord => "chord",
            LossArg::Cosine => "cosine",
        }
    }
}

/// Runs `rig train-ps`.
pub fn run(args: TrainPsArgs) -> Result<()> {
    if args.steps == 0 || args.batch == 0 {
        bail!("--steps and --batch must be at least 1");
    }
    let config = TrainConfig {
        steps: args.steps,
        batch: args.batch,
        seed: args.seed,
        learning_rate: args.learning_rate,
        weight_decay: args.weight_decay,
        init_weights: args.init.clone(),
        loss: match args.loss {
            LossArg::Chord => TrainLoss::Chord,
            LossArg::Cosine => TrainLoss::Cosine,
        },
    };
    // Read before the first checkpoint, which may overwrite it (--init the same as --out).
    let lineage = args.init.as_deref().map(earlier_record).transpose()?;
    let mut command = format!(
        "rig train-ps --out {} --seed {} --steps {} --batch {} --learning-rate {} --weight-decay {} --loss {} --device {}",
        args.out.display(),
        args.seed,
        args.steps,
        args.batch,
        args.learning_rate,
        args.weight_decay,
        args.loss.name(),
        match ComputeDevice::from(args.device) {
            ComputeDevice::Cpu => "cpu",
            ComputeDevice::Wgpu => "wgpu",
        }
    );
    if let Some(init) = &args.init {
        command.push_str(&format!(" --init {}", init.display()));
    }
    println!("{command}");
    let started = Instant::now();
    let device = ComputeDevice::from(args.device).device();
    let mut last: Option<TrainProgress> = None;
    train(
        &config,
        &device,
        Synthesizer::new,
        args.report_every,
        |progress, net| {
            let remaining = (args.steps - progress.step) as f64 / progress.steps_per_s.max(1e-9);
            println!(
                "step {:>6}/{}  loss {:.5}  validation {:.2}°  {:.2} steps/s  ETA {:.0} s",
                progress.step,
                args.steps,
                progress.loss,
                progress.validation_deg,
                progress.steps_per_s,
                remaining
            );
            net.save(&args.out)?;
            write_sidecar(
                &args,
                &command,
                lineage.as_deref(),
                progress,
                started.elapsed().as_secs_f64(),
            )?;
            last = Some(*progress);
            Ok(())
        },
    )?;
    if let Some(progress) = last {
        println!(
            "trained in {:.0} s; final loss {:.5}, validation {:.2}°; wrote {}",
            started.elapsed().as_secs_f64(),
            progress.loss,
            progress.validation_deg,
            args.out.display()
        );
    }
    Ok(())
}

/// What `--init WEIGHTS` started from, for the new record: the record beside those weights,
/// indented, or a line saying there is none (a missing weights file is refused by the
/// training's load, which names it).
fn earlier_record(init: &Path) -> Result<String> {
    let record = init.with_extension("txt");
    let earlier = match std::fs::read_to_string(&record) {
        Ok(text) => text.lines().map(|line| format!("  {line}\n")).collect(),
        Err(error) if error.kind() == std::io::ErrorKind::NotFound => {
            format!("  (no record: {} does not exist)\n", record.display())
        }
        Err(error) => return Err(error).with_context(|| format!("reading {}", record.display())),
    };
    Ok(format!("started from {}:\n{earlier}", init.display()))
}

/// The record of how the weights were made, beside them (after `lineage`, what `--init`
/// started from).
fn write_sidecar(
    args: &TrainPsArgs,
    command: &str,
    lineage: Option<&str>,
    progress: &TrainProgress,
    elapsed_s: f64,
) -> Result<()> {
    let mut text = format!(
        "CNN-PS weights (burnpack), made by:\n  {command}\nsteps done: {} of {}\ntraining time: {elapsed_s:.0} s ({:.2} steps/s, {} threads)\nloss ({}, mean of the last {} steps): {:.5}\nvalidation (512 synthetic pixels, no dropout): {:.2}° mean angular error\n",
        progress.step,
        args.steps,
        progress.steps_per_s,
        rayon::current_num_threads(),
        match args.loss {
            LossArg::Chord => "chord |n - n_true|",
            LossArg::Cosine => "1 - cos",
        },
        args.report_every,
        progress.loss,
        progress.validation_deg,
    );
    if let Some(lineage) = lineage {
        text.push_str(lineage);
    }
    reconstruction::files::write_atomically(&args.out.with_extension("txt"), text.as_bytes())
}
