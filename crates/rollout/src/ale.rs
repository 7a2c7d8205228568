//! A small safe wrapper over ALE 0.6 (the `ale-sys` crate): the emulator at
//! the start of the data flow (emulator -> preprocessing -> window -> model ->
//! target-return strategy -> action -> emulator).
//!
//! ALE calls `exit()` on a missing or unknown ROM, so [`Ale::new`] checks the
//! file and its name first (see [`crate::roms::check_rom_file`]). ALE's
//! informational and warning output (banner, "mismatched MD5" for the ale-py
//! ROMs, which play identically) is silenced through its logger mode; ALE's
//! constructor also switches C stdio's `stdout` to unbuffered, which cannot be
//! avoided through the C API (Rust's own `stdout` is unaffected).

use std::ffi::CString;
use std::path::{Path, PathBuf};

use crate::error::{Result, RolloutError};
use crate::games::{Game, NUM_FULL_ACTIONS};

/// Emulator options that must be set before a ROM is loaded.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AleOptions {
    /// ALE's `random_seed` (1..=i32::MAX; ALE treats 0 as "seed from the clock").
    /// ALE 0.6 also draws the initial console RAM from it, so some games
    /// depend on it even without sticky actions (`tests/ale_py.rs`).
    pub seed: u32,
    /// Probability that the emulator repeats the previous action instead of
    /// the given one, per frame (0 = deterministic, 0.25 = "sticky actions").
    pub repeat_action_probability: f32,
}

impl Default for AleOptions {
    fn default() -> Self {
        AleOptions {
            seed: 1,
            repeat_action_probability: 0.0,
        }
    }
}

/// One Arcade Learning Environment instance with a game loaded.
///
/// `Ale` is `Send` (it can step on a worker thread) but not `Sync`.
pub struct Ale {
    ptr: *mut ale_sys::ALEInterface,
    path: CString,
    path_buf: PathBuf,
    game: &'static Game,
    width: usize,
    height: usize,
    minimal: Vec<u8>,
}

// SAFETY: an ALEInterface owns its emulator, settings and RNG and is used
// through `&mut self` only, so moving it to another thread is sound. ALE
// also has process-wide state (its logger mode, Stella's static CPU and TIA
// tables, which each console construction rewrites, and whatever made
// concurrent loads corrupt the heap, not pinned down): creating, loading and
// deleting an instance hold `ALE_SETUP`; stepping instances in parallel has
// never failed.
unsafe impl Send for Ale {}

/// Held while an ALE instance is created, (re)loads a ROM or is deleted.
/// Concurrent loads on two rollout workers corrupted the heap (about one
/// run in ten of `mtro-run --game Breakout,Pong --batch 2`: glibc's
/// "malloc(): unaligned tcache chunk" inside `loadROM` and `setInt`), while
/// stepping instances in parallel never did; loads happen once per episode,
/// so serialising them costs nothing measurable.
static ALE_SETUP: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// [`ALE_SETUP`], also after a panic elsewhere poisoned it (the guarded
/// state is ALE's, not the mutex's).
fn setup_lock() -> std::sync::MutexGuard<'static, ()> {
    ALE_SETUP.lock().unwrap_or_else(|e| e.into_inner())
}

impl std::fmt::Debug for Ale {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Ale")
            .field("rom", &self.path_buf)
            .field("game", &self.game.name)
            .finish()
    }
}

impl Ale {
    /// Loads the ROM at `rom_path` with `opts`. The file must exist, be
    /// readable and be named after one of the table's games (`breakout.bin`).
    pub fn new(rom_path: &Path, opts: AleOptions) -> Result<Ale> {
        let game = crate::roms::check_rom_file(rom_path)?;
        let path = CString::new(rom_path.as_os_str().as_encoded_bytes()).map_err(|_| {
            RolloutError::BadRom {
                path: rom_path.to_path_buf(),
                reason: "path contains a NUL byte".into(),
            }
        })?;
        check_opts(&opts)?;
        let ptr = {
            let _setup = setup_lock();
            // SAFETY: setLoggerMode only stores a global enum value; ALE_new
            // returns a fresh heap object that we own until Drop.
            unsafe {
                ale_sys::setLoggerMode(2);
                ale_sys::ALE_new()
            }
        };
        if ptr.is_null() {
            return Err(RolloutError::Worker("ALE_new returned null".into()));
        }
        let mut ale = Ale {
            ptr,
            path,
            path_buf: rom_path.to_path_buf(),
            game,
            width: 0,
            height: 0,
            minimal: Vec::new(),
        };
        ale.load(opts)?;
        Ok(ale)
    }

