//! Dopamine's Atari preprocessing as pure functions: max-pool of two
//! grayscale frames, area-interpolation resize to 84 x 84 (OpenCV's
//! `INTER_AREA`), and the JPEG round trip at quality 95 that the MGDT training
//! data went through. In the data flow (emulator -> preprocessing -> window
//! -> model -> ...) this turns an emulator screen into the model's frame.
//!
//! Every function works on frames from any source, so a user with their own
//! emulator gets the exact frames [`crate::AtariEnv`] produces:
//!
//! ```
//! use rollout::preprocess::{max_pool, resize_area, MODEL_FRAME_LEN};
//! let a = vec![10u8; 210 * 160];
//! let mut b = vec![0u8; 210 * 160];
//! b[0] = 200;
//! let pooled = max_pool(&a, &b).unwrap();
//! assert_eq!((pooled[0], pooled[1]), (200, 10));
//! let small = resize_area(&pooled, 160, 210).unwrap();
//! assert_eq!(small.len(), MODEL_FRAME_LEN);
//! assert_eq!(small[84 * 83 + 83], 10); // a flat region stays flat
//! ```

use crate::error::{Result, RolloutError};

/// Side of the model's square frame.
pub const MODEL_FRAME_SIZE: usize = 84;
/// Bytes of one model frame (84 x 84 x 1, row-major).
pub const MODEL_FRAME_LEN: usize = MODEL_FRAME_SIZE * MODEL_FRAME_SIZE;
/// JPEG quality of TensorFlow's `encode_jpeg` default, used by the reference.
pub const JPEG_QUALITY: i32 = 95;

/// Element-wise maximum of two equally sized frames.
pub fn max_pool(a: &[u8], b: &[u8]) -> Result<Vec<u8>> {
    let mut out = vec![0u8; a.len()];
    max_pool_into(a, b, &mut out)?;
    Ok(out)
}

/// [`max_pool`] into a caller-owned buffer of the same length.
pub fn max_pool_into(a: &[u8], b: &[u8], out: &mut [u8]) -> Result<()> {
    if a.len() != b.len() || a.len() != out.len() {
        return Err(RolloutError::InvalidInput(format!(
            "max_pool: expected three buffers of equal length, found {}, {} and {}",
            a.len(),
            b.len(),
            out.len()
        )));
    }
    for ((o, &x), &y) in out.iter_mut().zip(a).zip(b) {
        *o = x.max(y);
    }
    Ok(())
}

/// Luminance of an interleaved RGB frame, with the formula ALE uses for its
/// own grayscale palette: `round(0.2989 R + 0.5870 G + 0.1140 B)` (computed in
/// f64, halves rounded away from zero). For an ALE RGB screen this gives
/// exactly ALE's grayscale screen.
pub fn rgb_to_gray(rgb: &[u8]) -> Result<Vec<u8>> {
    if !rgb.len().is_multiple_of(3) {
        return Err(RolloutError::InvalidInput(format!(
            "rgb_to_gray: expected a multiple of 3 bytes (interleaved RGB), found {}",
            rgb.len()
        )));
    }
    Ok(rgb
        .chunks_exact(3)
        .map(|p| {
            let (r, g, b) = (p[0] as f64, p[1] as f64, p[2] as f64);
            (r * 0.2989 + g * 0.5870 + b * 0.1140).round() as u8
        })
        .collect())
}

/// One source contribution to one output pixel along one axis.
#[derive(Clone, Copy, Debug)]
struct Tap {
    src: usize,
    dst: usize,
    weight: f32,
}

/// Per-axis area weights, as OpenCV builds them for a fractional ratio: the
/// output cell `[d*scale, (d+1)*scale)` covers whole source pixels with
/// weight `1/cell` and the partly covered edge pixels with their covered
/// fraction over `cell`; edge slivers under 1e-3 are ignored. Weights are
/// computed in f64 and stored as f32, as in OpenCV.
fn area_taps(src_len: usize, dst_len: usize) -> Vec<Tap> {
    // OpenCV derives the scale as 1 / (dst/src), not src/dst; the two can
    // differ in the last bit.
    let scale = 1.0 / (dst_len as f64 / src_len as f64);
    let mut taps = Vec::with_capacity(src_len * 2);
    for d in 0..dst_len {
        let f1 = d as f64 * scale;
        let f2 = f1 + scale;
        let cell = scale.min(src_len as f64 - f1);
        let s2 = (f2.floor() as usize).min(src_len - 1);
        let s1 = (f1.ceil() as usize).min(s2);
        if s1 as f64 - f1 > 1e-3 {
            taps.push(Tap {
                src: s1 - 1,
                dst: d,
                weight: ((s1 as f64 - f1) / cell) as f32,
            });
        }
        for s in s1..s2 {
            taps.push(Tap {
                src: s,
                dst: d,
                weight: (1.0 / cell) as f32,
            });
        }
        if f2 - s2 as f64 > 1e-3 {
            taps.push(Tap {
                src: s2,
                dst: d,
                weight: ((f2 - s2 as f64).min(1.0).min(cell) / cell) as f32,
            });
        }
    }
    taps
}

