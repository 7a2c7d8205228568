//! Small helpers shared by the kernel drivers.

use std::ops::Range;

/// A raw pointer that may cross into the pool's jobs. Every use documents
/// why the parts touch disjoint memory (or only read).
#[derive(Clone, Copy)]
pub(crate) struct SendPtr<T>(*mut T);

// SAFETY: a plain address; the drivers guarantee disjoint writes.
unsafe impl<T> Send for SendPtr<T> {}
unsafe impl<T> Sync for SendPtr<T> {}

impl<T> SendPtr<T> {
    pub(crate) fn new(p: *mut T) -> Self {
        SendPtr(p)
    }
    pub(crate) fn from_const(p: *const T) -> Self {
        SendPtr(p as *mut T)
    }
    /// A method (not field access) so closures capture the whole wrapper.
    pub(crate) fn get(self) -> *mut T {
        self.0
    }
}

/// The `part`-th of `parts` contiguous, nearly equal ranges of `0..total`.
pub(crate) fn split(total: usize, parts: usize, part: usize) -> Range<usize> {
    (total * part / parts)..(total * (part + 1) / parts)
}

/// How a job divides an output of `row_blocks` x `col_panels` tiles among
/// its parts: along columns when there are enough column panels (each part
/// then streams its own slice of the weights exactly once), else along rows.
/// Either way every output element is summed in the same order, so results do
/// not depend on the thread count.
pub(crate) fn partition(
    row_blocks: usize,
    col_panels: usize,
    parts: usize,
    part: usize,
) -> (Range<usize>, Range<usize>) {
    if col_panels >= 2 * parts || row_blocks < 2 * parts || col_panels >= row_blocks {
        (0..row_blocks, split(col_panels, parts, part))
    } else {
        (split(row_blocks, parts, part), 0..col_panels)
    }
}

pub(crate) fn div_ceil(a: usize, b: usize) -> usize {
    a.div_ceil(b)
}
