//! Training-time augmentation of a cloud, as KPConv's data loaders do it before the pyramid: a
//! random rotation about the vertical axis, a random scale per axis with a random mirror, and
//! Gaussian jitter of the coordinates.
//!
//! ScanNetPR clouds are in the camera frame (y down, SPEC.md 6), so "vertical" is the camera's y
//! axis: the rotation turns a keyframe as a camera turning on the spot would, which is how two
//! keyframes of one place differ (their headings differ by 40 degrees at the median in the
//! synthetic test scans). Without it the encoder learns features of the headings it was shown,
//! and no head on top of it can match a place seen from another direction.

use crate::data::Cloud;
use crate::rng::Rng;

/// What to draw for each cloud. [`Augmentation::NONE`] leaves clouds unchanged.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Augmentation {
    /// Rotate by an angle uniform in [0, 2 pi) about the vertical (y) axis.
    pub rotate: bool,
    /// Each axis scaled by a factor uniform in `[scale[0], scale[1])`.
    pub scale: [f32; 2],
    /// Mirror the x axis (left and right) with probability 1/2.
    pub mirror: bool,
    /// Standard deviation in metres of the Gaussian jitter added to every coordinate.
    pub noise: f32,
}

impl Augmentation {
    /// No augmentation.
    pub const NONE: Augmentation = Augmentation {
        rotate: false,
        scale: [1.0, 1.0],
        mirror: false,
        noise: 0.0,
    };

    /// KPConv's indoor settings (its S3DIS and ScanNet configurations): a vertical rotation,
    /// anisotropic scales in [0.9, 1.1), a mirror of x, 1 mm of jitter.
    pub const KPCONV: Augmentation = Augmentation {
        rotate: true,
        scale: [0.9, 1.1],
        mirror: true,
        noise: 0.001,
    };

    /// True when [`Augmentation::apply`] can change a cloud.
    pub fn is_active(&self) -> bool {
        *self != Augmentation::NONE
    }

    /// `cloud` transformed by one draw from `rng`: p' = R (s * p) + noise, with R the vertical
    /// rotation and s the per-axis scales (x's negated by the mirror). Colours and labels are
    /// kept. The draws per cloud are fixed in number, so one cloud's draw never shifts another's.
    pub fn apply(&self, cloud: &Cloud, rng: &mut Rng) -> Cloud {
        if !self.is_active() {
            return cloud.clone();
        }
        let angle = if self.rotate {
            rng.range(0.0, std::f64::consts::TAU) as f32
        } else {
            0.0
        };
        let mut s = [0f32; 3];
        for v in &mut s {
            *v = rng.range(f64::from(self.scale[0]), f64::from(self.scale[1])) as f32;
        }
        if self.mirror && rng.f64() < 0.5 {
            s[0] = -s[0];
        }
        let (sin, cos) = angle.sin_cos();
        let mut jitter = Rng::new(rng.next_u64());
        let noise = f64::from(self.noise);
        let points = cloud
            .points
            .iter()
            .map(|p| {
                let (x, y, z) = (s[0] * p[0], s[1] * p[1], s[2] * p[2]);
                let mut q = [cos * x + sin * z, y, cos * z - sin * x];
                if noise > 0.0 {
                    for v in &mut q {
                        *v += (noise * jitter.normal()) as f32;
                    }
                }
                q
            })
            .collect();
        Cloud {
            points,
            colors: cloud.colors.clone(),
            labels: cloud.labels.clone(),
        }
    }

    /// Each cloud of a batch augmented by its own stream of `Rng::new(seed)`.
    pub fn apply_batch(&self, clouds: &[Cloud], seed: u64) -> Vec<Cloud> {
        let base = Rng::new(seed);
        clouds
            .iter()
            .enumerate()
            .map(|(i, c)| self.apply(c, &mut base.fork(i as u64)))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud() -> Cloud {
        let mut rng = Rng::new(7);
        let points: Vec<[f32; 3]> = (0..37)
            .map(|_| [rng.f32() - 0.5, rng.f32() - 0.5, rng.f32() - 0.5])
            .collect();
        Cloud {
            colors: Some(points.iter().map(|p| [p[0] + 0.5, 0.25, 0.75]).collect()),
            labels: Some((0..37).collect()),
            points,
        }
    }

    #[test]
    fn none_changes_nothing() {
        let c = cloud();
        assert_eq!(Augmentation::NONE.apply(&c, &mut Rng::new(1)), c);
    }

    #[test]
    fn a_rotation_keeps_heights_and_distances_to_the_axis() {
        let c = cloud();
        let rot = Augmentation {
            rotate: true,
            ..Augmentation::NONE
        };
        let mut moved = 0;
        for seed in 0..8 {
            let a = rot.apply(&c, &mut Rng::new(seed));
            assert_eq!(a.colors, c.colors);
            assert_eq!(a.labels, c.labels);
            for (p, q) in c.points.iter().zip(&a.points) {
                assert_eq!(p[1], q[1], "the vertical coordinate must not change");
                let r = |v: &[f32; 3]| (v[0] * v[0] + v[2] * v[2]).sqrt();
                assert!((r(p) - r(q)).abs() < 1e-5);
            }
            moved += usize::from(a.points[0] != c.points[0]);
        }
        assert_eq!(moved, 8, "every draw turns the cloud");
    }

    #[test]
    fn draws_are_seeded_and_bounded() {
        let c = cloud();
        let a = Augmentation::KPCONV.apply_batch(&[c.clone(), c.clone()], 5);
        assert_eq!(
            a,
            Augmentation::KPCONV.apply_batch(&[c.clone(), c.clone()], 5)
        );
        assert_ne!(a[0], a[1], "each cloud of a batch has its own draw");
        assert_ne!(
            a,
            Augmentation::KPCONV.apply_batch(&[c.clone(), c.clone()], 6)
        );
        // Scales within [0.9, 1.1) and 1 mm of noise bound the change of each point's norm.
        for q in &a {
            for (p, q) in c.points.iter().zip(&q.points) {
                let n = |v: &[f32; 3]| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
                assert!(n(q) <= 1.1 * n(p) + 0.01 && n(q) >= 0.9 * n(p) - 0.01);
            }
        }
    }
}
