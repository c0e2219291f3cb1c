//! The GPU runtime: adapter choice, the doctor self-tests, pipeline caching, grid splitting,
//! chunked bindings past the 128 MiB lavapipe limit, and errors instead of panics.

mod common;

use aegis::doctor::{self, Status};
use aegis::gpu::{list_adapters, DType, GpuOptions};
use aegis::ops::elementwise;
use aegis::{Error, Gpu};

#[test]
fn an_adapter_is_listed_with_name_and_driver() {
    let list = list_adapters();
    assert!(
        !list.is_empty(),
        "no Vulkan adapter: install Mesa's lavapipe"
    );
    for a in &list {
        assert!(!a.name.is_empty());
        assert_eq!(a.backend, "vulkan");
        assert!(
            ["discrete", "integrated", "virtual", "cpu", "other"].contains(&a.device_type.as_str())
        );
    }
}

#[test]
fn unknown_adapter_name_is_an_error_listing_the_adapters() {
    let err = Gpu::with_options(&GpuOptions {
        adapter: Some("no-such-adapter-xyz".into()),
        ..Default::default()
    })
    .unwrap_err();
    match &err {
        Error::AdapterNotFound {
            requested,
            available,
        } => {
            assert_eq!(requested, "no-such-adapter-xyz");
            assert!(!available.is_empty());
        }
        other => panic!("wrong error: {other}"),
    }
    let msg = err.to_string();
    assert!(msg.contains(&list_adapters()[0].name), "{msg}");
}

#[test]
fn adapter_is_chosen_by_case_insensitive_substring() {
    let first = list_adapters().remove(0);
    let part = first.name[..first.name.len().min(5)].to_uppercase();
    let gpu = Gpu::with_options(&GpuOptions {
        adapter: Some(part),
        ..Default::default()
    })
    .unwrap();
    assert!(gpu
        .adapter()
        .name
        .to_uppercase()
        .contains(&first.name[..first.name.len().min(5)].to_uppercase()));
}

#[test]
fn doctor_passes_on_the_test_adapter() {
    let gpu = common::gpu();
    let checks = doctor::run_all(&gpu);
    for c in &checks {
        assert_ne!(
            c.status,
            Status::Fail,
            "{}: {} ({:?})",
            c.name,
            c.detail,
            c.remedy
        );
    }
    assert!(checks
        .iter()
        .any(|c| c.name == "loop-200000" && c.status == Status::Pass));
}

#[test]
fn loop_test_detects_a_short_count() {
    // The check compares against the host; asking for a count the kernel then runs must pass,
    // and the check's own arithmetic must distinguish counts that differ by one.
    let gpu = common::gpu();
    assert!(doctor::loop_trips(&gpu, 65_536).unwrap().is_ok());
    assert!(doctor::loop_trips(&gpu, 1).unwrap().is_ok());
    // What a driver that stops loops early leaves (Mesa 22.3 stops at 65,535 trips): the
    // count, or the checksum of the trips it did run, gives it away.
    let exact = doctor::loop_verdict(200_000, [0, 0]).unwrap_err();
    assert!(exact.contains("ran 0"), "{exact}");
    let stopped = doctor::lcg(12345, 65_535);
    assert!(doctor::loop_verdict(65_535, [65_535, stopped]).is_ok());
    let short = doctor::loop_verdict(200_000, [65_535, stopped]).unwrap_err();
    assert!(short.contains("ran 65535"), "{short}");
    let e = doctor::loop_verdict(200_000, [200_000, stopped]).unwrap_err();
    assert!(e.contains("checksum wrong"), "{e}");
}

#[test]
fn doctor_passes_without_optional_features() {
    let gpu = common::gpu_plain();
    let caps = gpu.caps();
    assert!(!caps.subgroups && !caps.f32_atomics && !caps.f16 && !caps.timestamps);
    for c in doctor::run_all(&gpu) {
        assert_ne!(c.status, Status::Fail, "{}: {}", c.name, c.detail);
    }
}

#[test]
fn pipelines_are_built_once() {
    let gpu = common::gpu();
    let t = gpu.zeros(&[1000], DType::F32).unwrap();
    for _ in 0..3 {
        let mut r = gpu.recorder("fill");
        elementwise::fill(&mut r, &t, 2.0).unwrap();
        elementwise::affine(&mut r, &t, 3.0, 1.0).unwrap();
        r.submit().unwrap();
    }
    assert_eq!(gpu.pipeline_count(), 2);
    let v: Vec<f32> = gpu.read(&t).unwrap();
    assert!(v.iter().all(|&x| x == 7.0));
}

