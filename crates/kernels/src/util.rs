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

/// Packs `w` (`[k, n]` row-major) into column panels `[panel][k][nr]`
/// (zero padded past `n`) for the FMA kernels, optionally rounding every
/// weight to bf16 first.
pub(crate) fn pack_panels(
    w: &[f32],
    k: usize,
    n: usize,
    nr: usize,
    round: bool,
) -> crate::scratch::AVec<f32> {
    let panels = n.div_ceil(nr);
    let mut packed = crate::scratch::AVec::<f32>::zeroed(panels * k * nr);
    let dst = packed.as_mut_slice();
    for p in 0..k {
        let row = &w[p * n..(p + 1) * n];
        for (jp, cols) in row.chunks(nr).enumerate() {
            let base = (jp * k + p) * nr;
            for (d, &v) in dst[base..base + cols.len()].iter_mut().zip(cols) {
                *d = if round {
                    crate::bf16::round_to_bf16(v)
                } else {
                    v
                };
            }
        }
    }
    packed
}

/// Which instantiation of the element-wise and attention loops this CPU
/// runs (see `norm` and `attention`).
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub(crate) enum Isa {
    /// AVX-512F and FMA: the hand-vectorised attention helpers too.
    Avx512,
    /// AVX2 and FMA (x86-64 CPUs without AVX-512): the portable loops,
    /// auto-vectorised on 8 lanes, multiply-adds fused.
    Avx2,
    /// Anything else: the portable loops, unfused.
    Portable,
}

impl Isa {
    pub(crate) fn get() -> Isa {
        let f = crate::cpu::cpu_features();
        if f.avx512f && f.avx2_fma {
            Isa::Avx512
        } else if f.avx2_fma {
            Isa::Avx2
        } else {
            Isa::Portable
        }
    }
}

/// `a + b * c`, fused where the build has FMA.
#[inline(always)]
pub(crate) fn madd<const FMA: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FMA {
        b.mul_add(c, a)
    } else {
        a + b * c
    }
}

/// Grows `v` to at least `n` values (never shrinks: buffers are reused).
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
pub(crate) fn grow<T: Clone + Default>(v: &mut Vec<T>, n: usize) {
    if v.len() < n {
        v.resize(n, T::default());
    }
}
