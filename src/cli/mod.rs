//! The command line. `run` dispatches to one module per subcommand.

pub mod args;
pub mod backend_choice;
pub mod bench_kernels;
pub mod bench_model;
pub mod bench_stage2;
pub mod bench_synthetic;
pub mod devices;
pub mod forward;
pub mod forward_stage2;
pub mod geometry;
pub mod inspect;
pub mod profile;
pub mod reconstruct;
pub mod train;
pub mod train_tools;

use crate::{Error, Result};

pub const USAGE: &str = "\
contactgen — contact-guided 3D reconstruction (TRELLIS/Amodal3R stage 1 on wgpu)

usage: contactgen <command> [options]

commands:
  reconstruct   image/condition + contacts → mesh, occupancy, report
  forward       run one checkpoint on a safetensors file of inputs
  inspect       print a checkpoint's class, args, parameters and layout check
  eval          metrics of a predicted mesh against a ground truth
  contacts      contact point tools (fps, transform)
  mesh          occupancy logits → mesh
  devices       list GPU adapters
  bench         benchmarks (kernels, model, eval, reconstruct, synthetic)
  profile       run another command with per-kernel GPU timing (table, --trace FILE.json)
  train         train the SS VAE or the flow DiT + image encoder (vae|flow --config --out)
";

/// Run the command line `args` (without the program name); returns the exit code.
pub fn run(args: &[String]) -> Result<i32> {
    let Some(cmd) = args.first() else {
        print!("{USAGE}");
        return Ok(2);
    };
    let rest = &args[1..];
    match cmd.as_str() {
        "help" | "--help" | "-h" => {
            print!("{USAGE}");
            Ok(0)
        }
        "forward" => forward::run(rest),
        "reconstruct" => reconstruct::run(rest),
        "inspect" => inspect::run(rest),
        "devices" => devices::run(rest),
        "bench" => bench(rest),
        "profile" => profile::run(rest),
        "eval" => geometry::eval(rest),
        "contacts" => geometry::contacts(rest),
        "mesh" => geometry::mesh(rest),
        "train" => train::run(rest),
        other => Err(Error::usage(format!("unknown command {other:?}\n{USAGE}"))),
    }
}

/// `bench <what>`: dispatch on the first positional word.
fn bench(rest: &[String]) -> Result<i32> {
    const KNOWN: &str = "kernels, model, reconstruct, eval, synthetic";
    match rest.first().map(|s| s.as_str()) {
        Some("kernels") => bench_kernels::run(&rest[1..]),
        Some("model") => bench_model::run_model(&rest[1..]),
        Some("reconstruct") => bench_model::run_reconstruct(&rest[1..]),
        Some("eval") => geometry::bench_eval(&rest[1..]),
        Some("synthetic") => bench_synthetic::run(&rest[1..]),
        Some(other) => Err(Error::usage(format!(
            "unknown bench {other:?}; known: {KNOWN}"
        ))),
        None => Err(Error::usage(format!(
            "bench needs a subcommand; known: {KNOWN}"
        ))),
    }
}
