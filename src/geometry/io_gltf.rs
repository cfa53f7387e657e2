//! glTF 2.0 meshes: binary `.glb` and JSON `.gltf` with buffers in the GLB BIN chunk, in base64
//! data URIs, or in files beside the `.gltf`. The default scene's node tree is walked (node
//! `matrix` or `translation`/`rotation`/`scale` applied); without scenes every mesh is taken as
//! is. Triangle lists, strips and fans are read (POSITION + optional indices); point and line
//! primitives are skipped. Errors name the file and the byte offset (GLB framing) or the JSON
//! object (accessor / bufferView / buffer index) at fault.

use super::mesh::{extension, read_bytes, write_bytes, Mesh};
use crate::{Error, Result};
use glam::{Mat4, Quat, Vec3};
use serde_json::{json, Value};
use std::path::Path;

const GLB_MAGIC: u32 = 0x4654_6C67; // "glTF"
const CHUNK_JSON: u32 = 0x4E4F_534A;
const CHUNK_BIN: u32 = 0x004E_4942;

type R<T> = std::result::Result<T, String>;

/// Reads a `.glb` or `.gltf` mesh (the content decides: GLB starts with the magic "glTF").
pub fn read_gltf(path: impl AsRef<Path>) -> Result<Mesh> {
    let path = path.as_ref();
    let bytes = read_bytes(path)?;
    let dir = path.parent().map(|p| p.to_path_buf()).unwrap_or_default();
    let is_glb = bytes.len() >= 4
        && u32::from_le_bytes([bytes[0], bytes[1], bytes[2], bytes[3]]) == GLB_MAGIC;
    if !is_glb && extension(path) == "glb" {
        return Err(Error::format(
            path,
            "byte offset 0: not a GLB file (magic \"glTF\" missing)",
        ));
    }
    let loader = |uri: &str| -> R<Vec<u8>> {
        let p = dir.join(uri);
        std::fs::read(&p).map_err(|e| format!("cannot read external buffer {}: {e}", p.display()))
    };
    parse_gltf(&bytes, &loader).map_err(|m| Error::format(path, m))
}

fn u32_at(b: &[u8], off: usize) -> u32 {
    u32::from_le_bytes([b[off], b[off + 1], b[off + 2], b[off + 3]])
}

/// Splits a GLB into its JSON text and optional BIN chunk.
fn split_glb(bytes: &[u8]) -> R<(&[u8], Option<&[u8]>)> {
    if bytes.len() < 12 {
        return Err(format!(
            "byte offset {}: file ends inside the 12-byte GLB header",
            bytes.len()
        ));
    }
    let version = u32_at(bytes, 4);
    if version != 2 {
        return Err(format!(
            "byte offset 4: GLB version {version}, only 2 is supported"
        ));
    }
    let total = u32_at(bytes, 8) as usize;
    if total > bytes.len() {
        return Err(format!(
            "byte offset 8: header says the file has {total} bytes, it has {}",
            bytes.len()
        ));
    }
    let mut pos = 12;
    let mut json = None;
    let mut bin = None;
    while pos < total {
        if pos + 8 > total {
            return Err(format!(
                "byte offset {pos}: file ends inside a chunk header"
            ));
        }
        let len = u32_at(bytes, pos) as usize;
        let ty = u32_at(bytes, pos + 4);
        let start = pos + 8;
        if start + len > total {
            return Err(format!(
                "byte offset {pos}: chunk of {len} bytes runs past the end of the file ({total} bytes)"
            ));
        }
        let data = &bytes[start..start + len];
        match (ty, json.is_none()) {
            (CHUNK_JSON, true) => json = Some(data),
            (_, true) => {
                return Err(format!(
                    "byte offset {pos}: the first chunk must be JSON (type 0x{CHUNK_JSON:08x}), found 0x{ty:08x}"
                ))
            }
            (CHUNK_BIN, false) if bin.is_none() => bin = Some(data),
            _ => {} // unknown chunks are skipped, as the spec says
        }
        pos = start + len;
    }
    let json = json.ok_or_else(|| "byte offset 12: GLB has no JSON chunk".to_string())?;
    Ok((json, bin))
}

fn get_usize(v: &Value, key: &str, ctx: &str) -> R<Option<usize>> {
    match v.get(key) {
        None => Ok(None),
        Some(x) => x
            .as_u64()
            .map(|u| Some(u as usize))
            .ok_or_else(|| format!("{ctx}: \"{key}\" must be a non-negative integer, found {x}")),
    }
}

fn req_usize(v: &Value, key: &str, ctx: &str) -> R<usize> {
    get_usize(v, key, ctx)?.ok_or_else(|| format!("{ctx}: missing \"{key}\""))
}

