//! Matrix-product throughput of every kernel variant on the chosen adapter, in GFLOP/s.
//!
//! Run: `cargo run --release --example matmul_gflops [VARIANT...]` (pick an adapter with
//! `AEGIS_ADAPTER`; name variants to time only those, e.g. `subgroup subgroup-scalar` to compare
//! the subgroup kernel's vec4 and scalar loads at each shape). Each shape is warmed up
//! once (the shader JIT happens at the first dispatch), then timed over whole submissions that
//! each end with a wait, for at least half a second; the best submission is reported beside the
//! mean, because other processes on a shared 2-core machine only ever make a run slower.

use std::time::{Duration, Instant};

use aegis::gpu::DType;
use aegis::ops::matmul::{self, MatmulSpec, Trans, Variant};
use aegis::rng::Rng;
use aegis::{Gpu, Tensor};

/// (m, k, n, A transposed, B transposed).
const SHAPES: [(usize, usize, usize, Trans, Trans); 12] = [
    (1024, 1024, 1024, Trans::No, Trans::No),
    (1024, 1024, 1024, Trans::No, Trans::Yes),
    (1024, 1024, 1024, Trans::Yes, Trans::No),
    (3300, 1024, 1024, Trans::No, Trans::No),
    (3000, 128, 128, Trans::No, Trans::No),
    // nn.Linear forward (x W^T) and its weight gradient (dy^T x) at the paper's width.
    (3300, 1024, 1024, Trans::No, Trans::Yes),
    (1024, 3300, 1024, Trans::Yes, Trans::No),
    // The tiny preset's transformer layer at the demo's cap (484 tokens, width 128, heads of
    // 32): one head's scores Q K^T, weights times V, dK = dS^T Q, then the in-projection and
    // its weight gradient.
    (484, 32, 484, Trans::No, Trans::Yes),
    (484, 484, 32, Trans::No, Trans::No),
    (484, 484, 32, Trans::Yes, Trans::No),
    (484, 128, 384, Trans::No, Trans::Yes),
    (384, 484, 128, Trans::Yes, Trans::No),
];

fn random(gpu: &Gpu, rng: &mut Rng, shape: [usize; 2]) -> anyhow::Result<Tensor> {
    let data: Vec<f32> = (0..shape[0] * shape[1]).map(|_| rng.f32() - 0.5).collect();
    Ok(gpu.upload(&data, &shape)?)
}

/// Seconds of one product: first (JIT) run, best and mean of the timed runs.
fn time(
    gpu: &Gpu,
    a: &Tensor,
    b: &Tensor,
    c: &Tensor,
    spec: MatmulSpec<'_>,
) -> anyhow::Result<(f64, f64, f64)> {
    let once = || -> anyhow::Result<Duration> {
        let t = Instant::now();
        let mut r = gpu.recorder("matmul_gflops");
        matmul::matmul(&mut r, a, b, c, spec)?;
        r.submit()?;
        gpu.wait()?;
        Ok(t.elapsed())
    };
    let first = once()?.as_secs_f64();
    let (mut total, mut best, mut reps) = (Duration::ZERO, Duration::MAX, 0u32);
    while total < Duration::from_millis(500) || reps < 3 {
        let t = once()?;
        total += t;
        best = best.min(t);
        reps += 1;
    }
    Ok((
        first,
        best.as_secs_f64(),
        total.as_secs_f64() / f64::from(reps),
    ))
}

fn main() -> anyhow::Result<()> {
    let gpu = Gpu::new()?;
    let info = gpu.adapter();
    println!(
        "adapter: {} ({}, {})",
        info.name, info.device_type, info.driver_info
    );
    println!("best variant here: {}", Variant::best(&gpu).name());
    let only: Vec<String> = std::env::args().skip(1).collect();
    let wanted = |v: &Variant| only.is_empty() || only.iter().any(|o| o == v.name());
    let mut rng = Rng::new(1);
    for (m, k, n, ta, tb) in SHAPES {
        let a = random(
            &gpu,
            &mut rng,
            if ta == Trans::Yes { [k, m] } else { [m, k] },
        )?;
        let b = random(
            &gpu,
            &mut rng,
            if tb == Trans::Yes { [n, k] } else { [k, n] },
        )?;
        let c = gpu.empty(&[m, n], DType::F32)?;
        let flop = 2.0 * (m * k * n) as f64;
        for variant in Variant::ALL
            .into_iter()
            .filter(|v| v.available(&gpu) && wanted(v))
        {
            let spec = MatmulSpec {
                ta,
                tb,
                variant: Some(variant),
                ..MatmulSpec::default()
            };
            let (first, best, mean) = time(&gpu, &a, &b, &c, spec)?;
            println!(
                "{m:>5}x{k:>5}x{n:>5} ta={:<3} tb={:<3} {:<9} best {:>6.1} GFLOP/s, mean {:>6.1} ({:.1} ms; first run {:.0} ms)",
                format!("{ta:?}"),
                format!("{tb:?}"),
                variant.name(),
                flop / best / 1e9,
                flop / mean / 1e9,
                best * 1e3,
                first * 1e3
            );
        }
    }
    Ok(())
}
