//! Segmentation metrics from a confusion matrix: overall accuracy and the mean IoU over the
//! classes present in the ground truth (a class never labelled in the evaluated clouds has no
//! defined IoU and is left out of the mean, so a small validation set is not penalised for the
//! classes it lacks).

/// A `classes x classes` confusion matrix over labelled points (row: truth, column: prediction).
#[derive(Clone, Debug, PartialEq)]
pub struct Confusion {
    classes: usize,
    counts: Vec<u64>,
}

impl Confusion {
    /// An empty matrix.
    pub fn new(classes: usize) -> Confusion {
        Confusion {
            classes,
            counts: vec![0; classes * classes],
        }
    }

    /// Adds points: `labels` (negative or `>= classes` = ignored) against `predictions`.
    pub fn add(&mut self, labels: &[i32], predictions: &[u32]) {
        for (&l, &p) in labels.iter().zip(predictions) {
            if l >= 0 && (l as usize) < self.classes && (p as usize) < self.classes {
                self.counts[l as usize * self.classes + p as usize] += 1;
            }
        }
    }

    /// Labelled points counted.
    pub fn total(&self) -> u64 {
        self.counts.iter().sum()
    }

    /// Correctly predicted points.
    pub fn correct(&self) -> u64 {
        (0..self.classes)
            .map(|c| self.counts[c * self.classes + c])
            .sum()
    }

    /// Overall accuracy (NaN with no labelled point).
    pub fn accuracy(&self) -> f64 {
        self.correct() as f64 / self.total() as f64
    }

    /// IoU of each class present in the ground truth (`None` for an absent class).
    pub fn ious(&self) -> Vec<Option<f64>> {
        let k = self.classes;
        (0..k)
            .map(|c| {
                let truth: u64 = self.counts[c * k..(c + 1) * k].iter().sum();
                if truth == 0 {
                    return None;
                }
                let predicted: u64 = (0..k).map(|r| self.counts[r * k + c]).sum();
                let tp = self.counts[c * k + c];
                Some(tp as f64 / (truth + predicted - tp) as f64)
            })
            .collect()
    }

    /// Mean IoU over the classes present (NaN when none is).
    pub fn miou(&self) -> f64 {
        let present: Vec<f64> = self.ious().into_iter().flatten().collect();
        present.iter().sum::<f64>() / present.len() as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accuracy_and_miou_by_hand() {
        let mut c = Confusion::new(3);
        // class 0: 3 points, 2 right, 1 predicted 1; class 1: 1 point right; class 2 absent;
        // one ignored point.
        c.add(&[0, 0, 0, 1, -1], &[0, 0, 1, 1, 2]);
        assert_eq!((c.total(), c.correct()), (4, 3));
        assert!((c.accuracy() - 0.75).abs() < 1e-12);
        let ious = c.ious();
        assert_eq!(ious[2], None);
        assert!((ious[0].unwrap() - 2.0 / 3.0).abs() < 1e-12);
        assert!((ious[1].unwrap() - 0.5).abs() < 1e-12);
        assert!((c.miou() - (2.0 / 3.0 + 0.5) / 2.0).abs() < 1e-12);
    }
}
