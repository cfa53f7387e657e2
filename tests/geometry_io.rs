//! Mesh readers and writers: round trips, the shared PLYs, and one test per malformed input.

mod common;
mod geometry_shapes;

use contactgen::geometry::io_ply::write_ply;
use contactgen::geometry::{read_mesh, write_mesh, Mesh};
use geometry_shapes::{box_mesh, icosphere};
use std::path::PathBuf;

fn scratch(name: &str) -> PathBuf {
    common::scratch_dir(&format!("geometry_io_{name}"))
}

/// Writes `bytes` as `name` in a scratch dir, reads it as a mesh, and checks the error names the
/// file and contains every `needle`.
fn expect_err(name: &str, bytes: &[u8], needles: &[&str]) {
    let dir = scratch(&name.replace('.', "_"));
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    let e = match read_mesh(&p) {
        Ok(m) => panic!("{name}: read succeeded with {} faces", m.faces.len()),
        Err(e) => e.to_string(),
    };
    assert!(
        e.contains(name),
        "{name}: error does not name the file: {e}"
    );
    for n in needles {
        assert!(e.contains(n), "{name}: error lacks {n:?}: {e}");
    }
}

fn roundtrip(ext: &str, m: &Mesh) -> Mesh {
    let p = scratch(&format!("rt_{ext}")).join(format!("m.{ext}"));
    write_mesh(&p, m).unwrap();
    read_mesh(&p).unwrap()
}

#[test]
fn round_trips_keep_counts_and_positions() {
    let m = icosphere(0.3, [0.1, 0.0, -0.05], 3);
    for ext in ["ply", "obj", "glb", "gltf"] {
        let r = roundtrip(ext, &m);
        assert_eq!(r.vertices.len(), m.vertices.len(), "{ext}");
        assert_eq!(r.faces, m.faces, "{ext}");
        for (a, b) in r.vertices.iter().zip(&m.vertices) {
            for k in 0..3 {
                assert!((a[k] - b[k]).abs() <= 1e-7, "{ext}: {a:?} vs {b:?}");
            }
        }
    }
    let p = scratch("rt_ascii").join("a.ply");
    write_ply(&p, &m, true).unwrap();
    let r = read_mesh(&p).unwrap();
    assert_eq!((r.vertices, r.faces), (m.vertices.clone(), m.faces.clone()));
    assert!(write_mesh(scratch("rt_bad").join("m.stl"), &m).is_err());
}

#[test]
fn reads_every_shared_mesh_with_the_manifest_counts() {
    let dir = common::shared_dir().join("data/meshes");
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("manifest.json")).unwrap()).unwrap();
    for e in manifest.as_array().unwrap() {
        for key in ["unit_ply", "metric_ply"] {
            let m = read_mesh(dir.join(e[key].as_str().unwrap())).unwrap();
            assert_eq!(
                m.vertices.len() as u64,
                e["vertices"].as_u64().unwrap(),
                "{}",
                e["id"]
            );
            assert_eq!(
                m.faces.len() as u64,
                e["faces"].as_u64().unwrap(),
                "{}",
                e["id"]
            );
            if e["watertight_final"].as_bool().unwrap() {
                assert!(m.signed_volume() > 0.0, "{} is inward", e["id"]);
            }
        }
    }
}

fn ply_header(format: &str, body_props: &str, nv: usize, nf: usize) -> String {
    format!(
        "ply\nformat {format} 1.0\nelement vertex {nv}\n{body_props}element face {nf}\nproperty list uchar int vertex_indices\nend_header\n"
    )
}

