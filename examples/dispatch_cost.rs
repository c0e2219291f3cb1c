//! The fixed cost of one dispatch on the adapter in use: 2,000 `fill` dispatches of 16 floats
//! recorded into one submission, timing the host's recording apart from the device's
//! submission and run (which on a small kernel is almost all per-dispatch overhead).
//!
//! Run: `cargo run --release --example dispatch_cost` (pick the adapter with `AEGIS_ADAPTER`).

use std::time::Instant;

fn main() -> anyhow::Result<()> {
    let gpu = aegis::Gpu::new()?;
    println!("adapter: {}", gpu.adapter().name);
    let t = gpu.empty(&[16], aegis::gpu::DType::F32)?;
    const DISPATCHES: usize = 2000;
    for round in 0..3 {
        let start = Instant::now();
        let mut r = gpu.recorder("dispatch cost");
        for _ in 0..DISPATCHES {
            aegis::ops::elementwise::fill(&mut r, &t, 1.0)?;
        }
        let recorded = start.elapsed().as_secs_f64();
        r.submit()?;
        gpu.read::<f32>(&t)?;
        let run = start.elapsed().as_secs_f64() - recorded;
        let per = |s: f64| s / DISPATCHES as f64 * 1e6;
        println!(
            "round {round}: recording {:.1} us a dispatch, submission and run {:.1} us a dispatch",
            per(recorded),
            per(run)
        );
    }
    Ok(())
}
