//! Recording what an episode looked like: an animated GIF of the emulator's
//! RGB screens at full resolution (optionally with the running score and
//! step drawn in a band under the screen), and the exact 84 x 84 model
//! frames as numbered lossless PNG files (`000000.png` is the frame after
//! reset).
//!
//! Both recorders can continue a saved episode: the GIF is a header and one
//! self-contained block per frame, so a recording cut at a frame boundary
//! ([`GifRecorder::save`]) continues by appending the next frame's block;
//! the PNG folder continues at the next number.

use std::collections::BTreeSet;
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use font8x8::UnicodeFonts;

use crate::error::{Result, RolloutError};
use crate::preprocess::MODEL_FRAME_SIZE;
use crate::runner::EpisodeJob;

/// Height of the score band under the screen, in pixels.
pub const SCORE_BAND: u32 = 12;

/// The GIF quantizer's speed: Atari screens have at most 128 colours (and
/// the band adds white), so the palette is exact at any speed; 10 only
/// matters for images with more colours.
const GIF_SPEED: i32 = 10;

/// Which episodes to record, and where.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RecordConfig {
    /// Output folder (created when needed).
    pub dir: PathBuf,
    /// Episode indices recorded (of every game and tag) as `<dir>/<Game>-<tag>-ep<index>.gif`.
    pub gif_episodes: BTreeSet<u64>,
    /// Episode indices whose model frames go to `<dir>/<Game>-<tag>-ep<index>-frames/NNNNNN.png`.
    pub png_episodes: BTreeSet<u64>,
    /// Draw the running score and the step under each GIF frame
    /// ([`SCORE_BAND`] pixels high): frame `k` shows the sum of the first
    /// `k` rewards and `step k`.
    pub score_band: bool,
}

impl RecordConfig {
    /// Whether any episode is recorded.
    pub fn is_empty(&self) -> bool {
        self.gif_episodes.is_empty() && self.png_episodes.is_empty()
    }

    /// GIF path of an episode.
    pub fn gif_path(&self, job: &EpisodeJob) -> PathBuf {
        self.dir.join(format!(
            "{}-{}-ep{:05}.gif",
            job.game.name, job.tag, job.episode_index
        ))
    }

    /// PNG folder of an episode.
    pub fn png_dir(&self, job: &EpisodeJob) -> PathBuf {
        self.dir.join(format!(
            "{}-{}-ep{:05}-frames",
            job.game.name, job.tag, job.episode_index
        ))
    }
}

fn rec_err(path: &Path, e: impl std::fmt::Display) -> RolloutError {
    RolloutError::Record {
        path: path.to_path_buf(),
        reason: e.to_string(),
    }
}

/// Discards the first `skip` bytes written to it: a continued GIF's header,
/// which the encoder always writes and the file already holds.
struct SkipHeader<W> {
    skip: usize,
    inner: W,
}

impl<W: Write> Write for SkipHeader<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        if self.skip >= buf.len() {
            self.skip -= buf.len();
            return Ok(buf.len());
        }
        let rest = &buf[self.skip..];
        let skipped = self.skip;
        self.skip = 0;
        Ok(skipped + self.inner.write(rest)?)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

/// Streams RGB screens into an animated GIF, one frame per agent step.
pub struct GifRecorder {
    path: PathBuf,
    enc: gif::Encoder<SkipHeader<BufWriter<File>>>,
    width: u16,
    height: u16,
    band: bool,
    delay: u16,
    rgba: Vec<u8>,
}

impl std::fmt::Debug for GifRecorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GifRecorder")
            .field("path", &self.path)
            .finish()
    }
}

