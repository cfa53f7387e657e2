//! Checkpoint reading: `<name>.json` + `<name>.safetensors` (F16 / BF16 / F32, memory-mapped),
//! checked key by key against the model the JSON names before any GPU work.

pub mod pth;
