//! Wavefront OBJ meshes: `v x y z [w | r g b]` and `f` statements (`i`, `i/t`, `i//n`, `i/t/n`,
//! negative = relative indices), polygons fan-triangulated; `vt`, `vn`, `o`, `g`, `s`, `usemtl`,
//! `mtllib`, `l`, `p` and other statements are skipped. Errors name the file and line.

use super::mesh::{read_bytes, write_bytes, Mesh};
use crate::{Error, Result};
use std::path::Path;

/// Reads an OBJ mesh.
pub fn read_obj(path: impl AsRef<Path>) -> Result<Mesh> {
    let path = path.as_ref();
    let bytes = read_bytes(path)?;
    parse_obj(&bytes).map_err(|m| Error::format(path, m))
}

/// Parses OBJ text; the error message names the line.
pub fn parse_obj(bytes: &[u8]) -> std::result::Result<Mesh, String> {
    let text = std::str::from_utf8(bytes).map_err(|e| {
        let line = 1 + bytes[..e.valid_up_to()]
            .iter()
            .filter(|&&b| b == b'\n')
            .count();
        format!("line {line}: not UTF-8 text")
    })?;
    let mut mesh = Mesh::default();
    // faces are resolved as they come (OBJ indices refer to the vertices defined so far)
    for (ln, raw) in text.lines().enumerate() {
        let ln = ln + 1;
        let line = raw.split('#').next().unwrap_or("").trim();
        let mut toks = line.split_whitespace();
        let Some(kw) = toks.next() else { continue };
        match kw {
            "v" => {
                let rest: Vec<&str> = toks.collect();
                if rest.len() < 3 {
                    return Err(format!(
                        "line {ln}: vertex needs 3 coordinates, found {}",
                        rest.len()
                    ));
                }
                let mut v = [0f32; 3];
                for (slot, tok) in v.iter_mut().zip(&rest) {
                    let x: f32 = tok.parse().map_err(|_| {
                        format!("line {ln}: vertex coordinate {tok:?} is not a number")
                    })?;
                    if !x.is_finite() {
                        return Err(format!("line {ln}: non-finite vertex coordinate {tok:?}"));
                    }
                    *slot = x;
                }
                for tok in &rest[3..] {
                    tok.parse::<f32>().map_err(|_| {
                        format!("line {ln}: vertex component {tok:?} is not a number")
                    })?;
                }
                mesh.vertices.push(v);
            }
            "f" => {
                let nv = mesh.vertices.len() as i64;
                let mut idx = Vec::new();
                for tok in toks {
                    let first = tok.split('/').next().unwrap_or("");
                    let i: i64 = first.parse().map_err(|_| {
                        format!(
                            "line {ln}: face vertex {tok:?} does not start with an integer index"
                        )
                    })?;
                    let r = if i > 0 {
                        i - 1
                    } else if i < 0 {
                        nv + i
                    } else {
                        return Err(format!("line {ln}: face index 0 (OBJ indices start at 1)"));
                    };
                    if r < 0 || r >= nv {
                        return Err(format!(
                            "line {ln}: face index {i} refers to a vertex that does not exist ({nv} defined so far)"
                        ));
                    }
                    idx.push(r as u32);
                }
                if idx.len() < 3 {
                    return Err(format!(
                        "line {ln}: face has {} vertices (at least 3 needed)",
                        idx.len()
                    ));
                }
                for k in 1..idx.len() - 1 {
                    mesh.faces.push([idx[0], idx[k], idx[k + 1]]);
                }
            }
            _ => {}
        }
    }
    Ok(mesh)
}

/// Writes `mesh` as OBJ (`v` then `f` lines, 1-based).
pub fn write_obj(path: impl AsRef<Path>, mesh: &Mesh) -> Result<()> {
    let mut s = String::from("# written by contactgen\n");
    for v in &mesh.vertices {
        s.push_str(&format!("v {} {} {}\n", v[0], v[1], v[2]));
    }
    for f in &mesh.faces {
        s.push_str(&format!("f {} {} {}\n", f[0] + 1, f[1] + 1, f[2] + 1));
    }
    write_bytes(path.as_ref(), s.as_bytes())
}
