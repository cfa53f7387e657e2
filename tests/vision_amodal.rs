//! Amodal3R preprocessing against the upstream fixture `amodal_preprocess.*`.

mod common;

use contactgen::vision::{amodal, image_io, imagenet_normalize, to_chw_unit};
use std::collections::HashMap;
use std::path::Path;

/// A tiny F32-only safetensors reader: 8-byte LE header length, JSON header, data offsets
/// relative to the end of the header.
fn read_st(path: &Path) -> HashMap<String, (Vec<usize>, Vec<f32>)> {
    let bytes = std::fs::read(path).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let base = 8 + n;
    let mut out = HashMap::new();
    for (k, v) in header.as_object().unwrap() {
        if k == "__metadata__" {
            continue;
        }
        assert_eq!(v["dtype"], "F32", "{k}");
        let shape: Vec<usize> = v["shape"]
            .as_array()
            .unwrap()
            .iter()
            .map(|d| d.as_u64().unwrap() as usize)
            .collect();
        let off = v["data_offsets"].as_array().unwrap();
        let (a, b) = (
            off[0].as_u64().unwrap() as usize,
            off[1].as_u64().unwrap() as usize,
        );
        let data = bytes[base + a..base + b]
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect();
        out.insert(k.clone(), (shape, data));
    }
    out
}

fn fixture_input() -> amodal::AmodalInput {
    amodal::preprocess_files(
        &common::fixture("amodal_preprocess.rgb.png"),
        &common::fixture("amodal_preprocess.mask.png"),
        &amodal::AmodalParams::default(),
        None,
    )
    .unwrap()
}

#[test]
fn amodal_preprocess_matches_upstream() {
    let exp = read_st(&common::fixture("amodal_preprocess.expected.safetensors"));
    let got = fixture_input();

    // masks, exactly
    let (s, nv) = &exp["info.mask_notvisible"];
    assert_eq!(s, &vec![160, 200]);
    let nv_got: Vec<f32> = got.masks.notvisible.iter().map(|&v| v as f32).collect();
    assert_eq!(&nv_got, nv, "mask_notvisible");
    let (_, occ) = &exp["info.mask_occ"];
    let occ_got: Vec<f32> = got.masks.occ.iter().map(|&v| v as f32).collect();
    assert_eq!(&occ_got, occ, "mask_occ");

    // ratios, exactly
    assert_eq!(&got.vis_ratio, &exp["vis_ratio"].1, "vis_ratio");
    assert_eq!(&got.occ_ratio, &exp["occ_ratio"].1, "occ_ratio");

    // the 518² image: count differing pixels and the largest difference in 1/255 levels
    let (s, img) = &exp["image_518"];
    assert_eq!(s, &vec![1, 3, 518, 518]);
    let ours = to_chw_unit(&got.image);
    let mut ndiff = 0;
    let mut worst = 0f32;
    for (a, b) in ours.iter().zip(img) {
        let d = ((a - b) * 255.0).abs();
        if d > 1e-3 {
            ndiff += 1;
        }
        worst = worst.max(d);
    }
    eprintln!("image_518: {ndiff} values differ, max {worst} levels");
    assert_eq!(
        ndiff, 0,
        "image_518 not bit-exact: {ndiff} values differ, max {worst}/255"
    );

    let norm = imagenet_normalize(&got.image);
    common::assert_close(
        "image_518_normalized",
        &norm,
        &exp["info.image_518_normalized"].1,
        1e-6,
    );
}

