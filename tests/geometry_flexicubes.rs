//! Stage 2's mesh extraction (FlexiCubes, issue 17): the derived case tables have the properties
//! the dual construction needs; the mesh from the upstream decoder's stored features
//! (`../shared/fixtures/upstream/stage2/tiny_mesh_extract`) matches upstream's vertices, colours
//! and corner grid within 1e-5 absolute and its faces index by index, up to one near-tie quad
//! (fixture README §9); an analytic sphere gives a closed mesh on the sphere.

mod common;
mod gpu_support;

use contactgen::geometry::flexicubes::{
    feature_channels, sparse_features_to_mesh, CaseTables, EDGES,
};
use contactgen::weights::safetensors::SafeTensors;

#[test]
fn every_crossing_edge_is_in_one_group_and_groups_are_closed_loops() {
    let t = CaseTables::get();
    assert!(t.groups[0].is_empty() && t.groups[255].is_empty());
    let mut checked = 0;
    for c in 0..256usize {
        let occ = |k: usize| (c >> k) & 1 == 1;
        let crossing: Vec<u8> = (0..12u8)
            .filter(|&e| occ(EDGES[e as usize][0]) != occ(EDGES[e as usize][1]))
            .collect();
        let mut all: Vec<u8> = t.groups[c].iter().flatten().copied().collect();
        all.sort_unstable();
        assert_eq!(
            all, crossing,
            "case {c}: groups cover the crossing edges once"
        );
        assert!(t.groups[c].len() <= 4, "case {c}: at most 4 dual vertices");
        for g in &t.groups[c] {
            assert!(g.len() >= 3 && g.len() <= 7, "case {c}: group {g:?}");
        }
        // the complement crosses the same edges
        let mut comp: Vec<u8> = t.groups[255 - c].iter().flatten().copied().collect();
        comp.sort_unstable();
        assert_eq!(comp, crossing, "case {c}: complement");
        if let Some(d) = t.check[c] {
            assert_eq!(
                d.iter().map(|v| v.abs()).sum::<i32>(),
                1,
                "case {c}: a face direction"
            );
            assert!(t.groups[c].len() < t.groups[255 - c].len());
            checked += 1;
        }
    }
    // the C16/C19 cases: 5 or 6 occupied corners with exactly one ambiguous face
    assert_eq!(checked, 36);
    // a single occupied corner gives one triangle around it, two diagonal ones on a face two
    assert_eq!(t.groups[1], vec![vec![0, 3, 8]]);
    assert_eq!(t.groups[0b0110].len(), 2);
    assert_eq!(t.groups[255 - 0b0110].len(), 1);
}

#[test]
fn mesh_from_the_upstream_decoder_features_matches_upstream() {
    let dir = common::fixture("stage2");
    let inp = SafeTensors::open(&dir.join("tiny_mesh_extract.in.safetensors")).unwrap();
    let exp = SafeTensors::open(&dir.join("tiny_mesh_extract.expected.safetensors")).unwrap();
    let ints = |st: &SafeTensors, k: &str| -> Vec<i32> {
        st.to_f64(k).unwrap().iter().map(|&v| v as i32).collect()
    };
    let flat = ints(&inp, "coords");
    let coords: Vec<[i32; 3]> = flat.chunks(4).map(|c| [c[1], c[2], c[3]]).collect();
    let feats = inp.tensor("feats").unwrap().to_f32();
    assert_eq!(feats.len(), coords.len() * feature_channels(true));
    let m = sparse_features_to_mesh(&coords, &feats, 64, true).unwrap();

    let v_pos: Vec<i32> = m.v_pos.iter().flatten().copied().collect();
    assert_eq!(v_pos, ints(&exp, "info.mesh.v_pos"), "corner vertices");
    let max_abs = |a: &[f32], b: &[f32]| {
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max)
    };
    let e = max_abs(
        &m.v_attrs,
        &exp.tensor("info.mesh.v_attrs").unwrap().to_f32(),
    );
    assert!(e <= 1e-5, "corner attributes: max abs error {e:.2e}");

    let want_v = exp.tensor("mesh.vertices").unwrap().to_f32();
    let got_v: Vec<f32> = m.vertices.iter().flatten().copied().collect();
    let e = max_abs(&got_v, &want_v);
    eprintln!(
        "{} vertices, {} faces; vertex max abs error {e:.2e}",
        m.vertices.len(),
        m.faces.len()
    );
    assert!(e <= 1e-5, "vertices: max abs error {e:.2e}");
    let e = max_abs(
        &m.vertex_attrs,
        &exp.tensor("mesh.vertex_attrs").unwrap().to_f32(),
    );
    assert!(e <= 1e-5, "vertex colours: max abs error {e:.2e}");

    let want_f = ints(&exp, "mesh.faces");
    assert_eq!(m.faces.len() * 3, want_f.len(), "face count");
    let differing = m
        .faces
        .iter()
        .zip(want_f.chunks(3))
        .filter(|(a, b)| a.iter().zip(b.iter()).any(|(x, y)| *x as i32 != *y))
        .count();
    eprintln!("{differing} triangles differ from upstream's");
    assert!(
        differing <= 2,
        "{differing} triangles differ (one near-tie quad allowed)"
    );
}