#[test]
fn ply_skips_extra_properties_and_fan_triangulates() {
    // doubles for x/y/z, extra props, a quad and a pentagon, an extra element
    let mut s = String::from(
        "ply\nformat ascii 1.0\ncomment hi\nelement vertex 5\nproperty double x\nproperty float nx\nproperty double y\nproperty double z\nproperty list uchar float junk\nelement face 2\nproperty uchar flags\nproperty list uchar int vertex_indices\nelement edge 1\nproperty int a\nproperty int b\nend_header\n",
    );
    for i in 0..5 {
        s.push_str(&format!("{i} 9 {} 0 2 1.5 2.5\n", i * i));
    }
    s.push_str("7 4 0 1 2 3\n0 5 0 1 2 3 4\n0 1\n");
    let p = scratch("ply_extra").join("x.ply");
    std::fs::write(&p, &s).unwrap();
    let m = read_mesh(&p).unwrap();
    assert_eq!(m.vertices.len(), 5);
    assert_eq!(m.vertices[3], [3.0, 9.0, 0.0]);
    assert_eq!(
        m.faces,
        vec![[0, 1, 2], [0, 2, 3], [0, 1, 2], [0, 2, 3], [0, 3, 4]]
    );

    // the same in big-endian binary, with a double texture coordinate skipped
    let mut b = ply_header(
        "binary_big_endian",
        "property float x\nproperty float y\nproperty float z\nproperty double s\n",
        4,
        1,
    )
    .into_bytes();
    for i in 0..4 {
        for c in [i as f32, 1.0, 2.0] {
            b.extend_from_slice(&c.to_be_bytes());
        }
        b.extend_from_slice(&0.5f64.to_be_bytes());
    }
    b.push(4);
    for i in [0i32, 1, 2, 3] {
        b.extend_from_slice(&i.to_be_bytes());
    }
    let p = scratch("ply_be").join("be.ply");
    std::fs::write(&p, &b).unwrap();
    let m = read_mesh(&p).unwrap();
    assert_eq!(m.vertices[2], [2.0, 1.0, 2.0]);
    assert_eq!(m.faces, vec![[0, 1, 2], [0, 2, 3]]);
}

