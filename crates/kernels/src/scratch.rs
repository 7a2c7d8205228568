//! Page-aligned buffers: packed weights (fixed size, made once at load) and
//! the per-call scratch space that lives in the [`crate::Pool`] and only
//! grows, so the steady state allocates nothing.
//!
//! 4 KiB alignment keeps every AMX tile (1-2 KiB) and every 64-byte vector
//! load inside one page and one cache line.

use std::alloc::{alloc_zeroed, dealloc, handle_alloc_error, Layout};
use std::ptr::NonNull;

const ALIGN: usize = 4096;

/// A zero-initialised, 4 KiB-aligned array of plain numbers (`f32`, `u16`).
pub(crate) struct AVec<T: Copy> {
    ptr: NonNull<T>,
    len: usize,
}

// SAFETY: AVec owns its allocation like a Vec<T> of plain numbers.
unsafe impl<T: Copy + Send> Send for AVec<T> {}
unsafe impl<T: Copy + Sync> Sync for AVec<T> {}

impl<T: Copy> AVec<T> {
    /// `len` zeros (all-zero bits are 0.0 for f32 and 0 for u16).
    pub(crate) fn zeroed(len: usize) -> AVec<T> {
        let bytes = len.max(1) * std::mem::size_of::<T>();
        let layout = Layout::from_size_align(bytes, ALIGN).expect("buffer size overflows");
        // SAFETY: layout has non-zero size.
        let raw = unsafe { alloc_zeroed(layout) };
        let Some(ptr) = NonNull::new(raw as *mut T) else {
            handle_alloc_error(layout)
        };
        AVec { ptr, len }
    }

    pub(crate) fn as_mut_slice(&mut self) -> &mut [T] {
        // SAFETY: as above, and we hold &mut self.
        unsafe { std::slice::from_raw_parts_mut(self.ptr.as_ptr(), self.len) }
    }

    pub(crate) fn as_ptr(&self) -> *const T {
        self.ptr.as_ptr()
    }

    pub(crate) fn as_mut_ptr(&mut self) -> *mut T {
        self.ptr.as_ptr()
    }

    pub(crate) fn len(&self) -> usize {
        self.len
    }
}

impl<T: Copy> Drop for AVec<T> {
    fn drop(&mut self) {
        let bytes = self.len.max(1) * std::mem::size_of::<T>();
        let layout = Layout::from_size_align(bytes, ALIGN).expect("checked at allocation");
        // SAFETY: allocated in `zeroed` with this layout.
        unsafe { dealloc(self.ptr.as_ptr() as *mut u8, layout) };
    }
}

/// A grow-only aligned byte buffer.
#[derive(Default)]
pub(crate) struct GrowBuf {
    buf: Option<AVec<u8>>,
}

impl GrowBuf {
    /// A pointer to at least `bytes` bytes (contents unspecified after growth
    /// beyond zero-fill: callers always write before they read).
    pub(crate) fn ensure(&mut self, bytes: usize) -> *mut u8 {
        let big_enough = self.buf.as_ref().is_some_and(|b| b.len() >= bytes);
        if !big_enough {
            // Round up so slowly growing sizes do not reallocate each call.
            let want = bytes.max(1).next_power_of_two();
            self.buf = Some(AVec::zeroed(want));
        }
        self.buf.as_mut().expect("just ensured").as_mut_ptr()
    }
}

/// The scratch space one kernel call needs: the packed activations `a` and
/// per-thread accumulators `c` (AMX).
#[derive(Default)]
pub(crate) struct Scratch {
    pub(crate) a: GrowBuf,
    pub(crate) c: GrowBuf,
}