/// An analytic ball written as decoder features at 32³: one closed mesh whose vertices lie
/// on the sphere within a fraction of a cell.
#[test]
fn a_sphere_gives_one_closed_mesh_on_the_sphere() {
    let res = 32usize;
    let radius = 0.3f32;
    let nf = feature_channels(false);
    let (mut coords, mut feats) = (Vec::new(), Vec::new());
    for x in 0..res as i32 {
        for y in 0..res as i32 {
            for z in 0..res as i32 {
                let corner_sdf = |k: usize| {
                    let p = [
                        x + (k & 1) as i32,
                        y + ((k >> 1) & 1) as i32,
                        z + (k >> 2) as i32,
                    ];
                    let q: Vec<f32> = p.iter().map(|&v| v as f32 / res as f32 - 0.5).collect();
                    (q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).sqrt() - radius
                };
                // the solid ball and a band of two cells outside it (vertices no voxel touches
                // count as outside, so a band alone would add an inner shell, as upstream's does)
                if (0..8).all(|k| corner_sdf(k) > 2.0 / res as f32) {
                    continue;
                }
                coords.push([x, y, z]);
                let mut f = vec![0f32; nf];
                for (k, v) in f.iter_mut().take(8).enumerate() {
                    // undo the extractor's −1/res bias
                    *v = corner_sdf(k) + 1.0 / res as f32;
                }
                feats.extend(f);
            }
        }
    }
    let m = sparse_features_to_mesh(&coords, &feats, res, false).unwrap();
    let mesh = m.to_mesh();
    mesh.validate("sphere").unwrap();
    assert_eq!(mesh.components(), 1);
    assert!(mesh.is_closed(), "the sphere's mesh is watertight");
    let worst = m
        .vertices
        .iter()
        .map(|v| ((v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt() - radius).abs())
        .fold(0f32, f32::max);
    assert!(worst < 0.25 / res as f32, "off the sphere by {worst}");
    // outward winding: positive enclosed volume close to the sphere's
    let vol = mesh.signed_volume();
    let want = 4.0 / 3.0 * std::f64::consts::PI * (radius as f64).powi(3);
    assert!(
        (vol - want).abs() < 0.03 * want,
        "volume {vol} against {want}"
    );
}

#[test]
fn bad_extraction_input_is_refused() {
    let nf = feature_channels(true);
    let err = sparse_features_to_mesh(&[[0, 0, 0]], &vec![0.0; nf - 1], 8, true).unwrap_err();
    assert!(err.to_string().contains("101"), "{err}");
    let err = sparse_features_to_mesh(&[[8, 0, 0]], &vec![0.0; nf], 8, true).unwrap_err();
    assert!(err.to_string().contains("outside"), "{err}");
}

/// Decoder → mesh end to end on the CPU reference: our decoder's output extracts to upstream's
/// mesh (the occupancy is identical while the sdf error stays below 4.2e-4, README §9).
#[test]
fn decoder_output_extracts_to_the_upstream_mesh() {
    use contactgen::models::slat_mesh_decoder::SLatMeshDecoder;
    use contactgen::ops::sparse::SparseCoords;
    use contactgen::ops::CpuBackend;
    let dir = common::fixture("stage2");
    let m = SLatMeshDecoder::open(&CpuBackend, &dir.join("tiny_mesh_dec")).unwrap();
    let inp = SafeTensors::open(&dir.join("tiny_mesh_dec.in.safetensors")).unwrap();
    let exp = SafeTensors::open(&dir.join("tiny_mesh_extract.expected.safetensors")).unwrap();
    let ints = |st: &SafeTensors, k: &str| -> Vec<i32> {
        st.to_f64(k).unwrap().iter().map(|&v| v as i32).collect()
    };
    let coords = SparseCoords::from_flat(&ints(&inp, "coords"), "coords").unwrap();
    let out = m
        .forward(&CpuBackend, &coords, &inp.tensor("x").unwrap().to_f32())
        .unwrap();
    let mesh = m.extract(&out).unwrap();
    let want_f = ints(&exp, "mesh.faces");
    assert_eq!(mesh.faces.len() * 3, want_f.len(), "face count");
    let want_v = exp.tensor("mesh.vertices").unwrap().to_f32();
    assert_eq!(mesh.vertices.len() * 3, want_v.len(), "vertex count");
    let e = mesh
        .vertices
        .iter()
        .flatten()
        .zip(&want_v)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(e <= 1e-4, "vertices: max abs error {e:.2e}");
    let differing = mesh
        .faces
        .iter()
        .zip(want_f.chunks(3))
        .filter(|(a, b)| a.iter().zip(b.iter()).any(|(x, y)| *x as i32 != *y))
        .count();
    assert!(
        differing <= 32,
        "{differing} triangles differ (≤ 16 diagonal flips)"
    );
}

/// Decoder → mesh end to end with the decoder on the GPU (lavapipe): at GPU accuracy the
/// occupancy stays that of upstream here, so vertex and face counts match and the vertices lie
/// within 1e-4 of upstream's (fixture README §9 expects counts within a few and Chamfer ≤ 1e-4).
#[test]
fn decoder_on_the_gpu_extracts_to_the_upstream_mesh() {
    use contactgen::models::slat_mesh_decoder::SLatMeshDecoder;
    use contactgen::ops::sparse::SparseCoords;
    let be = gpu_support::gpu();
    let dir = common::fixture("stage2");
    let m = SLatMeshDecoder::open(&*be, &dir.join("tiny_mesh_dec")).unwrap();
    let inp = SafeTensors::open(&dir.join("tiny_mesh_dec.in.safetensors")).unwrap();
    let exp = SafeTensors::open(&dir.join("tiny_mesh_extract.expected.safetensors")).unwrap();
    let ints = |st: &SafeTensors, k: &str| -> Vec<i32> {
        st.to_f64(k).unwrap().iter().map(|&v| v as i32).collect()
    };
    let coords = SparseCoords::from_flat(&ints(&inp, "coords"), "coords").unwrap();
    let out = m
        .forward(&*be, &coords, &inp.tensor("x").unwrap().to_f32())
        .unwrap();
    let mesh = m.extract(&out).unwrap();
    let want_v = exp.tensor("mesh.vertices").unwrap().to_f32();
    assert_eq!(mesh.vertices.len() * 3, want_v.len(), "vertex count");
    assert_eq!(
        mesh.faces.len() * 3,
        ints(&exp, "mesh.faces").len(),
        "face count"
    );
    let e = mesh
        .vertices
        .iter()
        .flatten()
        .zip(&want_v)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    eprintln!("GPU decoder → mesh: vertex max abs error {e:.2e}");
    assert!(e <= 1e-4, "vertices: max abs error {e:.2e}");
}