/// Rounds like OpenCV's `saturate_cast<uchar>(float)`: to nearest, ties to
/// even, clamped to 0..=255.
fn saturate_u8(v: f32) -> u8 {
    v.round_ties_even().clamp(0.0, 255.0) as u8
}

/// Area-interpolation resize of a grayscale `width x height` frame (row-major)
/// to the model's 84 x 84, as OpenCV's `cv2.resize(..., (84, 84),
/// interpolation=cv2.INTER_AREA)` on uint8 (which dopamine used).
///
/// The frame must be at least 84 x 84 (only downscaling is supported; it is
/// OpenCV's area-averaging path). Fractional ratios (ALE's 160 x 210) follow
/// OpenCV's float algorithm bit for bit: per output pixel a weighted sum of
/// the covered source pixels, rows first, in f32, rounded to nearest even.
/// Integer ratios take OpenCV's "fast area" paths: exactly 2 x 2 (a 168 x 168
/// frame) is `(a + b + c + d + 2) >> 2`, halves rounded up; any other
/// integer ratio is the integer sum times `1/area` in f32, rounded to nearest
/// even. Every integer-ratio path is compared with OpenCV 4.13 bit for bit
/// (`tests/preprocess.rs`).
pub fn resize_area(src: &[u8], width: usize, height: usize) -> Result<Vec<u8>> {
    let mut out = vec![0u8; MODEL_FRAME_LEN];
    resize_area_into(
        src,
        width,
        height,
        MODEL_FRAME_SIZE,
        MODEL_FRAME_SIZE,
        &mut out,
    )?;
    Ok(out)
}

/// [`resize_area`] to any `out_w x out_h` no larger than the source, into `out`.
pub fn resize_area_into(
    src: &[u8],
    width: usize,
    height: usize,
    out_w: usize,
    out_h: usize,
    out: &mut [u8],
) -> Result<()> {
    if width == 0 || height == 0 || src.len() != width * height {
        return Err(RolloutError::InvalidInput(format!(
            "resize_area: expected a grayscale frame of {width}x{height} = {} bytes, found {}",
            width * height,
            src.len()
        )));
    }
    if out_w == 0 || out_h == 0 || out_w > width || out_h > height {
        return Err(RolloutError::InvalidInput(format!(
            "resize_area: only downscaling is supported: expected a frame of at least {out_w}x{out_h}, found {width}x{height}"
        )));
    }
    if out.len() != out_w * out_h {
        return Err(RolloutError::InvalidInput(format!(
            "resize_area: expected an output buffer of {} bytes, found {}",
            out_w * out_h,
            out.len()
        )));
    }
    if width.is_multiple_of(out_w) && height.is_multiple_of(out_h) {
        let (sx, sy) = (width / out_w, height / out_h);
        let scale = 1.0f32 / (sx * sy) as f32;
        for dy in 0..out_h {
            for dx in 0..out_w {
                let mut sum = 0i32;
                for y in dy * sy..(dy + 1) * sy {
                    let row = &src[y * width + dx * sx..y * width + (dx + 1) * sx];
                    sum += row.iter().map(|&v| v as i32).sum::<i32>();
                }
                out[dy * out_w + dx] = if (sx, sy) == (2, 2) {
                    // OpenCV's own 2 x 2 path: halves round up, not to even
                    ((sum + 2) >> 2) as u8
                } else {
                    saturate_u8(sum as f32 * scale)
                };
            }
        }
        return Ok(());
    }
    let xtaps = area_taps(width, out_w);
    let ytaps = area_taps(height, out_h);
    let mut row_buf = vec![0f32; out_w];
    let mut sum = vec![0f32; out_w];
    let mut current: Option<usize> = None;
    for ty in &ytaps {
        let row = &src[ty.src * width..(ty.src + 1) * width];
        row_buf.fill(0.0);
        for tx in &xtaps {
            row_buf[tx.dst] += row[tx.src] as f32 * tx.weight;
        }
        if current != Some(ty.dst) {
            if let Some(prev) = current {
                for (o, &s) in out[prev * out_w..(prev + 1) * out_w].iter_mut().zip(&sum) {
                    *o = saturate_u8(s);
                }
            }
            for (s, &b) in sum.iter_mut().zip(&row_buf) {
                *s = ty.weight * b;
            }
            current = Some(ty.dst);
        } else {
            for (s, &b) in sum.iter_mut().zip(&row_buf) {
                *s += ty.weight * b;
            }
        }
    }
    if let Some(prev) = current {
        for (o, &s) in out[prev * out_w..(prev + 1) * out_w].iter_mut().zip(&sum) {
            *o = saturate_u8(s);
        }
    }
    Ok(())
}

