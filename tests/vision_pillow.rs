//! Bit-exact parity with Pillow 13.0.0's LANCZOS resize and TRELLIS's `preprocess_image`, on
//! small images made by `tests/data/pillow_lanczos/make.py` (with Pillow itself).

use contactgen::vision::image_io::load_image;
use contactgen::vision::{lanczos, trellis};
use std::path::PathBuf;

fn data(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/pillow_lanczos")
        .join(name)
}

#[test]
fn lanczos_matches_pillow_13() {
    let cases = std::fs::read_to_string(data("cases.txt")).unwrap();
    let mut n = 0;
    for line in cases.lines() {
        let mut it = line.splitn(4, ' ');
        let i: usize = it.next().unwrap().parse().unwrap();
        let w: usize = it.next().unwrap().parse().unwrap();
        let h: usize = it.next().unwrap().parse().unwrap();
        let what = it.next().unwrap_or("");
        let inp = load_image(&data(&format!("c{i}_in.png"))).unwrap();
        let exp = load_image(&data(&format!("c{i}_out.png"))).unwrap();
        let got = lanczos::resize(&inp, w, h).unwrap();
        assert_eq!(
            (got.width, got.height, got.channels),
            (exp.width, exp.height, exp.channels)
        );
        let diff = got
            .data
            .iter()
            .zip(&exp.data)
            .filter(|(a, b)| a != b)
            .count();
        assert_eq!(
            diff, 0,
            "case {i} ({what}): {diff} values differ from Pillow"
        );
        // Where Pillow 13 runs the vertical pass first, the other order really differs.
        if lanczos::PassOrder::Pillow13.vertical_first(inp.width, inp.height, w, h) {
            assert!(what.contains("vertical first"), "case {i}: {what}");
            let c = if inp.channels == 4 {
                lanczos::premultiply_rgba(&inp)
            } else {
                inp.clone()
            };
            let hf = lanczos::resize_window_ordered(
                &c,
                w,
                h,
                0..w,
                0..h,
                lanczos::PassOrder::HorizontalFirst,
            )
            .unwrap();
            let hf = if inp.channels == 4 {
                lanczos::unpremultiply_rgba(&hf)
            } else {
                hf
            };
            assert_ne!(
                hf, exp,
                "case {i}: both orders agree, the case tests nothing"
            );
        } else {
            assert!(!what.contains("vertical first"), "case {i}: {what}");
        }
        n += 1;
    }
    assert_eq!(n, 7);
}

#[test]
fn trellis_matches_pillow_13() {
    let inp = load_image(&data("trellis_in.png")).unwrap();
    let exp = load_image(&data("trellis_out.png")).unwrap();
    let got = trellis::preprocess(&inp).unwrap();
    assert_eq!(got.image.channels, 3);
    let diff = got
        .image
        .data
        .iter()
        .zip(&exp.data)
        .filter(|(a, b)| a != b)
        .count();
    assert_eq!(
        diff, 0,
        "TRELLIS preprocess: {diff} values differ from Pillow"
    );
}