fn array<'a>(root: &'a Value, key: &str) -> &'a [Value] {
    root.get(key)
        .and_then(|v| v.as_array())
        .map(|v| v.as_slice())
        .unwrap_or(&[])
}

fn base64_decode(s: &str) -> R<Vec<u8>> {
    let mut out = Vec::with_capacity(s.len() * 3 / 4);
    let mut acc = 0u32;
    let mut bits = 0;
    for (i, c) in s.bytes().enumerate() {
        let v = match c {
            b'A'..=b'Z' => c - b'A',
            b'a'..=b'z' => c - b'a' + 26,
            b'0'..=b'9' => c - b'0' + 52,
            b'+' | b'-' => 62,
            b'/' | b'_' => 63,
            b'=' => break,
            b'\r' | b'\n' | b' ' => continue,
            _ => {
                return Err(format!(
                    "invalid base64 character {:?} at position {i}",
                    c as char
                ))
            }
        };
        acc = (acc << 6) | v as u32;
        bits += 6;
        if bits >= 8 {
            bits -= 8;
            out.push((acc >> bits) as u8);
        }
    }
    Ok(out)
}

fn base64_encode(b: &[u8]) -> String {
    const T: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut s = String::with_capacity(b.len().div_ceil(3) * 4);
    for c in b.chunks(3) {
        let n = (c[0] as u32) << 16
            | (*c.get(1).unwrap_or(&0) as u32) << 8
            | *c.get(2).unwrap_or(&0) as u32;
        for k in 0..4 {
            if k <= c.len() {
                s.push(T[(n >> (18 - 6 * k) & 63) as usize] as char);
            } else {
                s.push('=');
            }
        }
    }
    s
}

