//! PLY meshes: ASCII, binary little and big endian. Only `vertex` x/y/z and the `face` list
//! `vertex_indices` (or `vertex_index`) are used; every other element and property is skipped;
//! polygons are fan-triangulated. Errors name the file and the header line, body line (ASCII) or
//! byte offset (binary).

use super::mesh::{read_bytes, write_bytes, Mesh};
use crate::{Error, Result};
use std::path::Path;

#[derive(Clone, Copy, Debug, PartialEq)]
enum Ty {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Ty {
    fn parse(s: &str) -> Option<Ty> {
        Some(match s {
            "char" | "int8" => Ty::I8,
            "uchar" | "uint8" => Ty::U8,
            "short" | "int16" => Ty::I16,
            "ushort" | "uint16" => Ty::U16,
            "int" | "int32" => Ty::I32,
            "uint" | "uint32" => Ty::U32,
            "float" | "float32" => Ty::F32,
            "double" | "float64" => Ty::F64,
            _ => return None,
        })
    }
    fn size(self) -> usize {
        match self {
            Ty::I8 | Ty::U8 => 1,
            Ty::I16 | Ty::U16 => 2,
            Ty::I32 | Ty::U32 | Ty::F32 => 4,
            Ty::F64 => 8,
        }
    }
    fn is_int(self) -> bool {
        !matches!(self, Ty::F32 | Ty::F64)
    }
}

#[derive(Clone, Debug)]
enum PropKind {
    Scalar(Ty),
    List(Ty, Ty),
}

#[derive(Clone, Debug)]
struct Prop {
    name: String,
    kind: PropKind,
}

#[derive(Clone, Debug)]
struct Element {
    name: String,
    count: usize,
    props: Vec<Prop>,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Format {
    Ascii,
    Le,
    Be,
}

struct Header {
    format: Format,
    elements: Vec<Element>,
    /// byte offset of the body
    body: usize,
    /// number of header lines (the ASCII body starts on line `lines + 1`)
    lines: usize,
}

fn parse_header(bytes: &[u8]) -> std::result::Result<Header, String> {
    if !bytes.starts_with(b"ply") {
        return Err("not a PLY file: it does not start with \"ply\"".into());
    }
    let mut pos = 0usize;
    let mut line_no = 0usize;
    let mut format = None;
    let mut elements: Vec<Element> = Vec::new();
    loop {
        let Some(nl) = bytes[pos..].iter().position(|&b| b == b'\n') else {
            return Err(format!(
                "header line {}: file ends before \"end_header\"",
                line_no + 1
            ));
        };
        line_no += 1;
        let raw = &bytes[pos..pos + nl];
        pos += nl + 1;
        let line = std::str::from_utf8(raw)
            .map_err(|_| format!("header line {line_no}: not ASCII text"))?
            .trim();
        let toks: Vec<&str> = line.split_whitespace().collect();
        let bad = |what: &str| format!("header line {line_no}: {what}: {line:?}");
        match toks.first().copied() {
            None => {}
            Some("ply") if line_no == 1 => {}
            Some("comment") | Some("obj_info") => {}
            Some("format") => {
                if toks.len() != 3 {
                    return Err(bad("malformed format line"));
                }
                format = Some(match toks[1] {
                    "ascii" => Format::Ascii,
                    "binary_little_endian" => Format::Le,
                    "binary_big_endian" => Format::Be,
                    _ => return Err(bad("unknown format")),
                });
            }
            Some("element") => {
                if toks.len() != 3 {
                    return Err(bad(
                        "malformed element line (expected `element NAME COUNT`)",
                    ));
                }
                let count: usize = toks[2]
                    .parse()
                    .map_err(|_| bad("element count is not a non-negative integer"))?;
                elements.push(Element {
                    name: toks[1].to_string(),
                    count,
                    props: Vec::new(),
                });
            }
            Some("property") => {
                let el = elements
                    .last_mut()
                    .ok_or_else(|| bad("property before any element"))?;
                let (kind, name) = if toks.get(1) == Some(&"list") {
                    if toks.len() != 5 {
                        return Err(bad(
                            "malformed list property (expected `property list COUNT_TYPE ITEM_TYPE NAME`)",
                        ));
                    }
                    let ct = Ty::parse(toks[2]).ok_or_else(|| bad("unknown list count type"))?;
                    let it = Ty::parse(toks[3]).ok_or_else(|| bad("unknown list item type"))?;
                    if !ct.is_int() {
                        return Err(bad("list count type must be an integer type"));
                    }
                    (PropKind::List(ct, it), toks[4])
                } else {
                    if toks.len() != 3 {
                        return Err(bad("malformed property (expected `property TYPE NAME`)"));
                    }
                    let t = Ty::parse(toks[1]).ok_or_else(|| bad("unknown property type"))?;
                    (PropKind::Scalar(t), toks[2])
                };
                el.props.push(Prop {
                    name: name.to_string(),
                    kind,
                });
            }
            Some("end_header") => break,
            Some(_) => return Err(bad("unknown header keyword")),
        }
    }
    let format = format.ok_or("header has no format line")?;
    Ok(Header {
        format,
        elements,
        body: pos,
        lines: line_no,
    })
}

/// Where a value is read from: ASCII tokens (with line numbers) or binary (with byte offsets).
enum Body<'a> {
    Ascii {
        toks: std::iter::Peekable<Box<dyn Iterator<Item = (usize, &'a str)> + 'a>>,
        last_line: usize,
    },
    Bin {
        data: &'a [u8],
        pos: usize,
        big: bool,
    },
}

impl Body<'_> {
    fn where_(&self) -> String {
        match self {
            Body::Ascii { last_line, .. } => format!("line {last_line}"),
            Body::Bin { pos, .. } => format!("byte offset {pos}"),
        }
    }

