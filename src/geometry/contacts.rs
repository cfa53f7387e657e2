//! Contact point files: UTF-8 text, one `x y z` per line (white space or commas between the
//! numbers), `#` starts a comment, blank lines allowed; and the check that contacts lie in the
//! generator's frame, the unit cube [-0.5, 0.5]³ (method.md §1), with an explicit policy for
//! those that do not ([`OutsideFrame`]).

use super::mesh::{read_bytes, write_bytes};
use crate::{Error, Result};
use glam::Vec3;
use std::path::Path;

/// Half the side of the generator's frame: contacts must lie in `[-FRAME_HALF, FRAME_HALF]³`.
pub const FRAME_HALF: f32 = 0.5;
/// Slack on the frame's bounds (rounding in files written by other tools).
pub const FRAME_TOLERANCE: f32 = 1e-6;

/// What to do with a contact outside the generator's frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum OutsideFrame {
    /// Refuse it (the default).
    #[default]
    Error,
    /// Move it onto the nearest point of the frame's box (each coordinate clamped).
    Clamp,
    /// Leave it out.
    Drop,
}

impl OutsideFrame {
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "error" => Ok(OutsideFrame::Error),
            "clamp" => Ok(OutsideFrame::Clamp),
            "drop" => Ok(OutsideFrame::Drop),
            o => Err(Error::usage(format!(
                "--contacts-outside {o:?}: expected error, clamp or drop"
            ))),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            OutsideFrame::Error => "error",
            OutsideFrame::Clamp => "clamp",
            OutsideFrame::Drop => "drop",
        }
    }
}

/// True when every coordinate of `p` is within the frame (with [`FRAME_TOLERANCE`]); false for
/// NaN.
pub fn in_frame(p: Vec3) -> bool {
    p.to_array()
        .iter()
        .all(|c| c.abs() <= FRAME_HALF + FRAME_TOLERANCE)
}

/// A contact that [`fit_to_frame`] clamped or dropped.
#[derive(Clone, Debug, PartialEq)]
pub struct OutsideContact {
    /// Where it came from (`line 4` of a file, `contacts[2]` of a list).
    pub at: String,
    /// The point as given.
    pub given: Vec3,
}

/// Contacts after the frame check: the points to use and those the policy changed.
#[derive(Clone, Debug, PartialEq)]
pub struct FramedContacts {
    pub points: Vec<Vec3>,
    pub policy: OutsideFrame,
    /// The points that were outside the frame (clamped or dropped), in input order.
    pub outside: Vec<OutsideContact>,
}

impl FramedContacts {
    /// One line saying what the policy did (`None` when every contact was inside).
    pub fn summary(&self, source: &str) -> Option<String> {
        if self.outside.is_empty() {
            return None;
        }
        let verb = match self.policy {
            OutsideFrame::Clamp => "clamped onto the frame",
            _ => "dropped",
        };
        let at: Vec<&str> = self.outside.iter().map(|o| o.at.as_str()).collect();
        Some(format!(
            "{source}: {} contact(s) outside the generator's frame {} {verb} ({}); {} used",
            self.outside.len(),
            frame_bounds(),
            at.join(", "),
            self.points.len()
        ))
    }

    /// `{"policy", "bounds", "affected", "points": [{"at", "given"}]}` for reports.
    pub fn report_json(&self) -> serde_json::Value {
        serde_json::json!({
            "policy": self.policy.name(),
            "bounds": [-FRAME_HALF, FRAME_HALF],
            "affected": self.outside.len(),
            "points": self.outside.iter()
                .map(|o| serde_json::json!({"at": o.at, "given": o.given.to_array()}))
                .collect::<Vec<_>>(),
        })
    }
}

/// `[-0.5, 0.5]³`, as error messages write the frame.
pub fn frame_bounds() -> String {
    format!("[{}, {}]³", -FRAME_HALF, FRAME_HALF)
}

