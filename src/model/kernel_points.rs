//! KPConv kernel-point dispositions (KEYS.md section 4).
//!
//! The reference ships one unit-radius disposition of 15 points (the centre plus 14 points at a
//! mean radius 0.66) and randomises it per KPConv instance: a rotation about z, Gaussian noise
//! of standard deviation 0.01 on every coordinate, and scaling by the layer's kernel radius.
//! [`K15_UNIT`] embeds that file, [`randomise`] is the seeded version of the per-instance step,
//! and [`optimise_disposition`] is the repulsion optimisation that generated the file, for other
//! kernel sizes.
//!
//! Loaded models never come through here: their kernel points are read from the weights file,
//! because the learned `weights[k]` belong to those exact randomised positions.

use crate::rng::Rng;

/// `kernels/dispositions/k_015_center_3D.ply` of the reference (unit radius, float64; KEYS.md
/// 4.3). Point 0 is the fixed centre.
// 17 significant digits: the file's float64 values exactly, as KEYS.md prints them.
#[allow(clippy::excessive_precision)]
pub const K15_UNIT: [[f64; 3]; 15] = [
    [0.0, 0.0, 0.0],
    [
        -0.085988002914868758,
        0.20712129421066511,
        0.62180334788771718,
    ],
    [
        -0.60954606565258684,
        0.16006213478571249,
        0.19941488193869841,
    ],
    [
        0.23415401394059118,
        0.059035503581191494,
        -0.61532048199884493,
    ],
    [
        -0.40806354416760965,
        0.23816636058369567,
        -0.45210311215352444,
    ],
    [
        -0.13550923338730667,
        -0.38841863829136247,
        -0.51739805923648008,
    ],
    [
        0.46138477815375611,
        -0.4262216898863716,
        -0.20589251654347032,
    ],
    [0.37098310345810537, 0.4362996079383975, 0.33007086754737763],
    [
        0.0044089454684475126,
        -0.65539724492585627,
        0.085834731439511494,
    ],
    [
        -0.23989529996977668,
        0.60752355868940466,
        0.10147863395856524,
    ],
    [
        -0.26927012420572288,
        -0.33872833120587026,
        0.49968916378315958,
    ],
    [
        0.64467465701063031,
        0.11962341087782567,
        -0.083769737410024137,
    ],
    [
        0.18195803801151919,
        0.55700898508944752,
        -0.30588369316688785,
    ],
    [
        -0.55735481044722401,
        -0.33790859110750487,
        -0.11002713326999664,
    ],
    [
        0.40806354992789817,
        -0.23816636269564445,
        0.45210310639961526,
    ],
];

/// Standard deviation of the per-instance noise, in units of the kernel radius.
pub const NOISE_STD: f64 = 0.01;

/// Candidate kernels the reference optimises before keeping the best one.
pub const CANDIDATES: usize = 100;

/// The unit-radius disposition of `k` points: the shipped table for 15, otherwise the repulsion
/// optimisation of [`optimise_disposition`] over [`CANDIDATES`] candidates drawn from `rng`.
pub fn unit_disposition(k: usize, rng: &mut Rng) -> Vec<[f64; 3]> {
    if k == K15_UNIT.len() {
        K15_UNIT.to_vec()
    } else {
        optimise_disposition(k, CANDIDATES, rng)
    }
}

/// One KPConv instance's kernel points (KEYS.md 4.1 step 4, seeded): theta ~ U[0, 2 pi),
/// p + N(0, 0.01^2) on every coordinate, times `radius`, then the row vector times
/// R = [[c, -s, 0], [s, c, 0], [0, 0, 1]] (a rotation by -theta about z). Returns `[K, 3]`.
pub fn randomise(unit: &[[f64; 3]], radius: f32, rng: &mut Rng) -> Vec<[f32; 3]> {
    let theta = rng.f64() * std::f64::consts::TAU;
    let (s, c) = theta.sin_cos();
    let radius = radius as f64;
    unit.iter()
        .map(|p| {
            let q = p.map(|x| (x + NOISE_STD * rng.normal()) * radius);
            // p' = p R: x' = x c + y s, y' = -x s + y c, z' = z.
            [
                (q[0] * c + q[1] * s) as f32,
                (-q[0] * s + q[1] * c) as f32,
                q[2] as f32,
            ]
        })
        .collect()
}