    fn load(&mut self, opts: AleOptions) -> Result<()> {
        let _setup = setup_lock();
        let set_int = |p, k: &str, v: i32| {
            let k = CString::new(k).expect("static key");
            // SAFETY: valid instance and NUL-terminated key; known setting names.
            unsafe { ale_sys::setInt(p, k.as_ptr(), v) }
        };
        let k_rap = CString::new("repeat_action_probability").expect("static key");
        let k_avg = CString::new("color_averaging").expect("static key");
        set_int(self.ptr, "random_seed", opts.seed as i32);
        // Frame skipping and max-pooling are done by the caller, as dopamine did.
        set_int(self.ptr, "frame_skip", 1);
        set_int(self.ptr, "max_num_frames_per_episode", 0);
        // SAFETY: valid instance, NUL-terminated strings; the ROM file was
        // checked by `new` so loadROM does not reach its exit() paths.
        unsafe {
            ale_sys::setFloat(self.ptr, k_rap.as_ptr(), opts.repeat_action_probability);
            ale_sys::setBool(self.ptr, k_avg.as_ptr(), false);
            ale_sys::loadROM(self.ptr, self.path.as_ptr());
            self.width = ale_sys::getScreenWidth(self.ptr) as usize;
            self.height = ale_sys::getScreenHeight(self.ptr) as usize;
            let n = ale_sys::getMinimalActionSize(self.ptr) as usize;
            let mut buf = vec![0i32; n];
            ale_sys::getMinimalActionSet(self.ptr, buf.as_mut_ptr());
            self.minimal = buf.into_iter().map(|a| a as u8).collect();
        }
        check_minimal_action_set(self.game, &self.minimal, &self.path_buf)
    }

    /// Reloads the ROM with new options (a new seed): the emulator and its
    /// random generator start afresh, as after [`Ale::new`].
    pub fn reload(&mut self, opts: AleOptions) -> Result<()> {
        check_opts(&opts)?;
        self.load(opts)
    }

