//! `contactgen forward <CKPT> --inputs IN.safetensors --out OUT.safetensors
//! [--backend auto|gpu|cpu] [--taps all|I,J,..]`: run one checkpoint on named inputs (see
//! [`crate::models::run_forward`]). `--backend` defaults to auto ([`super::backend_choice`]).

use super::args::Args;
use super::backend_choice::{BackendChoice, BackendRequest};
use crate::models::{run_forward, Named, Taps};
use crate::weights::safetensors::{write_f32, SafeTensors};
use crate::weights::Checkpoint;
use crate::{Error, Result};
use std::path::Path;

pub fn run(argv: &[String]) -> Result<i32> {
    let a = Args::parse(argv, &[])?;
    let [ckpt] = a.positional.as_slice() else {
        return Err(Error::usage(
            "forward <CKPT> --inputs IN.safetensors --out OUT.safetensors [--backend auto|gpu|cpu] \
             [--taps all|I,J,..]",
        ));
    };
    let inputs = a.require("inputs")?.to_string();
    let out = a.require("out")?.to_string();
    let request = BackendRequest::parse(a.get("backend").unwrap_or("auto"))?;
    let taps = match a.get("taps") {
        Some(s) => Taps::parse(s)?,
        None => Taps::None,
    };
    a.finish()?;
    // every file check happens before any GPU work (the stage-2 loaders check theirs first too)
    let stage2 = super::forward_stage2::stage2_class(Path::new(ckpt));
    let ck = match stage2 {
        Some(_) => None,
        None => Some(Checkpoint::open(Path::new(ckpt))?),
    };
    let named = read_named(Path::new(&inputs))?;
    let choice = BackendChoice::resolve(request)?;
    choice.announce(false);
    let outputs = crate::with_backend!(choice.kind, |be| match (&ck, &stage2) {
        (Some(ck), _) => run_forward(be, ck, &named, &taps),
        (None, Some(class)) => {
            super::forward_stage2::run_forward_stage2(be, Path::new(ckpt), class, &named, &taps)
        }
        (None, None) => unreachable!("one of the two is set"),
    })?;
    let views: Vec<(&str, &[usize], &[f32])> = outputs
        .iter()
        .map(|n| (n.name.as_str(), n.shape.as_slice(), n.data.as_slice()))
        .collect();
    write_f32(Path::new(&out), &views)?;
    for n in &outputs {
        eprintln!("{} {:?}", n.name, n.shape);
    }
    Ok(0)
}

/// Every tensor of a safetensors file as f32 (integer tensors, e.g. stage 2's I32 `coords`,
/// through their exact f64 values).
pub fn read_named(path: &Path) -> Result<Vec<Named>> {
    let st = SafeTensors::open(path)?;
    let names: Vec<String> = st.names().map(|s| s.to_string()).collect();
    names
        .iter()
        .map(|n| {
            let (dtype, shape) = st.info(n)?;
            let data = if ["F16", "BF16", "F32"].contains(&dtype) {
                st.tensor(n)?.to_f32()
            } else {
                st.to_f64(n)?.iter().map(|&v| v as f32).collect()
            };
            Ok(Named {
                name: n.clone(),
                shape: shape.to_vec(),
                data,
            })
        })
        .collect()
}