/// The JPEG round trip of the MGDT training data, through libjpeg-turbo (the
/// library inside TensorFlow's `encode_jpeg`/`decode_jpeg`): a grayscale
/// baseline JPEG at quality 95 with the accurate integer forward DCT
/// (`JDCT_ISLOW`, libjpeg's default, which `encode_jpeg` keeps), decoded with
/// the fast integer inverse DCT (`JDCT_IFAST`, the default TensorFlow's
/// `decode_jpeg` picks when `dct_method` is empty). Its pixels are
/// TensorFlow 2.21's bit for bit on 300 emulator frames, with libjpeg-turbo's
/// AVX2, SSE2 and plain C code alike (`tests/jpeg_tensorflow.rs`).
///
/// A codec holds two libjpeg-turbo handles; it is `Send` but not `Sync`.
pub struct JpegCodec {
    enc: *mut std::ffi::c_void,
    dec: *mut std::ffi::c_void,
    quality: i32,
}

// SAFETY: TurboJPEG handles carry no thread affinity; the codec is only used
// through `&mut self`, so one thread at a time touches them.
unsafe impl Send for JpegCodec {}

impl std::fmt::Debug for JpegCodec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("JpegCodec")
            .field("quality", &self.quality)
            .finish()
    }
}

fn tj_error(handle: *mut std::ffi::c_void, what: &str) -> RolloutError {
    // SAFETY: tj3GetErrorStr accepts any handle (or null) and returns a
    // NUL-terminated static or per-handle string.
    let msg = unsafe {
        let p = turbojpeg_sys::tj3GetErrorStr(handle);
        if p.is_null() {
            String::from("unknown error")
        } else {
            std::ffi::CStr::from_ptr(p).to_string_lossy().into_owned()
        }
    };
    RolloutError::Jpeg(format!("{what}: {msg}"))
}

impl JpegCodec {
    /// A codec at TensorFlow's default quality, 95.
    pub fn new() -> Result<JpegCodec> {
        Self::with_quality(JPEG_QUALITY)
    }

    /// A codec at `quality` (1..=100).
    pub fn with_quality(quality: i32) -> Result<JpegCodec> {
        if !(1..=100).contains(&quality) {
            return Err(RolloutError::InvalidInput(format!(
                "JPEG quality: expected 1..=100, found {quality}"
            )));
        }
        use turbojpeg_sys as tj;
        // SAFETY: plain constructor calls; null results are checked.
        unsafe {
            let enc = tj::tj3Init(tj::TJINIT_TJINIT_COMPRESS as i32);
            if enc.is_null() {
                return Err(tj_error(enc, "creating the JPEG compressor"));
            }
            let dec = tj::tj3Init(tj::TJINIT_TJINIT_DECOMPRESS as i32);
            if dec.is_null() {
                tj::tj3Destroy(enc);
                return Err(tj_error(dec, "creating the JPEG decompressor"));
            }
            let codec = JpegCodec { enc, dec, quality };
            let settings = [
                (enc, tj::TJPARAM_TJPARAM_QUALITY, quality),
                (enc, tj::TJPARAM_TJPARAM_SUBSAMP, tj::TJSAMP_TJSAMP_GRAY),
                (enc, tj::TJPARAM_TJPARAM_FASTDCT, 0),
                (enc, tj::TJPARAM_TJPARAM_OPTIMIZE, 0),
                (dec, tj::TJPARAM_TJPARAM_FASTDCT, 1),
            ];
            for (h, param, value) in settings {
                if tj::tj3Set(h, param as i32, value) != 0 {
                    return Err(tj_error(h, "configuring libjpeg-turbo"));
                }
            }
            Ok(codec)
        }
    }

