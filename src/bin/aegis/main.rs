//! The `aegis` command line: one module per subcommand.

mod device;

use clap::{Parser, Subcommand};

/// AEGIS-Net indoor place recognition on any Vulkan device (GPU or Mesa's lavapipe).
#[derive(Parser)]
#[command(name = "aegis", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// List every Vulkan adapter with its driver, limits and features.
    Devices(device::DevicesArgs),
    /// Self-test the chosen adapter; exits non-zero on any failure.
    Doctor(device::DoctorArgs),
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Devices(a) => device::devices(a),
        Command::Doctor(a) => device::doctor(a),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
