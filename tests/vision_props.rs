//! Properties of the image front end that have no upstream fixture: the Lanczos resize on
//! synthetic images, TRELLIS's alpha-bbox crop, the visible-part crop, dilation, mask helpers.

mod common;

use contactgen::vision::{amodal, crop, image_io, lanczos, trellis, Image8};

/// A deterministic pseudo-random image.
fn noise(w: usize, h: usize, c: usize, seed: u32) -> Image8 {
    let mut s = seed.wrapping_mul(2654435761).wrapping_add(1);
    let data = (0..w * h * c)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            (s >> 24) as u8
        })
        .collect();
    Image8::from_vec(w, h, c, data).unwrap()
}

#[test]
fn lanczos_constant_stays_constant_and_sizes() {
    for (w, h, c, ow, oh, v) in [
        (200, 160, 3, 518, 518, 37u8),
        (518, 518, 3, 37, 37, 255),
        (7, 5, 1, 3, 11, 1),
        (1, 1, 4, 5, 5, 200),
        (64, 9, 1, 64, 30, 128),
    ] {
        let img = Image8::filled(w, h, c, v);
        let r = lanczos::resize(&img, ow, oh).unwrap();
        assert_eq!((r.width, r.height, r.channels), (ow, oh, c));
        assert!(
            r.data.iter().all(|&x| x == v),
            "{w}×{h}→{ow}×{oh} value {v}"
        );
    }
    assert!(lanczos::resize(&Image8::filled(4, 4, 1, 0), 0, 3).is_err());
}

#[test]
fn lanczos_taps_match_the_formula() {
    // 200 → 518 (upscale, f = 1): taps around center (i + 0.5)·200/518, support 3.
    let t = lanczos::axis_taps(200, 518);
    let (x0, w) = &t.taps[259];
    let center = 259.5 * 200.0 / 518.0;
    assert_eq!(*x0, (center - 3.0 + 0.5) as usize);
    assert_eq!(w.len(), ((center + 3.5) as usize).min(200) - x0);
    let sum: i64 = w.iter().map(|&v| v as i64).sum();
    assert!((sum - (1 << 22)).abs() <= w.len() as i64, "sum {sum}");
    // Downscale 518 → 37: support 3·14 = 42 on each side.
    let t = lanczos::axis_taps(518, 37);
    assert_eq!(t.taps[18].1.len(), 84);
    assert_eq!(t.taps[0].0, 0);
    assert!(t.taps[36].0 + t.taps[36].1.len() <= 518);
    // Identity size leaves the image unchanged, even when noisy.
    let img = noise(13, 7, 3, 1);
    assert_eq!(lanczos::resize(&img, 13, 7).unwrap(), img);
}

#[test]
fn lanczos_window_equals_crop_of_full() {
    let img = noise(50, 40, 3, 7);
    let full = lanczos::resize_channels(&img, 130, 90).unwrap();
    let win = lanczos::resize_window(&img, 130, 90, 17..101, 5..60).unwrap();
    assert_eq!((win.width, win.height), (84, 55));
    for y in 0..55 {
        for x in 0..84 {
            for c in 0..3 {
                assert_eq!(win.get(x, y, c), full.get(x + 17, y + 5, c));
            }
        }
    }
    // Horizontal only (height unchanged) and vertical only.
    let a = lanczos::resize_window(&img, 71, 40, 3..9, 2..30).unwrap();
    let fa = lanczos::resize_channels(&img, 71, 40).unwrap();
    assert_eq!(a.get(2, 3, 1), fa.get(5, 5, 1));
    let b = lanczos::resize_window(&img, 50, 23, 0..50, 4..6).unwrap();
    let fb = lanczos::resize_channels(&img, 50, 23).unwrap();
    assert_eq!(b.get(30, 1, 2), fb.get(30, 5, 2));
}

#[test]
fn lanczos_is_not_trivial() {
    // A step edge upscaled rings (Lanczos has negative lobes): values overshoot near the edge and
    // clamp, the far sides keep their values.
    let mut img = Image8::filled(20, 1, 1, 50);
    for x in 10..20 {
        img.data[x] = 200;
    }
    let r = lanczos::resize(&img, 80, 1).unwrap();
    assert_eq!(r.data[0], 50);
    assert_eq!(r.data[79], 200);
    assert!(
        r.data.iter().any(|&v| v < 50),
        "no undershoot: {:?}",
        r.data
    );
    assert!(
        r.data.iter().any(|&v| v > 200),
        "no overshoot: {:?}",
        r.data
    );
}

