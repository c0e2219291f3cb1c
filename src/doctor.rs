//! Self-tests of an adapter, run by `aegis doctor` and by the test suite: known values from a
//! kernel, an exact 200,000-trip loop (Debian 12's Mesa 22.3 lavapipe stops at 65,535), a grid
//! past 65,535 workgroups, and each optional feature aegis uses.

use crate::gpu::{Access, Gpu, Kernel, Shader};
use crate::ops::elementwise;
use crate::Result;

/// Outcome of one check.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize)]
pub enum Status {
    /// Works.
    Pass,
    /// Broken; aegis would compute wrong results or fail.
    Fail,
    /// Not present on this adapter; the fallback path is used (not a failure).
    Absent,
}

/// One self-test result.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Check {
    /// Short name, e.g. "loop-200000".
    pub name: &'static str,
    /// Pass, fail or absent.
    pub status: Status,
    /// What was seen.
    pub detail: String,
    /// What to do when it failed.
    pub remedy: Option<String>,
}

impl Check {
    fn from(
        name: &'static str,
        r: Result<std::result::Result<String, String>>,
        remedy: &str,
    ) -> Check {
        match r {
            Ok(Ok(detail)) => Check {
                name,
                status: Status::Pass,
                detail,
                remedy: None,
            },
            Ok(Err(detail)) => Check {
                name,
                status: Status::Fail,
                detail,
                remedy: Some(remedy.to_string()),
            },
            Err(e) => Check {
                name,
                status: Status::Fail,
                detail: e.to_string(),
                remedy: Some(remedy.to_string()),
            },
        }
    }

    fn absent(name: &'static str, detail: &str) -> Check {
        Check {
            name,
            status: Status::Absent,
            detail: detail.to_string(),
            remedy: None,
        }
    }
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    n: u32,
    seed: u32,
    _pad: [u32; 2],
}

fn params(n: u32, seed: u32) -> Params {
    Params {
        n,
        seed,
        _pad: [0; 2],
    }
}

const KNOWN: Kernel = Kernel {
    shader: Shader::Doctor,
    entry: "known_values",
    bindings: &[Access::Uniform, Access::Read, Access::ReadWrite],
    workgroup: 64,
};
const LOOP: Kernel = Kernel {
    shader: Shader::Doctor,
    entry: "loop_count",
    bindings: &[Access::Uniform, Access::ReadWrite],
    workgroup: 1,
};
const SUBGROUP: Kernel = Kernel {
    shader: Shader::DoctorSubgroup,
    entry: "subgroup_check",
    bindings: &[Access::Uniform, Access::Read, Access::ReadWrite],
    workgroup: 64,
};
const ATOMIC: Kernel = Kernel {
    shader: Shader::DoctorAtomic,
    entry: "atomic_sum",
    bindings: &[Access::Uniform, Access::Read, Access::ReadWrite],
    workgroup: 64,
};
const HALF: Kernel = Kernel {
    shader: Shader::DoctorF16,
    entry: "half_double",
    bindings: &[Access::Uniform, Access::Read, Access::ReadWrite],
    workgroup: 64,
};

/// Trips of the loop test: past Mesa 22.3's silent cut at 65,535.
pub const LOOP_TRIPS: u32 = 200_000;

const MESA_REMEDY: &str = "the Vulkan driver cuts long shader loops short (Debian 12's Mesa 22.3 lavapipe stops at 65,535 trips): install Mesa 25, e.g. `apt-get install -t bookworm-backports mesa-vulkan-drivers` (see .ci/install-lavapipe)";

/// `out[i] = 2 x[i] + i` on 1,031 elements, compared exactly.
pub fn known_values(gpu: &Gpu) -> Result<std::result::Result<String, String>> {
    let n = 1031u32;
    let x: Vec<f32> = (0..n).map(|i| (i as f32) * 0.25 - 100.0).collect();
    let xt = gpu.upload(&x, &[n as usize])?;
    let out = gpu.empty(&[n as usize], crate::gpu::DType::F32)?;
    let mut r = gpu.recorder("doctor known values");
    elementwise::fill(&mut r, &out, f32::NAN)?;
    r.dispatch(&KNOWN, &[], &params(n, 0), &[xt.bind(), out.bind()], n)?;
    r.submit()?;
    let got: Vec<f32> = gpu.read(&out)?;
    let bad = (0..n as usize)
        .filter(|&i| got[i] != 2.0 * x[i] + i as f32)
        .count();
    Ok(if bad == 0 {
        Ok(format!("{n} values exact"))
    } else {
        Err(format!("{bad} of {n} values wrong"))
    })
}

