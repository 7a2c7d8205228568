//! `--record` and `--dump-frames`: the rollout crate records into a scratch
//! folder under its own names; as each episode ends, its files are moved to
//! the layout of `mtro-run` (so a folder never holds a half-written
//! recording under its final name):
//!
//! - `DIR/frames/<game>-<strategy>-<episode>/<step>.png`: the exact 84 x 84
//!   model frames, lossless, `000000.png` being the frame after reset;
//! - `DIR/videos/<game>-<strategy>-<episode>.gif`: the emulator's RGB
//!   screens with a band under the screen showing the running score and step
//!   (the rollout recorder writes plain screens; the score is drawn here,
//!   from the rewards the agent saw).

use std::fs::File;
use std::io::{BufReader, BufWriter};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use font8x8::UnicodeFonts;
use image::codecs::gif::{GifDecoder, GifEncoder, Repeat};
use image::{AnimationDecoder, Frame, Rgba, RgbaImage};

/// Height of the score band under the screen, in pixels.
pub const SCORE_BAND: u32 = 12;

/// Where the model frames of an episode go.
pub fn frames_dir(out: &Path, game: &str, strategy: &str, episode: u64) -> PathBuf {
    out.join("frames")
        .join(format!("{game}-{strategy}-{episode}"))
}

/// Where the GIF of an episode goes.
pub fn gif_path(out: &Path, game: &str, strategy: &str, episode: u64) -> PathBuf {
    out.join("videos")
        .join(format!("{game}-{strategy}-{episode}.gif"))
}

/// Moves a finished frame folder into place (replacing one left by an
/// earlier, interrupted attempt at the same episode).
pub fn move_frames(from: &Path, to: &Path) -> Result<()> {
    if let Some(p) = to.parent() {
        std::fs::create_dir_all(p).with_context(|| format!("cannot create {}", p.display()))?;
    }
    if to.exists() {
        std::fs::remove_dir_all(to).with_context(|| format!("cannot replace {}", to.display()))?;
    }
    std::fs::rename(from, to)
        .with_context(|| format!("cannot move {} to {}", from.display(), to.display()))
}

fn score_text(score: f64) -> String {
    if score.fract() == 0.0 {
        format!("{score:.0}")
    } else {
        format!("{score:.1}")
    }
}

fn draw_text(img: &mut RgbaImage, s: &str, x: u32, y: u32, c: Rgba<u8>) {
    for (i, ch) in s.chars().enumerate() {
        let g = font8x8::BASIC_FONTS.get(ch).unwrap_or([0; 8]);
        for (row, bits) in g.iter().enumerate() {
            for col in 0..8u32 {
                let (px, py) = (x + i as u32 * 8 + col, y + row as u32);
                if bits >> col & 1 == 1 && px < img.width() && py < img.height() {
                    img.put_pixel(px, py, c);
                }
            }
        }
    }
}