/// Check `points` against the generator's frame and apply `policy` to those outside it; `at(i)`
/// names point `i` in messages (`line 4`, `contacts[2]`). A non-finite coordinate is an error
/// under every policy; under [`OutsideFrame::Error`] so is the first point outside the frame
/// (the message names it, the point and the bounds).
pub fn fit_to_frame(
    points: &[Vec3],
    policy: OutsideFrame,
    at: impl Fn(usize) -> String,
) -> std::result::Result<FramedContacts, String> {
    let mut out = FramedContacts {
        points: Vec::with_capacity(points.len()),
        policy,
        outside: Vec::new(),
    };
    for (i, &p) in points.iter().enumerate() {
        if !p.is_finite() {
            return Err(format!(
                "{}: contact ({}, {}, {}) has a non-finite coordinate",
                at(i),
                p.x,
                p.y,
                p.z
            ));
        }
        if in_frame(p) {
            out.points.push(p);
            continue;
        }
        match policy {
            OutsideFrame::Error => {
                return Err(format!(
                    "{}: contact ({}, {}, {}) is outside the generator's frame {} \
                     (tolerance {:e})",
                    at(i),
                    p.x,
                    p.y,
                    p.z,
                    frame_bounds(),
                    FRAME_TOLERANCE
                ))
            }
            OutsideFrame::Clamp => out
                .points
                .push(p.clamp(Vec3::splat(-FRAME_HALF), Vec3::splat(FRAME_HALF))),
            OutsideFrame::Drop => {}
        }
        out.outside.push(OutsideContact {
            at: at(i),
            given: p,
        });
    }
    Ok(out)
}

/// Reads a contact file ([`read_contacts`]) and checks it against the generator's frame with
/// `policy` ([`fit_to_frame`]); errors name the file and the line.
pub fn read_contacts_in_frame(
    path: impl AsRef<Path>,
    policy: OutsideFrame,
) -> Result<FramedContacts> {
    let path = path.as_ref();
    let bytes = read_bytes(path)?;
    let lines = parse_contact_lines(&bytes).map_err(|m| Error::format(path, m))?;
    let pts: Vec<Vec3> = lines.iter().map(|l| l.1).collect();
    fit_to_frame(&pts, policy, |i| format!("line {}", lines[i].0)).map_err(|m| {
        let hint = if policy == OutsideFrame::Error {
            "; move it into the frame, or pass --contacts-outside clamp|drop to clamp or drop \
             such contacts"
        } else {
            ""
        };
        Error::format(path, format!("{m}{hint}"))
    })
}

/// Reads a contact file; any other content is an error naming the file and the line. Any
/// finite coordinates are accepted (see [`read_contacts_in_frame`] for the generator's frame).
pub fn read_contacts(path: impl AsRef<Path>) -> Result<Vec<Vec3>> {
    let path = path.as_ref();
    let bytes = read_bytes(path)?;
    parse_contacts(&bytes).map_err(|m| Error::format(path, m))
}

/// Parses contact-file text (see the module doc); the error message names the line.
pub fn parse_contacts(bytes: &[u8]) -> std::result::Result<Vec<Vec3>, String> {
    Ok(parse_contact_lines(bytes)?
        .into_iter()
        .map(|(_, p)| p)
        .collect())
}

