//! Page-aligned buffers: packed weights (fixed size, made once at load) and
//! the per-call scratch space that lives in the [`crate::Pool`] and only
//! grows, so the steady state allocates nothing.
//!
//! 4 KiB alignment keeps every AMX tile (1-2 KiB) and every 64-byte vector
//! load inside one page and one cache line.
//!
//! Buffers of 2 MiB and more (the packed weights: 393 MB per 200M model in
//! bf16) are mapped directly on Linux, 2 MiB aligned, with
//! `madvise(MADV_HUGEPAGE)`: streaming the weights with 4 KiB pages costs a
//! TLB miss (and a page walk in the middle of the prefetch stream) every
//! 4 KiB, since the weights are ~100x larger than the TLB's reach.

use std::alloc::{alloc_zeroed, dealloc, handle_alloc_error, Layout};
use std::ptr::NonNull;

const ALIGN: usize = 4096;

/// A zero-initialised, 4 KiB-aligned array of plain numbers (`f32`, `u16`).
pub(crate) struct AVec<T: Copy> {
    ptr: NonNull<T>,
    len: usize,
    /// `(base, bytes)` of the mapping when the buffer was mapped with
    /// `mmap` (huge pages) instead of the global allocator.
    mapping: Option<(usize, usize)>,
}

/// Buffers at least this large get their own huge-page mapping.
#[cfg(target_os = "linux")]
const HUGE: usize = 2 << 20;

// SAFETY: AVec owns its allocation like a Vec<T> of plain numbers.
unsafe impl<T: Copy + Send> Send for AVec<T> {}
unsafe impl<T: Copy + Sync> Sync for AVec<T> {}

impl<T: Copy> AVec<T> {
    /// `len` zeros (all-zero bits are 0.0 for f32 and 0 for u16).
    pub(crate) fn zeroed(len: usize) -> AVec<T> {
        let bytes = len.max(1) * std::mem::size_of::<T>();
        #[cfg(target_os = "linux")]
        if bytes >= HUGE {
            if let Some(v) = Self::mapped(len, bytes) {
                return v;
            }
        }
        let layout = Layout::from_size_align(bytes, ALIGN).expect("buffer size overflows");
        // SAFETY: layout has non-zero size.
        let raw = unsafe { alloc_zeroed(layout) };
        let Some(ptr) = NonNull::new(raw as *mut T) else {
            handle_alloc_error(layout)
        };
        AVec {
            ptr,
            len,
            mapping: None,
        }
    }

    /// A fresh anonymous mapping (zero filled by the OS), 2 MiB aligned and
    /// advised for transparent huge pages; `None` if the OS refuses, and
    /// the caller falls back to the allocator.
    #[cfg(target_os = "linux")]
    fn mapped(len: usize, bytes: usize) -> Option<AVec<T>> {
        let total = bytes.checked_add(HUGE)?;
        // SAFETY: a private anonymous mapping of `total` bytes; the result
        // is checked before use.
        let base = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                total,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_PRIVATE | libc::MAP_ANONYMOUS,
                -1,
                0,
            )
        };
        if base == libc::MAP_FAILED {
            return None;
        }
        let start = (base as usize).next_multiple_of(HUGE);
        // SAFETY: [start, start + bytes) lies inside the mapping. The
        // advice is best effort: without huge pages the buffer still works.
        unsafe { libc::madvise(start as *mut libc::c_void, bytes, libc::MADV_HUGEPAGE) };
        Some(AVec {
            ptr: NonNull::new(start as *mut T)?,
            len,
            mapping: Some((base as usize, total)),
        })
    }

    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    pub(crate) fn as_slice(&self) -> &[T] {
        // SAFETY: `ptr` holds `len` initialised values (zeroed at creation).
        unsafe { std::slice::from_raw_parts(self.ptr.as_ptr(), self.len) }
    }

    pub(crate) fn as_mut_slice(&mut self) -> &mut [T] {
        // SAFETY: as above, and we hold &mut self.
        unsafe { std::slice::from_raw_parts_mut(self.ptr.as_ptr(), self.len) }
    }

    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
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
        if let Some((base, total)) = self.mapping {
            // SAFETY: the mapping made in `mapped`, unmapped once.
            #[cfg(target_os = "linux")]
            unsafe {
                libc::munmap(base as *mut libc::c_void, total)
            };
            #[cfg(not(target_os = "linux"))]
            let _ = (base, total);
            return;
        }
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
