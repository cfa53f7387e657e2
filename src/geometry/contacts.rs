//! Contact point files: UTF-8 text, one `x y z` per line (white space or commas between the
//! numbers), `#` starts a comment, blank lines allowed.

use super::mesh::{read_bytes, write_bytes};
use crate::{Error, Result};
use glam::Vec3;
use std::path::Path;

/// Reads a contact file; any other content is an error naming the file and the line.
pub fn read_contacts(path: impl AsRef<Path>) -> Result<Vec<Vec3>> {
    let path = path.as_ref();
    let bytes = read_bytes(path)?;
    parse_contacts(&bytes).map_err(|m| Error::format(path, m))
}

/// Parses contact-file text (see the module doc); the error message names the line.
pub fn parse_contacts(bytes: &[u8]) -> std::result::Result<Vec<Vec3>, String> {
    let text = std::str::from_utf8(bytes).map_err(|e| {
        let line = 1 + bytes[..e.valid_up_to()]
            .iter()
            .filter(|&&b| b == b'\n')
            .count();
        format!("line {line}: not UTF-8 text")
    })?;
    let mut out = Vec::new();
    for (ln, raw) in text.lines().enumerate() {
        let line = raw.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        let toks: Vec<&str> = line
            .split(|c: char| c.is_whitespace() || c == ',')
            .filter(|t| !t.is_empty())
            .collect();
        if toks.len() != 3 {
            return Err(format!(
                "line {}: expected 3 numbers `x y z`, found {} field(s) in {:?}",
                ln + 1,
                toks.len(),
                line
            ));
        }
        let mut v = [0f32; 3];
        for (slot, tok) in v.iter_mut().zip(&toks) {
            let x: f32 = tok
                .parse()
                .map_err(|_| format!("line {}: {tok:?} is not a number", ln + 1))?;
            if !x.is_finite() {
                return Err(format!("line {}: non-finite coordinate {tok:?}", ln + 1));
            }
            *slot = x;
        }
        out.push(Vec3::from_array(v));
    }
    Ok(out)
}

/// Writes contact points, one `x y z` per line (shortest round-trip decimal form), after a `#`
/// header line `comment` (when not empty).
pub fn write_contacts(path: impl AsRef<Path>, points: &[Vec3], comment: &str) -> Result<()> {
    let mut s = String::new();
    for line in comment.lines() {
        s.push_str("# ");
        s.push_str(line);
        s.push('\n');
    }
    for p in points {
        s.push_str(&format!("{} {} {}\n", p.x, p.y, p.z));
    }
    write_bytes(path.as_ref(), s.as_bytes())
}
