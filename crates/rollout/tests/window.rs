//! The 4-step window after reset and after steps.

use rollout::preprocess::MODEL_FRAME_LEN;
use rollout::window::Window;

fn frame(v: u8) -> Vec<u8> {
    vec![v; MODEL_FRAME_LEN]
}

#[test]
fn reset_gives_three_padding_steps() {
    let mut w = Window::new(4).unwrap();
    w.reset(&frame(5)).unwrap();
    assert_eq!(w.len(), 4);
    assert_eq!(w.frames().len(), 4 * MODEL_FRAME_LEN);
    for t in 0..3 {
        assert!(w.frame(t).iter().all(|&v| v == 0), "padding {t}");
    }
    assert!(w.current_frame().iter().all(|&v| v == 5));
    assert_eq!(w.actions(), &[0, 0, 0, 0]);
    assert_eq!(w.rewards(), &[0.0; 4]);
}

#[test]
fn steps_fill_the_current_timestep_and_slide() {
    let mut w = Window::new(4).unwrap();
    w.reset(&frame(1)).unwrap();
    w.push(3, 1.0, &frame(2)).unwrap();
    w.push(11, -1.0, &frame(3)).unwrap();
    assert_eq!(w.actions(), &[0, 3, 11, 0]);
    assert_eq!(w.rewards(), &[0.0, 1.0, -1.0, 0.0]);
    let firsts: Vec<u8> = (0..4).map(|t| w.frame(t)[0]).collect();
    assert_eq!(firsts, [0, 1, 2, 3]);
    w.push(4, 7.0, &frame(4)).unwrap();
    w.push(5, 0.0, &frame(5)).unwrap();
    // The padding and the first frame are gone.
    let firsts: Vec<u8> = (0..4).map(|t| w.frame(t)[MODEL_FRAME_LEN - 1]).collect();
    assert_eq!(firsts, [2, 3, 4, 5]);
    assert_eq!(w.actions(), &[11, 4, 5, 0]);
    assert_eq!(w.rewards(), &[-1.0, 7.0, 0.0, 0.0]);
    // Reset clears everything.
    w.reset(&frame(9)).unwrap();
    assert_eq!(w.actions(), &[0; 4]);
    assert!(w.frame(2).iter().all(|&v| v == 0));
}

#[test]
fn other_lengths_and_bad_input() {
    let mut w = Window::new(1).unwrap();
    w.reset(&frame(1)).unwrap();
    w.push(2, 3.0, &frame(2)).unwrap();
    assert_eq!(
        (w.actions(), w.rewards(), w.frame(0)[0]),
        (&[0u8][..], &[0.0f32][..], 2)
    );
    assert!(Window::new(0).is_err());
    let mut w = Window::new(4).unwrap();
    assert!(w.reset(&[0u8; 10]).is_err());
    w.reset(&frame(1)).unwrap();
    assert!(w.push(18, 0.0, &frame(1)).is_err());
    assert!(w.push(0, 0.0, &[0u8; 3]).is_err());
}