impl GifRecorder {
    /// Creates `path`; frames are `width x height` RGB shown for
    /// `frame_skip` emulator frames each (60 Hz), with the score band under
    /// them if `band`.
    pub fn create(
        path: &Path,
        width: usize,
        height: usize,
        frame_skip: u32,
        band: bool,
    ) -> Result<GifRecorder> {
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).map_err(|e| rec_err(parent, e))?;
        }
        let file = File::create(path).map_err(|e| rec_err(path, e))?;
        Self::open(path, file, 0, width, height, frame_skip, band)
    }

    /// Continues the recording at `path` after its first `bytes` bytes (a
    /// length [`GifRecorder::save`] returned; anything after it, written
    /// after that save, is cut off). The other arguments must be those the
    /// recording was created with.
    pub fn resume(
        path: &Path,
        bytes: u64,
        width: usize,
        height: usize,
        frame_skip: u32,
        band: bool,
    ) -> Result<GifRecorder> {
        // Append: the encoder's writes land after the kept frames.
        let file = OpenOptions::new()
            .append(true)
            .open(path)
            .map_err(|e| rec_err(path, format!("cannot continue the recording: {e}")))?;
        let len = file.metadata().map_err(|e| rec_err(path, e))?.len();
        if len < bytes {
            return Err(rec_err(
                path,
                format!(
                    "cannot continue the recording: expected at least {bytes} bytes (its \
                     length at the snapshot), found {len}"
                ),
            ));
        }
        file.set_len(bytes).map_err(|e| rec_err(path, e))?;
        let (w, h) = Self::dims(width, height, band).map_err(|e| rec_err(path, e))?;
        let header = Self::header_len(w, h)?;
        if bytes < header as u64 {
            return Err(rec_err(
                path,
                format!("cannot continue the recording: {bytes} bytes is shorter than its header"),
            ));
        }
        Self::open(path, file, header, width, height, frame_skip, band)
    }

    fn open(
        path: &Path,
        file: File,
        skip: usize,
        width: usize,
        height: usize,
        frame_skip: u32,
        band: bool,
    ) -> Result<GifRecorder> {
        let (w, h) = Self::dims(width, height, band).map_err(|e| rec_err(path, e))?;
        let sink = SkipHeader {
            skip,
            inner: BufWriter::new(file),
        };
        let mut enc = gif::Encoder::new(sink, w, h, &[]).map_err(|e| rec_err(path, e))?;
        enc.set_repeat(gif::Repeat::Infinite)
            .map_err(|e| rec_err(path, e))?;
        Ok(GifRecorder {
            path: path.to_path_buf(),
            enc,
            width: width as u16,
            height: height as u16,
            band,
            // GIF delays are in 1/100 s: frame_skip / 60 s, rounded.
            delay: ((frame_skip.max(1) * 100 + 30) / 60) as u16,
            rgba: Vec::new(),
        })
    }

    /// The GIF's size: the screen, plus the band.
    fn dims(width: usize, height: usize, band: bool) -> std::result::Result<(u16, u16), String> {
        let h = height + if band { SCORE_BAND as usize } else { 0 };
        match (u16::try_from(width), u16::try_from(h)) {
            (Ok(w), Ok(h)) => Ok((w, h)),
            _ => Err(format!(
                "a GIF is at most 65535 x 65535, found {width} x {h}"
            )),
        }
    }

    /// Bytes of the header (screen descriptor and loop extension) a
    /// recording of this size starts with.
    fn header_len(width: u16, height: u16) -> Result<usize> {
        let mut enc = gif::Encoder::new(Vec::new(), width, height, &[])
            .map_err(|e| RolloutError::InvalidInput(format!("GIF header: {e}")))?;
        enc.set_repeat(gif::Repeat::Infinite)
            .map_err(|e| RolloutError::InvalidInput(format!("GIF header: {e}")))?;
        let n = enc.get_ref().len();
        drop(enc);
        Ok(n)
    }

    /// Appends one interleaved RGB screen; with the band, `score` and
    /// `step` are drawn under it.
    pub fn push_rgb(&mut self, rgb: &[u8], score: f64, step: u64) -> Result<()> {
        let (w, h) = (self.width as usize, self.height as usize);
        if rgb.len() != w * h * 3 {
            return Err(RolloutError::InvalidInput(format!(
                "GIF frame: expected {w}x{h}x3 = {} bytes, found {}",
                w * h * 3,
                rgb.len()
            )));
        }
        let band_rows = if self.band { SCORE_BAND as usize } else { 0 };
        self.rgba.clear();
        self.rgba.reserve(w * (h + band_rows) * 4);
        for p in rgb.chunks_exact(3) {
            self.rgba.extend_from_slice(&[p[0], p[1], p[2], 255]);
        }
        if self.band {
            let start = self.rgba.len();
            self.rgba.resize(start + w * band_rows * 4, 0);
            let band = &mut self.rgba[start..];
            for px in band.chunks_exact_mut(4) {
                px[3] = 255;
            }
            let text = format!("score {}  step {step}", score_text(score));
            draw_text(band, w, band_rows, &text, 2, 2);
        }
        let mut frame = gif::Frame::from_rgba_speed(
            w as u16,
            (h + band_rows) as u16,
            &mut self.rgba,
            GIF_SPEED,
        );
        frame.delay = self.delay;
        self.enc
            .write_frame(&frame)
            .map_err(|e| rec_err(&self.path, e))
    }

    /// Writes what is buffered to disk and returns the recording's length,
    /// all of it whole frames: what [`GifRecorder::resume`] continues from.
    pub fn save(&mut self) -> Result<u64> {
        let w = &mut self.enc.get_mut().inner;
        w.flush().map_err(|e| rec_err(&self.path, e))?;
        let f = w.get_ref();
        f.sync_data().map_err(|e| rec_err(&self.path, e))?;
        Ok(f.metadata().map_err(|e| rec_err(&self.path, e))?.len())
    }

    /// Path being written.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

