//! The high-level API: agents, batched steps, and their errors.

mod common;

use mtro_engine::mtro::stats::OfflineStats;
use mtro_engine::{
    Agent, AgentSpec, Engine, Error, Frame, Observation, StrategyKind, StrategySpec,
};

fn engine() -> Engine {
    Engine::load(common::fixture("tiny/model.safetensors")).unwrap()
}

fn frame(seed: usize) -> Vec<u8> {
    (0..84 * 84)
        .map(|p| ((p * 31 + seed * 17) % 256) as u8)
        .collect()
}

fn obs(f: &[u8], reward: f32) -> Observation<'_> {
    Observation {
        frame: Frame::Preprocessed(f),
        reward,
    }
}

#[test]
fn decisions_are_well_formed() {
    let e = engine();
    let mut agent = e
        .agent(AgentSpec::new("Breakout", StrategySpec::builtin(StrategyKind::Mgdt)).with_seed(3))
        .unwrap();
    let f = frame(1);
    for step in 1..=4u64 {
        let action = agent
            .step(obs(&f, if step == 3 { 1.0 } else { 0.0 }))
            .unwrap();
        let d = agent.last_decision().unwrap();
        assert_eq!(d.step, step);
        assert_eq!(d.action, action);
        assert!(
            [0u8, 1, 3, 4].contains(&action.ale),
            "Breakout's minimal set"
        );
        let s: f32 = d.p_action.iter().sum();
        assert!((s - 1.0).abs() < 1e-5, "p_action sums to {s}");
        // top percentile 50: at most half of the 18 logits survive, the rest have p = 0.
        assert!(d.p_action.iter().filter(|&&p| p > 0.0).count() <= 9);
        assert!(d.p_action[usize::from(action.full)] > 0.0);
        assert!((-20..100).contains(&d.target_return));
        assert!(d.target.p_target[(d.target_return + 20) as usize] > 0.0);
    }
    // The reward handed in at step 3 was earned by step 2's action, so it sits
    // in step 2's timestep (the window now holds steps 1..4; the last is open).
    assert_eq!(agent.window().rewards(), &[0.0, 1.0, 0.0, 0.0]);
}

#[test]
fn an_agent_step_is_the_engine_decision_on_its_window() {
    let e = engine();
    let spec = AgentSpec::new("Pong", StrategySpec::builtin(StrategyKind::Mgdt)).with_seed(11);
    let mut agent = e.agent(spec.clone()).unwrap();
    let f = frame(2);
    agent.step(obs(&f, 0.0)).unwrap();
    let mine = agent.last_decision().unwrap().clone();
    let mut state = e.policy_state(&spec).unwrap();
    let theirs = e
        .decide(&[agent.window()], &mut [&mut state])
        .unwrap()
        .remove(0);
    assert_eq!(mine.return_logits, theirs.return_logits);
    assert_eq!(mine.action_logits, theirs.action_logits);
    assert_eq!(mine.target_return, theirs.target_return);
    assert_eq!(mine.action, theirs.action);
}

#[test]
fn batched_steps_match_single_steps() {
    let e = engine();
    let make = |i: u64| {
        let game = ["Breakout", "Pong", "MsPacman"][i as usize % 3];
        e.agent(AgentSpec::new(game, StrategySpec::builtin(StrategyKind::Mgdt)).with_seed(100 + i))
            .unwrap()
    };
    let mut batched: Vec<Agent> = (0..5).map(make).collect();
    let mut single: Vec<Agent> = (0..5).map(make).collect();
    let frames: Vec<Vec<u8>> = (0..5).map(frame).collect();
    for step in 0..3 {
        let reward = step as f32 - 1.0;
        let o: Vec<Observation> = frames.iter().map(|f| obs(f, reward)).collect();
        let mut refs: Vec<&mut Agent> = batched.iter_mut().collect();
        let got = e.step_batch(&mut refs, &o).unwrap();
        for (i, a) in single.iter_mut().enumerate() {
            let want = a.step(o[i]).unwrap();
            assert_eq!(got[i], want, "agent {i} step {step}");
            let (db, ds) = (
                batched[i].last_decision().unwrap(),
                a.last_decision().unwrap(),
            );
            let err = common::max_abs_diff(&db.action_logits, &ds.action_logits);
            assert!(
                err < 1e-5,
                "batched vs single action logits differ by {err}"
            );
        }
    }
}

#[test]
fn raw_frames_of_any_size_are_preprocessed() {
    let e = engine();
    let mut agent = e
        .agent(AgentSpec::new(
            "Breakout",
            StrategySpec::builtin(StrategyKind::Mgdt),
        ))
        .unwrap();
    let rgb = vec![90u8; 250 * 160 * 3];
    agent
        .step(Observation {
            frame: Frame::Rgb {
                data: &rgb,
                width: 160,
                height: 250,
            },
            reward: 0.0,
        })
        .unwrap();
    // A flat frame stays flat through resize and JPEG: gray = round(0.2989*90+0.587*90+0.114*90).
    assert!(agent
        .window()
        .current_frame()
        .iter()
        .all(|&p| p == 89 || p == 90));
    let tiny = vec![0u8; 10 * 10];
    let err = agent
        .step(Observation {
            frame: Frame::Gray {
                data: &tiny,
                width: 10,
                height: 10,
            },
            reward: 0.0,
        })
        .unwrap_err();
    assert!(err.to_string().contains("10"), "{err}");
}

