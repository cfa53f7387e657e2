//! Checkpoint reading: `<name>.json` + `<name>.safetensors` (F16 / BF16 / F32, memory-mapped),
//! checked key by key against the model the JSON names before any GPU work.
//!
//! [`Checkpoint::open`] takes the checkpoint path without extension, as upstream names models
//! (`ckpts/ss_flow_img_dit_L_16l8_fp16`); a path ending in `.json` or `.safetensors` is accepted
//! too. Float dtypes are interchangeable on load (upstream `load_state_dict` casts to the
//! parameter's dtype), so an F32 tensor where the release has F16 loads fine; any other dtype,
//! a missing or unexpected key, or a wrong shape is an error naming the file and the tensor.

pub mod config;
pub mod layout;
pub mod pth;
pub mod safetensors;

pub use config::{FlowConfig, ModelConfig, VaeConfig};
pub use layout::{expected_layout, Expected};
pub use safetensors::{FileDType, HostTensor, SafeTensors, TensorView};

use crate::{Error, Result};
use std::ffi::OsString;
use std::path::{Path, PathBuf};

/// A checkpoint: its parsed config and its memory-mapped, layout-checked tensors.
#[derive(Debug)]
pub struct Checkpoint {
    pub json_path: PathBuf,
    pub st: SafeTensors,
    pub config: ModelConfig,
    /// The whole JSON file as read (`{"name", "args"}`).
    pub raw_args: serde_json::Value,
}

/// `ckpt` with a `.json`/`.safetensors` extension stripped (other extensions are kept, since
/// upstream names may contain dots), and the two file paths.
pub fn checkpoint_paths(ckpt: &Path) -> (PathBuf, PathBuf, PathBuf) {
    let stem = match ckpt.extension().and_then(|e| e.to_str()) {
        Some("json") | Some("safetensors") => ckpt.with_extension(""),
        _ => ckpt.to_path_buf(),
    };
    let with = |ext: &str| {
        let mut s: OsString = stem.clone().into_os_string();
        s.push(ext);
        PathBuf::from(s)
    };
    let (j, s) = (with(".json"), with(".safetensors"));
    (stem, j, s)
}

impl Checkpoint {
    /// Read `ckpt.json` and `ckpt.safetensors`, build the config and check the layout.
    pub fn open(ckpt: &Path) -> Result<Checkpoint> {
        let (_, json_path, st_path) = checkpoint_paths(ckpt);
        let (config, raw_args) = ModelConfig::read(&json_path)?;
        let st = SafeTensors::open(&st_path)?;
        check_layout(&st, &expected_layout(&config))?;
        Ok(Checkpoint {
            json_path,
            st,
            config,
            raw_args,
        })
    }

    /// A tensor by key (error naming the file and key when missing).
    pub fn get(&self, key: &str) -> Result<TensorView<'_>> {
        self.st.tensor(key)
    }

    /// See [`SafeTensors::release`]: the tensor's mapped pages leave the resident set.
    pub fn release(&self, key: &str) {
        self.st.release(key)
    }

    /// Elements over all tensors in the file (learnable parameters plus buffers such as the
    /// flow model's `pos_emb`).
    pub fn param_count(&self) -> usize {
        self.st
            .names()
            .filter_map(|n| self.st.info(n).ok())
            .map(|(_, s)| s.iter().product::<usize>())
            .sum()
    }

    /// Size of the safetensors file in bytes.
    pub fn bytes(&self) -> u64 {
        self.st.file_len()
    }

    /// Elements stored as (F16, BF16, F32).
    pub fn dtype_mix(&self) -> (usize, usize, usize) {
        dtype_mix(&self.st)
    }
}

/// Elements stored as (F16, BF16, F32) in `st` (other dtypes are not counted).
pub fn dtype_mix(st: &SafeTensors) -> (usize, usize, usize) {
    let mut m = (0, 0, 0);
    for n in st.names() {
        if let Ok((dt, s)) = st.info(n) {
            let k: usize = s.iter().product();
            match dt {
                "F16" => m.0 += k,
                "BF16" => m.1 += k,
                "F32" => m.2 += k,
                _ => {}
            }
        }
    }
    m
}