/// The LCG the loop kernel runs, replayed on the host: the checksum it leaves after `trips`
/// trips from `seed`.
pub fn lcg(seed: u32, trips: u32) -> u32 {
    (0..trips).fold(seed, |a, _| {
        a.wrapping_mul(1664525).wrapping_add(1013904223)
    })
}

/// One invocation loops `trips` times; count and checksum must be exact.
pub fn loop_trips(gpu: &Gpu, trips: u32) -> Result<std::result::Result<String, String>> {
    let out = gpu.upload(&[u32::MAX, 0u32], &[2])?;
    gpu.run(&LOOP, &[], &params(trips, 12345), &[out.bind()], 1)?;
    let got: Vec<u32> = gpu.read(&out)?;
    Ok(loop_verdict(trips, [got[0], got[1]]))
}

/// What [`loop_trips`] says of a kernel asked for `trips` trips (seed 12345) that counted
/// `got[0]` trips and left the checksum `got[1]`: exact, or the trips the driver ran.
pub fn loop_verdict(trips: u32, got: [u32; 2]) -> std::result::Result<String, String> {
    let want = lcg(12345, trips);
    if got == [trips, want] {
        Ok(format!("{trips} trips exact"))
    } else {
        Err(format!(
            "asked for {trips} loop trips, the driver ran {} (checksum {})",
            got[0],
            if got[1] == want { "right" } else { "wrong" }
        ))
    }
}

/// A fill over more than 65,535 workgroups: the 2-D grid split must cover every element.
pub fn big_grid(gpu: &Gpu) -> Result<std::result::Result<String, String>> {
    let n = 65_536 * 256 + 7;
    let t = gpu.zeros(&[n], crate::gpu::DType::F32)?;
    let mut r = gpu.recorder("doctor big grid");
    elementwise::fill(&mut r, &t, 3.0)?;
    r.submit()?;
    let got: Vec<f32> = gpu.read(&t)?;
    let bad = got.iter().filter(|&&v| v != 3.0).count();
    Ok(if bad == 0 {
        Ok(format!("{n} elements over {} workgroups", n.div_ceil(256)))
    } else {
        Err(format!("{bad} of {n} elements unwritten"))
    })
}

/// Subgroup broadcast and sum agree with the host over every subgroup.
pub fn subgroups(gpu: &Gpu) -> Result<std::result::Result<String, String>> {
    let n = 200usize;
    let x: Vec<f32> = (0..n).map(|i| (i % 17) as f32).collect();
    let xt = gpu.upload(&x, &[n])?;
    let out = gpu.empty(&[4 * n], crate::gpu::DType::F32)?;
    gpu.run(
        &SUBGROUP,
        &[],
        &params(n as u32, 0),
        &[xt.bind(), out.bind()],
        n as u32,
    )?;
    let got: Vec<f32> = gpu.read(&out)?;
    let size = got[3] as usize;
    for i in 0..n {
        // Each invocation's own size (a device may vary it between workgroups), its subgroup
        // taken as the run of invocations from i - lane, which never leaves the workgroup of 64
        // (a subgroup wider than that holds just the workgroup).
        let size = got[4 * i + 3] as usize;
        if size == 0 || size > 128 || !size.is_power_of_two() {
            return Ok(Err(format!(
                "invocation {i}: implausible subgroup size {size}"
            )));
        }
        let lane = got[4 * i + 2] as usize;
        let base = i - lane.min(i);
        let end = (base + size).min(n).min((i / 64 + 1) * 64);
        let sum: f32 = x[base..end].iter().sum();
        if got[4 * i] != x[base] || got[4 * i + 1] != sum {
            return Ok(Err(format!(
                "invocation {i}: broadcast/sum disagree with the host"
            )));
        }
    }
    Ok(Ok(format!("broadcast and sum exact, subgroup size {size}")))
}

