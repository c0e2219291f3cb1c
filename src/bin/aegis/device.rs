//! `aegis devices` and `aegis doctor`.

use std::process::ExitCode;

use aegis::doctor::{self, Status};
use aegis::gpu::{list_adapters, Gpu, GpuOptions};

/// Options shared by every command that opens a device.
#[derive(clap::Args, Clone, Debug, Default)]
pub struct AdapterArgs {
    /// Adapter to use: a case-insensitive part of its name (see `aegis devices`); default: the
    /// AEGIS_ADAPTER environment variable, else the best adapter (discrete > integrated >
    /// virtual > CPU).
    #[arg(long, value_name = "NAME")]
    pub adapter: Option<String>,
}

impl AdapterArgs {
    /// Open the device these options ask for.
    pub fn open(&self) -> aegis::Result<Gpu> {
        Gpu::with_options(&GpuOptions {
            adapter: self.adapter.clone(),
            ..Default::default()
        })
    }
}

/// `aegis devices`
#[derive(clap::Args)]
pub struct DevicesArgs {
    /// Print JSON (a list of objects with name, backend, device_type, driver, ...).
    #[arg(long)]
    json: bool,
}

/// `aegis doctor`
#[derive(clap::Args)]
pub struct DoctorArgs {
    #[command(flatten)]
    adapter: AdapterArgs,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
}

fn yes(b: bool) -> &'static str {
    if b {
        "yes"
    } else {
        "no"
    }
}

pub fn devices(args: &DevicesArgs) -> anyhow::Result<ExitCode> {
    let list = list_adapters();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&list)?);
        return Ok(ExitCode::SUCCESS);
    }
    if list.is_empty() {
        return Err(aegis::Error::NoAdapter.into());
    }
    for (i, a) in list.iter().enumerate() {
        let c = &a.caps;
        println!("[{i}] {} ({}, {})", a.name, a.device_type, a.backend);
        println!("    driver: {} {}", a.driver, a.driver_info);
        println!(
            "    max storage binding {} MiB, max buffer {} MiB, {} workgroups/dim, {} invocations/workgroup, {} KiB workgroup memory",
            c.max_storage_binding >> 20,
            c.max_buffer >> 20,
            c.max_workgroups_per_dim,
            c.max_invocations_per_workgroup,
            c.max_workgroup_storage >> 10
        );
        println!(
            "    subgroups {} (size {}-{}), f32 atomics {}, f16 {}, timestamps {}",
            yes(c.subgroups),
            c.subgroup_size.0,
            c.subgroup_size.1,
            yes(c.f32_atomics),
            yes(c.f16),
            yes(c.timestamps)
        );
    }
    Ok(ExitCode::SUCCESS)
}

/// Which kernel variants the ops pick on `gpu` ([`aegis::gpu::KERNELS_ENV`]).
fn kernels(gpu: &aegis::Gpu) -> &'static str {
    if gpu.is_cpu() {
        "cpu (a CPU adapter's variants)"
    } else {
        "gpu (a GPU's variants)"
    }
}

pub fn doctor(args: &DoctorArgs) -> anyhow::Result<ExitCode> {
    let gpu = args.adapter.open()?;
    let checks = doctor::run_all(&gpu);
    let failed = checks.iter().any(|c| c.status == Status::Fail);
    if args.json {
        let v = serde_json::json!({
            "adapter": gpu.adapter(),
            "kernels": kernels(&gpu),
            "checks": checks,
            "ok": !failed,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        let a = gpu.adapter();
        println!(
            "adapter: {} ({}, driver {} {})",
            a.name, a.device_type, a.driver, a.driver_info
        );
        println!("kernels: {}", kernels(&gpu));
        for c in &checks {
            let tag = match c.status {
                Status::Pass => "PASS  ",
                Status::Fail => "FAIL  ",
                Status::Absent => "absent",
            };
            println!("{tag} {:<16} {}", c.name, c.detail);
            if let Some(r) = &c.remedy {
                println!("       remedy: {r}");
            }
        }
        println!(
            "{}",
            if failed {
                "doctor: FAILED"
            } else {
                "doctor: all checks passed"
            }
        );
    }
    Ok(if failed {
        ExitCode::FAILURE
    } else {
        ExitCode::SUCCESS
    })
}