#[test]
fn configuration_errors_are_typed_and_clear() {
    let e = engine();
    let err = e
        .agent(AgentSpec::new(
            "Breakuot",
            StrategySpec::builtin(StrategyKind::Mgdt),
        ))
        .unwrap_err();
    assert!(
        err.to_string().contains("Breakout"),
        "close match listed: {err}"
    );

    // An unknown name fails where it is parsed, listing the valid ones.
    let err = "greedy".parse::<StrategyKind>().unwrap_err();
    assert!(
        err.to_string().contains("mtro-no-barp"),
        "valid names listed: {err}"
    );

    let err = e
        .agent(AgentSpec::new("Pong", StrategyKind::Mtro.into()))
        .unwrap_err();
    assert!(matches!(err, Error::Strategy(_)));
    assert!(err.to_string().to_lowercase().contains("stat"), "{err}");
    assert!(err.to_string().to_lowercase().contains("stat"), "{err}");

    let mut n = vec![0u64; 120];
    n[40] = 3;
    let stats = OfflineStats::from_counts("Breakout", Default::default(), n.clone(), n).unwrap();
    let spec = StrategySpec::Builtin {
        kind: StrategyKind::Mtro,
        params: Default::default(),
        stats: Some(std::sync::Arc::new(stats)),
    };
    let err = e.agent(AgentSpec::new("Pong", spec.clone())).unwrap_err();
    assert!(matches!(err, Error::StatsGame { .. }), "{err}");
    assert!(e.agent(AgentSpec::new("Breakout", spec)).is_ok());
}

#[test]
fn return_logits_reused_from_the_previous_step_are_the_window_first_frames() {
    // Each step's pass 2 also runs the next window's pass 1 (its first frame is
    // this window's second); the decision must still read the return logits of
    // exactly the window's own first frame.
    let e = engine();
    let mut agent = e
        .agent(AgentSpec::new("Breakout", StrategySpec::builtin(StrategyKind::Mgdt)).with_seed(5))
        .unwrap();
    for step in 0..7 {
        let f = frame(40 + step);
        agent.step(obs(&f, 0.0)).unwrap();
        let d = agent.last_decision().unwrap();
        let fresh = e
            .packed()
            .expect("the default engine is packed")
            .first_pass(1, agent.window().frame(0))
            .unwrap();
        let want: Vec<f32> = fresh
            .return_logits
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let err = common::max_abs_diff(&d.return_logits, &want);
        assert!(
            err <= 1e-5,
            "step {step}: reused return logits differ by {err}"
        );
    }
}

/// Plays one episode of `steps` steps from `reset_or_seed` (None: plain
/// `reset`) and returns its (target return, full action) draws.
fn play_episode(agent: &mut Agent, reset_to: Option<(u64, u64)>, steps: usize) -> Vec<(i32, u8)> {
    match reset_to {
        Some((run_seed, k)) => agent.reset_episode(run_seed, k),
        None => agent.reset(),
    }
    (0..steps)
        .map(|i| {
            let f = frame(i % 5);
            agent
                .step(obs(&f, if i % 3 == 1 { 1.0 } else { 0.0 }))
                .unwrap();
            let d = agent.last_decision().unwrap();
            (d.target_return, d.action.full)
        })
        .collect()
}

/// `reset_episode(seed, k)` makes episode k's draws independent of the
/// episodes before it (two runs with different episode lengths agree on
/// episode 2), and equal to mtro-run's: a policy state reseeded with
/// `EvalAgent::episode_rng_seed(seed, 2)` on the same windows draws the same.
/// Plain `reset` keeps one stream, so there episode 2 differs.
#[test]
fn reset_episode_makes_episode_k_reproducible() {
    let e = engine();
    let spec = AgentSpec::new("Breakout", StrategySpec::builtin(StrategyKind::Mgdt)).with_seed(9);
    let (seed, k, steps) = (42u64, 2u64, 12);
    let mut a = e.agent(spec.clone()).unwrap();
    let mut b = e.agent(spec.clone()).unwrap();
    for (i, (la, lb)) in [(7, 3), (2, 11)].into_iter().enumerate() {
        play_episode(&mut a, Some((seed, i as u64)), la);
        play_episode(&mut b, Some((seed, i as u64)), lb);
    }
    let ep_a = play_episode(&mut a, Some((seed, k)), steps);
    let ep_b = play_episode(&mut b, Some((seed, k)), steps);
    assert_eq!(ep_a, ep_b, "episode {k} after different episode lengths");
    // mtro-run's per-episode seed on the same windows.
    let mut c = e.agent(spec.clone()).unwrap();
    let mut state = e.policy_state(&spec).unwrap();
    state.reset(Some(mtro_engine::EvalAgent::episode_rng_seed(seed, k)));
    c.reset_episode(seed, k);
    for (i, want) in ep_a.iter().enumerate() {
        let f = frame(i % 5);
        c.step(obs(&f, if i % 3 == 1 { 1.0 } else { 0.0 })).unwrap();
        let d = e
            .decide(&[c.window()], &mut [&mut state])
            .unwrap()
            .remove(0);
        assert_eq!(&(d.target_return, d.action.full), want, "step {}", i + 1);
        state.observe_reward(if (i + 1) % 3 == 1 { 1.0 } else { 0.0 });
    }
    // Without reseeding, episode 2 depends on the lengths of episodes 0 and 1.
    let mut a = e.agent(spec.clone()).unwrap();
    let mut b = e.agent(spec).unwrap();
    for (la, lb) in [(7, 3), (2, 11)] {
        play_episode(&mut a, None, la);
        play_episode(&mut b, None, lb);
    }
    assert_ne!(
        play_episode(&mut a, None, steps),
        play_episode(&mut b, None, steps),
        "plain reset continues one stream"
    );
}