/// [`parse_contacts`], with the (1-based) line number of each point.
pub fn parse_contact_lines(bytes: &[u8]) -> std::result::Result<Vec<(usize, Vec3)>, String> {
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
        out.push((ln + 1, Vec3::from_array(v)));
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

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp_file(name: &str, text: &str) -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("contactgen-contacts-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        let p = d.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    const TEXT: &str =
        "# header\n0.1 0.2 0.3\n\n5 5 5  # far out\n-0.5 0.5 -0.5000005\n0.2,-0.7,0\n";

    #[test]
    fn the_frame_is_the_unit_cube_with_a_tiny_tolerance() {
        assert!(in_frame(Vec3::ZERO));
        assert!(in_frame(Vec3::splat(0.5)) && in_frame(Vec3::splat(-0.5)));
        assert!(in_frame(Vec3::new(0.5 + 0.5e-6, -0.5 - 0.5e-6, 0.0)));
        assert!(!in_frame(Vec3::new(0.5 + 1e-5, 0.0, 0.0)));
        assert!(!in_frame(Vec3::new(0.0, 0.0, -0.51)));
        assert!(!in_frame(Vec3::new(f32::NAN, 0.0, 0.0)));
    }

    #[test]
    fn outside_the_frame_is_an_error_naming_file_line_point_and_bounds() {
        let p = tmp_file("far.txt", TEXT);
        let e = read_contacts_in_frame(&p, OutsideFrame::Error)
            .unwrap_err()
            .to_string();
        for want in [
            "far.txt",
            "line 4",
            "(5, 5, 5)",
            "[-0.5, 0.5]³",
            "--contacts-outside",
        ] {
            assert!(e.contains(want), "{want:?} missing in {e}");
        }
        // the frame-agnostic reader still takes any finite point
        assert_eq!(read_contacts(&p).unwrap().len(), 4);
        // the library-side check names the index instead
        let e = fit_to_frame(
            &[Vec3::ZERO, Vec3::new(0.0, -2.0, 0.0)],
            OutsideFrame::Error,
            |i| format!("contacts[{i}]"),
        )
        .unwrap_err();
        assert!(e.contains("contacts[1]") && e.contains("(0, -2, 0)"), "{e}");
    }

    #[test]
    fn clamp_and_drop_count_and_name_what_they_changed() {
        let p = tmp_file("clamp.txt", TEXT);
        let c = read_contacts_in_frame(&p, OutsideFrame::Clamp).unwrap();
        assert_eq!(
            c.points,
            vec![
                Vec3::new(0.1, 0.2, 0.3),
                Vec3::splat(0.5),
                Vec3::new(-0.5, 0.5, -0.5000005),
                Vec3::new(0.2, -0.5, 0.0),
            ]
        );
        let at: Vec<&str> = c.outside.iter().map(|o| o.at.as_str()).collect();
        assert_eq!(at, ["line 4", "line 6"]);
        assert_eq!(c.outside[0].given, Vec3::splat(5.0));
        let j = c.report_json();
        assert_eq!(j["policy"], "clamp");
        assert_eq!(j["affected"], 2);
        assert_eq!(j["points"][1]["at"], "line 6");
        let s = c.summary("clamp.txt").unwrap();
        assert!(
            s.contains("2 contact(s)") && s.contains("clamped") && s.contains("line 4"),
            "{s}"
        );

        let d = read_contacts_in_frame(&p, OutsideFrame::Drop).unwrap();
        assert_eq!(
            d.points,
            vec![Vec3::new(0.1, 0.2, 0.3), Vec3::new(-0.5, 0.5, -0.5000005)]
        );
        assert_eq!(d.outside.len(), 2);
        assert_eq!(d.report_json()["policy"], "drop");
        assert!(d.summary("f").unwrap().contains("dropped"));
        // nothing outside: nothing to say
        let ok = fit_to_frame(&[Vec3::ZERO], OutsideFrame::Drop, |i| i.to_string()).unwrap();
        assert!(ok.outside.is_empty() && ok.summary("f").is_none());
    }

    #[test]
    fn non_finite_coordinates_are_refused_under_every_policy() {
        for policy in [OutsideFrame::Error, OutsideFrame::Clamp, OutsideFrame::Drop] {
            let p = tmp_file("nan.txt", "0 0 0\n0.1 NaN 0.2\n");
            let e = read_contacts_in_frame(&p, policy).unwrap_err().to_string();
            assert!(e.contains("nan.txt") && e.contains("line 2"), "{e}");
            let p = tmp_file("inf.txt", "0 0 0\n\n0.1 0 -inf\n");
            let e = read_contacts_in_frame(&p, policy).unwrap_err().to_string();
            assert!(e.contains("inf.txt") && e.contains("line 3"), "{e}");
            let e = fit_to_frame(&[Vec3::new(0.0, f32::INFINITY, 0.0)], policy, |i| {
                format!("contacts[{i}]")
            })
            .unwrap_err();
            assert!(e.contains("contacts[0]") && e.contains("non-finite"), "{e}");
        }
    }

    #[test]
    fn policies_parse() {
        for s in ["error", "clamp", "drop"] {
            assert_eq!(OutsideFrame::parse(s).unwrap().name(), s);
        }
        let e = OutsideFrame::parse("wrap").unwrap_err().to_string();
        assert!(e.contains("error, clamp or drop"), "{e}");
        assert_eq!(OutsideFrame::default(), OutsideFrame::Error);
    }
}