    /// Reads one value of type `ty` as f64; `what` describes it for errors.
    fn read(&mut self, ty: Ty, what: &dyn Fn() -> String) -> std::result::Result<f64, String> {
        match self {
            Body::Ascii { toks, last_line } => {
                let Some((line, tok)) = toks.next() else {
                    return Err(format!(
                        "line {}: file ends while reading {}",
                        last_line,
                        what()
                    ));
                };
                *last_line = line;
                let v: f64 = if ty.is_int() {
                    tok.parse::<i64>().map(|v| v as f64).map_err(|_| {
                        format!("line {line}: {tok:?} is not an integer ({})", what())
                    })?
                } else {
                    tok.parse::<f64>()
                        .map_err(|_| format!("line {line}: {tok:?} is not a number ({})", what()))?
                };
                let ok = match ty {
                    Ty::I8 => (-128.0..=127.0).contains(&v),
                    Ty::U8 => (0.0..=255.0).contains(&v),
                    Ty::I16 => (-32768.0..=32767.0).contains(&v),
                    Ty::U16 => (0.0..=65535.0).contains(&v),
                    Ty::I32 => (-2147483648.0..=2147483647.0).contains(&v),
                    Ty::U32 => (0.0..=4294967295.0).contains(&v),
                    _ => true,
                };
                if !ok {
                    return Err(format!(
                        "line {line}: {tok:?} out of range for {ty:?} ({})",
                        what()
                    ));
                }
                Ok(v)
            }
            Body::Bin { data, pos, big } => {
                let n = ty.size();
                if *pos + n > data.len() {
                    return Err(format!(
                        "byte offset {}: file ends while reading {} ({} bytes needed, {} left)",
                        pos,
                        what(),
                        n,
                        data.len() - *pos
                    ));
                }
                let mut b = [0u8; 8];
                b[..n].copy_from_slice(&data[*pos..*pos + n]);
                if *big {
                    b[..n].reverse();
                }
                *pos += n;
                Ok(match ty {
                    Ty::I8 => b[0] as i8 as f64,
                    Ty::U8 => b[0] as f64,
                    Ty::I16 => i16::from_le_bytes([b[0], b[1]]) as f64,
                    Ty::U16 => u16::from_le_bytes([b[0], b[1]]) as f64,
                    Ty::I32 => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                    Ty::U32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                    Ty::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                    Ty::F64 => f64::from_le_bytes(b),
                })
            }
        }
    }
}

/// Reads a PLY mesh.
pub fn read_ply(path: impl AsRef<Path>) -> Result<Mesh> {
    let path = path.as_ref();
    let bytes = read_bytes(path)?;
    parse_ply(&bytes).map_err(|m| Error::format(path, m))
}

/// Parses PLY bytes; the error message names the line or byte offset.
pub fn parse_ply(bytes: &[u8]) -> std::result::Result<Mesh, String> {
    let h = parse_header(bytes)?;
    let mut body = match h.format {
        Format::Ascii => {
            let text = std::str::from_utf8(&bytes[h.body..]).map_err(|e| {
                format!(
                    "ASCII body is not text (byte offset {})",
                    h.body + e.valid_up_to()
                )
            })?;
            let first = h.lines;
            let it: Box<dyn Iterator<Item = (usize, &str)>> = Box::new(
                text.lines()
                    .enumerate()
                    .flat_map(move |(i, l)| l.split_whitespace().map(move |t| (first + i + 1, t))),
            );
            Body::Ascii {
                toks: it.peekable(),
                last_line: first,
            }
        }
        Format::Le | Format::Be => Body::Bin {
            data: bytes,
            pos: h.body,
            big: h.format == Format::Be,
        },
    };
    let mut mesh = Mesh::default();
    let mut seen_vertex = false;
    let mut face_lists: Vec<(usize, Vec<i64>)> = Vec::new(); // (face index, indices)
    for el in &h.elements {
        let is_vertex = el.name == "vertex";
        let is_face = el.name == "face";
        let (mut xi, mut yi, mut zi) = (None, None, None);
        let mut fi = None;
        for (k, p) in el.props.iter().enumerate() {
            match (&p.kind, p.name.as_str()) {
                (PropKind::Scalar(_), "x") if is_vertex => xi = Some(k),
                (PropKind::Scalar(_), "y") if is_vertex => yi = Some(k),
                (PropKind::Scalar(_), "z") if is_vertex => zi = Some(k),
                (PropKind::List(..), "vertex_indices" | "vertex_index") if is_face => fi = Some(k),
                _ => {}
            }
        }
        if is_vertex {
            if seen_vertex {
                return Err("header declares two \"vertex\" elements".into());
            }
            seen_vertex = true;
            if xi.is_none() || yi.is_none() || zi.is_none() {
                return Err("the vertex element lacks one of the scalar properties x, y, z".into());
            }
            mesh.vertices.reserve(el.count.min(bytes.len()));
        }
        if is_face && fi.is_none() && el.count > 0 {
            return Err(
                "the face element has no list property \"vertex_indices\" (or \"vertex_index\")"
                    .into(),
            );
        }
        for i in 0..el.count {
            let mut xyz = [0f64; 3];
            for (k, p) in el.props.iter().enumerate() {
                let what = || format!("{} {i} property {}", el.name, p.name);
                match p.kind {
                    PropKind::Scalar(t) => {
                        let v = body.read(t, &what)?;
                        if Some(k) == xi {
                            xyz[0] = v;
                        } else if Some(k) == yi {
                            xyz[1] = v;
                        } else if Some(k) == zi {
                            xyz[2] = v;
                        }
                    }
                    PropKind::List(ct, it) => {
                        let before = body.where_();
                        let n = body
                            .read(ct, &|| format!("{} {i} list length of {}", el.name, p.name))?;
                        // ASCII: the line of the count; binary: the offset where the list starts
                        let at = match body {
                            Body::Ascii { .. } => body.where_(),
                            Body::Bin { .. } => before,
                        };
                        if n < 0.0 {
                            return Err(format!(
                                "{at}: {} {i} has a negative list length {n}",
                                el.name
                            ));
                        }
                        let n = n as usize;
                        let is_idx = Some(k) == fi;
                        let mut idx = Vec::with_capacity(if is_idx { n.min(1 << 16) } else { 0 });
                        for j in 0..n {
                            let v =
                                body.read(it, &|| format!("{} {i} {}[{j}]", el.name, p.name))?;
                            if is_idx {
                                if !it.is_int() && v.fract() != 0.0 {
                                    return Err(format!(
                                        "{}: face {i} index {v} is not an integer",
                                        body.where_()
                                    ));
                                }
                                idx.push(v as i64);
                            }
                        }
                        if is_idx {
                            if n < 3 {
                                return Err(format!(
                                    "{at}: face {i} has {n} vertex indices (at least 3 needed)"
                                ));
                            }
                            face_lists.push((i, idx));
                        }
                    }
                }
            }
            if is_vertex {
                let v = [xyz[0] as f32, xyz[1] as f32, xyz[2] as f32];
                if !v.iter().all(|c| c.is_finite()) {
                    return Err(format!(
                        "{}: vertex {i} has a non-finite coordinate {xyz:?}",
                        body.where_()
                    ));
                }
                mesh.vertices.push(v);
            }
        }
    }
    if let Body::Ascii { toks, .. } = &mut body {
        if let Some((line, tok)) = toks.peek() {
            return Err(format!(
                "line {line}: unexpected data {tok:?} after the last element"
            ));
        }
    }
    if !seen_vertex {
        return Err("header declares no \"vertex\" element".into());
    }
    let nv = mesh.vertices.len() as i64;
    for (i, idx) in face_lists {
        if let Some(bad) = idx.iter().find(|&&v| v < 0 || v >= nv) {
            return Err(format!(
                "face {i} references vertex {bad}, but there are {nv} vertices"
            ));
        }
        for k in 1..idx.len() - 1 {
            mesh.faces
                .push([idx[0] as u32, idx[k] as u32, idx[k + 1] as u32]);
        }
    }
    Ok(mesh)
}

/// Writes `mesh` as PLY: binary little endian (`float x y z`, `list uchar int vertex_indices`), or
/// ASCII when `ascii`.
pub fn write_ply(path: impl AsRef<Path>, mesh: &Mesh, ascii: bool) -> Result<()> {
    let mut out = format!(
        "ply\nformat {} 1.0\ncomment written by contactgen\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nelement face {}\nproperty list uchar int vertex_indices\nend_header\n",
        if ascii { "ascii" } else { "binary_little_endian" },
        mesh.vertices.len(),
        mesh.faces.len()
    )
    .into_bytes();
    if ascii {
        let mut s = String::new();
        for v in &mesh.vertices {
            s.push_str(&format!("{} {} {}\n", v[0], v[1], v[2]));
        }
        for f in &mesh.faces {
            s.push_str(&format!("3 {} {} {}\n", f[0], f[1], f[2]));
        }
        out.extend_from_slice(s.as_bytes());
    } else {
        out.reserve(mesh.vertices.len() * 12 + mesh.faces.len() * 13);
        for v in &mesh.vertices {
            for c in v {
                out.extend_from_slice(&c.to_le_bytes());
            }
        }
        for f in &mesh.faces {
            out.push(3);
            for i in f {
                out.extend_from_slice(&(*i as i32).to_le_bytes());
            }
        }
    }
    write_bytes(path.as_ref(), &out)
}