    /// Encodes a grayscale `width x height` frame and decodes it again, in place.
    pub fn round_trip(&mut self, frame: &mut [u8], width: usize, height: usize) -> Result<()> {
        use turbojpeg_sys as tj;
        if width == 0 || height == 0 || frame.len() != width * height {
            return Err(RolloutError::InvalidInput(format!(
                "JPEG round trip: expected a grayscale frame of {width}x{height} = {} bytes, found {}",
                width * height,
                frame.len()
            )));
        }
        let (w, h) = (width as i32, height as i32);
        let mut jpeg: *mut u8 = std::ptr::null_mut();
        let mut size: usize = 0;
        // SAFETY: `frame` holds width*height gray pixels (pitch = width);
        // libjpeg-turbo allocates the output, freed below with tj3Free.
        unsafe {
            let rc = tj::tj3Compress8(
                self.enc,
                frame.as_ptr(),
                w,
                w,
                h,
                tj::TJPF_TJPF_GRAY,
                &mut jpeg,
                &mut size as *mut usize as *mut _,
            );
            if rc != 0 {
                if !jpeg.is_null() {
                    tj::tj3Free(jpeg as *mut _);
                }
                return Err(tj_error(self.enc, "encoding"));
            }
            let result = (|| {
                if tj::tj3DecompressHeader(self.dec, jpeg, size as _) != 0 {
                    return Err(tj_error(self.dec, "reading the JPEG header"));
                }
                let rc = tj::tj3Decompress8(
                    self.dec,
                    jpeg,
                    size as _,
                    frame.as_mut_ptr(),
                    w,
                    tj::TJPF_TJPF_GRAY,
                );
                if rc != 0 {
                    return Err(tj_error(self.dec, "decoding"));
                }
                Ok(())
            })();
            tj::tj3Free(jpeg as *mut _);
            result
        }
    }
}

impl Drop for JpegCodec {
    fn drop(&mut self) {
        // SAFETY: both handles came from tj3Init and are destroyed once.
        unsafe {
            turbojpeg_sys::tj3Destroy(self.enc);
            turbojpeg_sys::tj3Destroy(self.dec);
        }
    }
}

/// Turns any raw frame into the model's 84 x 84 u8 frame, with the code path
/// [`crate::AtariEnv`] uses: (max-pool) -> area resize -> optional JPEG round
/// trip.
#[derive(Debug)]
pub struct Preprocessor {
    jpeg: Option<JpegCodec>,
}

impl Preprocessor {
    /// A preprocessor; `jpeg` turns the quality-95 round trip on (the default
    /// of the reference evaluation).
    pub fn new(jpeg: bool) -> Result<Preprocessor> {
        Ok(Preprocessor {
            jpeg: if jpeg { Some(JpegCodec::new()?) } else { None },
        })
    }

    /// Whether the JPEG round trip is on.
    pub fn jpeg(&self) -> bool {
        self.jpeg.is_some()
    }

    /// A grayscale `width x height` frame to the model frame.
    pub fn gray(&mut self, gray: &[u8], width: usize, height: usize) -> Result<Vec<u8>> {
        let mut out = resize_area(gray, width, height)?;
        if let Some(codec) = self.jpeg.as_mut() {
            codec.round_trip(&mut out, MODEL_FRAME_SIZE, MODEL_FRAME_SIZE)?;
        }
        Ok(out)
    }

    /// An interleaved RGB `width x height` frame to the model frame (luminance
    /// by [`rgb_to_gray`]).
    pub fn rgb(&mut self, rgb: &[u8], width: usize, height: usize) -> Result<Vec<u8>> {
        if rgb.len() != width * height * 3 {
            return Err(RolloutError::InvalidInput(format!(
                "Preprocessor::rgb: expected {width}x{height}x3 = {} bytes, found {}",
                width * height * 3,
                rgb.len()
            )));
        }
        let gray = rgb_to_gray(rgb)?;
        self.gray(&gray, width, height)
    }

    /// The last two grayscale frames of an agent step, max-pooled, to the
    /// model frame (what dopamine does after each frame-skipped step).
    pub fn pooled(&mut self, a: &[u8], b: &[u8], width: usize, height: usize) -> Result<Vec<u8>> {
        let pooled = max_pool(a, b)?;
        self.gray(&pooled, width, height)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn taps_for_ale_width() {
        // 160 -> 84: scale = 1.904761..., output 0 covers [0, 1.9048): pixel 0
        // whole (1/1.9048 = 0.525) and 90.48% of pixel 1 (0.475).
        let t = area_taps(160, 84);
        assert_eq!((t[0].src, t[0].dst), (0, 0));
        assert!((t[0].weight - 0.525).abs() < 1e-6, "{}", t[0].weight);
        assert_eq!((t[1].src, t[1].dst), (1, 0));
        assert!((t[1].weight - 0.475).abs() < 1e-6, "{}", t[1].weight);
        // Each output's weights sum to 1 (within f32 rounding).
        for d in 0..84 {
            let s: f32 = t.iter().filter(|x| x.dst == d).map(|x| x.weight).sum();
            assert!((s - 1.0).abs() < 1e-5, "dst {d}: {s}");
        }
    }
}