fn score_text(score: f64) -> String {
    if score.fract() == 0.0 {
        format!("{score:.0}")
    } else {
        format!("{score:.1}")
    }
}

/// White 8 x 8 text at (x, y) of an RGBA image `w` pixels wide, `h` high.
fn draw_text(rgba: &mut [u8], w: usize, h: usize, s: &str, x: usize, y: usize) {
    for (i, ch) in s.chars().enumerate() {
        let glyph = font8x8::BASIC_FONTS.get(ch).unwrap_or([0; 8]);
        for (row, bits) in glyph.iter().enumerate() {
            for col in 0..8 {
                let (px, py) = (x + i * 8 + col, y + row);
                if bits >> col & 1 == 1 && px < w && py < h {
                    let o = (py * w + px) * 4;
                    rgba[o..o + 3].fill(255);
                }
            }
        }
    }
}

/// Writes model frames as `000000.png`, `000001.png`, ... into a folder.
#[derive(Debug)]
pub struct PngDumper {
    dir: PathBuf,
    next: u64,
}

impl PngDumper {
    /// Creates the folder (emptied if an earlier attempt left one).
    pub fn create(dir: &Path) -> Result<PngDumper> {
        if dir.exists() {
            std::fs::remove_dir_all(dir).map_err(|e| rec_err(dir, e))?;
        }
        std::fs::create_dir_all(dir).map_err(|e| rec_err(dir, e))?;
        Ok(PngDumper {
            dir: dir.to_path_buf(),
            next: 0,
        })
    }

    /// Continues the folder at frame `next`: frames `0..next` must be there;
    /// any later ones (written after the snapshot) are removed.
    pub fn resume(dir: &Path, next: u64) -> Result<PngDumper> {
        let d = PngDumper {
            dir: dir.to_path_buf(),
            next,
        };
        if let Some(missing) = (0..next).map(|k| d.path_of(k)).find(|p| !p.exists()) {
            return Err(rec_err(
                &missing,
                format!("cannot continue the frame dump: frames 0..{next} expected, this one is missing"),
            ));
        }
        let mut k = next;
        while d.path_of(k).exists() {
            std::fs::remove_file(d.path_of(k)).map_err(|e| rec_err(&d.path_of(k), e))?;
            k += 1;
        }
        Ok(d)
    }

    fn path_of(&self, k: u64) -> PathBuf {
        self.dir.join(format!("{k:06}.png"))
    }

    /// Writes the next 84 x 84 grayscale frame, losslessly.
    pub fn push(&mut self, frame: &[u8]) -> Result<PathBuf> {
        let path = self.path_of(self.next);
        let s = MODEL_FRAME_SIZE as u32;
        if frame.len() != (s * s) as usize {
            return Err(RolloutError::InvalidInput(format!(
                "PNG frame: expected 84x84 = {} bytes, found {}",
                s * s,
                frame.len()
            )));
        }
        image::save_buffer_with_format(
            &path,
            frame,
            s,
            s,
            image::ExtendedColorType::L8,
            image::ImageFormat::Png,
        )
        .map_err(|e| rec_err(&path, e))?;
        self.next += 1;
        Ok(path)
    }

