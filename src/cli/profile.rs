//! `contactgen profile [--trace FILE.json] <command> [args]`: run any other command with the
//! kernel profiler on ([`crate::gpu::profiler`]) and print the per-kernel and per-stage table to
//! stdout afterwards; `--trace` (anywhere on the line) also writes a Chrome/Perfetto trace.

use crate::gpu::profiler;
use crate::{Error, Result};
use std::path::PathBuf;

pub const HELP: &str = "\
contactgen profile [--trace FILE.json] <command> [its options]
  runs <command> (e.g. reconstruct ...) with a GPU timestamp around every dispatch (host wall
  clock per dispatch where the adapter has no timestamp queries, or CONTACTGEN_PROFILE_CLOCK=wall;
  on the CPU backend, the host wall clock around every op, rows named cpu::<op>)
  and prints per kernel: calls, total ms, share, GFLOP/s, GB/s; and per stage: wall ms, kernel ms.
  --trace FILE.json      also write a Chrome/Perfetto trace (one \"X\" event per dispatch)
";

/// Remove `--trace FILE` / `--trace=FILE` from `argv` (anywhere on the line).
fn take_trace(argv: &[String]) -> Result<(Option<PathBuf>, Vec<String>)> {
    let mut trace = None;
    let mut rest = Vec::with_capacity(argv.len());
    let mut i = 0;
    while i < argv.len() {
        let a = &argv[i];
        if a == "--trace" {
            let v = argv
                .get(i + 1)
                .ok_or_else(|| Error::usage("profile: --trace needs a file name"))?;
            trace = Some(PathBuf::from(v));
            i += 2;
            continue;
        }
        if let Some(v) = a.strip_prefix("--trace=") {
            trace = Some(PathBuf::from(v));
        } else {
            rest.push(a.clone());
        }
        i += 1;
    }
    Ok((trace, rest))
}

pub fn run(argv: &[String]) -> Result<i32> {
    let (trace, rest) = take_trace(argv)?;
    match rest.first().map(|s| s.as_str()) {
        None => return Err(Error::usage(format!("profile needs a command\n{HELP}"))),
        Some("help" | "--help" | "-h") => {
            print!("{HELP}");
            return Ok(0);
        }
        Some("profile") => return Err(Error::usage("profile: cannot profile `profile`")),
        _ => {}
    }
    if let Some(t) = &trace {
        // fail before the run, not after it
        std::fs::write(t, b"").map_err(|e| Error::io(t, e))?;
    }
    profiler::enable();
    let code = super::run(&rest);
    let report = profiler::finish();
    let code = code?;
    let report = report.ok_or_else(|| Error::invalid("profile: the profiler was not running"))?;
    print!("{}", report.table());
    if let Some(t) = &trace {
        let text = serde_json::to_string(&report.trace_json())
            .map_err(|e| Error::invalid(format!("profile: trace JSON: {e}")))?;
        std::fs::write(t, text).map_err(|e| Error::io(t, e))?;
        println!("trace: {}", t.display());
    }
    Ok(code)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trace_option_is_taken_from_anywhere() {
        let v = |s: &[&str]| s.iter().map(|x| x.to_string()).collect::<Vec<_>>();
        let (t, r) = take_trace(&v(&["reconstruct", "--out", "o", "--trace", "t.json"])).unwrap();
        assert_eq!(t, Some(PathBuf::from("t.json")));
        assert_eq!(r, v(&["reconstruct", "--out", "o"]));
        let (t, r) = take_trace(&v(&["--trace=a.json", "devices"])).unwrap();
        assert_eq!(t, Some(PathBuf::from("a.json")));
        assert_eq!(r, v(&["devices"]));
        assert!(take_trace(&v(&["devices", "--trace"])).is_err());
    }
}
