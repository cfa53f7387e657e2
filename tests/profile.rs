//! `contactgen profile reconstruct ...` on a tiny model: the table lists the kernels that ran with
//! their calls, FLOP rates for matmul/attention, the stage totals, and `--trace` writes a
//! Chrome/Perfetto JSON trace with one "X" event per dispatch (per kernel, as many as the table's
//! calls). Once with GPU timestamps (where the adapter has them; a tiny query set so it is resolved
//! in many chunks) and once with the wall-clock fallback forced: both see the same dispatches.

mod common;

use common::scratch_dir;
use contactgen::flow::rng::Rng;
use contactgen::models::random::write_tiny_model_dir;
use contactgen::weights::safetensors::write_f32;
use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

struct Table {
    clock: String,
    /// kernel → (calls, GFLOP/s column)
    kernels: BTreeMap<String, (usize, String)>,
    total_calls: usize,
    /// stage → dispatches
    stages: BTreeMap<String, usize>,
}

fn parse_table(out: &str) -> Table {
    let mut lines = out.lines();
    let clock = lines
        .find(|l| l.starts_with("profile ("))
        .unwrap_or_else(|| panic!("no profile header in\n{out}"))
        .to_string();
    let header = lines.next().unwrap();
    assert!(header.starts_with("kernel"), "{out}");
    let mut kernels = BTreeMap::new();
    let mut total_calls = None;
    for l in lines.by_ref() {
        let f: Vec<&str> = l.split_whitespace().collect();
        if f[0] == "total" {
            total_calls = Some(f[1].parse::<usize>().unwrap());
            break;
        }
        assert_eq!(f.len(), 6, "kernel row {l:?}");
        kernels.insert(f[0].to_string(), (f[1].parse().unwrap(), f[4].to_string()));
    }
    let mut stages = BTreeMap::new();
    let mut in_stages = false;
    for l in lines {
        if l.starts_with("stage") {
            in_stages = true;
            continue;
        }
        if in_stages && !l.trim().is_empty() && !l.starts_with("trace:") {
            // the name may contain spaces: the last three columns are numbers
            let f: Vec<&str> = l.split_whitespace().collect();
            let n = f.len();
            assert!(n >= 4, "stage row {l:?}");
            let name = f[..n - 3].join(" ");
            stages.insert(name, f[n - 1].parse().unwrap());
        }
    }
    Table {
        clock,
        kernels,
        total_calls: total_calls.unwrap_or_else(|| panic!("no total row in\n{out}")),
        stages,
    }
}

fn profile_reconstruct(d: &Path, tag: &str, wall: bool) -> (Table, serde_json::Value) {
    let out = d.join(format!("out_{tag}"));
    let trace = d.join(format!("trace_{tag}.json"));
    let mut c = Command::new(env!("CARGO_BIN_EXE_contactgen"));
    if wall {
        c.env("CONTACTGEN_PROFILE_CLOCK", "wall");
    } else {
        // a query set of 6 timestamps: resolved every 3 dispatches (exercises the chunking)
        c.env("CONTACTGEN_PROFILE_QUERIES", "6");
    }
    let o = c
        .args(["profile", "reconstruct", "--model"])
        .arg(d)
        .arg("--cond")
        .arg(d.join("cond.safetensors"))
        .arg("--contacts")
        .arg(d.join("contacts.txt"))
        .arg("--out")
        .arg(&out)
        // the profiler times GPU dispatches: the GPU path, whatever `auto` would pick
        .args(["--backend", "gpu", "--steps", "2", "--quiet", "--trace"])
        .arg(&trace)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(
        o.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    println!("{stdout}");
    assert!(out.join("mesh.ply").is_file() && out.join("report.json").is_file());
    let t = parse_table(&stdout);
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&trace).unwrap()).expect("trace is JSON");
    (t, j)
}

