//! The portable int8 micro-kernel: plain i32 arithmetic on the packed
//! layout (every target; the compiler vectorizes what it can). It reads
//! only the signed copy of the activations.

/// See [`super::Ukr`].
///
/// # Safety
/// `a` holds `kq * 16` bytes, `b` `kq * 64`, `c` 4 rows of 16 i32 at
/// stride 64.
pub(super) unsafe fn ukr(
    kq: usize,
    a: *const u8,
    _a2: *const u8,
    b: *const i8,
    c: *mut i32,
    first: bool,
) {
    let a = std::slice::from_raw_parts(a as *const i8, kq * 16);
    let b = std::slice::from_raw_parts(b, kq * 64);
    let mut acc = [[0i32; 16]; 4];
    for (ag, bg) in a.chunks_exact(16).zip(b.chunks_exact(64)) {
        for (r, accr) in acc.iter_mut().enumerate() {
            let ar = &ag[r * 4..r * 4 + 4];
            for (j, s) in accr.iter_mut().enumerate() {
                let w = &bg[j * 4..j * 4 + 4];
                *s += ar
                    .iter()
                    .zip(w)
                    .map(|(&x, &y)| i32::from(x) * i32::from(y))
                    .sum::<i32>();
            }
        }
    }
    for (r, accr) in acc.iter().enumerate() {
        let d = std::slice::from_raw_parts_mut(c.add(r * super::UNIT_COLS), 16);
        for (d, &s) in d.iter_mut().zip(accr) {
            *d = if first { s } else { *d + s };
        }
    }
}