/// Parses GLB or glTF JSON bytes; `load` reads an external buffer by its URI.
pub fn parse_gltf(bytes: &[u8], load: &dyn Fn(&str) -> R<Vec<u8>>) -> R<Mesh> {
    let is_glb = bytes.len() >= 4 && u32_at(bytes, 0) == GLB_MAGIC;
    let (json_bytes, bin) = if is_glb {
        split_glb(bytes)?
    } else {
        (bytes, None)
    };
    let root: Value = serde_json::from_slice(json_bytes).map_err(|e| {
        if is_glb {
            format!("JSON chunk (from byte offset 20): {e}")
        } else {
            format!("JSON: {e}")
        }
    })?;
    if !root.is_object() {
        return Err("JSON: the top level is not an object".into());
    }
    let version = root
        .get("asset")
        .and_then(|a| a.get("version"))
        .and_then(|v| v.as_str());
    match version {
        Some(v) if v.starts_with("2.") => {}
        Some(v) => {
            return Err(format!(
                "asset.version is {v:?}, only glTF 2.x is supported"
            ))
        }
        None => return Err("missing asset.version".into()),
    }
    // buffers
    let mut buffers: Vec<Vec<u8>> = Vec::new();
    for (i, b) in array(&root, "buffers").iter().enumerate() {
        let ctx = format!("buffers[{i}]");
        let len = req_usize(b, "byteLength", &ctx)?;
        let data = match b.get("uri").and_then(|u| u.as_str()) {
            None => {
                let bin = bin.filter(|_| i == 0).ok_or_else(|| {
                    format!("{ctx}: no \"uri\" and no GLB BIN chunk to stand for it")
                })?;
                bin.to_vec()
            }
            Some(uri) if uri.starts_with("data:") => {
                let (_, payload) = uri
                    .split_once(";base64,")
                    .ok_or_else(|| format!("{ctx}: data URI is not base64"))?;
                base64_decode(payload).map_err(|e| format!("{ctx}: {e}"))?
            }
            Some(uri) => load(uri).map_err(|e| format!("{ctx}: {e}"))?,
        };
        if data.len() < len {
            return Err(format!(
                "{ctx}: byteLength is {len} but only {} bytes are present",
                data.len()
            ));
        }
        buffers.push(data);
    }
    let views = array(&root, "bufferViews");
    let accessors = array(&root, "accessors");

    // Reads accessor `a` as f32 components (`ncomp` per element).
    let read_accessor = |a: usize, want_vec3: bool| -> R<(Vec<f64>, usize)> {
        let ctx = format!("accessors[{a}]");
        let acc = accessors
            .get(a)
            .ok_or_else(|| format!("{ctx} does not exist ({} accessors)", accessors.len()))?;
        if acc.get("sparse").is_some() {
            return Err(format!("{ctx}: sparse accessors are not supported"));
        }
        let count = req_usize(acc, "count", &ctx)?;
        let ctype = req_usize(acc, "componentType", &ctx)?;
        let ty = acc
            .get("type")
            .and_then(|t| t.as_str())
            .ok_or_else(|| format!("{ctx}: missing \"type\""))?;
        let ncomp = match ty {
            "SCALAR" => 1,
            "VEC2" => 2,
            "VEC3" => 3,
            "VEC4" => 4,
            _ => return Err(format!("{ctx}: unsupported type {ty:?}")),
        };
        if want_vec3 && (ncomp != 3 || ctype != 5126) {
            return Err(format!(
                "{ctx}: POSITION must be VEC3 of FLOAT (5126), found {ty} of {ctype}"
            ));
        }
        if !want_vec3 && (ncomp != 1 || !matches!(ctype, 5121 | 5123 | 5125)) {
            return Err(format!(
                "{ctx}: indices must be SCALAR of UNSIGNED_BYTE/SHORT/INT, found {ty} of {ctype}"
            ));
        }
        let csize = match ctype {
            5120 | 5121 => 1,
            5122 | 5123 => 2,
            5125 | 5126 => 4,
            _ => return Err(format!("{ctx}: unknown componentType {ctype}")),
        };
        let Some(vi) = get_usize(acc, "bufferView", &ctx)? else {
            if count > 1 << 26 {
                return Err(format!(
                    "{ctx}: {count} elements without a bufferView is implausibly large"
                ));
            }
            return Ok((vec![0.0; count * ncomp], ncomp)); // no view: all zeros (spec)
        };
        let vctx = format!("bufferViews[{vi}]");
        let view = views.get(vi).ok_or_else(|| {
            format!(
                "{ctx}: bufferView {vi} does not exist ({} views)",
                views.len()
            )
        })?;
        let bi = req_usize(view, "buffer", &vctx)?;
        let buf = buffers.get(bi).ok_or_else(|| {
            format!(
                "{vctx}: buffer {bi} does not exist ({} buffers)",
                buffers.len()
            )
        })?;
        let voff = get_usize(view, "byteOffset", &vctx)?.unwrap_or(0);
        let vlen = req_usize(view, "byteLength", &vctx)?;
        if voff as u128 + vlen as u128 > buf.len() as u128 {
            return Err(format!(
                "{vctx}: bytes {voff}..{} run past the end of buffer {bi} ({} bytes)",
                voff + vlen,
                buf.len()
            ));
        }
        let elem = csize * ncomp;
        let stride = get_usize(view, "byteStride", &vctx)?.unwrap_or(elem);
        if stride < elem {
            return Err(format!(
                "{vctx}: byteStride {stride} is smaller than the element ({elem} bytes)"
            ));
        }
        let aoff = get_usize(acc, "byteOffset", &ctx)?.unwrap_or(0);
        if count > 0
            && aoff as u128 + (count as u128 - 1) * stride as u128 + elem as u128 > vlen as u128
        {
            return Err(format!(
                "{ctx}: {count} elements from byte {aoff} (stride {stride}) run past the end of bufferView {vi} ({vlen} bytes)"
            ));
        }
        let data = &buf[voff..voff + vlen];
        let mut out = Vec::with_capacity(count * ncomp);
        for e in 0..count {
            for c in 0..ncomp {
                let o = aoff + e * stride + c * csize;
                let b = &data[o..o + csize];
                out.push(match ctype {
                    5120 => b[0] as i8 as f64,
                    5121 => b[0] as f64,
                    5122 => i16::from_le_bytes([b[0], b[1]]) as f64,
                    5123 => u16::from_le_bytes([b[0], b[1]]) as f64,
                    5125 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                    _ => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                });
            }
        }
        Ok((out, ncomp))
    };

    let meshes = array(&root, "meshes");
    let mut out = Mesh::default();
    let mut add_mesh = |mi: usize, m: &Mat4| -> R<()> {
        let mesh = meshes
            .get(mi)
            .ok_or_else(|| format!("mesh {mi} does not exist ({} meshes)", meshes.len()))?;
        for (pi, prim) in array(mesh, "primitives").iter().enumerate() {
            let ctx = format!("meshes[{mi}].primitives[{pi}]");
            let mode = get_usize(prim, "mode", &ctx)?.unwrap_or(4);
            if mode < 4 {
                continue; // points / lines
            }
            if mode > 6 {
                return Err(format!("{ctx}: unknown mode {mode}"));
            }
            let pos_acc = prim
                .get("attributes")
                .and_then(|a| a.get("POSITION"))
                .ok_or_else(|| format!("{ctx}: no POSITION attribute"))?
                .as_u64()
                .ok_or_else(|| format!("{ctx}: POSITION must be an accessor index"))?
                as usize;
            let (pos, _) = read_accessor(pos_acc, true)?;
            let nv = pos.len() / 3;
            let idx: Vec<u32> = match get_usize(prim, "indices", &ctx)? {
                Some(ia) => {
                    let (v, _) = read_accessor(ia, false)?;
                    if let Some(bad) = v.iter().find(|&&i| i as usize >= nv) {
                        return Err(format!(
                            "{ctx}: index {bad} (accessors[{ia}]) is past the {nv} positions"
                        ));
                    }
                    v.iter().map(|&i| i as u32).collect()
                }
                None => (0..nv as u32).collect(),
            };
            let base = out.vertices.len() as u32;
            for p in pos.chunks_exact(3) {
                let q = m.transform_point3(Vec3::new(p[0] as f32, p[1] as f32, p[2] as f32));
                if !q.is_finite() {
                    return Err(format!("{ctx}: non-finite vertex position {p:?}"));
                }
                out.vertices.push(q.to_array());
            }
            let flip = m.determinant() < 0.0;
            let mut push = |a: u32, b: u32, c: u32| {
                let (b, c) = if flip { (c, b) } else { (b, c) };
                out.faces.push([base + a, base + b, base + c]);
            };
            match mode {
                4 => {
                    if !idx.len().is_multiple_of(3) {
                        return Err(format!(
                            "{ctx}: triangle list of {} indices is not a multiple of 3",
                            idx.len()
                        ));
                    }
                    for t in idx.chunks_exact(3) {
                        push(t[0], t[1], t[2]);
                    }
                }
                5 => {
                    for k in 2..idx.len() {
                        if k % 2 == 0 {
                            push(idx[k - 2], idx[k - 1], idx[k]);
                        } else {
                            push(idx[k - 1], idx[k - 2], idx[k]);
                        }
                    }
                }
                _ => {
                    for k in 2..idx.len() {
                        push(idx[0], idx[k - 1], idx[k]);
                    }
                }
            }
        }
        Ok(())
    };

    let nodes = array(&root, "nodes");
    let scenes = array(&root, "scenes");
    if scenes.is_empty() {
        for mi in 0..meshes.len() {
            add_mesh(mi, &Mat4::IDENTITY)?;
        }
        return Ok(out);
    }
    let si = get_usize(&root, "scene", "root")?.unwrap_or(0);
    let scene = scenes
        .get(si)
        .ok_or_else(|| format!("scene {si} does not exist ({} scenes)", scenes.len()))?;
    let mut stack: Vec<(usize, Mat4, usize)> = Vec::new();
    for n in array(scene, "nodes") {
        let ni = n
            .as_u64()
            .ok_or_else(|| format!("scenes[{si}].nodes: {n} is not a node index"))?;
        stack.push((ni as usize, Mat4::IDENTITY, 0));
    }
    while let Some((ni, parent, depth)) = stack.pop() {
        let ctx = format!("nodes[{ni}]");
        if depth > nodes.len() {
            return Err(format!("{ctx}: the node hierarchy has a cycle"));
        }
        let node = nodes
            .get(ni)
            .ok_or_else(|| format!("{ctx} does not exist ({} nodes)", nodes.len()))?;
        let local = node_matrix(node, &ctx)?;
        let m = parent * local;
        if let Some(mi) = get_usize(node, "mesh", &ctx)? {
            add_mesh(mi, &m)?;
        }
        for c in array(node, "children") {
            let ci = c
                .as_u64()
                .ok_or_else(|| format!("{ctx}.children: {c} is not a node index"))?;
            stack.push((ci as usize, m, depth + 1));
        }
    }
    Ok(out)
}

