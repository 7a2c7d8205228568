//! `--record` and `--dump-frames`: the rollout crate records into a scratch
//! folder under its own names; as each episode ends, its files are moved to
//! the layout of `mtro-run` (so a folder never holds a half-written
//! recording under its final name):
//!
//! - `DIR/frames/<game>-<strategy>-<episode>/<step>.png`: the exact 84 x 84
//!   model frames, lossless, `000000.png` being the frame after reset;
//! - `DIR/videos/<game>-<strategy>-<episode>.gif`: the emulator's RGB
//!   screens with a band under the screen showing the running score and step
//!   (drawn by the rollout recorder, [`rollout::RecordConfig::score_band`]).
//!
//! An episode saved in flight keeps its recording in the scratch folder, and
//! a resumed episode continues it there.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

/// Height of the score band under the screen, in pixels.
pub use rollout::record::SCORE_BAND;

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

/// Moves a finished recording (a GIF, or a frame folder) into place,
/// replacing one left by an earlier, interrupted attempt at the same
/// episode.
pub fn move_into_place(from: &Path, to: &Path) -> Result<()> {
    if let Some(p) = to.parent() {
        std::fs::create_dir_all(p).with_context(|| format!("cannot create {}", p.display()))?;
    }
    // rename replaces a file, but not a non-empty folder.
    if to.is_dir() {
        std::fs::remove_dir_all(to).with_context(|| format!("cannot replace {}", to.display()))?;
    }
    std::fs::rename(from, to)
        .with_context(|| format!("cannot move {} to {}", from.display(), to.display()))
}
