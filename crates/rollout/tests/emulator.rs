//! The ALE wrapper and the dopamine environment on the real emulator.

mod common;

use rollout::ale::{Ale, AleOptions};
use rollout::{games, roms, AtariEnv, EnvConfig, RolloutError};

fn rom(name: &str) -> std::path::PathBuf {
    roms::find_rom(games::lookup(name).unwrap(), None).expect("ROMs installed by tools/setup.sh")
}

/// Plays a fixed action sequence, returning every model frame and reward.
fn play(game: &str, cfg: &EnvConfig, seed: u32, actions: &[u8]) -> (Vec<Vec<u8>>, Vec<f32>) {
    let mut env = AtariEnv::new(games::lookup(game).unwrap(), cfg).unwrap();
    let mut frames = vec![env.reset(seed).unwrap()];
    let mut rewards = Vec::new();
    for &a in actions {
        let out = env.step(a).unwrap();
        let done = out.done();
        frames.push(out.frame);
        rewards.push(out.reward);
        if done {
            break;
        }
    }
    (frames, rewards)
}

fn action_sequence(n: usize) -> Vec<u8> {
    // FIRE to launch, then a fixed left/right sweep (full-set ids).
    (0..n)
        .map(|i| {
            if i % 40 == 0 {
                1
            } else if (i / 15) % 2 == 0 {
                3
            } else {
                4
            }
        })
        .collect()
}

#[test]
fn same_seed_same_actions_same_frames_and_rewards() {
    let acts = action_sequence(400);
    let cfg = common::short(1000);
    let a = play("Breakout", &cfg, 5, &acts);
    let b = play("Breakout", &cfg, 5, &acts);
    assert_eq!(a, b);
    assert!(
        a.1.iter().sum::<f32>() > 0.0,
        "the sweep should hit some bricks"
    );
    // Without sticky actions Breakout does not depend on the seed (some games do:
    // ALE 0.6 draws the initial console RAM from it, see tests/ale_py.rs).
    let c = play("Breakout", &cfg, 99, &acts);
    assert_eq!(a, c);
}

#[test]
fn sticky_actions_make_seeds_differ() {
    let acts = action_sequence(300);
    let cfg = EnvConfig {
        sticky_actions: true,
        ..common::short(1000)
    };
    let a = play("Breakout", &cfg, 5, &acts);
    let b = play("Breakout", &cfg, 5, &acts);
    let c = play("Breakout", &cfg, 6, &acts);
    assert_eq!(a, b, "same seed, same sticky-action draws");
    assert_ne!(a.0, c.0, "different seeds repeat different frames");
}

#[test]
fn runtime_minimal_sets_match_the_table_and_the_fixture() {
    let fixture = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../tests/fixtures/minimal-action-sets.tsv"
    ))
    .unwrap();
    let mut checked = 0;
    for line in fixture
        .lines()
        .filter(|l| !l.starts_with('#') && !l.is_empty())
    {
        let cols: Vec<&str> = line.split('\t').collect();
        let game = games::lookup(cols[0]).unwrap();
        assert_eq!(game.name, cols[0]);
        assert_eq!(game.rom, cols[1]);
        let names: Vec<&str> = game
            .minimal_actions
            .iter()
            .map(|&a| games::FULL_ACTION_NAMES[a as usize])
            .collect();
        assert_eq!(names.join(","), cols[2], "{}", game.name);
        // Every full-set action maps into the set; absent ones become NOOP.
        for full in 0..18u8 {
            let m = game.to_minimal(full);
            assert!(game.minimal_actions.contains(&m));
            assert_eq!(
                m == full,
                cols[2]
                    .split(',')
                    .any(|n| n == games::FULL_ACTION_NAMES[full as usize])
            );
        }
        if let Ok(path) = roms::find_rom(game, None) {
            // Ale::new checks the ROM's set against the table on every load.
            let mut ale = Ale::new(&path, AleOptions::default())
                .unwrap_or_else(|e| panic!("{}: {e}", game.name));
            ale.reload(AleOptions {
                seed: 2,
                ..AleOptions::default()
            })
            .unwrap_or_else(|e| panic!("{}: {e}", game.name));
            assert_eq!(
                ale.minimal_action_set(),
                game.minimal_actions,
                "{}",
                game.name
            );
            // 160 wide everywhere; most are 210 tall (AirRaid 250, Carnival 214).
            assert_eq!(ale.width(), 160, "{}", game.name);
            assert!((210..=250).contains(&ale.height()), "{}", game.name);
            checked += 1;
        }
    }
    assert_eq!(
        checked, 60,
        "all 60 ROMs should be installed (tools/setup.sh)"
    );
}

