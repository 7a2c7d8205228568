//! The rollout crate's ALE 0.6 against ale-py 0.12.1, a separately built,
//! newer ALE: the same random action sequence in every game of the table,
//! compared through the digests of `tests/data/ale-py-traces.tsv` (written by
//! `tests/data/make_ale_py_traces.py`, whose docstring defines the trace).
//!
//! At ALE seed 1 the two emulators agree frame for frame (screens, rewards,
//! lives, game overs) on 45 of the 60 games. On the 15 of
//! [`DIFFER_FROM_ALE_PY`] they part (at seed 5 within the first 1,000 frames,
//! most within 130). Measured, not a full explanation: right after loading, the
//! console RAM of 12 of the 15 already differs from ale-py's (1-31 of 128
//! bytes; 2-9 bytes also in 5 of the 45 games that agree for all 2,000 frames);
//! ALE 0.6 draws the initial console RAM and RIOT timer from its seeded random
//! generator (`emucore/M6532.cxx`), and 7 games' ALE 0.6 traces differ between
//! seeds 5 and 6 (Berzerk among them: it agrees with ale-py at seed 1, not at
//! seed 5), while no game's ale-py 0.12.1 trace depends on the seed.

mod common;

use std::collections::BTreeMap;

use rollout::ale::{Ale, AleOptions};
use rollout::{games, roms};

/// Games whose ALE 0.6 trace is not ale-py 0.12.1's (see the module docs).
const DIFFER_FROM_ALE_PY: [&str; 15] = [
    "assault",
    "boxing",
    "demon_attack",
    "elevator_action",
    "fishing_derby",
    "freeway",
    "frostbite",
    "ice_hockey",
    "private_eye",
    "seaquest",
    "skiing",
    "solaris",
    "tennis",
    "wizard_of_wor",
    "yars_revenge",
];

/// The parameters of the trace, as the fixture's header states them.
const SEED: u32 = 1;
const ACTION_SEED: u64 = 12345;
const FRAMES: usize = 2000;
const CHECKPOINT: usize = 250;

#[derive(Debug, PartialEq)]
struct Trace {
    minimal: Vec<u8>,
    reward: i64,
    game_overs: u32,
    checkpoints: Vec<u64>,
}

fn screen_hash(screen: &[u8]) -> u64 {
    screen.iter().enumerate().fold(0u64, |h, (i, &p)| {
        h.wrapping_add(u64::from(p).wrapping_mul((i as u64).wrapping_mul(2_654_435_761) + 1))
    })
}

fn fold(digest: u64, h: u64, reward: i32, lives: i32, over: bool) -> u64 {
    [
        h,
        (7 * i64::from(reward)) as u64,
        (13 * i64::from(lives)) as u64,
        u64::from(over),
    ]
    .iter()
    .fold(digest, |d, &v| d.wrapping_mul(31).wrapping_add(v))
}

/// The trace of `make_ale_py_traces.py`, on the rollout crate's ALE.
fn trace(rom: &str, action_seed: u64) -> Trace {
    let game = games::by_rom(rom).unwrap_or_else(|| panic!("{rom}: not in the game table"));
    let path = roms::find_rom(game, None).expect("ROMs installed by tools/setup.sh");
    let opts = AleOptions {
        seed: SEED,
        repeat_action_probability: 0.0,
    };
    let mut ale = Ale::new(&path, opts).unwrap();
    let minimal = ale.minimal_action_set().to_vec();
    let mut screen = vec![0u8; ale.width() * ale.height()];
    ale.screen_grayscale(&mut screen).unwrap();
    let mut digest = fold(0, screen_hash(&screen), 0, 0, false);
    let (mut x, mut reward, mut game_overs, mut checkpoints) = (action_seed, 0i64, 0u32, vec![]);
    for k in 0..FRAMES {
        x = common::lcg(x);
        let action = minimal[((x >> 33) % minimal.len() as u64) as usize];
        let r = ale.act(action).unwrap();
        reward += i64::from(r);
        let over = ale.game_over();
        ale.screen_grayscale(&mut screen).unwrap();
        let lives = ale.lives();
        digest = fold(digest, screen_hash(&screen), r, lives, over);
        if over {
            game_overs += 1;
            ale.reset();
        }
        if (k + 1) % CHECKPOINT == 0 {
            checkpoints.push(digest);
        }
    }
    Trace {
        minimal,
        reward,
        game_overs,
        checkpoints,
    }
}

