//! Drag sources and neighbourhood pairs.
//!
//! The source of a contact p^c is the nearest *surface voxel* centre of the binary reference
//! occupancy (an occupied voxel with at least one empty 6-neighbour, or on the grid border),
//! distance measured in unit-cube coordinates; voxel centre of index i is (i + 0.5)/R − 0.5.

use crate::{Error, Result};

/// Grid index of a unit-frame coordinate at resolution `res`: ⌊(p + 0.5)·res⌋ clamped.
pub fn grid_index(p: f32, res: usize) -> i32 {
    let i = ((p as f64 + 0.5) * res as f64).floor();
    i.clamp(0.0, (res - 1) as f64) as i32
}

/// Fine/coarse index of a point.
pub fn point_index(p: [f32; 3], res: usize) -> [i32; 3] {
    [
        grid_index(p[0], res),
        grid_index(p[1], res),
        grid_index(p[2], res),
    ]
}

/// Voxel centre of an index.
pub fn voxel_centre(i: [i32; 3], res: usize) -> [f32; 3] {
    let c = |v: i32| ((v as f64 + 0.5) / res as f64 - 0.5) as f32;
    [c(i[0]), c(i[1]), c(i[2])]
}

/// Row of a grid index (`x·R² + y·R + z`).
pub fn row(i: [i32; 3], res: usize) -> usize {
    (i[0] as usize * res + i[1] as usize) * res + i[2] as usize
}

/// Surface voxels of a binary grid `[R³]` (row order as [`row`]).
pub fn surface_voxels(occ: &[bool], res: usize) -> Vec<[i32; 3]> {
    let r = res as i32;
    let at = |x: i32, y: i32, z: i32| -> bool {
        x >= 0 && y >= 0 && z >= 0 && x < r && y < r && z < r && occ[row([x, y, z], res)]
    };
    let mut out = Vec::new();
    for x in 0..r {
        for y in 0..r {
            for z in 0..r {
                if !at(x, y, z) {
                    continue;
                }
                let border = x == 0 || y == 0 || z == 0 || x == r - 1 || y == r - 1 || z == r - 1;
                let open = !at(x - 1, y, z)
                    || !at(x + 1, y, z)
                    || !at(x, y - 1, z)
                    || !at(x, y + 1, z)
                    || !at(x, y, z - 1)
                    || !at(x, y, z + 1);
                if border || open {
                    out.push([x, y, z]);
                }
            }
        }
    }
    out
}

/// For each contact, the fine index of its drag source on the reference surface.
pub fn drag_sources(occ: &[bool], res: usize, contacts: &[[f32; 3]]) -> Result<Vec<[i32; 3]>> {
    let surf = surface_voxels(occ, res);
    if surf.is_empty() && !contacts.is_empty() {
        return Err(Error::invalid(
            "contact guidance: the unguided reference shape is empty (no occupied voxel), so \
             contacts have no drag source",
        ));
    }
    Ok(contacts
        .iter()
        .map(|p| {
            let mut best = (f32::INFINITY, surf[0]);
            for &v in &surf {
                let c = voxel_centre(v, res);
                let d = (c[0] - p[0]).powi(2) + (c[1] - p[1]).powi(2) + (c[2] - p[2]).powi(2);
                if d < best.0 {
                    best = (d, v);
                }
            }
            best.1
        })
        .collect())
}

/// Pairs `(row(c + Δ), y_offset + row(s + Δ))` for Δ in the cube `[−radius, radius]³`, skipping
/// offsets that leave the grid on either side.
pub fn neighbourhood_pairs(
    c: [i32; 3],
    s: [i32; 3],
    radius: i32,
    res: usize,
    y_offset: usize,
) -> Vec<(u32, u32)> {
    let r = res as i32;
    let inside = |v: [i32; 3]| v.iter().all(|&a| a >= 0 && a < r);
    let mut out = Vec::new();
    for dx in -radius..=radius {
        for dy in -radius..=radius {
            for dz in -radius..=radius {
                let a = [c[0] + dx, c[1] + dy, c[2] + dz];
                let b = [s[0] + dx, s[1] + dy, s[2] + dz];
                if inside(a) && inside(b) {
                    out.push((row(a, res) as u32, (y_offset + row(b, res)) as u32));
                }
            }
        }
    }
    out
}

