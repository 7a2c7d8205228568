//! Recording what an episode looked like: an animated GIF of the emulator's
//! RGB screens at full resolution, and the exact 84 x 84 model frames as
//! numbered lossless PNG files (`000000.png` is the frame after reset).

use std::collections::BTreeSet;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use image::codecs::gif::{GifEncoder, Repeat};
use image::{Delay, Frame, RgbaImage};

use crate::error::{Result, RolloutError};
use crate::preprocess::MODEL_FRAME_SIZE;
use crate::runner::EpisodeJob;

/// Which episodes to record, and where.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RecordConfig {
    /// Output folder (created when needed).
    pub dir: PathBuf,
    /// Episode indices recorded (of every game and tag) as `<dir>/<Game>-<tag>-ep<index>.gif`.
    pub gif_episodes: BTreeSet<u64>,
    /// Episode indices whose model frames go to `<dir>/<Game>-<tag>-ep<index>-frames/NNNNNN.png`.
    pub png_episodes: BTreeSet<u64>,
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

/// Streams RGB screens into an animated GIF, one frame per agent step.
pub struct GifRecorder {
    path: PathBuf,
    enc: GifEncoder<BufWriter<File>>,
    width: u32,
    height: u32,
    delay: Delay,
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
    /// `frame_skip` emulator frames each (60 Hz).
    pub fn create(
        path: &Path,
        width: usize,
        height: usize,
        frame_skip: u32,
    ) -> Result<GifRecorder> {
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).map_err(|e| rec_err(parent, e))?;
        }
        let file = File::create(path).map_err(|e| rec_err(path, e))?;
        // Atari screens have at most 128 colours, so the encoder's palette is
        // exact; speed 10 only matters for images with more colours.
        let mut enc = GifEncoder::new_with_speed(BufWriter::new(file), 10);
        enc.set_repeat(Repeat::Infinite)
            .map_err(|e| rec_err(path, e))?;
        Ok(GifRecorder {
            path: path.to_path_buf(),
            enc,
            width: width as u32,
            height: height as u32,
            delay: Delay::from_numer_denom_ms(1000 * frame_skip.max(1), 60),
        })
    }

    /// Appends one interleaved RGB screen.
    pub fn push_rgb(&mut self, rgb: &[u8]) -> Result<()> {
        let n = (self.width * self.height) as usize;
        if rgb.len() != n * 3 {
            return Err(RolloutError::InvalidInput(format!(
                "GIF frame: expected {}x{}x3 = {} bytes, found {}",
                self.width,
                self.height,
                n * 3,
                rgb.len()
            )));
        }
        let mut rgba = Vec::with_capacity(n * 4);
        for p in rgb.chunks_exact(3) {
            rgba.extend_from_slice(&[p[0], p[1], p[2], 255]);
        }
        let img = RgbaImage::from_raw(self.width, self.height, rgba)
            .ok_or_else(|| rec_err(&self.path, "frame buffer size"))?;
        self.enc
            .encode_frame(Frame::from_parts(img, 0, 0, self.delay))
            .map_err(|e| rec_err(&self.path, e))
    }

    /// Path being written.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// Writes model frames as `000000.png`, `000001.png`, ... into a folder.
#[derive(Debug)]
pub struct PngDumper {
    dir: PathBuf,
    next: u64,
}

impl PngDumper {
    /// Creates the folder.
    pub fn create(dir: &Path) -> Result<PngDumper> {
        std::fs::create_dir_all(dir).map_err(|e| rec_err(dir, e))?;
        Ok(PngDumper {
            dir: dir.to_path_buf(),
            next: 0,
        })
    }

    /// Writes the next 84 x 84 grayscale frame, losslessly.
    pub fn push(&mut self, frame: &[u8]) -> Result<PathBuf> {
        let path = self.dir.join(format!("{:06}.png", self.next));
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
