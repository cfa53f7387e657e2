//! The command line. `run` dispatches to one module per subcommand.

pub mod args;
pub mod geometry;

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
  bench         benchmarks (kernels, model, eval, reconstruct)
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
        "eval" => geometry::eval(rest),
        "contacts" => geometry::contacts(rest),
        "mesh" => geometry::mesh(rest),
        other => {
            let _ = rest;
            Err(Error::usage(format!("unknown command {other:?}\n{USAGE}")))
        }
    }
}