#[test]
fn rgba_resize_is_premultiplied() {
    // Transparent pixels with a bright colour must not bleed into the opaque ones.
    let mut img = Image8::filled(8, 1, 4, 0);
    for x in 0..8 {
        let p = &mut img.data[x * 4..x * 4 + 4];
        if x < 4 {
            p.copy_from_slice(&[255, 255, 255, 0]);
        } else {
            p.copy_from_slice(&[10, 20, 30, 255]);
        }
    }
    let r = lanczos::resize(&img, 16, 1).unwrap();
    let last = &r.data[15 * 4..16 * 4];
    assert_eq!(last, &[10, 20, 30, 255]);
    // a pixel near the edge with partial alpha keeps the opaque colour (±1)
    for x in 8..16 {
        let p = &r.data[x * 4..x * 4 + 4];
        if p[3] > 64 {
            assert!(
                p[0] <= 12 && p[1] <= 22 && p[2] <= 33,
                "bleed at {x}: {p:?}"
            );
        }
    }
}

#[test]
fn trellis_bbox_crop_geometry() {
    // 100×80, opaque rectangle x 20..=59, y 10..=39, one α = 204 pixel (ignored), one α = 205
    // pixel far away (counted) in a second image.
    let mut img = Image8::filled(100, 80, 4, 0);
    for y in 10..40 {
        for x in 20..60 {
            img.data[(y * 100 + x) * 4..(y * 100 + x) * 4 + 4]
                .copy_from_slice(&[200, 100, 50, 255]);
        }
    }
    img.data[(70 * 100 + 90) * 4 + 3] = 204;
    assert_eq!(trellis::alpha_bbox(&img), Some([20, 10, 59, 39]));
    // centre (39.5, 24.5), size int(39·1.2) = 46, box (16.5, 1.5, 62.5, 47.5) → half to even.
    assert_eq!(trellis::crop_box([20, 10, 59, 39]), [16, 2, 62, 48]);
    let out = trellis::preprocess(&img).unwrap();
    assert_eq!(out.crop_box, [16, 2, 62, 48]);
    assert_eq!(
        (out.image.width, out.image.height, out.image.channels),
        (518, 518, 3)
    );
    // Object rows in the crop: 8..38 of 46 → output rows ≈ 90..428; cols 4..44 → 45..495.
    assert_eq!(
        &out.image.data[(259 * 518 + 259) * 3..(259 * 518 + 259) * 3 + 3],
        &[200, 100, 50]
    );
    for y in 0..50 {
        for x in 0..518 {
            assert_eq!(out.image.get(x, y, 0), 0, "not black at ({x}, {y})");
        }
    }
    assert_eq!(out.image.get(10, 259, 1), 0);
    assert_eq!(out.image.get(300, 470, 2), 0);

    let mut img2 = img.clone();
    img2.data[(70 * 100 + 90) * 4 + 3] = 205;
    assert_eq!(trellis::alpha_bbox(&img2), Some([20, 10, 90, 70]));
    // Box leaving the image: outside is transparent black.
    let c = trellis::crop(&img, [-5, -5, 5, 5]).unwrap();
    assert!(c.data.iter().all(|&v| v == 0));

    // No transparency / no object → clear errors.
    let e = trellis::preprocess(&Image8::filled(10, 10, 4, 255))
        .unwrap_err()
        .to_string();
    assert!(e.contains("no transparency"), "{e}");
    let e = trellis::preprocess(&Image8::filled(10, 10, 4, 100))
        .unwrap_err()
        .to_string();
    assert!(e.contains("alpha > 204"), "{e}");
}

#[test]
fn trellis_premultiplication() {
    let mut img = Image8::filled(256, 1, 4, 0);
    for a in 0..256 {
        img.data[a * 4..a * 4 + 4].copy_from_slice(&[255, 128, 7, a as u8]);
    }
    let p = trellis::premultiply_to_black(&img);
    assert_eq!(&p.data[255 * 3..], &[255, 128, 7]);
    assert_eq!(&p.data[..3], &[0, 0, 0]);
    for a in 0..256 {
        for (c, v) in [255f64, 128., 7.].iter().enumerate() {
            let exact = v * a as f64 / 255.0;
            let got = p.data[a * 3 + c] as f64;
            assert!(
                got <= exact + 1e-3 && got > exact - 1.0,
                "α {a} c {v}: {got} vs {exact}"
            );
        }
    }
    // RGB + mask as alpha
    let rgba = trellis::rgba_from_mask(&noise(4, 3, 3, 2), &Image8::filled(4, 3, 1, 9)).unwrap();
    assert_eq!(rgba.channels, 4);
    assert!(rgba.data.chunks(4).all(|p| p[3] == 9));
    assert!(trellis::rgba_from_mask(&noise(4, 3, 3, 2), &Image8::filled(3, 4, 1, 9)).is_err());
}

