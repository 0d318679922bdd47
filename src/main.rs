//! `rig`: the operator's command. Parses the command line, sets up logging, and runs the
//! chosen command on a tokio runtime; errors are printed with their chain of causes.

use anyhow::Result;
use clap::Parser;
use mvps_rig::cli::{Cli, Command, LogFormat};
use mvps_rig::commands;
use std::process::ExitCode;
use tracing_subscriber::EnvFilter;

fn init_logging(verbose: u8, format: LogFormat) {
    let default = match verbose {
        // Unattended runs want their progress records without asking.
        0 if format == LogFormat::Json => "info",
        // Long reconstructions report their progress lines even when nobody asked for more.
        0 => "warn,mvps_rig::commands::reconstruct=info",
        1 => "info",
        _ => "debug",
    };
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(default));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        // Colour codes only for a person at a terminal, not in log files and the queue's logs.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()));
    match format {
        LogFormat::Text => builder.init(),
        LogFormat::Json => builder.json().init(),
    }
}

async fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Scan(mut args) => {
            // The global --store, unless scan's older --out spelling was given.
            args.out = args.out.or(cli.store);
            commands::scan::run(args).await
        }
        Command::Normals(args) => commands::normals::run(args),
        Command::Calibrate(args) => commands::calibrate::run(args).await,
        Command::Mvs(args) => commands::mvs::run(args),
        Command::Hull(args) => commands::hull::run(args),
        Command::Eval(args) => commands::eval::run(args),
        Command::Reconstruct(args) => commands::reconstruct::run(args),
        Command::TrainPs(args) => commands::train_ps::run(args),
        Command::Verify(args) => commands::verify::run(args),
        Command::Export(args) => commands::export::run(args),
        Command::Import(args) => commands::import::run(args),
        Command::Controller(args) => commands::controller::run(args).await,
        Command::Sim(args) => commands::sim::run(args).await,
        Command::Ports(args) => commands::ports::run(args),
        Command::Config(args) => commands::config::run(args),
        Command::Doctor(args) => commands::doctor::run(args, cli.store.as_deref()),
        Command::Report(args) => commands::report::run(args),
        Command::Queue(args) => commands::queue::run(args, cli.store.as_deref()).await,
    }
}

/// The error with its chain of causes, each cause shown once: library errors often already
/// quote their source in their own message.
fn describe(error: &anyhow::Error) -> String {
    let mut message = error.to_string();
    for cause in error.chain().skip(1) {
        let text = cause.to_string();
        if !message.contains(&text) {
            message.push_str(": ");
            message.push_str(&text);
        }
    }
    message
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    init_logging(cli.verbose, cli.log);
    let runtime = match tokio::runtime::Runtime::new() {
        Ok(runtime) => runtime,
        Err(e) => {
            eprintln!("error: cannot start the async runtime: {e}");
            return ExitCode::FAILURE;
        }
    };
    match runtime.block_on(run(cli)) {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("error: {}", describe(&error));
            ExitCode::FAILURE
        }
    }
}
