//! The `aegis` command line: one module per subcommand.

mod demo;
mod device;
mod eval;
mod extract;
mod features;
mod info;
mod init;
mod pyramid;
mod synth;
mod train;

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
    /// The whole job on built-in synthetic rooms: train both stages of the tiny model and print
    /// recall@1/2/3 beside the "w/o attention" variant, the untrained model and a hand-crafted
    /// baseline.
    Demo(demo::Args),
    /// List every Vulkan adapter with its driver, limits and features.
    Devices(device::DevicesArgs),
    /// Self-test the chosen adapter; exits non-zero on any failure.
    Doctor(device::DoctorArgs),
    /// Recall@1/2/3 under the ScanNetPR protocol, of descriptors from a file or a built-in method.
    Eval(eval::Args),
    /// Write freshly initialised weights of the whole model (encoder, decoder, head).
    Init(init::Args),
    /// Descriptors of PLY clouds through the whole model, as float32 [N, D] .npy plus ids.
    Extract(extract::Args),
    /// The encoder's taps F2, F4, F5 (and their points) of a cloud, as safetensors.
    Features(features::Args),
    /// Train stage 1 (semantic segmentation) or stage 2 (place recognition head).
    Train(train::Args),
    /// Describe a PLY file: points, fields, colour and labels, bounding box.
    Info(info::Args),
    /// Grid-subsample a cloud on the device and write it in the ScanNetPR PLY layout.
    Subsample(pyramid::SubsampleArgs),
    /// Build the 5-level KPConv input pyramid of a cloud on the device and report it.
    Pyramid(pyramid::PyramidArgs),
    /// Calibrate the neighbour limits on a sample of a data set (written beside the data).
    Calibrate(pyramid::CalibrateArgs),
    /// Generate synthetic indoor rooms in the ScanNetPR layout.
    Synth(synth::Args),
}

