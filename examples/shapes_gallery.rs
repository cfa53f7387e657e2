//! Writes procedural shapes for eyeballing:
//!
//! `cargo run --release --example shapes_gallery -- OUT_DIR [N=22] [SEED=0] [RES=64]`
//!
//! For shape `i` (`NNN_<family>`): `.ply` (the fitted mesh), `_occ.png` (its solid occupancy at
//! `RES`³ as a montage of z slices, z = 0 top left, row-major; each slice has x to the right and
//! y down), and `_mask.png` (a gray Amodal3R mask: the occupancy projected along −y as the
//! "object", split by a random occluder: 0 occluder, 188 visible, 255 background). Prints per
//! shape the family, colour, triangle count, volume, occupied fraction and occupancy time.

use contactgen::geometry::rng::Rng;
use contactgen::geometry::write_mesh;
use contactgen::shapes::{occlude, occupancy, random_object, OccluderParams, ShapeParams};
use contactgen::vision::image_io::{save_png, Image8};
use contactgen::{Error, Result};
use std::path::PathBuf;
use std::time::Instant;

fn arg<T: std::str::FromStr>(args: &[String], i: usize, default: T, name: &str) -> Result<T> {
    match args.get(i) {
        None => Ok(default),
        Some(s) => s
            .parse()
            .map_err(|_| Error::usage(format!("{name}: {s:?} is not a valid value"))),
    }
}

fn main() {
    if let Err(e) = run() {
        eprintln!("shapes_gallery: {e}");
        std::process::exit(1);
    }
}

fn run() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let Some(out) = args.first().map(PathBuf::from) else {
        return Err(Error::usage(
            "usage: shapes_gallery OUT_DIR [N=22] [SEED=0] [RES=64]",
        ));
    };
    let n: usize = arg(&args, 1, 22, "N")?;
    let seed: u64 = arg(&args, 2, 0, "SEED")?;
    let res: usize = arg(&args, 3, 64, "RES")?;
    if !(1..=256).contains(&res) {
        return Err(Error::usage(format!("RES {res} must be in 1..=256")));
    }
    std::fs::create_dir_all(&out).map_err(|e| Error::io(&out, e))?;
    let params = ShapeParams::default();
    let mut rng = Rng::new(seed);
    let cols = (res as f64).sqrt().ceil() as usize;
    let rows = res.div_ceil(cols);
    let mut total_ms = 0.0;
    for i in 0..n {
        let s = random_object(&mut rng, &params)?;
        let stem = format!("{i:03}_{}", s.kind.name());
        write_mesh(out.join(format!("{stem}.ply")), &s.mesh)?;
        let t0 = Instant::now();
        let occ = occupancy(&s.mesh, res)?;
        let ms = t0.elapsed().as_secs_f64() * 1e3;
        total_ms += ms;
        // montage of z slices: slice z at tile (z % cols, z / cols); pixel (x, y) of the slice
        let (w, h) = (cols * (res + 1), rows * (res + 1));
        let mut img = vec![96u8; w * h];
        for z in 0..res {
            let (tx, ty) = ((z % cols) * (res + 1), (z / cols) * (res + 1));
            for x in 0..res {
                for y in 0..res {
                    let v = occ[(x * res + y) * res + z];
                    img[(ty + y) * w + tx + x] = if v > 0.5 { 255 } else { 0 };
                }
            }
        }
        save_png(
            &Image8::from_vec(w, h, 1, img)?,
            &out.join(format!("{stem}_occ.png")),
        )?;
        // the occupancy seen along −y (image x = grid x, image row = res − 1 − z), 4× upscaled
        let up = 4;
        let side = res * up;
        let mut object = vec![false; side * side];
        for (p, o) in object.iter_mut().enumerate() {
            let (px, py) = (p % side / up, p / side / up);
            let z = res - 1 - py;
            *o = (0..res).any(|y| occ[(px * res + y) * res + z] > 0.5);
        }
        let frac = occ.iter().map(|&v| v as f64).sum::<f64>() / (res * res * res) as f64;
        let mask_note = match occlude(&mut rng, &object, side, side, &OccluderParams::default()) {
            Ok(o) => {
                save_png(&o.gray_mask()?, &out.join(format!("{stem}_mask.png")))?;
                format!("{} hides {:.2}", o.kind.name(), o.hidden_fraction)
            }
            Err(e) => format!("no occluder ({e})"),
        };
        println!(
            "{stem}: colour [{:.2}, {:.2}, {:.2}], {} triangles, volume {:.4}, occupied {:.4} at {res}³ in {ms:.2} ms, {mask_note}",
            s.colour[0],
            s.colour[1],
            s.colour[2],
            s.mesh.faces.len(),
            s.mesh.signed_volume(),
            frac
        );
    }
    println!(
        "{n} shapes in {}, occupancy {:.2} ms per shape on average at {res}³",
        out.display(),
        total_ms / n.max(1) as f64
    );
    Ok(())
}
