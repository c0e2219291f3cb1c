//! The in-memory point cloud every stage works on.

/// One RGB point cloud: positions, optional colours in [0, 1], optional integer labels.
///
/// `colors` and `labels`, when present, have one entry per point.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Cloud {
    /// x y z per point, metres.
    pub points: Vec<[f32; 3]>,
    /// r g b per point, each in [0, 1].
    pub colors: Option<Vec<[f32; 3]>>,
    /// Semantic label per point (NYU40 ids in ScanNetPR).
    pub labels: Option<Vec<i32>>,
}

impl Cloud {
    /// Number of points.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// True when the cloud has no points.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Axis-aligned bounding box (min, max), or `None` for an empty cloud.
    pub fn bbox(&self) -> Option<([f32; 3], [f32; 3])> {
        let first = *self.points.first()?;
        let mut lo = first;
        let mut hi = first;
        for p in &self.points {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        Some((lo, hi))
    }

    /// The cloud restricted to the points at `indices`, in that order.
    pub fn select(&self, indices: &[usize]) -> Cloud {
        Cloud {
            points: indices.iter().map(|&i| self.points[i]).collect(),
            colors: self
                .colors
                .as_ref()
                .map(|c| indices.iter().map(|&i| c[i]).collect()),
            labels: self
                .labels
                .as_ref()
                .map(|l| indices.iter().map(|&i| l[i]).collect()),
        }
    }
}
