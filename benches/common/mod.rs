//! What several benches share: the synthetic room-like cloud they time the model on.

use aegis::data::Cloud;
use aegis::rng::Rng;

/// A 9000-point room-like cloud with random colours: floor, two walls and a table top, points
/// uniform on each (the size of the paper's point cap).
pub fn room_cloud(seed: u64) -> Cloud {
    let mut rng = Rng::new(seed);
    let n = 9000;
    let points = (0..n)
        .map(|i| {
            let (u, v) = (4.0 * rng.f32() - 2.0, 3.0 * rng.f32() - 1.5);
            match i % 4 {
                0 => [u, v, -1.0],
                1 => [u, 1.5, v * 0.7],
                2 => [-2.0, v, u * 0.5],
                _ => [0.3 * u, 0.3 * v, -0.25],
            }
        })
        .collect();
    Cloud {
        colors: Some((0..n).map(|_| [rng.f32(), rng.f32(), rng.f32()]).collect()),
        labels: None,
        points,
    }
}