#[test]
fn threshold_probes() {
    // Row 100–101, columns 100/104/108/112: values 126 (occluded), 127, 230 (visible), 231 (bg).
    let mask = image_io::load_l(&common::fixture("amodal_preprocess.mask.png")).unwrap();
    let got = fixture_input();
    let w = mask.width;
    for (col, v, occluded, background) in [
        (100, 126, true, false),
        (104, 127, false, false),
        (108, 230, false, false),
        (112, 231, false, true),
    ] {
        for dy in 0..2 {
            for dx in 0..2 {
                let k = (100 + dy) * w + col + dx;
                assert_eq!(
                    mask.data[k],
                    v,
                    "probe value at ({}, {})",
                    col + dx,
                    100 + dy
                );
                if occluded {
                    assert_eq!(got.masks.occ[k], 1, "probe {v} must be occluded");
                }
                if background {
                    assert_eq!(got.masks.occ[k], 0, "probe {v} is background, not occluded");
                    assert_eq!(got.masks.notvisible[k], 1, "probe {v} must be not visible");
                }
            }
        }
        if !occluded && !background {
            // The probe's inner pixels are visible unless a dilated occluded neighbour reaches them.
            let k = 100 * w + col;
            let near_occ = [k - 1, k + 2, k - w, k + 2 * w]
                .iter()
                .any(|&n| mask.data[n] < 127);
            if !near_occ {
                assert_eq!(got.masks.notvisible[k], 0, "probe {v} must be visible");
            }
        }
    }
}

#[test]
fn condition_layout() {
    let got = fixture_input();
    let c = 5;
    let dino: Vec<f32> = (0..amodal::DINO_TOKENS * c).map(|i| i as f32).collect();
    let cond = amodal::assemble_condition(&dino, &got.vis_ratio, &got.occ_ratio, c).unwrap();
    assert_eq!(cond.len(), 4112 * c);
    assert_eq!(&cond[..1374 * c], &dino[..]);
    for r in 0..1369 {
        for ch in 0..c {
            assert_eq!(cond[(1374 + r) * c + ch], got.vis_ratio[r]);
            assert_eq!(cond[(2743 + r) * c + ch], got.occ_ratio[r]);
        }
    }
    assert!(amodal::assemble_condition(&dino[1..], &got.vis_ratio, &got.occ_ratio, c).is_err());
    assert!(amodal::assemble_condition(&dino, &got.vis_ratio[1..], &got.occ_ratio, c).is_err());
}

