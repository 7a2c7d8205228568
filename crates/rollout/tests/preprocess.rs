//! Preprocessing against hand-computed values and OpenCV's own outputs.

mod common;

use rollout::preprocess::{
    max_pool, resize_area, resize_area_into, rgb_to_gray, JpegCodec, Preprocessor, MODEL_FRAME_LEN,
};

#[test]
fn max_pool_is_elementwise_max() {
    assert_eq!(
        max_pool(&[0, 5, 200, 7], &[3, 5, 100, 255]).unwrap(),
        [3, 5, 200, 255]
    );
    assert!(max_pool(&[1, 2], &[1]).is_err());
}

#[test]
fn area_resize_hand_computed_fractional() {
    // 5 -> 2 pixels: scale 2.5. Output 0 covers [0, 2.5): pixels 0 and 1 at
    // 1/2.5 = 0.4, half of pixel 2 at 0.2: 0.4*10 + 0.4*20 + 0.2*30 = 18.
    // Output 1: 0.2*30 + 0.4*40 + 0.4*50 = 42.
    let mut out = [0u8; 2];
    resize_area_into(&[10, 20, 30, 40, 50], 5, 1, 2, 1, &mut out).unwrap();
    assert_eq!(out, [18, 42]);
    // ALE-sized frame with one lit pixel at (0, 0): weights 1/1.904762 = 0.525
    // across, 1/2.5 = 0.4 down: 255 * 0.525 * 0.4 = 53.55 -> 54.
    let mut src = vec![0u8; 210 * 160];
    src[0] = 255;
    let out = resize_area(&src, 160, 210).unwrap();
    assert_eq!(out[0], 54);
    assert_eq!(out.iter().filter(|&&v| v != 0).count(), 1);
    // Lit pixel at x = 1: 90.48% of it lies in output 0 (weight 0.475), 4.76%
    // in output 1 (0.05): 255*0.475*0.4 = 48.45 -> 48 and 255*0.05*0.4 = 5.1 -> 5.
    let mut src = vec![0u8; 210 * 160];
    src[1] = 255;
    let out = resize_area(&src, 160, 210).unwrap();
    assert_eq!((out[0], out[1], out[2]), (48, 5, 0));
}

#[test]
fn area_resize_integer_ratio_rounding() {
    // 2 -> 1 (a 2 x 1 area): the mean, ties to even (OpenCV's cvRound of
    // sum * 1/area).
    let mut out = [0u8; 1];
    for (src, want) in [
        ([1u8, 2u8], 2u8),
        ([2, 3], 2),
        ([0, 1], 0),
        ([254, 255], 254),
        ([9, 9], 9),
    ] {
        resize_area_into(&src, 2, 1, 1, 1, &mut out).unwrap();
        assert_eq!(out[0], want, "{src:?}");
    }
    // 2 x 2: OpenCV's own path, (a + b + c + d + 2) >> 2, halves up.
    for (src, want) in [([1u8, 2, 3, 4], 3u8), ([0, 0, 1, 1], 1), ([1, 2, 2, 4], 2)] {
        resize_area_into(&src, 2, 2, 1, 1, &mut out).unwrap();
        assert_eq!(out[0], want, "{src:?}");
    }
}

#[test]
fn area_resize_integer_ratios_match_opencv_bit_for_bit() {
    // Outputs of cv2.resize(noise, (out_w, out_h), interpolation=cv2.INTER_AREA)
    // for every integer-ratio path (2 x 2, other ratios, 1 on one axis, the
    // identity), written by tests/data/make_resize_fixture.py (INTEGER_CASES).
    let cases = [
        (168, 168, 84, 84),
        (210, 160, 105, 80),
        (2, 2, 1, 1),
        (98, 134, 49, 67),
        (168, 84, 84, 84),
        (84, 168, 84, 84),
        (252, 252, 84, 84),
        (336, 336, 84, 84),
        (210, 160, 70, 80),
        (160, 210, 80, 70),
        (336, 168, 84, 84),
        (240, 160, 40, 40),
        (588, 420, 84, 84),
        (210, 160, 21, 16),
        (210, 160, 42, 32),
        (84, 84, 84, 84),
        (97, 131, 97, 131),
    ];
    for (h, w, oh, ow) in cases {
        let name = format!("int{h}x{w}to{oh}x{ow}.area.bin");
        let path = format!("{}/tests/data/{name}", env!("CARGO_MANIFEST_DIR"));
        let want = std::fs::read(&path).unwrap();
        let src = lcg_frame(h, w, (h * 1000 + w) as u64);
        let mut got = vec![0u8; oh * ow];
        resize_area_into(&src, w, h, ow, oh, &mut got).unwrap();
        let diff = got.iter().zip(&want).filter(|(a, b)| a != b).count();
        assert_eq!(want.len(), oh * ow, "{name}");
        assert_eq!(
            diff,
            0,
            "{name}: {diff} of {} pixels differ from OpenCV",
            oh * ow
        );
    }
}