/// Everything that differs between a file and an expected layout.
#[derive(Clone, Debug, Default)]
pub struct LayoutReport {
    /// Expected keys absent from the file.
    pub missing: Vec<String>,
    /// File keys the model does not have.
    pub unexpected: Vec<String>,
    /// `tensor T: shape [..] where [..] was expected`, and unreadable dtypes.
    pub mismatched: Vec<String>,
    /// Float tensors stored in another float dtype than the release (accepted on load).
    pub dtype_notes: Vec<String>,
}

impl LayoutReport {
    pub fn is_ok(&self) -> bool {
        self.missing.is_empty() && self.unexpected.is_empty() && self.mismatched.is_empty()
    }

    /// Every problem, one line each (dtype notes excluded).
    pub fn problems(&self) -> Vec<String> {
        let mut v: Vec<String> = self
            .missing
            .iter()
            .map(|k| format!("missing tensor {k}"))
            .collect();
        v.extend(
            self.unexpected
                .iter()
                .map(|k| format!("unexpected tensor {k}")),
        );
        v.extend(self.mismatched.iter().cloned());
        v
    }

    /// One summary line: missing/unexpected keys listed up to 5 each, then all mismatches.
    pub fn summary(&self) -> String {
        fn list(what: &str, v: &[String]) -> Option<String> {
            if v.is_empty() {
                return None;
            }
            let shown: Vec<&str> = v.iter().take(5).map(|s| s.as_str()).collect();
            let more = if v.len() > 5 {
                format!(" and {} more", v.len() - 5)
            } else {
                String::new()
            };
            Some(format!(
                "{} {what} tensor(s): {}{more}",
                v.len(),
                shown.join(", ")
            ))
        }
        let mut parts: Vec<String> = Vec::new();
        parts.extend(list("missing", &self.missing));
        parts.extend(list("unexpected", &self.unexpected));
        let shown: Vec<String> = self.mismatched.iter().take(5).cloned().collect();
        parts.extend(shown);
        if self.mismatched.len() > 5 {
            parts.push(format!("and {} more mismatches", self.mismatched.len() - 5));
        }
        parts.join("; ")
    }
}

/// Compare `st` with `expected` key by key.
pub fn layout_report(st: &SafeTensors, expected: &[Expected]) -> LayoutReport {
    let mut r = LayoutReport::default();
    let want: std::collections::HashMap<&str, &Expected> =
        expected.iter().map(|e| (e.key.as_str(), e)).collect();
    for e in expected {
        let Ok((dt, shape)) = st.info(&e.key) else {
            r.missing.push(e.key.clone());
            continue;
        };
        if shape != e.shape.as_slice() {
            r.mismatched.push(format!(
                "tensor {}: shape {:?} where {:?} was expected",
                e.key, shape, e.shape
            ));
        }
        match FileDType::parse(dt) {
            None => r.mismatched.push(format!(
                "tensor {}: unsupported dtype {dt} ({} expected; only F16, BF16, F32 load)",
                e.key, e.dtype
            )),
            Some(d) if d != e.dtype => r.dtype_notes.push(format!(
                "tensor {}: dtype {d} where the release has {} (accepted, as upstream load_state_dict casts)",
                e.key, e.dtype
            )),
            Some(_) => {}
        }
    }
    for n in st.names() {
        if !want.contains_key(n) {
            r.unexpected.push(n.to_string());
        }
    }
    r
}

/// Error (naming the file and the tensors) unless `st` has exactly the keys and shapes of
/// `expected`, each in a float dtype.
pub fn check_layout(st: &SafeTensors, expected: &[Expected]) -> Result<()> {
    let r = layout_report(st, expected);
    if r.is_ok() {
        Ok(())
    } else {
        Err(Error::format(
            st.path(),
            format!("does not match the model layout: {}", r.summary()),
        ))
    }
}