#[test]
fn ply_malformed_inputs_give_clear_errors() {
    let xyz = "property float x\nproperty float y\nproperty float z\n";
    let ascii =
        |body: &str, nv: usize, nf: usize| format!("{}{body}", ply_header("ascii", xyz, nv, nf));
    expect_err(
        "magic.ply",
        b"plx\nformat ascii 1.0\n",
        &["does not start with \"ply\""],
    );
    expect_err(
        "noend.ply",
        b"ply\nformat ascii 1.0\nelement vertex 0\n",
        &["header line 4", "end_header"],
    );
    expect_err(
        "fmt.ply",
        b"ply\nformat binary_middle_endian 1.0\nend_header\n",
        &["header line 2", "unknown format"],
    );
    expect_err(
        "nofmt.ply",
        b"ply\nelement vertex 0\nend_header\n",
        &["no format line"],
    );
    expect_err(
        "count.ply",
        b"ply\nformat ascii 1.0\nelement vertex -3\nend_header\n",
        &["header line 3", "count"],
    );
    expect_err(
        "orphan.ply",
        b"ply\nformat ascii 1.0\nproperty float x\nend_header\n",
        &["header line 3", "before any element"],
    );
    expect_err(
        "ptype.ply",
        b"ply\nformat ascii 1.0\nelement vertex 1\nproperty quad x\nend_header\n",
        &["header line 4", "unknown property type"],
    );
    expect_err(
        "list.ply",
        b"ply\nformat ascii 1.0\nelement face 1\nproperty list uchar vertex_indices\nend_header\n",
        &["header line 4", "list property"],
    );
    expect_err("listcount.ply", b"ply\nformat ascii 1.0\nelement face 1\nproperty list float int vertex_indices\nend_header\n", &["header line 4", "integer type"]);
    expect_err(
        "kw.ply",
        b"ply\nformat ascii 1.0\nbanana\nend_header\n",
        &["header line 3", "unknown header keyword"],
    );
    expect_err("noxyz.ply", b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n", &["x, y, z"]);
    expect_err("novi.ply", b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int idx\nend_header\n3 0 0 0\n", &["vertex_indices"]);
    expect_err(
        "novert.ply",
        b"ply\nformat ascii 1.0\nend_header\n",
        &["no \"vertex\" element"],
    );
    expect_err("twovert.ply", b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nend_header\n", &["two \"vertex\""]);
    expect_err(
        "shortascii.ply",
        ascii("0 0 0\n1 1\n", 3, 0).as_bytes(),
        &["line 11", "file ends", "vertex 1"],
    );
    expect_err(
        "nan.ply",
        ascii("0 0 0\n1 x 1\n", 2, 0).as_bytes(),
        &["line 11", "\"x\" is not a number", "vertex 1 property y"],
    );
    expect_err(
        "inf.ply",
        ascii("0 0 inf\n", 1, 0).as_bytes(),
        &["line 10", "vertex 0", "non-finite"],
    );
    expect_err(
        "fidx.ply",
        ascii("0 0 0\n1 0 0\n0 1 0\n3 0 1 1.5\n", 3, 1).as_bytes(),
        &["line 13", "not an integer"],
    );
    expect_err(
        "range.ply",
        ascii("0 0 0\n1 0 0\n0 1 0\n3 0 1 3\n", 3, 1).as_bytes(),
        &["face 0", "vertex 3", "3 vertices"],
    );
    expect_err(
        "neg.ply",
        ascii("0 0 0\n1 0 0\n0 1 0\n3 0 -1 2\n", 3, 1).as_bytes(),
        &["face 0", "vertex -1"],
    );
    expect_err(
        "two.ply",
        ascii("0 0 0\n1 0 0\n2 0 1\n", 2, 1).as_bytes(),
        &["line 12", "face 0 has 2 vertex indices"],
    );
    expect_err(
        "uchar.ply",
        ascii("0 0 0\n300 0 0 0\n", 1, 1).as_bytes(),
        &["line 11", "out of range"],
    );
    expect_err(
        "trailing.ply",
        ascii("0 0 0\n5\n", 1, 0).as_bytes(),
        &["line 11", "unexpected data"],
    );
    // binary: truncated vertex and face data name the byte offset
    let mut b = ply_header("binary_little_endian", xyz, 2, 1).into_bytes();
    let hl = b.len();
    b.extend_from_slice(&[0u8; 12]);
    b.extend_from_slice(&[0u8; 6]);
    expect_err(
        "shortbin.ply",
        &b,
        &[&format!("byte offset {}", hl + 16), "vertex 1 property y"],
    );
    let mut b = ply_header("binary_little_endian", xyz, 1, 1).into_bytes();
    b.extend_from_slice(&[0u8; 12]);
    b.push(3);
    b.extend_from_slice(&0i32.to_le_bytes());
    let off = b.len();
    expect_err(
        "shortface.ply",
        &b,
        &[&format!("byte offset {off}"), "face 0 vertex_indices[1]"],
    );
    expect_err(
        "utf.ply",
        b"ply\nformat ascii 1.0\n\xff\xfe\nend_header\n",
        &["header line 3", "ASCII"],
    );
}

#[test]
fn obj_reads_polygons_slashes_and_negative_indices() {
    let s = "# c\nmtllib x.mtl\no thing\nv 0 0 0\nv 1 0 0 1.0\nv 1 1 0 0.5 0.5 0.5\nv 0 1 0\nvt 0 0\nvn 0 0 1\ng g\ns off\nusemtl m\nf 1/1/1 2/1/1 3//1 4\nf -4 -3 -2\nl 1 2\n";
    let p = scratch("obj_ok").join("m.obj");
    std::fs::write(&p, s).unwrap();
    let m = read_mesh(&p).unwrap();
    assert_eq!(m.vertices.len(), 4);
    assert_eq!(m.faces, vec![[0, 1, 2], [0, 2, 3], [0, 1, 2]]);
}

#[test]
fn obj_malformed_inputs_give_clear_errors() {
    expect_err(
        "coord.obj",
        b"v 0 0 0\nv 1 a 0\n",
        &["line 2", "\"a\" is not a number"],
    );
    expect_err("few.obj", b"\n\nv 0 0\n", &["line 3", "3 coordinates"]);
    expect_err("vinf.obj", b"v 0 0 NaN\n", &["line 1", "non-finite"]);
    expect_err("vextra.obj", b"v 0 0 0 w\n", &["line 1", "\"w\""]);
    expect_err(
        "zero.obj",
        b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n",
        &["line 4", "index 0"],
    );
    expect_err(
        "range.obj",
        b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n",
        &["line 4", "index 4", "3 defined"],
    );
    expect_err(
        "negrange.obj",
        b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf -1 -2 -4\n",
        &["line 4", "index -4"],
    );
    expect_err(
        "forward.obj",
        b"v 0 0 0\nv 1 0 0\nf 1 2 3\nv 0 1 0\n",
        &["line 3", "index 3"],
    );
    expect_err(
        "fewf.obj",
        b"v 0 0 0\nv 1 0 0\nf 1 2\n",
        &["line 3", "2 vertices"],
    );
    expect_err(
        "token.obj",
        b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 x/2 3\n",
        &["line 4", "\"x/2\""],
    );
    expect_err("utf.obj", b"v 0 0 0\nv \xff 0 0\n", &["line 2", "UTF-8"]);
}

/// A minimal GLB with the given JSON and BIN chunk.
fn glb(json: &str, bin: &[u8]) -> Vec<u8> {
    let mut js = json.as_bytes().to_vec();
    while !js.len().is_multiple_of(4) {
        js.push(b' ');
    }
    let mut bin = bin.to_vec();
    while !bin.len().is_multiple_of(4) {
        bin.push(0);
    }
    let total = 12 + 8 + js.len() + if bin.is_empty() { 0 } else { 8 + bin.len() };
    let mut out = Vec::new();
    out.extend_from_slice(b"glTF");
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&(total as u32).to_le_bytes());
    out.extend_from_slice(&(js.len() as u32).to_le_bytes());
    out.extend_from_slice(b"JSON");
    out.extend_from_slice(&js);
    if !bin.is_empty() {
        out.extend_from_slice(&(bin.len() as u32).to_le_bytes());
        out.extend_from_slice(b"BIN\0");
        out.extend_from_slice(&bin);
    }
    out
}