/// Shift a binary grid by `r` voxels (zero fill): out[i] = occ[i − r].
pub fn shift_grid(occ: &[bool], res: usize, r: [i32; 3]) -> Vec<bool> {
    let n = res as i32;
    let mut out = vec![false; occ.len()];
    for x in 0..n {
        for y in 0..n {
            for z in 0..n {
                let s = [x - r[0], y - r[1], z - r[2]];
                if s.iter().all(|&a| a >= 0 && a < n) && occ[row(s, res)] {
                    out[row([x, y, z], res)] = true;
                }
            }
        }
    }
    out
}

/// Latent-energy geometry of one contact (method.md §3.2): `d = fine(p^c) − fine(p^s)`,
/// `d_c = round(d / 4)` (half away from zero), `r = d − 4·d_c`; returns `(r, c^c, c^s')` with
/// `c^s' = c^c − d_c`. `ratio` = fine / coarse resolution (4 for 64 / 16).
pub fn latent_shift(
    fine_c: [i32; 3],
    fine_s: [i32; 3],
    coarse_c: [i32; 3],
    ratio: i32,
) -> ([i32; 3], [i32; 3], [i32; 3]) {
    let mut r = [0; 3];
    let mut cs = [0; 3];
    for a in 0..3 {
        let d = fine_c[a] - fine_s[a];
        let dc = (d as f64 / ratio as f64).round() as i32;
        r[a] = d - ratio * dc;
        cs[a] = coarse_c[a] - dc;
    }
    (r, coarse_c, cs)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn indices_and_centres() {
        assert_eq!(grid_index(-0.5, 64), 0);
        assert_eq!(grid_index(0.5, 64), 63);
        assert_eq!(grid_index(0.0, 16), 8);
        let c = voxel_centre([0, 63, 32], 64);
        assert!((c[0] + 0.5 - 0.5 / 64.0).abs() < 1e-7 && (c[1] - 0.5 + 0.5 / 64.0).abs() < 1e-7);
        assert_eq!(point_index(voxel_centre([3, 40, 17], 64), 64), [3, 40, 17]);
    }

    #[test]
    fn surface_of_a_solid_cube_and_nearest_source() {
        let res = 16;
        let mut occ = vec![false; res * res * res];
        for x in 4..12 {
            for y in 4..12 {
                for z in 4..12 {
                    occ[row([x, y, z], res)] = true;
                }
            }
        }
        let s = surface_voxels(&occ, res);
        assert_eq!(s.len(), 8 * 8 * 8 - 6 * 6 * 6);
        // a contact outside the +x face maps to the face voxel in front of it
        let p = voxel_centre([14, 6, 7], res);
        assert_eq!(drag_sources(&occ, res, &[p]).unwrap(), vec![[11, 6, 7]]);
        assert!(drag_sources(&vec![false; res * res * res], res, &[p]).is_err());
    }

    #[test]
    fn pairs_skip_offsets_leaving_the_grid() {
        let p = neighbourhood_pairs([0, 5, 5], [5, 5, 5], 2, 16, 0);
        assert_eq!(p.len(), 3 * 25, "dx ∈ {{0,1,2}} only");
        let q = neighbourhood_pairs([20, 30, 40], [12, 50, 40], 10, 64, 100);
        assert_eq!(q.len(), 21 * 21 * 21);
        let shift = (row([12, 50, 40], 64) as i64) - (row([20, 30, 40], 64) as i64);
        assert!(q.iter().all(|&(i, j)| j as i64 == i as i64 + 100 + shift));
    }

    #[test]
    fn latent_shift_geometry() {
        let (r, cc, cs) = latent_shift([30, 10, 3], [21, 12, 3], [7, 2, 0], 4);
        // d = (9, −2, 0); d_c = (2, −1, 0) (−0.5 rounds away from zero); r = (1, 2, 0)
        assert_eq!(r, [1, 2, 0]);
        assert_eq!(cc, [7, 2, 0]);
        assert_eq!(cs, [5, 3, 0]);
        let occ: Vec<bool> = (0..64).map(|i| i == row([1, 1, 1], 4)).collect();
        let sh = shift_grid(&occ, 4, [1, 0, -1]);
        assert!(sh[row([2, 1, 0], 4)] && sh.iter().filter(|&&b| b).count() == 1);
    }
}