#[test]
fn dilation_kernel_and_borders() {
    assert_eq!(amodal::ellipse_kernel(3), vec![0, 1, 0, 1, 1, 1, 0, 1, 0]);
    assert_eq!(
        amodal::ellipse_kernel(5),
        vec![0, 0, 1, 0, 0, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 1, 0, 0]
    );
    let mut m = vec![0u8; 5 * 4];
    m[0] = 1; // corner
    m[2 * 5 + 3] = 1;
    let d = amodal::dilate(&m, 5, 4, 3);
    let on: Vec<usize> = (0..20).filter(|&i| d[i] == 1).collect();
    assert_eq!(on, vec![0, 1, 5, 8, 12, 13, 14, 18]);
    assert_eq!(amodal::dilate(&m, 5, 4, 0), m);
    // nothing occluded, nothing dilates in from outside the image
    assert!(amodal::dilate(&[0; 12], 4, 3, 3).iter().all(|&v| v == 0));
}

#[test]
fn patcher_and_separate_masks() {
    // torch's f32 nearest mapping equals the exact floor for the fixture's sizes
    for n in [160usize, 200, 37, 1000] {
        for d in 0..518 {
            let i = amodal::nearest_index(d, n, 518);
            assert!(i < n);
            if n <= 518 {
                assert_eq!(i, d * n / 518, "n {n} d {d}");
            }
        }
    }
    // left half on at 518² itself: each patch column fully on or off, except the middle one
    let mut m = vec![0u8; 518 * 518];
    for y in 0..518 {
        for x in 0..259 {
            m[y * 518 + x] = 1;
        }
    }
    let r = amodal::mask_patcher(&m, 518, 518);
    assert_eq!(r.len(), 1369);
    assert_eq!(r[0], 1.0);
    assert_eq!(r[18], 7.0 * 14.0 / 196.0); // columns 252..266: 7 of 14 on
    assert_eq!(r[36], 0.0);
    assert_eq!(r[36 * 37 + 18], 0.5);

    let vis = Image8::from_vec(3, 1, 1, vec![255, 255, 0]).unwrap();
    let occ = Image8::from_vec(3, 1, 1, vec![0, 200, 255]).unwrap();
    let g = amodal::mask_from_separate(&vis, Some(&occ)).unwrap();
    assert_eq!(g.data, vec![188, 0, 0]);
    let g = amodal::mask_from_separate(&vis, None).unwrap();
    assert_eq!(g.data, vec![188, 188, 255]);
    assert!(amodal::mask_from_separate(&vis, Some(&Image8::filled(2, 1, 1, 0))).is_err());
}

/// A 300×200 image + mask with a visible rectangle x 100..=159 (60 wide), y 50..=89 (40 high).
fn crop_scene() -> (Image8, Image8) {
    let rgb = noise(300, 200, 3, 3);
    let mut mask = Image8::filled(300, 200, 1, 255);
    for y in 50..90 {
        for x in 100..160 {
            mask.data[y * 300 + x] = 188;
        }
    }
    for y in 60..70 {
        for x in 160..170 {
            mask.data[y * 300 + x] = 0;
        }
    }
    (rgb, mask)
}

