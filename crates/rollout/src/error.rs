//! Typed errors of the crate: every failure names the file, flag or value
//! involved, what was expected and what was found.

use std::path::PathBuf;

/// Everything that can go wrong in the rollout crate.
#[derive(Debug, thiserror::Error)]
pub enum RolloutError {
    /// A game name that is not one of the 60 games of the table.
    #[error("unknown game {name:?}: expected one of the 60 MGDT/ALE games (e.g. Breakout, MsPacman, UpNDown){}", suggest(.suggestions))]
    UnknownGame {
        /// The name as given.
        name: String,
        /// Close matches (canonical names), best first.
        suggestions: Vec<&'static str>,
    },
    /// A named game set that does not exist.
    #[error("unknown game set {name:?}: expected one of train41, heldout5, all")]
    UnknownGameSet {
        /// The set name as given.
        name: String,
    },
    /// The ROM file could not be found in the searched place.
    #[error("ROM for {game} not found: looked for {path} ({source_desc}); install the ROMs with `pip install ale-py==0.12.1` (or run tools/setup.sh), or pass --rom-dir / set MTRO_ROM_DIR to a folder holding {rom}.bin")]
    RomNotFound {
        /// MGDT game name.
        game: &'static str,
        /// ROM file stem.
        rom: &'static str,
        /// The path that was tried.
        path: PathBuf,
        /// Where that path came from (`--rom-dir`, `MTRO_ROM_DIR`, `ale_py`).
        source_desc: String,
    },
    /// No ROM folder could be determined (no `--rom-dir`, no `MTRO_ROM_DIR`, no `ale_py`).
    #[error("no ROM folder: --rom-dir not given, MTRO_ROM_DIR not set, and the Python package ale_py could not be located ({detail}); install the ROMs with `pip install ale-py==0.12.1` (or run tools/setup.sh), or pass --rom-dir")]
    NoRomDir {
        /// Why the `ale_py` lookup failed.
        detail: String,
    },
    /// The ROM file exists but is not usable (unreadable, empty, too large, bad name).
    #[error("bad ROM file {path}: {reason}")]
    BadRom {
        /// The ROM path.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// The minimal action set the loaded ROM reports differs from the
    /// embedded table the action mapping uses.
    #[error("{game}: the ROM {path} reports the minimal action set [{}], but the embedded table (crates/rollout/data/minimal-action-sets.tsv) has [{}]; the actions would be mapped wrongly. Use the ROMs of ale-py 0.12.1 (tools/setup.sh) or fix the table", names(.reported), names(.table))]
    ActionSetMismatch {
        /// MGDT game name.
        game: &'static str,
        /// The ROM file.
        path: PathBuf,
        /// The set the emulator reports (full-set action ids).
        reported: Vec<u8>,
        /// The embedded table's set (full-set action ids).
        table: Vec<u8>,
    },
    /// A frame, buffer or parameter of the wrong shape or value.
    #[error("invalid input: {0}")]
    InvalidInput(String),
    /// An action outside the full 18-action set.
    #[error("invalid action {action}: expected a full-set action id in 0..18")]
    InvalidAction {
        /// The offending action id.
        action: u8,
    },
    /// A failure inside libjpeg-turbo.
    #[error("JPEG round trip failed: {0}")]
    Jpeg(String),
    /// A failure writing a recording (GIF or PNG).
    #[error("recording to {path} failed: {reason}")]
    Record {
        /// File being written.
        path: PathBuf,
        /// What went wrong.
        reason: String,
    },
    /// An environment worker thread stopped unexpectedly.
    #[error("environment worker stopped: {0}")]
    Worker(String),
}

fn names(actions: &[u8]) -> String {
    actions
        .iter()
        .map(
            |&a| match crate::games::FULL_ACTION_NAMES.get(usize::from(a)) {
                Some(n) => format!("{n} ({a})"),
                None => format!("unknown action {a}"),
            },
        )
        .collect::<Vec<_>>()
        .join(", ")
}

fn suggest(s: &[&'static str]) -> String {
    if s.is_empty() {
        String::new()
    } else {
        format!("; close matches: {}", s.join(", "))
    }
}

/// Result alias of the crate.
pub type Result<T, E = RolloutError> = std::result::Result<T, E>;