/// Rewrites the GIF at `from` into `to` with the score drawn: frame `k`
/// (0 = after reset) shows the sum of `rewards[..k]` and step `k`. Removes
/// `from` when done. The frame count must be `rewards.len() + 1`.
pub fn gif_with_score(from: &Path, to: &Path, rewards: &[f32]) -> Result<()> {
    let ctx = || format!("cannot draw the score into {}", from.display());
    let dec =
        GifDecoder::new(BufReader::new(File::open(from).with_context(ctx)?)).with_context(ctx)?;
    if let Some(p) = to.parent() {
        std::fs::create_dir_all(p).with_context(|| format!("cannot create {}", p.display()))?;
    }
    let tmp = to.with_extension("gif.partial");
    let out = File::create(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
    let mut enc = GifEncoder::new_with_speed(BufWriter::new(out), 10);
    enc.set_repeat(Repeat::Infinite).with_context(ctx)?;
    let mut score = 0.0f64;
    let mut n = 0usize;
    for (k, frame) in dec.into_frames().enumerate() {
        let frame = frame.with_context(ctx)?;
        if k > 0 {
            score += f64::from(*rewards.get(k - 1).unwrap_or(&0.0));
        }
        let delay = frame.delay();
        let screen = frame.into_buffer();
        let (w, h) = screen.dimensions();
        let mut img = RgbaImage::from_pixel(w, h + SCORE_BAND, Rgba([0, 0, 0, 255]));
        image::imageops::replace(&mut img, &screen, 0, 0);
        let text = format!("score {}  step {k}", score_text(score));
        draw_text(&mut img, &text, 2, h + 2, Rgba([255, 255, 255, 255]));
        enc.encode_frame(Frame::from_parts(img, 0, 0, delay))
            .with_context(ctx)?;
        n += 1;
    }
    drop(enc);
    if n != rewards.len() + 1 {
        anyhow::bail!(
            "{}: expected {} frames (reset + one per step), found {n}",
            from.display(),
            rewards.len() + 1
        );
    }
    std::fs::rename(&tmp, to)
        .with_context(|| format!("cannot move {} to {}", tmp.display(), to.display()))?;
    std::fs::remove_file(from).with_context(|| format!("cannot remove {}", from.display()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::Delay;

    #[test]
    fn score_band_is_drawn_per_frame() {
        let d = tempfile::tempdir().unwrap();
        let src = d.path().join("in.gif");
        {
            let mut enc = GifEncoder::new(File::create(&src).unwrap());
            for v in [10u8, 20, 30] {
                let img = RgbaImage::from_pixel(160, 20, Rgba([v, v, v, 255]));
                enc.encode_frame(Frame::from_parts(
                    img,
                    0,
                    0,
                    Delay::from_numer_denom_ms(1000, 15),
                ))
                .unwrap();
            }
        }
        let dst = gif_path(d.path(), "Pong", "mgdt", 3);
        gif_with_score(&src, &dst, &[1.0, 0.0]).unwrap();
        assert!(!src.exists());
        assert!(dst.ends_with("videos/Pong-mgdt-3.gif"));
        let frames: Vec<_> = GifDecoder::new(BufReader::new(File::open(&dst).unwrap()))
            .unwrap()
            .into_frames()
            .collect::<Result<_, _>>()
            .unwrap();
        assert_eq!(frames.len(), 3);
        let f0 = frames[0].buffer();
        assert_eq!(f0.dimensions(), (160, 20 + SCORE_BAND));
        assert_eq!(f0.get_pixel(5, 5).0[..3], [10, 10, 10]);
        // frames 0 and 1 differ in the band only by their text ("score 0" vs "score 1")
        let band = |f: &Frame| -> Vec<u8> {
            let b = f.buffer();
            (20..20 + SCORE_BAND)
                .flat_map(|y| (0..160).map(move |x| b.get_pixel(x, y).0[0]))
                .collect()
        };
        // the band of frame k is exactly the text "score <sum of rewards[..k]>  step <k>"
        let expected = |t: &str| -> Vec<u8> {
            let mut img = RgbaImage::from_pixel(160, 20 + SCORE_BAND, Rgba([0, 0, 0, 255]));
            draw_text(&mut img, t, 2, 22, Rgba([255, 255, 255, 255]));
            let img = &img;
            (20..20 + SCORE_BAND)
                .flat_map(|y| (0..160).map(move |x| img.get_pixel(x, y).0[0]))
                .collect()
        };
        assert!(expected("score 0  step 0").contains(&255));
        assert_eq!(band(&frames[0]), expected("score 0  step 0"));
        assert_eq!(band(&frames[1]), expected("score 1  step 1"));
        assert_eq!(band(&frames[2]), expected("score 1  step 2"));
        assert_ne!(band(&frames[1]), expected("score 0  step 1"));
        // a frame-count mismatch is an error
        let src2 = d.path().join("in2.gif");
        std::fs::copy(&dst, &src2).unwrap();
        assert!(gif_with_score(&src2, &d.path().join("x.gif"), &[1.0]).is_err());
    }
}