    /// The game the ROM's name maps to.
    pub fn game(&self) -> &'static Game {
        self.game
    }

    /// The ROM file this instance plays.
    pub fn rom_path(&self) -> &Path {
        &self.path_buf
    }

    /// Screen width in pixels (160 for all supported games).
    pub fn width(&self) -> usize {
        self.width
    }

    /// Screen height in pixels (210 for all supported games).
    pub fn height(&self) -> usize {
        self.height
    }

    /// The minimal action set ALE reports for the loaded ROM (full-set ids).
    pub fn minimal_action_set(&self) -> &[u8] {
        &self.minimal
    }

    /// Emulates one frame with `action` (a full-set id; ALE turns an action
    /// the game does not use into NOOP) and returns the frame's reward.
    pub fn act(&mut self, action: u8) -> Result<i32> {
        if action as usize >= NUM_FULL_ACTIONS {
            return Err(RolloutError::InvalidAction { action });
        }
        // SAFETY: valid instance with a loaded ROM; action is a player-A action.
        Ok(unsafe { ale_sys::act(self.ptr, action as i32) })
    }

    /// Whether the episode has ended.
    pub fn game_over(&mut self) -> bool {
        // SAFETY: valid instance with a loaded ROM.
        unsafe { ale_sys::game_over(self.ptr) }
    }

    /// Starts a new episode (no reseeding: the RNG continues).
    pub fn reset(&mut self) {
        // SAFETY: valid instance with a loaded ROM.
        unsafe { ale_sys::reset_game(self.ptr) }
    }

    /// Remaining lives as the game's RAM reports them.
    pub fn lives(&mut self) -> i32 {
        // SAFETY: valid instance with a loaded ROM (lives() throws only without one).
        unsafe { ale_sys::lives(self.ptr) }
    }

    /// Frames emulated by `act` since the episode started.
    pub fn episode_frame_number(&mut self) -> u64 {
        // SAFETY: valid instance with a loaded ROM.
        unsafe { ale_sys::getEpisodeFrameNumber(self.ptr) as u64 }
    }

    /// Writes the grayscale screen (ALE's palette luminance, `height x width`)
    /// into `out`.
    pub fn screen_grayscale(&mut self, out: &mut [u8]) -> Result<()> {
        let n = self.width * self.height;
        if out.len() != n {
            return Err(RolloutError::InvalidInput(format!(
                "grayscale screen buffer: expected {n} bytes ({}x{}), found {}",
                self.height,
                self.width,
                out.len()
            )));
        }
        // SAFETY: `out` holds exactly width*height bytes, what ALE writes.
        unsafe { ale_sys::getScreenGrayscale(self.ptr, out.as_mut_ptr()) };
        Ok(())
    }

    /// Writes the RGB screen (`height x width x 3`, interleaved) into `out`.
    pub fn screen_rgb(&mut self, out: &mut [u8]) -> Result<()> {
        let n = self.width * self.height * 3;
        if out.len() != n {
            return Err(RolloutError::InvalidInput(format!(
                "RGB screen buffer: expected {n} bytes ({}x{}x3), found {}",
                self.height,
                self.width,
                out.len()
            )));
        }
        // SAFETY: `out` holds exactly width*height*3 bytes, what ALE writes.
        unsafe { ale_sys::getScreenRGB(self.ptr, out.as_mut_ptr()) };
        Ok(())
    }

    /// The emulator's whole state as bytes (ALE's `cloneSystemState`
    /// serialised): console RAM, CPU, TIA, cartridge, the game's reward and
    /// lives counters, the frame counters and ALE's random generator. Not
    /// in it: the last action sticky actions repeat, and the screen buffers.
    pub fn save_system_state(&mut self) -> Result<Vec<u8>> {
        // SAFETY: valid instance with a loaded ROM; the state is owned here
        // and deleted once; `buf` holds exactly `encodeStateLen` bytes.
        unsafe {
            let st = ale_sys::cloneSystemState(self.ptr);
            if st.is_null() {
                return Err(RolloutError::Worker(
                    "cloneSystemState returned null".into(),
                ));
            }
            let n = ale_sys::encodeStateLen(st);
            let mut buf = vec![0u8; n.max(0) as usize];
            ale_sys::encodeState(st, buf.as_mut_ptr().cast(), n);
            ale_sys::deleteState(st);
            Ok(buf)
        }
    }

    /// Restores a state [`Ale::save_system_state`] wrote for the same ROM.
    /// ALE cannot check the bytes (it aborts on a malformed state), so
    /// callers pass only bytes they wrote themselves and checked (the
    /// snapshot files carry a checksum).
    pub fn restore_system_state(&mut self, state: &[u8]) -> Result<()> {
        let len = i32::try_from(state.len())
            .ok()
            .filter(|&n| n > 0)
            .ok_or_else(|| {
                RolloutError::InvalidInput(format!(
                    "ALE state: expected 1..2^31 bytes, found {}",
                    state.len()
                ))
            })?;
        // SAFETY: valid instance with a loaded ROM; `state` is `len` bytes
        // of a serialised ALEState; the decoded state is deleted once.
        unsafe {
            let st = ale_sys::decodeState(state.as_ptr().cast(), len);
            if st.is_null() {
                return Err(RolloutError::Worker("decodeState returned null".into()));
            }
            ale_sys::restoreSystemState(self.ptr, st);
            ale_sys::deleteState(st);
        }
        Ok(())
    }
}

/// Checks the minimal action set the emulator reports for the ROM at
/// `rom` against `game`'s embedded table, which the action mapping
/// ([`Game::to_minimal`]) uses; [`Ale::new`] and [`Ale::reload`] call it.
/// ALE 0.6 takes the set from its own per-game settings, chosen by the ROM's
/// file name, so a mismatch means an emulator build or a table that is not
/// the one the mapping was written for.
pub fn check_minimal_action_set(game: &Game, reported: &[u8], rom: &Path) -> Result<()> {
    if reported == game.minimal_actions {
        Ok(())
    } else {
        Err(RolloutError::ActionSetMismatch {
            game: game.name,
            path: rom.to_path_buf(),
            reported: reported.to_vec(),
            table: game.minimal_actions.to_vec(),
        })
    }
}

fn check_opts(opts: &AleOptions) -> Result<()> {
    if opts.seed == 0 || opts.seed > i32::MAX as u32 {
        return Err(RolloutError::InvalidInput(format!(
            "ALE seed: expected 1..={} (0 means a clock seed in ALE), found {}",
            i32::MAX,
            opts.seed
        )));
    }
    let p = opts.repeat_action_probability;
    if !(0.0..=1.0).contains(&p) {
        return Err(RolloutError::InvalidInput(format!(
            "repeat_action_probability: expected 0..=1, found {p}"
        )));
    }
    Ok(())
}

impl Drop for Ale {
    fn drop(&mut self) {
        // SAFETY: `ptr` came from ALE_new and is deleted exactly once.
        let _setup = setup_lock();
        unsafe { ale_sys::ALE_del(self.ptr) }
    }
}