fn floats(v: &Value, n: usize, ctx: &str, key: &str) -> R<Option<Vec<f32>>> {
    let Some(x) = v.get(key) else { return Ok(None) };
    let a = x
        .as_array()
        .filter(|a| a.len() == n)
        .ok_or_else(|| format!("{ctx}: \"{key}\" must be an array of {n} numbers"))?;
    a.iter()
        .map(|e| {
            e.as_f64()
                .map(|f| f as f32)
                .ok_or_else(|| format!("{ctx}: \"{key}\" has a non-number {e}"))
        })
        .collect::<R<Vec<f32>>>()
        .map(Some)
}

fn node_matrix(node: &Value, ctx: &str) -> R<Mat4> {
    if let Some(m) = floats(node, 16, ctx, "matrix")? {
        return Ok(Mat4::from_cols_slice(&m)); // glTF stores column-major
    }
    let t = floats(node, 3, ctx, "translation")?.unwrap_or(vec![0.0; 3]);
    let r = floats(node, 4, ctx, "rotation")?.unwrap_or(vec![0.0, 0.0, 0.0, 1.0]);
    let s = floats(node, 3, ctx, "scale")?.unwrap_or(vec![1.0; 3]);
    let q = Quat::from_xyzw(r[0], r[1], r[2], r[3]);
    let q = if q.length() > 0.0 {
        q.normalize()
    } else {
        Quat::IDENTITY
    };
    Ok(Mat4::from_scale_rotation_translation(
        Vec3::from_slice(&s),
        q,
        Vec3::from_slice(&t),
    ))
}