    /// Folder being written.
    pub fn dir(&self) -> &Path {
        &self.dir
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::AnimationDecoder;

    fn frames_of(path: &Path) -> Vec<image::RgbaImage> {
        let dec =
            image::codecs::gif::GifDecoder::new(std::io::BufReader::new(File::open(path).unwrap()))
                .unwrap();
        dec.into_frames()
            .collect_frames()
            .unwrap()
            .into_iter()
            .map(|f| f.into_buffer())
            .collect()
    }

    fn screen(v: u8) -> Vec<u8> {
        (0..160 * 20)
            .flat_map(|i| [v, (i % 7) as u8 * 30, 40])
            .collect()
    }

    #[test]
    fn score_band_shows_the_running_score_and_step() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("a.gif");
        let mut g = GifRecorder::create(&p, 160, 20, 4, true).unwrap();
        for (k, score) in [(0u64, 0.0), (1, 1.0), (2, 1.0)] {
            g.push_rgb(&screen(10 * k as u8), score, k).unwrap();
        }
        drop(g);
        let frames = frames_of(&p);
        assert_eq!(frames.len(), 3);
        assert_eq!(frames[0].dimensions(), (160, 20 + SCORE_BAND));
        assert_eq!(frames[1].get_pixel(0, 0).0, [10, 0, 40, 255], "screen kept");
        let band = |f: &image::RgbaImage| -> Vec<u8> {
            (20..20 + SCORE_BAND)
                .flat_map(|y| (0..160).map(move |x| f.get_pixel(x, y).0[0]))
                .collect()
        };
        // The band of frame k is exactly the text drawn on black.
        let expected = |t: &str| -> Vec<u8> {
            let mut b = vec![0u8; 160 * SCORE_BAND as usize * 4];
            draw_text(&mut b, 160, SCORE_BAND as usize, t, 2, 2);
            b.chunks(4).map(|p| p[0]).collect()
        };
        assert!(expected("score 0  step 0").contains(&255));
        assert_eq!(band(&frames[0]), expected("score 0  step 0"));
        assert_eq!(band(&frames[1]), expected("score 1  step 1"));
        assert_eq!(band(&frames[2]), expected("score 1  step 2"));
        assert_ne!(band(&frames[1]), expected("score 0  step 1"));
        assert_eq!(score_text(2.5), "2.5");
    }

    /// Cut at a save, with frames written after it (as a killed run
    /// leaves it), and continued: byte for byte the uninterrupted file.
    #[test]
    fn a_continued_gif_equals_the_uninterrupted_one() {
        let d = tempfile::tempdir().unwrap();
        for band in [false, true] {
            let whole = d.path().join(format!("whole-{band}.gif"));
            let mut g = GifRecorder::create(&whole, 160, 20, 4, band).unwrap();
            for k in 0..6u64 {
                g.push_rgb(&screen(k as u8 * 20), k as f64, k).unwrap();
            }
            drop(g);

            let cut = d.path().join(format!("cut-{band}.gif"));
            let mut g = GifRecorder::create(&cut, 160, 20, 4, band).unwrap();
            let mut at = 0;
            for k in 0..5u64 {
                if k == 3 {
                    at = g.save().unwrap();
                }
                g.push_rgb(&screen(k as u8 * 20), k as f64, k).unwrap();
            }
            g.save().unwrap();
            std::mem::forget(g); // killed: no trailer
            let mut g = GifRecorder::resume(&cut, at, 160, 20, 4, band).unwrap();
            for k in 3..6u64 {
                g.push_rgb(&screen(k as u8 * 20), k as f64, k).unwrap();
            }
            drop(g);
            assert_eq!(std::fs::read(&cut).unwrap(), std::fs::read(&whole).unwrap());
            assert_eq!(frames_of(&cut).len(), 6);

            // A file shorter than the save is refused, naming it.
            let e = GifRecorder::resume(&cut, 1 << 30, 160, 20, 4, band).unwrap_err();
            assert!(e.to_string().contains("cut-"), "{e}");
        }
    }

    #[test]
    fn a_continued_frame_dump_drops_later_frames_and_needs_earlier_ones() {
        let d = tempfile::tempdir().unwrap();
        let dir = d.path().join("f");
        let mut p = PngDumper::create(&dir).unwrap();
        let frame = vec![7u8; MODEL_FRAME_SIZE * MODEL_FRAME_SIZE];
        for _ in 0..5 {
            p.push(&frame).unwrap();
        }
        let mut q = PngDumper::resume(&dir, 3).unwrap();
        assert!(!dir.join("000003.png").exists() && !dir.join("000004.png").exists());
        assert_eq!(q.push(&frame).unwrap(), dir.join("000003.png"));
        std::fs::remove_file(dir.join("000001.png")).unwrap();
        let e = PngDumper::resume(&dir, 3).unwrap_err();
        assert!(e.to_string().contains("000001.png"), "{e}");
        // A fresh start empties the folder.
        PngDumper::create(&dir).unwrap();
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 0);
    }
}