#[test]
fn area_resize_rejects_bad_shapes() {
    assert!(resize_area(&[0u8; 10], 5, 3).is_err(), "length mismatch");
    assert!(
        resize_area(&vec![0u8; 80 * 100], 80, 100).is_err(),
        "upscaling"
    );
    let e = resize_area(&[0u8; 10], 5, 3).unwrap_err().to_string();
    assert!(e.contains("5x3") && e.contains("found 10"), "{e}");
}

fn lcg_frame(h: usize, w: usize, seed: u64) -> Vec<u8> {
    let mut x = seed;
    (0..h * w)
        .map(|_| {
            x = common::lcg(x);
            (x >> 56) as u8
        })
        .collect()
}

fn gradient_frame(h: usize, w: usize) -> Vec<u8> {
    (0..h)
        .flat_map(|y| (0..w).map(move |x| ((3 * x + 7 * y) % 256) as u8))
        .collect()
}

#[test]
fn area_resize_matches_opencv_bit_for_bit() {
    // Outputs of cv2.resize(img, (84, 84), interpolation=cv2.INTER_AREA),
    // written by tests/data/make_resize_fixture.py from the same generators.
    let cases: [(&str, Vec<u8>, usize, usize); 4] = [
        ("noise210x160", lcg_frame(210, 160, 1), 160, 210),
        ("noise250x160", lcg_frame(250, 160, 2), 160, 250),
        ("gradient210x160", gradient_frame(210, 160), 160, 210),
        ("noise97x131", lcg_frame(97, 131, 3), 131, 97),
    ];
    for (name, src, w, h) in cases {
        let path = format!(
            "{}/tests/data/{name}.area84.bin",
            env!("CARGO_MANIFEST_DIR")
        );
        let want = std::fs::read(&path).unwrap();
        let got = resize_area(&src, w, h).unwrap();
        let diff = got.iter().zip(&want).filter(|(a, b)| a != b).count();
        assert_eq!(diff, 0, "{name}: {diff} of 7056 pixels differ from OpenCV");
    }
}

#[test]
fn rgb_luminance_formula() {
    // round(0.2989 R + 0.5870 G + 0.1140 B): pure channels and a mix.
    let rgb = [255, 0, 0, 0, 255, 0, 0, 0, 255, 100, 150, 200];
    // 76.2195 -> 76; 149.685 -> 150; 29.07 -> 29; 29.89 + 88.05 + 22.8 = 140.74 -> 141.
    assert_eq!(rgb_to_gray(&rgb).unwrap(), [76, 150, 29, 141]);
    assert!(rgb_to_gray(&[1, 2]).is_err());
}

#[test]
fn jpeg_round_trip_on_and_off() {
    // A flat frame is DC-only: quality 95 quantizes the DC by 2 and 8*(v-128)
    // is even, so it decodes exactly.
    let mut codec = JpegCodec::new().unwrap();
    for v in [0u8, 37, 100, 128, 255] {
        let mut f = vec![v; MODEL_FRAME_LEN];
        codec.round_trip(&mut f, 84, 84).unwrap();
        assert!(f.iter().all(|&x| x == v), "flat {v}");
    }
    // A detailed frame changes a little, deterministically.
    let src = gradient_frame(84, 84);
    let mut a = src.clone();
    codec.round_trip(&mut a, 84, 84).unwrap();
    let mut b = src.clone();
    JpegCodec::new()
        .unwrap()
        .round_trip(&mut b, 84, 84)
        .unwrap();
    assert_eq!(a, b);
    assert_ne!(a, src);
    // The gradient wraps from 255 to 0 (sharp edges that ring), so single
    // pixels may move by up to ~10% of the range, the average by under 3 levels
    // (this high-frequency pattern is a worst case for 8x8 DCT blocks).
    let errs: Vec<i32> = a
        .iter()
        .zip(&src)
        .map(|(&x, &y)| (x as i32 - y as i32).abs())
        .collect();
    let max = *errs.iter().max().unwrap();
    let mean = errs.iter().sum::<i32>() as f64 / errs.len() as f64;
    assert!(
        max <= 24 && mean < 3.0,
        "quality 95 error: max {max}, mean {mean}"
    );
    assert!(codec.round_trip(&mut [0u8; 10], 84, 84).is_err());
    assert!(JpegCodec::with_quality(0).is_err());

    // The preprocessor: JPEG off is exactly the resize; on is the resize
    // round-tripped.
    let big = lcg_frame(210, 160, 9);
    let resized = resize_area(&big, 160, 210).unwrap();
    assert_eq!(
        Preprocessor::new(false)
            .unwrap()
            .gray(&big, 160, 210)
            .unwrap(),
        resized
    );
    let mut rt = resized.clone();
    JpegCodec::new()
        .unwrap()
        .round_trip(&mut rt, 84, 84)
        .unwrap();
    let on = Preprocessor::new(true)
        .unwrap()
        .gray(&big, 160, 210)
        .unwrap();
    assert_eq!(on, rt);
    assert_ne!(on, resized);
}