#[test]
fn bad_inputs_give_clear_errors() {
    let dir = common::scratch_dir("vision_amodal_bad");
    let rgb = image_io::load_rgb(&common::fixture("amodal_preprocess.rgb.png")).unwrap();
    let mask = image_io::load_l(&common::fixture("amodal_preprocess.mask.png")).unwrap();
    let p = amodal::AmodalParams::default();

    // mask of a different size
    let small = image_io::Image8::filled(100, 80, 1, 188);
    let e = amodal::preprocess(&rgb, &small, &p, None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("100×80") && e.contains("200×160"), "{e}");

    // empty visible region: all background / occluded
    let mut empty = mask.clone();
    for v in &mut empty.data {
        *v = if *v < 127 { 0 } else { 255 };
    }
    let e = amodal::preprocess(&rgb, &empty, &p, None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("empty visible region"), "{e}");
    let e = amodal::preprocess(&rgb, &empty, &p, Some(&Default::default()))
        .unwrap_err()
        .to_string();
    assert!(e.contains("empty visible region"), "{e}");

    // a non-image file, named in the error
    let bogus = dir.join("not_an_image.png");
    std::fs::write(&bogus, b"this is text, not a PNG\n").unwrap();
    let e = amodal::preprocess_files(
        &bogus,
        &common::fixture("amodal_preprocess.mask.png"),
        &p,
        None,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("not_an_image.png"), "{e}");
    // a truncated PNG
    let bytes = std::fs::read(common::fixture("amodal_preprocess.rgb.png")).unwrap();
    let trunc = dir.join("truncated.png");
    std::fs::write(&trunc, &bytes[..bytes.len() / 2]).unwrap();
    let e = image_io::load_rgb(&trunc).unwrap_err().to_string();
    assert!(e.contains("truncated.png"), "{e}");
    // a missing file
    let e = image_io::load_rgb(&dir.join("missing.png"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("missing.png"), "{e}");
}

#[test]
fn rgba_input_is_processed_like_upstream() {
    // Upstream multiplies all four channels by the visibility, so alpha becomes 0 where the
    // image is blacked out; Pillow then resizes premultiplied and un-premultiplies, which
    // brightens the edge pixels relative to the RGB path (where they blend with black). Away
    // from edges both agree.
    let rgb = image_io::load_rgb(&common::fixture("amodal_preprocess.rgb.png")).unwrap();
    let mask = image_io::load_l(&common::fixture("amodal_preprocess.mask.png")).unwrap();
    let p = amodal::AmodalParams::default();
    let a = amodal::preprocess(&rgb, &mask, &p, None).unwrap();
    let b = amodal::preprocess(&rgb.to_rgba(), &mask, &p, None).unwrap();
    assert_eq!(b.image.channels, 3);
    assert_eq!(b.vis_ratio, a.vis_ratio);
    let brighter = a
        .image
        .data
        .iter()
        .zip(&b.image.data)
        .filter(|(x, y)| y > x)
        .count();
    let darker = a
        .image
        .data
        .iter()
        .zip(&b.image.data)
        .filter(|(x, y)| y < x)
        .count();
    let same = a
        .image
        .data
        .iter()
        .zip(&b.image.data)
        .filter(|(x, y)| x == y)
        .count();
    assert!(brighter > 1000, "{brighter} brighter");
    assert!(
        darker < brighter / 4,
        "{darker} darker vs {brighter} brighter"
    );
    assert!(same > a.image.data.len() / 2, "{same} equal");
}

/// `occluder_fill` (the embedded default's `"occluder_fill"`, not upstream): the occluded
/// pixels take the colour, the background stays black, the visible pixels and every mask and
/// ratio are those of upstream's blacked-out form, for RGB and RGBA input.
#[test]
fn occluder_fill_paints_only_the_occluded_pixels() {
    // 3 bands of 60 columns: occluded (0), visible (188), background (255); the image is red
    let (w, h) = (180usize, 60usize);
    let mask: Vec<u8> = (0..w * h)
        .map(|i| match (i % w) / 60 {
            0 => amodal::MASK_OCCLUDED,
            1 => amodal::MASK_VISIBLE,
            _ => amodal::MASK_BACKGROUND,
        })
        .collect();
    let mask = image_io::Image8::from_vec(w, h, 1, mask).unwrap();
    for channels in [3usize, 4] {
        let mut px = vec![200u8, 30, 40, 255];
        px.truncate(channels);
        let rgb = image_io::Image8::from_vec(w, h, channels, px.repeat(w * h)).unwrap();
        let black =
            amodal::preprocess(&rgb, &mask, &amodal::AmodalParams::default(), None).unwrap();
        let grey = [128u8, 127, 126];
        let params = amodal::AmodalParams {
            occluder_fill: Some(grey),
            ..Default::default()
        };
        let filled = amodal::preprocess(&rgb, &mask, &params, None).unwrap();
        assert_eq!(filled.vis_ratio, black.vis_ratio);
        assert_eq!(filled.occ_ratio, black.occ_ratio);
        assert_eq!(filled.masks, black.masks);
        // sample the 518² output at each band's middle row and column
        let at = |img: &image_io::Image8, col: usize| {
            let (x, y) = (col * 518 / w, 518 / 2);
            let i = (y * img.width + x) * img.channels;
            img.data[i..i + 3].to_vec()
        };
        assert_eq!(at(&black.image, 30), vec![0, 0, 0], "{channels} channels");
        assert_eq!(at(&filled.image, 30), grey.to_vec(), "{channels} channels");
        assert_eq!(at(&filled.image, 90), vec![200, 30, 40]);
        assert_eq!(at(&black.image, 90), vec![200, 30, 40]);
        assert_eq!(at(&filled.image, 150), vec![0, 0, 0]);
    }
}

#[test]
fn occluder_fill_is_parsed_or_refused_naming_the_key() {
    use serde_json::json;
    let p = |v: serde_json::Value| {
        amodal::parse_occluder_fill(Some(&v), "m/pipeline.json: \"occluder_fill\"")
    };
    assert_eq!(amodal::parse_occluder_fill(None, "x").unwrap(), None);
    assert_eq!(p(json!([128, 0, 255])).unwrap(), Some([128, 0, 255]));
    for bad in [
        json!([1, 2]),
        json!([256, 0, 0]),
        json!([-1, 0, 0]),
        json!([0.5, 0, 0]),
        json!("grey"),
    ] {
        let e = p(bad.clone()).unwrap_err().to_string();
        assert!(
            e.contains("m/pipeline.json") && e.contains("occluder_fill") && e.contains("0..=255"),
            "{bad}: {e}"
        );
    }
}
