//! Helpers shared by the integration tests.
#![allow(dead_code)]

use aegis::rng::Rng;
use aegis::Gpu;

/// The test device. A Vulkan adapter is a prerequisite of the suite: its absence is an error
/// with the install hint, never a silent skip.
pub fn gpu() -> Gpu {
    gpu_with(&aegis::GpuOptions::default())
}

/// The test device opened with `opts`.
pub fn gpu_with(opts: &aegis::GpuOptions) -> Gpu {
    match Gpu::with_options(opts) {
        Ok(g) => g,
        Err(e) => panic!("the test suite needs a Vulkan adapter: {e}"),
    }
}

/// lavapipe's storage-binding limit, 128 MiB, which the tests of the paths past one binding
/// impose on any adapter ([`gpu_binding_limit`]): a GPU's is 2 GiB or more, which would leave
/// those paths unreached and the tests' tensors gigabytes large.
pub const LAVAPIPE_BINDING: u64 = 128 << 20;

/// The test device with storage bindings treated as at most `bytes` large.
pub fn gpu_binding_limit(bytes: u64) -> Gpu {
    gpu_with(&aegis::GpuOptions {
        max_storage_binding: Some(bytes),
        ..Default::default()
    })
}

/// A device opened without any optional feature, so the fallback kernels run.
pub fn gpu_plain() -> Gpu {
    gpu_with(&aegis::GpuOptions {
        no_optional_features: true,
        ..Default::default()
    })
}

/// The test device with the kernel variants a GPU picks ([`aegis::GpuOptions::gpu_kernels`]):
/// on lavapipe, the paths a discrete GPU runs. Profiled, so that a test can check which
/// kernels ran ([`assert_kernels`]).
pub fn gpu_kernels() -> Gpu {
    let g = gpu_with(&aegis::GpuOptions {
        gpu_kernels: true,
        profile: true,
        ..Default::default()
    });
    assert!(
        !g.is_cpu(),
        "gpu_kernels: the device still picks CPU kernels"
    );
    g
}

/// `gpu` (profiled) ran every kernel of `ran` and none of `not`.
pub fn assert_kernels(gpu: &Gpu, ran: &[&str], not: &[&str]) {
    for k in ran {
        assert!(
            gpu.profile_workgroups(k).is_some(),
            "kernel {k} did not run"
        );
    }
    for k in not {
        assert!(gpu.profile_workgroups(k).is_none(), "kernel {k} ran");
    }
}

/// llvmpipe's subgroup size read from its adapter name (its vector width over 32: "(LLVM
/// 15.0.6, 256 bits)" is 8 lanes, 128 bits 4, 512 bits 16), `None` on other adapters. Read from
/// the name, not from the capabilities that aegis detects, so that a detection that lost the
/// subgroups is caught.
pub fn lavapipe_lanes(gpu: &Gpu) -> Option<u32> {
    let name = &gpu.adapter().name;
    if !name.contains("llvmpipe") {
        return None;
    }
    let bits = name.split(", ").nth(1)?.strip_suffix(" bits)")?;
    bits.parse::<u32>().ok().map(|b| b / 32)
}

/// Whether a test of one of the lavapipe subgroup kernels runs on `gpu`: `available` is the
/// kernel's own check, `lanes` the subgroup sizes it is written for. Where it is unavailable the
/// test is skipped with a note (a GPU, or lavapipe at a width it does not take, such as
/// `LP_NATIVE_VECTOR_WIDTH=512`), except on lavapipe at a width it takes, where it must be
/// available.
pub fn subgroup_kernel(gpu: &Gpu, available: bool, lanes: &[u32], what: &str) -> bool {
    if lavapipe_lanes(gpu).is_some_and(|l| lanes.contains(&l)) {
        assert!(
            available,
            "{what}: lavapipe with subgroups of {:?} must get it ({:?})",
            lavapipe_lanes(gpu),
            gpu.caps()
        );
    }
    if !available {
        eprintln!(
            "{what}: skipped on {} (no subgroups of {lanes:?} lanes)",
            gpu.adapter().name
        );
    }
    available
}

/// burn's tolerance rule: |x - y| <= max(rel * |x + y|, abs).
pub fn assert_close(got: &[f32], want: &[f32], rel: f32, abs: f32, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        assert!(!g.is_nan(), "{what}[{i}] is NaN (unwritten?)");
        let tol = (rel * (g + w).abs()).max(abs);
        assert!(
            (g - w).abs() <= tol,
            "{what}[{i}]: got {g}, want {w} (tol {tol})"
        );
    }
}

/// Seeded uniform values in [lo, hi).
pub fn uniform(rng: &mut Rng, n: usize, lo: f32, hi: f32) -> Vec<f32> {
    (0..n).map(|_| lo + (hi - lo) * rng.f32()).collect()
}