/// The glTF JSON document and its one binary buffer for `mesh` (u32 indices, f32 positions).
fn document(mesh: &Mesh, uri: Option<String>) -> (Value, Vec<u8>) {
    let mut bin = Vec::with_capacity(mesh.vertices.len() * 12 + mesh.faces.len() * 12);
    for v in &mesh.vertices {
        for c in v {
            bin.extend_from_slice(&c.to_le_bytes());
        }
    }
    let pos_len = bin.len();
    for f in &mesh.faces {
        for i in f {
            bin.extend_from_slice(&i.to_le_bytes());
        }
    }
    let (lo, hi) = mesh.bounds().unwrap_or((Vec3::ZERO, Vec3::ZERO));
    let mut buffer = json!({ "byteLength": bin.len() });
    if let Some(u) = uri {
        buffer["uri"] = Value::String(u);
    }
    let empty = mesh.vertices.is_empty() || mesh.faces.is_empty();
    let doc = if empty {
        json!({
            "asset": {"version": "2.0", "generator": "contactgen"},
            "scene": 0, "scenes": [{"nodes": []}]
        })
    } else {
        json!({
            "asset": {"version": "2.0", "generator": "contactgen"},
            "scene": 0,
            "scenes": [{"nodes": [0]}],
            "nodes": [{"mesh": 0}],
            "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1, "mode": 4}]}],
            "accessors": [
                {"bufferView": 0, "componentType": 5126, "count": mesh.vertices.len(), "type": "VEC3",
                 "min": [lo.x, lo.y, lo.z], "max": [hi.x, hi.y, hi.z]},
                {"bufferView": 1, "componentType": 5125, "count": mesh.faces.len() * 3, "type": "SCALAR"}
            ],
            "bufferViews": [
                {"buffer": 0, "byteOffset": 0, "byteLength": pos_len, "target": 34962},
                {"buffer": 0, "byteOffset": pos_len, "byteLength": bin.len() - pos_len, "target": 34963}
            ],
            "buffers": [buffer]
        })
    };
    (doc, bin)
}

/// Writes `mesh` as a binary glTF (`.glb`): JSON chunk (space padded) + BIN chunk (zero padded).
pub fn write_glb(path: impl AsRef<Path>, mesh: &Mesh) -> Result<()> {
    let (doc, mut bin) = document(mesh, None);
    let mut js = serde_json::to_vec(&doc).expect("serialising a JSON value");
    while !js.len().is_multiple_of(4) {
        js.push(b' ');
    }
    while !bin.len().is_multiple_of(4) {
        bin.push(0);
    }
    let has_bin = !(mesh.vertices.is_empty() || mesh.faces.is_empty());
    let total = 12 + 8 + js.len() + if has_bin { 8 + bin.len() } else { 0 };
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(&GLB_MAGIC.to_le_bytes());
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&(total as u32).to_le_bytes());
    out.extend_from_slice(&(js.len() as u32).to_le_bytes());
    out.extend_from_slice(&CHUNK_JSON.to_le_bytes());
    out.extend_from_slice(&js);
    if has_bin {
        out.extend_from_slice(&(bin.len() as u32).to_le_bytes());
        out.extend_from_slice(&CHUNK_BIN.to_le_bytes());
        out.extend_from_slice(&bin);
    }
    write_bytes(path.as_ref(), &out)
}

/// Writes `mesh` as JSON glTF (`.gltf`) with the buffer embedded as a base64 data URI.
pub fn write_gltf(path: impl AsRef<Path>, mesh: &Mesh) -> Result<()> {
    let (doc0, bin) = document(mesh, None);
    let (doc, _) = if doc0.get("buffers").is_some() {
        document(
            mesh,
            Some(format!(
                "data:application/octet-stream;base64,{}",
                base64_encode(&bin)
            )),
        )
    } else {
        (doc0, bin)
    };
    let js = serde_json::to_vec_pretty(&doc).expect("serialising a JSON value");
    write_bytes(path.as_ref(), &js)
}