/// Rust ignores SIGPIPE, so a write to a closed pipe (`aegis eval ... | head -1`) fails and
/// `println!` panics. Give the signal back its default action, as other Unix tools have it:
/// the process ends quietly when its reader has gone. Outputs on disk are written to a temp file
/// and renamed, so none is left half-written by it.
#[cfg(unix)]
fn default_sigpipe() {
    // SAFETY: called first in `main`, before any other thread exists; SIG_DFL is a valid
    // action for SIGPIPE and no handler of ours is replaced.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

#[cfg(not(unix))]
fn default_sigpipe() {}

/// Ctrl-C (SIGINT), SIGTERM and SIGHUP would end the process where it stands and leave the
/// hidden temporary file of a write in progress (a paper-size checkpoint is 140 MB) and the
/// demo's temporary data folder behind. The three signals are blocked in every thread (the
/// mask is inherited, so this must run before any thread starts) and one thread waits for
/// them: it removes the live temporaries ([`aegis::data::atomic::remove_live_temporaries`]),
/// then ends the process by the same signal with its default action, so the exit status is
/// what a shell expects of an interrupt (130 for Ctrl-C). Outputs already renamed into place
/// stay; an interrupted write leaves the old file as it was.
#[cfg(unix)]
fn clean_up_on_interrupt() {
    // SAFETY: plain libc calls on a zeroed, then initialised, signal set owned here; the
    // mask is changed before any other thread exists.
    let set = unsafe {
        let mut set: libc::sigset_t = std::mem::zeroed();
        libc::sigemptyset(&mut set);
        for sig in [libc::SIGINT, libc::SIGTERM, libc::SIGHUP] {
            libc::sigaddset(&mut set, sig);
        }
        if libc::pthread_sigmask(libc::SIG_BLOCK, &set, std::ptr::null_mut()) != 0 {
            return;
        }
        set
    };
    let waiter = std::thread::Builder::new()
        .name("aegis-interrupt".into())
        .spawn(move || {
            let mut sig: libc::c_int = 0;
            // SAFETY: `set` is a valid signal set; `sig` receives the signal number.
            if unsafe { libc::sigwait(&set, &mut sig) } != 0 {
                return;
            }
            aegis::data::atomic::remove_live_temporaries();
            // SAFETY: the signal gets its default action (end the process) and is unblocked
            // in this thread only, then raised here, so it ends the process now.
            unsafe {
                libc::signal(sig, libc::SIG_DFL);
                let mut one: libc::sigset_t = std::mem::zeroed();
                libc::sigemptyset(&mut one);
                libc::sigaddset(&mut one, sig);
                libc::pthread_sigmask(libc::SIG_UNBLOCK, &one, std::ptr::null_mut());
                libc::raise(sig);
            }
        });
    if waiter.is_err() {
        // No thread to act on them: give the signals back their default action.
        // SAFETY: as above, on the same valid set.
        unsafe {
            libc::pthread_sigmask(libc::SIG_UNBLOCK, &set, std::ptr::null_mut());
        }
    }
}

#[cfg(not(unix))]
fn clean_up_on_interrupt() {}

/// A count flag that must be at least 1 (`--batch`, `--max-tuples`, ...): clap's own range
/// check would say "0 is not in 1..18446744073709551615".
pub fn at_least_one<T: std::str::FromStr + TryFrom<u8> + PartialOrd>(s: &str) -> Result<T, String> {
    let one = T::try_from(1).map_err(|_| "a count".to_string())?;
    match s.trim().parse::<T>() {
        Ok(v) if v >= one => Ok(v),
        Ok(_) => Err("must be at least 1".into()),
        Err(_) => Err(format!("{s:?} is not a whole number")),
    }
}

/// Says on stderr which scenes of `split` of the data set at `data` other split lists name
/// too (a model trained on one split has seen them); nothing when the set cannot be opened,
/// which the command itself then reports.
pub fn note_shared_scenes(data: &std::path::Path, split: aegis::data::Split) {
    let Ok(set) = aegis::data::ScanNetPR::open(data) else {
        return;
    };
    let shared = set.shared_scenes(split);
    for (scene, other) in shared.iter().take(SHARED_LISTED) {
        eprintln!(
            "note: scene {scene} of the {} split is also listed in the {} split ({})",
            split.name(),
            other.name(),
            set.split_file(*other).display()
        );
    }
    if shared.len() > SHARED_LISTED {
        eprintln!(
            "note: and {} more scenes of the {} split are listed in another split too",
            shared.len() - SHARED_LISTED,
            split.name()
        );
    }
}

/// Shared scenes [`note_shared_scenes`] names one by one before it counts.
const SHARED_LISTED: usize = 5;

fn main() -> std::process::ExitCode {
    default_sigpipe();
    clean_up_on_interrupt();
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Demo(a) => demo::run_demo(a).map(|_| std::process::ExitCode::SUCCESS),
        Command::Devices(a) => device::devices(a),
        Command::Doctor(a) => device::doctor(a),
        Command::Eval(a) => eval::run(a).map(|_| std::process::ExitCode::SUCCESS),
        Command::Init(a) => init::run(a).map(|_| std::process::ExitCode::SUCCESS),
        Command::Extract(a) => extract::run(a),
        Command::Features(a) => features::run(a).map(|_| std::process::ExitCode::SUCCESS),
        Command::Train(a) => train::run(a).map(|_| std::process::ExitCode::SUCCESS),
        Command::Info(a) => info::run(a).map(|_| std::process::ExitCode::SUCCESS),
        Command::Subsample(a) => pyramid::subsample(a).map(|_| std::process::ExitCode::SUCCESS),
        Command::Pyramid(a) => pyramid::pyramid(a).map(|_| std::process::ExitCode::SUCCESS),
        Command::Calibrate(a) => pyramid::calibrate(a).map(|_| std::process::ExitCode::SUCCESS),
        Command::Synth(a) => synth::run(a).map(|_| std::process::ExitCode::SUCCESS),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