fn check(t: &Table, j: &serde_json::Value) {
    // kernels that must have run in a feature-guided reconstruct
    // (the subgroup kernels of llvmpipe-like adapters carry an `_sg` suffix; conv3d's is `k3`)
    for ks in [
        ["attention::fwd", "attention::fwd_sg"],
        ["attention::bwd_dq", "attention::bwd_dq_sg"],
        ["conv3d::fwd", "conv3d::k3"],
    ] {
        assert!(
            ks.iter().any(|k| t.kernels.contains_key(*k)),
            "{ks:?} missing: {:?}",
            t.kernels
        );
    }
    let mm: Vec<_> = t
        .kernels
        .iter()
        .filter(|(k, _)| k.starts_with("matmul::"))
        .collect();
    assert!(!mm.is_empty(), "no matmul kernel: {:?}", t.kernels);
    // FLOPs derived for matmul and attention: a number, not "–"
    for (k, (_, gf)) in mm
        .iter()
        .copied()
        .chain(t.kernels.get_key_value("attention::fwd"))
        .chain(t.kernels.get_key_value("attention::fwd_sg"))
    {
        if !k.ends_with("::colsum") {
            let v: f64 = gf.parse().unwrap_or_else(|_| panic!("{k}: GFLOP/s {gf:?}"));
            assert!(v > 0.0, "{k}: {v}");
        }
    }
    let sum: usize = t.kernels.values().map(|v| v.0).sum();
    assert_eq!(sum, t.total_calls);
    for s in [
        "condition",
        "reference pass",
        "guided pass",
        "decoder",
        "mesh",
    ] {
        assert!(
            t.stages.contains_key(s),
            "stage {s} missing: {:?}",
            t.stages
        );
    }
    assert!(t.stages["reference pass"] > 0 && t.stages["guided pass"] > 0);
    assert!(t.stages["decoder"] > 0);
    assert_eq!(t.stages.values().sum::<usize>(), t.total_calls);

    let ev = j["traceEvents"].as_array().expect("traceEvents array");
    let xs: Vec<&serde_json::Value> = ev.iter().filter(|e| e["ph"] == "X").collect();
    assert_eq!(xs.len(), t.total_calls, "one X event per dispatch");
    let mut per: BTreeMap<String, usize> = BTreeMap::new();
    for e in &xs {
        for f in ["ts", "dur", "pid", "tid"] {
            assert!(e[f].is_number(), "{f} in {e}");
        }
        assert!(e["dur"].as_f64().unwrap() >= 0.0);
        *per.entry(e["name"].as_str().unwrap().to_string())
            .or_default() += 1;
    }
    let calls: BTreeMap<String, usize> = t.kernels.iter().map(|(k, v)| (k.clone(), v.0)).collect();
    assert_eq!(per, calls);
    // stage spans as balanced B/E pairs
    let b = ev.iter().filter(|e| e["ph"] == "B").count();
    let e = ev.iter().filter(|e| e["ph"] == "E").count();
    assert!(b >= 5 && b == e, "{b} B, {e} E");
}

#[test]
fn profile_reconstruct_table_and_trace() {
    let d = scratch_dir("profile_rec");
    write_tiny_model_dir(&d, false, 4, 32, 16, &[8, 4, 4], 3).unwrap();
    write_f32(
        &d.join("cond.safetensors"),
        &[("cond", &[1, 9, 16], &Rng::new(1).normals(9 * 16))],
    )
    .unwrap();
    std::fs::write(
        d.join("contacts.txt"),
        "0.30 -0.20 0.10\n-0.25 0.30 -0.30\n",
    )
    .unwrap();
    let (ts, jts) = profile_reconstruct(&d, "ts", false);
    check(&ts, &jts);
    let (wall, jwall) = profile_reconstruct(&d, "wall", true);
    check(&wall, &jwall);
    assert!(wall.clock.contains("wall clock"), "{}", wall.clock);
    // the same run: the same dispatches whichever clock timed them
    let calls = |t: &Table| -> BTreeMap<String, usize> {
        t.kernels.iter().map(|(k, v)| (k.clone(), v.0)).collect()
    };
    assert_eq!(calls(&ts), calls(&wall));
}

#[test]
fn profile_needs_a_command() {
    let o = Command::new(env!("CARGO_BIN_EXE_contactgen"))
        .args(["profile", "--trace", "x.json"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("profile needs a command"));
}

#[test]
fn bench_kernels_refuses_an_unknown_family() {
    let o = Command::new(env!("CARGO_BIN_EXE_contactgen"))
        .args(["bench", "kernels", "--only", "matmul,softmax"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("unknown kernel family 'softmax'") && err.contains("linear_bwd"),
        "{err}"
    );
}