#[test]
fn the_profile_counts_every_dispatch_and_keeps_results() {
    let gpu = Gpu::with_options(&GpuOptions {
        profile: true,
        ..Default::default()
    })
    .unwrap();
    let t = gpu.zeros(&[1000], DType::F32).unwrap();
    let mut r = gpu.recorder("profiled");
    elementwise::fill(&mut r, &t, 2.0).unwrap();
    for _ in 0..3 {
        elementwise::affine(&mut r, &t, 3.0, 1.0).unwrap();
    }
    r.submit().unwrap();
    // Dispatches submitted one by one still run in recording order.
    let v: Vec<f32> = gpu.read(&t).unwrap();
    assert!(v.iter().all(|&x| x == 67.0), "{}", v[0]);
    let p = gpu.profile();
    let count = |name: &str| p.iter().find(|e| e.0 == name).map(|e| e.1);
    assert_eq!(count("fill"), Some(1), "{p:?}");
    assert_eq!(p.iter().map(|e| e.1).sum::<u64>(), 4, "{p:?}");
    assert!(gpu.profile_table().unwrap().contains("fill"));
    // 1000 floats in workgroups of 256 (elementwise kernels) are 4 workgroups a dispatch.
    assert_eq!(gpu.profile_workgroups("affine"), Some(4.0));
    // The slowest of the three affine dispatches is one of them: positive, at most their sum.
    let total = p.iter().find(|e| e.0 == "affine").unwrap().2;
    let worst = gpu.profile_slowest("affine").unwrap();
    assert!(worst > 0.0 && worst <= total, "{worst} of {total}");
    assert_eq!(gpu.profile_slowest("no such kernel"), None);
    gpu.profile_reset();
    assert!(gpu.profile().is_empty());
    // Without the option (and without AEGIS_PROFILE) nothing is collected.
    if std::env::var(aegis::gpu::PROFILE_ENV).is_err() {
        let plain = common::gpu();
        assert!(!plain.profiling() && plain.profile_table().is_none());
    }
}

#[test]
fn tensor_past_the_binding_limit_is_processed_in_chunks() {
    let gpu = common::gpu_binding_limit(common::LAVAPIPE_BINDING);
    let limit = gpu.caps().max_storage_binding;
    // Just over the binding limit (lavapipe's 128 MiB, imposed on any adapter), and an awkward
    // length.
    let n = (limit / 4) as usize + 1_000_003;
    let chunks = gpu.chunks(n, 1, 4).unwrap();
    assert!(chunks.len() >= 2);
    assert_eq!(chunks.iter().map(|c| c.len).sum::<usize>(), n);
    let x: Vec<f32> = (0..n).map(|i| (i % 1000) as f32).collect();
    let xt = gpu.upload(&x, &[n]).unwrap();
    let z = gpu.zeros(&[n], DType::F32).unwrap();
    let mut r = gpu.recorder("chunked axpy");
    elementwise::fill(&mut r, &z, 1.0).unwrap();
    elementwise::axpy(&mut r, 2.0, &xt, &z).unwrap();
    r.submit().unwrap();
    let got: Vec<f32> = gpu.read(&z).unwrap();
    let bad = got
        .iter()
        .enumerate()
        .filter(|(i, &g)| g != 1.0 + 2.0 * (i % 1000) as f32)
        .count();
    assert_eq!(bad, 0, "{bad} wrong elements of {n}");
}

#[test]
fn a_binding_over_the_limit_is_an_error_not_a_panic() {
    let gpu = common::gpu_binding_limit(common::LAVAPIPE_BINDING);
    let limit = gpu.caps().max_storage_binding;
    let n = (limit / 4) as usize + 16;
    let t = gpu.zeros(&[n], DType::F32).unwrap();
    let mut r = gpu.recorder("too big");
    // Bypass the chunking helper on purpose.
    let err = r
        .dispatch(
            &aegis::gpu::Kernel {
                shader: aegis::gpu::Shader::Elementwise,
                entry: "fill",
                bindings: &[aegis::gpu::Access::Uniform, aegis::gpu::Access::ReadWrite],
                workgroup: 256,
            },
            &[],
            &[0u32; 4],
            &[t.bind()],
            1,
        )
        .unwrap_err();
    assert!(matches!(err, Error::TooLarge { .. }), "{err}");
}

#[test]
fn a_buffer_over_the_device_limit_is_an_error() {
    let gpu = common::gpu();
    let n = (gpu.caps().max_buffer / 4) as usize + 1;
    let err = gpu.empty(&[n], DType::F32).unwrap_err();
    assert!(matches!(err, Error::TooLarge { .. }), "{err}");
}

#[test]
fn validation_errors_become_errors() {
    let gpu = common::gpu();
    let t = gpu.zeros(&[4], DType::F32).unwrap();
    let mut r = gpu.recorder("bad binding count");
    let err =
        elementwise::axpy(&mut r, 1.0, &t, &gpu.zeros(&[5], DType::F32).unwrap()).unwrap_err();
    assert!(err.to_string().contains("differ"), "{err}");
    // A u32 read of an f32 tensor is refused.
    assert!(gpu.read::<u32>(&t).is_err());
}

#[test]
fn empty_tensors_round_trip() {
    let gpu = common::gpu();
    let t = gpu.upload::<f32>(&[], &[0, 3]).unwrap();
    assert!(gpu.read::<f32>(&t).unwrap().is_empty());
    let mut r = gpu.recorder("empty");
    elementwise::fill(&mut r, &t, 1.0).unwrap();
    r.submit().unwrap();
}

#[test]
fn a_lost_device_is_a_clear_error_not_a_hang() {
    // Destroying the device stands in for a driver reset: the next readback and the next
    // dispatch must fail promptly with the device-lost error and its remedy.
    let gpu = Gpu::new().unwrap();
    let t = gpu.upload(&[1.0f32; 64], &[64]).unwrap();
    assert_eq!(gpu.read::<f32>(&t).unwrap()[0], 1.0);
    gpu.destroy();
    let started = std::time::Instant::now();
    let read = gpu.read::<f32>(&t).unwrap_err();
    let mut r = gpu.recorder("after loss");
    let fill = aegis::ops::elementwise::fill(&mut r, &t, 2.0).unwrap_err();
    assert!(started.elapsed() < std::time::Duration::from_secs(30));
    for err in [read, fill] {
        assert!(matches!(err, Error::DeviceLost { .. }), "{err}");
        assert!(err.to_string().contains("--adapter"), "{err}");
    }
}