/// Repulsion optimisation of KEYS.md 4.2 (`kernel_point_optimization_debug` with
/// `fixed = 'center'`, radius 1): `candidates` kernels of `k` points start uniformly inside the
/// ball of radius sqrt(0.5) with point 0 at the origin, descend the energy
/// sum 1/|p_i - p_j| + 5 sum |p|^2 with clipped normalised steps until the gradient norms settle,
/// are rescaled together to a mean non-centre radius 0.66, and the candidate with the smallest
/// final max-gradient norm is returned.
pub fn optimise_disposition(k: usize, candidates: usize, rng: &mut Rng) -> Vec<[f64; 3]> {
    assert!(
        k >= 2 && candidates >= 1,
        "need at least 2 points and 1 candidate"
    );
    let mut kernels = initial_candidates(k, candidates, rng);
    let final_norms = descend(&mut kernels, k);
    rescale(&mut kernels, k);
    let best = (0..candidates)
        .min_by(|&a, &b| final_norms[a].total_cmp(&final_norms[b]))
        .unwrap_or(0);
    kernels[best * k..(best + 1) * k].to_vec()
}

/// Uniform points of the cube [-1, 1]^3 filtered to |p|^2 < 0.5, as the reference draws them:
/// a first batch of n - 1, then batches of n - 1 appended and the whole set filtered, until n
/// remain. Point 0 of every kernel is then set to the origin.
fn initial_candidates(k: usize, candidates: usize, rng: &mut Rng) -> Vec<[f64; 3]> {
    let n = k * candidates;
    let draw = |rng: &mut Rng| [0; 3].map(|_| rng.f64() * 2.0 - 1.0);
    let mut points: Vec<[f64; 3]> = (0..n - 1).map(|_| draw(rng)).collect();
    while points.len() < n {
        points.extend((0..n - 1).map(|_| draw(rng)));
        points.retain(|p| norm2(p) < 0.5);
    }
    points.truncate(n);
    for kernel in points.chunks_mut(k) {
        kernel[0] = [0.0; 3];
    }
    points
}

/// Gradient descent of KEYS.md 4.2; returns each kernel's last max-gradient norm.
fn descend(kernels: &mut [[f64; 3]], k: usize) -> Vec<f64> {
    const STEPS: usize = 10_000;
    const THRESHOLD: f64 = 1e-5;
    const CLIP: f64 = 0.05;
    const DECAY: f64 = 0.9995;
    let candidates = kernels.len() / k;
    let mut moving_factor = 1e-2;
    let mut old_norms = vec![0.0f64; kernels.len()];
    let mut norms = vec![0.0f64; kernels.len()];
    let mut grads = vec![[0.0f64; 3]; kernels.len()];
    let mut max_norms = vec![0.0f64; candidates];
    for _ in 0..STEPS {
        for (c, kernel) in kernels.chunks(k).enumerate() {
            for j in 0..k {
                let g = gradient(kernel, j);
                grads[c * k + j] = g;
                norms[c * k + j] = norm2(&g).sqrt();
            }
            max_norms[c] = norms[c * k..(c + 1) * k].iter().fold(0.0, |m, &x| m.max(x));
        }
        // The centre point is fixed and excluded from the convergence test.
        let change = (0..kernels.len())
            .filter(|i| i % k != 0)
            .map(|i| (old_norms[i] - norms[i]).abs())
            .fold(0.0, f64::max);
        if change < THRESHOLD {
            break;
        }
        old_norms.copy_from_slice(&norms);
        for (i, p) in kernels.iter_mut().enumerate() {
            if i % k == 0 {
                continue;
            }
            let step = (moving_factor * norms[i]).min(CLIP) / (norms[i] + 1e-6);
            for a in 0..3 {
                p[a] -= step * grads[i][a];
            }
        }
        moving_factor *= DECAY;
    }
    max_norms
}

/// g_j = sum_i (p_i - p_j) / (|p_i - p_j|^3 + 1e-6) + 10 p_j (the self term is 0).
fn gradient(kernel: &[[f64; 3]], j: usize) -> [f64; 3] {
    let pj = kernel[j];
    let mut g = pj.map(|x| 10.0 * x);
    for (i, pi) in kernel.iter().enumerate() {
        if i == j {
            continue;
        }
        let d = [pi[0] - pj[0], pi[1] - pj[1], pi[2] - pj[2]];
        let denom = norm2(&d).powf(1.5) + 1e-6;
        for a in 0..3 {
            g[a] += d[a] / denom;
        }
    }
    g
}

/// One global scale for all candidates: mean non-centre radius becomes 0.66.
fn rescale(kernels: &mut [[f64; 3]], k: usize) {
    const RATIO: f64 = 0.66;
    let radii: Vec<f64> = kernels
        .iter()
        .enumerate()
        .filter(|(i, _)| i % k != 0)
        .map(|(_, p)| norm2(p).sqrt())
        .collect();
    let mean = radii.iter().sum::<f64>() / radii.len() as f64;
    let scale = RATIO / mean;
    for p in kernels.iter_mut() {
        *p = p.map(|x| x * scale);
    }
}

fn norm2(p: &[f64; 3]) -> f64 {
    p[0] * p[0] + p[1] * p[1] + p[2] * p[2]
}