#[test]
fn visible_crop_geometry() {
    let (rgb, mask) = crop_scene();
    let p = crop::CropParams::default();
    let (img, m, info) = crop::visible_crop(&rgb, &mask, &p).unwrap();
    assert_eq!(
        (img.width, img.height, m.width, m.height),
        (518, 518, 518, 518)
    );
    assert_eq!(info.visible_bbox, [100, 50, 159, 89]);
    let bb = crop::visible_bbox(&m).unwrap();
    let side = bb[2] - bb[0] + 1;
    assert!((side as f64 - 0.68 * 518.0).abs() <= 2.0, "side {side}");
    let cx = (bb[0] + bb[2] + 1) as f64 / 2.0;
    let cy = (bb[1] + bb[3] + 1) as f64 / 2.0;
    assert!(
        (cx - 259.0).abs() <= 1.5 && (cy - 259.0).abs() <= 1.5,
        "centre {cx} {cy}"
    );
    let (u0, v0) = info.map(100.0, 50.0);
    assert!((u0 - bb[0] as f64).abs() <= 1.0 && (v0 - bb[1] as f64).abs() <= 1.0);
    // Occluder pixels were carried along with the mask; the canvas outside the image is background.
    assert!(m.data.contains(&0));
    assert_eq!(m.data[0], 255);
    // The crop box maps back onto the canvas.
    let (a, b) = info.map(info.crop_box[0], info.crop_box[1]);
    assert!(a.abs() < 1e-9 && b.abs() < 1e-9);

    // Left offset moves the box left by offset·518; a large one is clamped to keep it inside.
    let p2 = crop::CropParams {
        left_offset: 0.1,
        ..Default::default()
    };
    let (_, m2, _) = crop::visible_crop(&rgb, &mask, &p2).unwrap();
    let bb2 = crop::visible_bbox(&m2).unwrap();
    assert!(
        ((bb[0] as f64 - bb2[0] as f64) - 51.8).abs() <= 1.5,
        "{bb:?} {bb2:?}"
    );
    let p3 = crop::CropParams {
        left_offset: 0.45,
        ..Default::default()
    };
    let (_, m3, i3) = crop::visible_crop(&rgb, &mask, &p3).unwrap();
    let bb3 = crop::visible_bbox(&m3).unwrap();
    assert_eq!(bb3[0], 0, "{i3:?}");
    assert_eq!(bb3[2] - bb3[0], bb[2] - bb[0]);

    // Bad parameters and empty masks are errors.
    let bad = crop::CropParams {
        fraction: 1.5,
        ..Default::default()
    };
    assert!(crop::visible_crop(&rgb, &mask, &bad).is_err());
    let e = crop::visible_crop(&rgb, &Image8::filled(300, 200, 1, 255), &p)
        .unwrap_err()
        .to_string();
    assert!(e.contains("empty visible region"), "{e}");

    // Through the Amodal3R path: the crop is recorded and the ratios are computed on it.
    let a = amodal::preprocess(&rgb, &mask, &Default::default(), Some(&p)).unwrap();
    assert_eq!(a.crop.as_ref(), Some(&info));
    assert_eq!((a.masks.width, a.masks.height), (518, 518));
    let vis_sum: f32 = a.vis_ratio.iter().sum();
    assert!(vis_sum > 0.3 * 1369.0 * 0.68 * 0.45, "{vis_sum}");
}

#[test]
fn save_inputs_writes_what_was_fed() {
    let a = amodal::preprocess_files(
        &common::fixture("amodal_preprocess.rgb.png"),
        &common::fixture("amodal_preprocess.mask.png"),
        &Default::default(),
        None,
    )
    .unwrap();
    let dir = common::scratch_dir("vision_save_inputs");
    let paths = amodal::save_inputs(&a, &dir).unwrap();
    assert_eq!(paths.len(), 4);
    let img = image_io::load_image(&paths[0]).unwrap();
    assert_eq!(img, a.image);
    let vis = image_io::load_image(&paths[1]).unwrap();
    assert_eq!((vis.width, vis.height, vis.channels), (518, 518, 1));
    // the patch means of the written visible mask are the visibility ratios
    let bin: Vec<u8> = vis.data.iter().map(|&v| (v > 127) as u8).collect();
    assert_eq!(amodal::mask_patcher(&bin, 518, 518), a.vis_ratio);
    let occ = image_io::load_image(&paths[2]).unwrap();
    let bin: Vec<u8> = occ.data.iter().map(|&v| (v > 127) as u8).collect();
    assert_eq!(amodal::mask_patcher(&bin, 518, 518), a.occ_ratio);
    let g = image_io::load_l(&paths[3]).unwrap();
    assert_eq!((g.width, g.height), (200, 160));
}

#[test]
fn pillow_conversions() {
    assert_eq!(image_io::luma601(255, 255, 255), 255);
    assert_eq!(image_io::luma601(0, 0, 0), 0);
    assert_eq!(image_io::luma601(255, 0, 0), 76); // 0.299·255
    assert_eq!(image_io::luma601(0, 255, 0), 150); // 0.587·255 (149.685 rounds up)
    assert_eq!(image_io::luma601(0, 0, 255), 29);
    let rgba = noise(3, 2, 4, 5);
    assert_eq!(rgba.to_rgb().to_rgba().channel(3).data, vec![255; 6]);
    assert_eq!(rgba.to_l().data, rgba.to_rgb().to_l().data);
}

#[test]
fn jpeg_loads() {
    let dir = common::scratch_dir("vision_jpeg");
    let p = dir.join("x.jpg");
    let img = Image8::filled(33, 17, 3, 120);
    let mut buf = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut buf, 95)
        .encode(&img.data, 33, 17, image::ExtendedColorType::Rgb8)
        .unwrap();
    std::fs::write(&p, &buf).unwrap();
    let got = image_io::load_rgb(&p).unwrap();
    assert_eq!((got.width, got.height, got.channels), (33, 17, 3));
    assert!(got.data.iter().all(|&v| (v as i32 - 120).abs() <= 2));
    // a JPEG cut short names the file
    std::fs::write(&p, &buf[..buf.len() / 3]).unwrap();
    let e = image_io::load_rgb(&p).unwrap_err().to_string();
    assert!(e.contains("x.jpg"), "{e}");
}