fn fixture() -> BTreeMap<String, Trace> {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/ale-py-traces.tsv");
    let text = std::fs::read_to_string(path).unwrap();
    let header: String = text.lines().take_while(|l| l.starts_with('#')).collect();
    let stated = format!(
        "seed {SEED}, repeat_action_probability 0, {FRAMES} frames, action LCG from {ACTION_SEED}"
    );
    assert!(
        header.contains(&stated) && header.contains(&format!("every {CHECKPOINT} frames")),
        "{path}: the header states other trace parameters than this test's ({stated})"
    );
    text.lines()
        .filter(|l| !l.starts_with('#'))
        .map(|line| {
            let cols: Vec<&str> = line.split('\t').collect();
            assert_eq!(cols.len(), 5, "{path}: bad line {line:?}");
            let t = Trace {
                minimal: cols[1].split(',').map(|a| a.parse().unwrap()).collect(),
                reward: cols[2].parse().unwrap(),
                game_overs: cols[3].parse().unwrap(),
                checkpoints: cols[4]
                    .split(',')
                    .map(|d| u64::from_str_radix(d, 16).unwrap())
                    .collect(),
            };
            (cols[0].to_string(), t)
        })
        .collect()
}

#[test]
fn frames_rewards_and_lives_match_ale_py_except_the_known_games() {
    let want = fixture();
    let table: Vec<&'static str> = games::all().iter().map(|g| g.rom).collect();
    assert_eq!(
        want.keys().map(String::as_str).collect::<Vec<_>>(),
        {
            let mut t = table.clone();
            t.sort_unstable();
            t
        },
        "the fixture covers exactly the game table"
    );

    // Two workers: the emulator is the cost (about 30 s of frames on one core).
    let halves: [Vec<&'static str>; 2] =
        [0, 1].map(|r| table.iter().copied().skip(r).step_by(2).collect());
    let got: BTreeMap<&str, Trace> = std::thread::scope(|s| {
        let workers = halves.map(|half| {
            s.spawn(move || {
                half.into_iter()
                    .map(|rom| (rom, trace(rom, ACTION_SEED)))
                    .collect::<Vec<_>>()
            })
        });
        workers
            .into_iter()
            .flat_map(|w| w.join().unwrap())
            .collect()
    });

    let mut problems = Vec::new();
    for (rom, w) in &want {
        let g = &got[rom.as_str()];
        assert_eq!(g.minimal, w.minimal, "{rom}: minimal action sets differ");
        let first = g
            .checkpoints
            .iter()
            .zip(&w.checkpoints)
            .position(|(a, b)| a != b);
        let known = DIFFER_FROM_ALE_PY.contains(&rom.as_str());
        match (first, known) {
            (Some(i), false) => problems.push(format!(
                "{rom}: differs from ale-py within frames {}..{} (reward {} vs {}, game overs {} vs {})",
                i * CHECKPOINT,
                (i + 1) * CHECKPOINT,
                g.reward,
                w.reward,
                g.game_overs,
                w.game_overs
            )),
            (None, true) => problems.push(format!(
                "{rom}: now agrees with ale-py; remove it from DIFFER_FROM_ALE_PY"
            )),
            (None, false) => assert_eq!((g.reward, g.game_overs), (w.reward, w.game_overs)),
            (Some(_), true) => {}
        }
    }
    assert!(problems.is_empty(), "{}", problems.join("\n"));
}

#[test]
fn another_action_sequence_gives_another_trace() {
    // The comparison can fail: the same game under other actions does not
    // reproduce the fixture's digests.
    let want = fixture();
    let other = trace("breakout", ACTION_SEED + 1);
    assert_eq!(other.minimal, want["breakout"].minimal);
    assert_ne!(other.checkpoints[0], want["breakout"].checkpoints[0]);
    assert_eq!(trace("breakout", ACTION_SEED), want["breakout"]);
}