/// 1,000 atomic adds of 0.5 give 500 exactly.
pub fn f32_atomics(gpu: &Gpu) -> Result<std::result::Result<String, String>> {
    let n = 1000usize;
    let xt = gpu.upload(&vec![0.5f32; n], &[n])?;
    let acc = gpu.zeros(&[1], crate::gpu::DType::F32)?;
    gpu.run(
        &ATOMIC,
        &[],
        &params(n as u32, 0),
        &[xt.bind(), acc.bind()],
        n as u32,
    )?;
    let got: Vec<f32> = gpu.read(&acc)?;
    Ok(if got[0] == 500.0 {
        Ok("1000 atomic adds exact".into())
    } else {
        Err(format!("1000 atomic adds of 0.5 gave {}", got[0]))
    })
}

/// Doubling in f16 of values exact in f16.
pub fn f16(gpu: &Gpu) -> Result<std::result::Result<String, String>> {
    let x: Vec<f32> = (0..100).map(|i| i as f32 * 0.5 - 20.0).collect();
    let xt = gpu.upload(&x, &[x.len()])?;
    let out = gpu.empty(&[x.len()], crate::gpu::DType::F32)?;
    gpu.run(
        &HALF,
        &[],
        &params(x.len() as u32, 0),
        &[xt.bind(), out.bind()],
        x.len() as u32,
    )?;
    let got: Vec<f32> = gpu.read(&out)?;
    let bad = x.iter().zip(&got).filter(|(a, b)| 2.0 * **a != **b).count();
    Ok(if bad == 0 {
        Ok("f16 arithmetic exact".into())
    } else {
        Err(format!("{bad} of {} f16 results wrong", x.len()))
    })
}

/// Two timestamps around a dispatch: the second must not precede the first.
pub fn timestamps(gpu: &Gpu) -> Result<std::result::Result<String, String>> {
    let Some(timer) = gpu.timer(2) else {
        return Ok(Err("no timer although the feature is present".into()));
    };
    let t = gpu.zeros(&[1 << 16], crate::gpu::DType::F32)?;
    let mut r = gpu.recorder("doctor timestamps");
    timer.mark(&mut r, 0);
    elementwise::fill(&mut r, &t, 1.0)?;
    timer.mark(&mut r, 1);
    timer.resolve(&mut r);
    r.submit()?;
    let ns = timer.read_ns(gpu)?;
    Ok(if ns[1] >= 0.0 {
        Ok(format!(
            "fill of 65,536 floats took {:.1} us on the device",
            ns[1] / 1e3
        ))
    } else {
        Err(format!("timestamps went backwards ({} ns)", ns[1]))
    })
}

/// Every check, in order. Optional features that are absent are reported as such.
pub fn run_all(gpu: &Gpu) -> Vec<Check> {
    let caps = gpu.caps().clone();
    let mut out = vec![
        Check::from(
            "known-values",
            known_values(gpu),
            "the driver computes wrong results: update the Vulkan driver or pick another adapter with --adapter",
        ),
        Check::from("loop-200000", loop_trips(gpu, LOOP_TRIPS), MESA_REMEDY),
        Check::from(
            "grid-over-65535",
            big_grid(gpu),
            "2-D dispatch grids are broken on this driver: update it or pick another adapter",
        ),
    ];
    let feature = |name,
                   (present, on_adapter): (bool, bool),
                   f: fn(&Gpu) -> Result<std::result::Result<String, String>>| {
        if present {
            Check::from(
                name,
                f(gpu),
                "the driver reports this feature but it misbehaves: update the driver, or set AEGIS_NO_OPTIONAL_FEATURES=1 to use the fallback kernels",
            )
        } else if on_adapter {
            Check::absent(
                name,
                "turned off (AEGIS_NO_OPTIONAL_FEATURES): the fallback kernels are used",
            )
        } else {
            Check::absent(name, "not on this adapter: the fallback kernels are used")
        }
    };
    let own = &gpu.adapter().caps;
    out.push(feature(
        "subgroups",
        (caps.subgroups, own.subgroups),
        subgroups,
    ));
    out.push(feature(
        "f32-atomics",
        (caps.f32_atomics, own.f32_atomics),
        f32_atomics,
    ));
    out.push(feature("f16", (caps.f16, own.f16), f16));
    out.push(feature(
        "timestamps",
        (caps.timestamps, own.timestamps),
        timestamps,
    ));
    out
}
