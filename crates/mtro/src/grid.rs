//! The return-class grid shared by the model's return head and the statistics.

use serde::{Deserialize, Serialize};

/// The return classes: class `k` in `0..num_returns` stands for the return
/// `return_min + k`. The released MGDT uses `return_min = -20` and
/// `num_returns = 120` (returns -20..99; a return of 100 or more acts as 99).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ReturnGrid {
    /// The return of class 0.
    pub return_min: i32,
    /// Number of classes (the length of the model's return logits).
    pub num_returns: usize,
}

impl Default for ReturnGrid {
    /// The released model's grid: 120 classes for returns -20..99.
    fn default() -> Self {
        ReturnGrid {
            return_min: -20,
            num_returns: 120,
        }
    }
}

impl ReturnGrid {
    /// The highest return of the grid, `return_min + num_returns - 1`.
    pub fn return_max(&self) -> i32 {
        self.return_min + self.num_returns as i32 - 1
    }

    /// The return that class `k` stands for (`return_min + k`).
    pub fn return_of_class(&self, k: usize) -> i32 {
        self.return_min + k as i32
    }

    /// The class of a (possibly fractional) return: rounded to the nearest
    /// integer (halves away from zero), then clamped to the grid, so returns
    /// of `return_max` or more land in the top class.
    ///
    /// ```
    /// let g = mtro::ReturnGrid::default();
    /// assert_eq!(g.class_of_return(-20.0), 0);
    /// assert_eq!(g.class_of_return(2.5), 23);
    /// assert_eq!(g.class_of_return(412.0), 119);
    /// assert_eq!(g.class_of_return(-77.0), 0);
    /// ```
    pub fn class_of_return(&self, r: f64) -> usize {
        let rounded = r.round();
        let clamped = rounded.clamp(self.return_min as f64, self.return_max() as f64);
        (clamped - self.return_min as f64) as usize
    }
}