fn tri_bin() -> Vec<u8> {
    let mut b = Vec::new();
    for v in [[0f32, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]] {
        for c in v {
            b.extend_from_slice(&c.to_le_bytes());
        }
    }
    for i in [0u16, 1, 2] {
        b.extend_from_slice(&i.to_le_bytes());
    }
    b
}

/// JSON of a one-triangle glTF; `extra` is spliced into the top level, `acc`/`views`/`prim`
/// replace those parts.
fn tri_json(acc: &str, views: &str, prim: &str, nodes: &str) -> String {
    format!(
        r#"{{"asset":{{"version":"2.0"}},"buffers":[{{"byteLength":42}}],"bufferViews":{views},"accessors":{acc},"meshes":[{{"primitives":[{prim}]}}]{nodes}}}"#
    )
}

const ACC: &str = r#"[{"bufferView":0,"componentType":5126,"count":3,"type":"VEC3"},{"bufferView":1,"componentType":5123,"count":3,"type":"SCALAR"}]"#;
const VIEWS: &str =
    r#"[{"buffer":0,"byteOffset":0,"byteLength":36},{"buffer":0,"byteOffset":36,"byteLength":6}]"#;
const PRIM: &str = r#"{"attributes":{"POSITION":0},"indices":1}"#;

#[test]
fn gltf_reads_node_transforms_u16_indices_and_external_buffers() {
    let nodes = r#","scene":0,"scenes":[{"nodes":[0]}],"nodes":[{"children":[1],"translation":[1,0,0]},{"mesh":0,"scale":[2,2,2]}]"#;
    let p = scratch("glb_nodes").join("n.glb");
    std::fs::write(&p, glb(&tri_json(ACC, VIEWS, PRIM, nodes), &tri_bin())).unwrap();
    let m = read_mesh(&p).unwrap();
    assert_eq!(
        m.vertices,
        vec![[1.0, 0.0, 0.0], [3.0, 0.0, 0.0], [1.0, 2.0, 0.0]]
    );
    assert_eq!(m.faces, vec![[0, 1, 2]]);
    // .gltf with the buffer in a .bin beside it; no scenes: meshes as they are
    let dir = scratch("gltf_ext");
    std::fs::write(dir.join("t.bin"), tri_bin()).unwrap();
    let js = tri_json(ACC, VIEWS, PRIM, "")
        .replace(r#"{"byteLength":42}"#, r#"{"byteLength":42,"uri":"t.bin"}"#);
    std::fs::write(dir.join("t.gltf"), js).unwrap();
    let m = read_mesh(dir.join("t.gltf")).unwrap();
    assert_eq!(m.vertices.len(), 3);
    assert_eq!(m.faces, vec![[0, 1, 2]]);
}

#[test]
fn glb_and_gltf_malformed_inputs_give_clear_errors() {
    let ok_json = tri_json(ACC, VIEWS, PRIM, "");
    let bin = tri_bin();
    expect_err("magic.glb", b"glTx\x02\0\0\0", &["byte offset 0", "magic"]);
    expect_err(
        "short.glb",
        b"glTF\x02\0\0\0",
        &["byte offset 8", "12-byte GLB header"],
    );
    let mut v1 = glb(&ok_json, &bin);
    v1[4] = 1;
    expect_err("version.glb", &v1, &["byte offset 4", "version 1"]);
    let mut long = glb(&ok_json, &bin);
    long[8] = 0xff;
    long[9] = 0xff;
    expect_err("length.glb", &long, &["byte offset 8", "header says"]);
    let mut chunk = glb(&ok_json, &bin);
    let n = chunk.len();
    chunk.truncate(n - 4);
    let total = (chunk.len() as u32).to_le_bytes();
    chunk[8..12].copy_from_slice(&total);
    let json_len = u32::from_le_bytes([chunk[12], chunk[13], chunk[14], chunk[15]]) as usize;
    expect_err(
        "chunk.glb",
        &chunk,
        &[
            &format!("byte offset {}", 20 + json_len),
            "runs past the end",
        ],
    );
    let mut first = glb(&ok_json, &bin);
    first[16..20].copy_from_slice(b"BIN\0");
    expect_err(
        "first.glb",
        &first,
        &["byte offset 12", "first chunk must be JSON"],
    );
    expect_err(
        "json.glb",
        &glb("{\"asset\": [", &bin),
        &["JSON chunk", "byte offset 20", "line 1"],
    );
    expect_err(
        "asset.glb",
        &glb(r#"{"meshes":[]}"#, &[]),
        &["asset.version"],
    );
    expect_err(
        "v1.glb",
        &glb(r#"{"asset":{"version":"1.0"}}"#, &[]),
        &["\"1.0\""],
    );
    expect_err(
        "nobin.glb",
        &glb(&ok_json, &[]),
        &["buffers[0]", "BIN chunk"],
    );
    expect_err(
        "buflen.glb",
        &glb(&ok_json.replace("42", "400"), &bin),
        &["buffers[0]", "byteLength is 400"],
    );
    expect_err(
        "acc.glb",
        &glb(
            &tri_json(ACC, VIEWS, r#"{"attributes":{"POSITION":5}}"#, ""),
            &bin,
        ),
        &["accessors[5] does not exist"],
    );
    expect_err(
        "view.glb",
        &glb(
            &tri_json(
                &ACC.replace(r#""bufferView":1"#, r#""bufferView":9"#),
                VIEWS,
                PRIM,
                "",
            ),
            &bin,
        ),
        &["accessors[1]", "bufferView 9 does not exist"],
    );
    expect_err(
        "viewlen.glb",
        &glb(
            &tri_json(
                ACC,
                &VIEWS.replace(r#""byteLength":6"#, r#""byteLength":60"#),
                PRIM,
                "",
            ),
            &bin,
        ),
        &["bufferViews[1]", "past the end of buffer 0"],
    );
    expect_err(
        "count.glb",
        &glb(
            &tri_json(
                &ACC.replace(r#""count":3,"type":"VEC3""#, r#""count":4,"type":"VEC3""#),
                VIEWS,
                PRIM,
                "",
            ),
            &bin,
        ),
        &["accessors[0]", "4 elements", "bufferView 0"],
    );
    expect_err(
        "postype.glb",
        &glb(
            &tri_json(&ACC.replace("\"VEC3\"", "\"VEC2\""), VIEWS, PRIM, ""),
            &bin,
        ),
        &["accessors[0]", "POSITION must be VEC3"],
    );
    expect_err(
        "idxtype.glb",
        &glb(
            &tri_json(&ACC.replace("5123", "5126"), VIEWS, PRIM, ""),
            &bin,
        ),
        &["accessors[1]", "indices must be"],
    );
    let mut bad_idx = bin.clone();
    bad_idx[40] = 7;
    expect_err(
        "idx.glb",
        &glb(&ok_json, &bad_idx),
        &["meshes[0].primitives[0]", "index 7", "3 positions"],
    );
    expect_err(
        "sparse.glb",
        &glb(
            &tri_json(
                &ACC.replace(
                    r#""count":3,"type":"VEC3""#,
                    r#""count":3,"type":"VEC3","sparse":{}"#,
                ),
                VIEWS,
                PRIM,
                "",
            ),
            &bin,
        ),
        &["accessors[0]", "sparse"],
    );
    expect_err(
        "mode.glb",
        &glb(
            &tri_json(
                ACC,
                VIEWS,
                r#"{"attributes":{"POSITION":0},"indices":1,"mode":9}"#,
                "",
            ),
            &bin,
        ),
        &["unknown mode 9"],
    );
    expect_err(
        "list.glb",
        &glb(
            &tri_json(ACC, VIEWS, r#"{"attributes":{"POSITION":0}}"#, "")
                .replace(r#""count":3,"type":"VEC3""#, r#""count":2,"type":"VEC3""#),
            &bin,
        ),
        &["triangle list of 2 indices"],
    );
    expect_err(
        "nopos.glb",
        &glb(&tri_json(ACC, VIEWS, r#"{"attributes":{}}"#, ""), &bin),
        &["no POSITION"],
    );
    expect_err(
        "cycle.glb",
        &glb(
            &tri_json(
                ACC,
                VIEWS,
                PRIM,
                r#","scenes":[{"nodes":[0]}],"nodes":[{"children":[1]},{"children":[0]}]"#,
            ),
            &bin,
        ),
        &["cycle"],
    );
    expect_err(
        "node.glb",
        &glb(
            &tri_json(ACC, VIEWS, PRIM, r#","scenes":[{"nodes":[3]}],"nodes":[]"#),
            &bin,
        ),
        &["nodes[3] does not exist"],
    );
    expect_err(
        "matrix.glb",
        &glb(
            &tri_json(
                ACC,
                VIEWS,
                PRIM,
                r#","scenes":[{"nodes":[0]}],"nodes":[{"mesh":0,"matrix":[1,2]}]"#,
            ),
            &bin,
        ),
        &["nodes[0]", "16 numbers"],
    );
    expect_err(
        "uri.gltf",
        tri_json(ACC, VIEWS, PRIM, "")
            .replace(
                r#"{"byteLength":42}"#,
                r#"{"byteLength":42,"uri":"data:application/octet-stream;base64,AA!A"}"#,
            )
            .as_bytes(),
        &["buffers[0]", "base64"],
    );
    expect_err(
        "missing.gltf",
        tri_json(ACC, VIEWS, PRIM, "")
            .replace(
                r#"{"byteLength":42}"#,
                r#"{"byteLength":42,"uri":"nothere.bin"}"#,
            )
            .as_bytes(),
        &["buffers[0]", "nothere.bin"],
    );
    expect_err(
        "hugeacc.glb",
        &glb(
            &tri_json(
                &ACC.replace(
                    r#""count":3,"type":"VEC3""#,
                    r#""count":4611686018427387904,"type":"VEC3""#,
                ),
                VIEWS,
                PRIM,
                "",
            ),
            &bin,
        ),
        &["accessors[0]", "run past the end"],
    );
    expect_err(
        "hugezero.glb",
        &glb(
            &tri_json(
                &ACC.replace(
                    r#""bufferView":0,"componentType":5126,"count":3"#,
                    r#""componentType":5126,"count":4611686018427387904"#,
                ),
                VIEWS,
                PRIM,
                "",
            ),
            &bin,
        ),
        &["accessors[0]", "implausibly large"],
    );
    expect_err("text.gltf", b"not json", &["JSON", "line 1"]);
}

#[test]
fn unknown_extension_and_missing_file_name_the_file() {
    expect_err("m.stl", b"solid", &["unknown mesh extension"]);
    let e = read_mesh("/nonexistent/dir/x.ply").unwrap_err().to_string();
    assert!(e.contains("/nonexistent/dir/x.ply"), "{e}");
    let _ = box_mesh([0.0; 3], [1.0; 3]);
}
