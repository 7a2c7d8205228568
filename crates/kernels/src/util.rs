//! Small helpers shared by the kernel drivers.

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

pub(crate) fn div_ceil(a: usize, b: usize) -> usize {
    a.div_ceil(b)
}