/// The load-time check: a table that is not the ROM's set is a clear
/// error naming the game, the ROM and both sets (fed a wrong table here;
/// every shipped game passes it with the real ROMs in the test above, since
/// `Ale::new` runs it on each load).
#[test]
fn a_minimal_set_other_than_the_roms_is_an_error() {
    let real = games::lookup("Breakout").unwrap();
    let path = rom("Breakout");
    let ale = Ale::new(&path, AleOptions::default()).unwrap();
    assert!(rollout::ale::check_minimal_action_set(real, ale.minimal_action_set(), &path).is_ok());
    let wrong = games::Game {
        minimal_actions: &[0, 1, 4, 3],
        ..real.clone()
    };
    let e = rollout::ale::check_minimal_action_set(&wrong, ale.minimal_action_set(), &path)
        .unwrap_err();
    assert!(matches!(e, RolloutError::ActionSetMismatch { .. }), "{e:?}");
    let msg = e.to_string();
    for part in [
        "Breakout",
        "breakout.bin",
        "[NOOP (0), FIRE (1), RIGHT (3), LEFT (4)]",
        "[NOOP (0), FIRE (1), LEFT (4), RIGHT (3)]",
    ] {
        assert!(msg.contains(part), "{part:?} missing from: {msg}");
    }
    let shorter = games::Game {
        minimal_actions: &[0, 1, 3],
        ..real.clone()
    };
    assert!(
        rollout::ale::check_minimal_action_set(&shorter, ale.minimal_action_set(), &path).is_err()
    );
}

#[test]
fn rgb_luminance_equals_ale_grayscale() {
    let mut ale = Ale::new(&rom("MsPacman"), AleOptions::default()).unwrap();
    for _ in 0..200 {
        ale.act(3).unwrap();
    }
    let mut gray = vec![0; 160 * 210];
    let mut rgb = vec![0; 160 * 210 * 3];
    ale.screen_grayscale(&mut gray).unwrap();
    ale.screen_rgb(&mut rgb).unwrap();
    assert_eq!(rollout::preprocess::rgb_to_gray(&rgb).unwrap(), gray);
    assert!(
        gray.iter().any(|&v| v != gray[0]),
        "a real, non-flat screen"
    );
}

#[test]
fn model_frame_is_the_pooled_resized_screen() {
    // JPEG off: the env's frame after a step equals max-pool + area resize of
    // the last two screens, computed here from the raw emulator.
    let cfg = EnvConfig {
        jpeg: false,
        ..common::short(100)
    };
    let game = games::lookup("SpaceInvaders").unwrap();
    let mut env = AtariEnv::new(game, &cfg).unwrap();
    let mut ale = Ale::new(
        &rom("SpaceInvaders"),
        AleOptions {
            seed: 3,
            ..Default::default()
        },
    )
    .unwrap();
    let first = env.reset(3).unwrap();
    let mut s0 = vec![0; 160 * 210];
    let mut s1 = vec![0; 160 * 210];
    ale.screen_grayscale(&mut s0).unwrap();
    assert_eq!(
        first,
        rollout::preprocess::resize_area(&s0, 160, 210).unwrap()
    );
    for step in 0..30 {
        let a = [1u8, 3, 4][step % 3];
        let out = env.step(a).unwrap();
        let mut reward = 0;
        for f in 0..4 {
            reward += ale.act(a).unwrap();
            if f == 2 {
                ale.screen_grayscale(&mut s0).unwrap();
            }
            if f == 3 {
                ale.screen_grayscale(&mut s1).unwrap();
            }
        }
        let pooled = rollout::preprocess::max_pool(&s0, &s1).unwrap();
        assert_eq!(
            out.frame,
            rollout::preprocess::resize_area(&pooled, 160, 210).unwrap()
        );
        assert_eq!(out.reward, reward as f32);
    }
    // JPEG on: same screens, small lossy differences, deterministic.
    let cfg_j = common::short(100);
    let a = play("SpaceInvaders", &cfg_j, 3, &[1, 3, 4, 1, 3]);
    let b = play(
        "SpaceInvaders",
        &EnvConfig {
            jpeg: false,
            ..cfg_j.clone()
        },
        3,
        &[1, 3, 4, 1, 3],
    );
    for (fj, fr) in a.0.iter().zip(&b.0) {
        assert_ne!(fj, fr, "quality 95 is lossy on real screens");
        let max = fj
            .iter()
            .zip(fr)
            .map(|(&x, &y)| (x as i32 - y as i32).abs())
            .max()
            .unwrap();
        assert!(max <= 40, "JPEG q95 error too large: {max}");
    }
}

#[test]
fn step_cap_ends_the_episode() {
    let cfg = common::short(25);
    let mut env = AtariEnv::new(games::lookup("Pong").unwrap(), &cfg).unwrap();
    env.reset(1).unwrap();
    for i in 1..=25 {
        let out = env.step(0).unwrap();
        assert_eq!(out.capped, i == 25, "step {i}");
        assert!(!out.game_over);
    }
    assert_eq!(env.steps(), 25);
    assert_eq!(env.frames(), 100, "25 agent steps x frame skip 4");
}

#[test]
fn bad_rom_paths_are_clear_errors() {
    let dir = common::scratch("badrom");
    let game = games::lookup("Breakout").unwrap();
    // A folder without the ROM.
    let e = roms::find_rom(game, Some(&dir)).unwrap_err();
    assert!(matches!(e, RolloutError::RomNotFound { .. }), "{e}");
    let msg = e.to_string();
    assert!(
        msg.contains("breakout.bin") && msg.contains("pip install ale-py==0.12.1"),
        "{msg}"
    );
    // An empty file with the right name.
    std::fs::write(dir.join("breakout.bin"), b"").unwrap();
    let e = Ale::new(&dir.join("breakout.bin"), AleOptions::default()).unwrap_err();
    assert!(matches!(e, RolloutError::BadRom { .. }), "{e}");
    // A real ROM under a name ALE does not know (ALE would exit()).
    std::fs::copy(rom("Breakout"), dir.join("not_a_game.bin")).unwrap();
    let e = Ale::new(&dir.join("not_a_game.bin"), AleOptions::default()).unwrap_err();
    assert!(e.to_string().contains("not_a_game"), "{e}");
    // A folder where the file should be; a missing file.
    std::fs::create_dir_all(dir.join("pong.bin")).unwrap();
    assert!(Ale::new(&dir.join("pong.bin"), AleOptions::default()).is_err());
    assert!(Ale::new(&dir.join("missing/alien.bin"), AleOptions::default()).is_err());
    // The env reports the folder it was told to use.
    let cfg = EnvConfig {
        rom_dir: Some(dir.join("nowhere")),
        ..EnvConfig::default()
    };
    let e = AtariEnv::new(games::lookup("Alien").unwrap(), &cfg).unwrap_err();
    assert!(
        e.to_string().contains("--rom-dir") && e.to_string().contains("alien.bin"),
        "{e}"
    );
    // Seed 0 would be a clock seed in ALE.
    let e = Ale::new(
        &rom("Breakout"),
        AleOptions {
            seed: 0,
            ..Default::default()
        },
    )
    .unwrap_err();
    assert!(e.to_string().contains("seed"), "{e}");
}

#[test]
fn bad_game_names_list_close_matches() {
    let e = games::lookup("SpaceInvader").unwrap_err();
    assert!(e.to_string().contains("SpaceInvaders"), "{e}");
    let e = games::lookup("Montezuma").unwrap_err();
    assert!(e.to_string().contains("MontezumaRevenge"), "{e}");
    assert!(
        games::lookup("Tetris").is_err(),
        "an ALE ROM outside the 60-game table"
    );
}
