//! Corrupted checkpoints: every error names the file and the tensor; no byte input panics.

mod common;

use common::{fixture, scratch_dir};
use contactgen::weights::safetensors::SafeTensors;
use contactgen::weights::Checkpoint;
use std::path::{Path, PathBuf};

/// Copy fixture `name` (json + safetensors) into a fresh scratch dir; returns the stem.
fn copy(name: &str, dir: &str) -> PathBuf {
    let d = scratch_dir(dir);
    for ext in ["json", "safetensors"] {
        std::fs::copy(
            fixture(&format!("{name}.{ext}")),
            d.join(format!("{name}.{ext}")),
        )
        .unwrap();
    }
    d.join(name)
}

fn st_path(stem: &Path) -> PathBuf {
    PathBuf::from(format!("{}.safetensors", stem.display()))
}

/// (header JSON, data) of a safetensors file.
fn split(bytes: &[u8]) -> (String, Vec<u8>) {
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    (
        String::from_utf8(bytes[8..8 + n].to_vec()).unwrap(),
        bytes[8 + n..].to_vec(),
    )
}

fn join(header: &str, data: &[u8]) -> Vec<u8> {
    let mut out = (header.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(data);
    out
}

fn edit_header(stem: &Path, f: impl Fn(&str) -> String) {
    let p = st_path(stem);
    let b = std::fs::read(&p).unwrap();
    let (h, d) = split(&b);
    let new = f(&h);
    assert_ne!(new, h, "the header edit must change something");
    std::fs::write(&p, join(&new, &d)).unwrap();
}

fn open_err(stem: &Path) -> String {
    Checkpoint::open(stem).unwrap_err().to_string()
}

#[test]
fn truncated_file_names_file_and_tensor() {
    let stem = copy("tiny_dec", "weights_bad_trunc");
    let p = st_path(&stem);
    let b = std::fs::read(&p).unwrap();
    std::fs::write(&p, &b[..b.len() - 100]).unwrap();
    let e = open_err(&stem);
    // the last tensor in the data section is middle_block.1.conv2.weight
    assert!(e.contains("tiny_dec.safetensors"), "{e}");
    assert!(
        e.contains("middle_block.1.conv2.weight") && e.contains("past the end"),
        "{e}"
    );
    std::fs::write(&p, &b[..5]).unwrap();
    let e = open_err(&stem);
    assert!(
        e.contains("tiny_dec.safetensors") && e.contains("shorter than the 8-byte"),
        "{e}"
    );
}

#[test]
fn renamed_key_is_missing_and_unexpected() {
    let stem = copy("tiny_flow", "weights_bad_rename");
    edit_header(&stem, |h| {
        h.replace("\"blocks.2.norm2.weight\"", "\"blocks.2.norm9.weight\"")
    });
    let e = open_err(&stem);
    assert!(e.contains("tiny_flow.safetensors"), "{e}");
    assert!(
        e.contains("1 missing tensor(s): blocks.2.norm2.weight"),
        "{e}"
    );
    assert!(
        e.contains("1 unexpected tensor(s): blocks.2.norm9.weight"),
        "{e}"
    );
}

#[test]
fn changed_shape_is_reported() {
    let stem = copy("tiny_flow", "weights_bad_shape");
    // same element count, different shape: passes the byte check, fails the layout
    edit_header(&stem, |h| {
        h.replace(
            "\"blocks.1.self_attn.q_rms_norm.gamma\":{\"dtype\":\"F32\",\"shape\":[4,16]",
            "\"blocks.1.self_attn.q_rms_norm.gamma\":{\"dtype\":\"F32\",\"shape\":[16,4]",
        )
    });
    let e = open_err(&stem);
    assert!(
        e.contains(
            "tensor blocks.1.self_attn.q_rms_norm.gamma: shape [16, 4] where [4, 16] was expected"
        ),
        "{e}"
    );
    // a shape that disagrees with the byte length
    edit_header(&stem, |h| {
        h.replace(
            "\"input_layer.bias\":{\"dtype\":\"F32\",\"shape\":[64]",
            "\"input_layer.bias\":{\"dtype\":\"F32\",\"shape\":[65]",
        )
    });
    let e = open_err(&stem);
    assert!(
        e.contains("tensor input_layer.bias") && e.contains("needs 260"),
        "{e}"
    );
}

#[test]
fn unsupported_dtype_in_layout_is_an_error_float_swap_is_not() {
    let stem = copy("tiny_enc", "weights_bad_dtype");
    // F16 → BF16 (same size): accepted, as upstream load_state_dict casts
    edit_header(&stem, |h| {
        h.replace(
            "\"blocks.0.conv1.bias\":{\"dtype\":\"F16\"",
            "\"blocks.0.conv1.bias\":{\"dtype\":\"BF16\"",
        )
    });
    let ck = Checkpoint::open(&stem).unwrap();
    assert_eq!(ck.dtype_mix().1, 8);
    edit_header(&stem, |h| {
        h.replace(
            "\"blocks.0.conv1.bias\":{\"dtype\":\"BF16\"",
            "\"blocks.0.conv1.bias\":{\"dtype\":\"I16\"",
        )
    });
    let e = open_err(&stem);
    assert!(
        e.contains("tiny_enc.safetensors")
            && e.contains("tensor blocks.0.conv1.bias: unsupported dtype I16"),
        "{e}"
    );
}

#[test]
fn corrupt_header_json_and_lengths() {
    let stem = copy("tiny_enc", "weights_bad_header");
    let p = st_path(&stem);
    let good = std::fs::read(&p).unwrap();
    let (h, d) = split(&good);
    // invalid JSON (same length, so nothing else moves)
    let bad = h.replacen("{\"", "{{", 1);
    std::fs::write(&p, join(&bad, &d)).unwrap();
    let e = open_err(&stem);
    assert!(
        e.contains("tiny_enc.safetensors") && e.contains("not valid JSON"),
        "{e}"
    );
    // header length past EOF
    let mut b = good.clone();
    b[..8].copy_from_slice(&(good.len() as u64).to_le_bytes());
    std::fs::write(&p, &b).unwrap();
    let e = open_err(&stem);
    assert!(
        e.contains("header length") && e.contains("past the end of the file"),
        "{e}"
    );
    // offsets past EOF
    let bad = h.replace(
        "\"data_offsets\":[1792,1824]",
        "\"data_offsets\":[9991792,9991824]",
    );
    assert_ne!(bad, h);
    std::fs::write(&p, join(&bad, &d)).unwrap();
    let e = open_err(&stem);
    assert!(
        e.contains("tensor input_layer.bias") && e.contains("past the end"),
        "{e}"
    );
    // overlapping offsets
    edit_header(&stem, |_| {
        h.replace(
            "\"data_offsets\":[1792,1824]",
            "\"data_offsets\":[1760,1792]",
        )
    });
    let e = open_err(&stem);
    assert!(
        e.contains("overlap") && e.contains("input_layer.bias"),
        "{e}"
    );
}

#[test]
fn bad_json_files() {
    let stem = copy("tiny_dec", "weights_bad_json");
    let jp = PathBuf::from(format!("{}.json", stem.display()));
    let txt = std::fs::read_to_string(&jp).unwrap();
    std::fs::write(
        &jp,
        txt.replace("SparseStructureDecoder", "SparseStructureDecoderXL"),
    )
    .unwrap();
    let e = open_err(&stem);
    assert!(
        e.contains("tiny_dec.json")
            && e.contains("unknown model class \"SparseStructureDecoderXL\""),
        "{e}"
    );
    std::fs::write(&jp, "{\"args\": {}}").unwrap();
    assert!(open_err(&stem).contains("no string \"name\""));
    std::fs::write(&jp, "{not json").unwrap();
    assert!(open_err(&stem).contains("not valid JSON"));
    std::fs::remove_file(&jp).unwrap();
    let e = open_err(&stem);
    assert!(
        e.contains("tiny_dec.json") && e.contains("cannot read"),
        "{e}"
    );
    // a JSON whose model differs from the tensors: the layout error names the safetensors file
    let fewer = txt.replace("\"num_res_blocks\": 2", "\"num_res_blocks\": 1");
    assert_ne!(fewer, txt);
    std::fs::write(&jp, fewer).unwrap();
    let e = open_err(&stem);
    assert!(
        e.contains("tiny_dec.safetensors") && e.contains("unexpected"),
        "{e}"
    );
}

#[test]
fn no_panic_on_truncation_or_flipped_header_bytes() {
    let good = std::fs::read(fixture("tiny_enc.safetensors")).unwrap();
    let n = u64::from_le_bytes(good[..8].try_into().unwrap()) as usize;
    let p = Path::new("fuzz.safetensors");
    // truncate at many lengths: every cut inside the header or the data must fail
    let mut cuts: Vec<usize> = (0..64).collect();
    cuts.extend((64..n + 8).step_by(97));
    cuts.extend((n + 8..good.len()).step_by(4099));
    for &c in &cuts {
        let r = SafeTensors::from_bytes(p, good[..c].to_vec());
        let e = r.expect_err(&format!("cut at {c} must fail")).to_string();
        assert!(e.contains("fuzz.safetensors"), "{e}");
    }
    // flip header bytes: must never panic (may or may not parse)
    let (mut ok, mut err) = (0, 0);
    for i in (0..n + 8).step_by(7) {
        for mask in [0x01u8, 0x20, 0x80, 0xff] {
            let mut b = good.clone();
            b[i] ^= mask;
            match SafeTensors::from_bytes(p, b) {
                Ok(s) => {
                    ok += 1;
                    for name in s.names().map(String::from).collect::<Vec<_>>() {
                        if let Ok(t) = s.tensor(&name) {
                            assert_eq!(t.to_f32().len(), t.numel());
                        }
                    }
                }
                Err(_) => err += 1,
            }
        }
    }
    assert!(err > 0, "flips must be detected");
    // flips inside the space padding still parse
    assert!(ok > 0);
}

#[test]
fn inspect_cli_ok_and_bad_exit_codes() {
    let bin = env!("CARGO_BIN_EXE_contactgen");
    let out = std::process::Command::new(bin)
        .args(["inspect", fixture("tiny_amodal_flow").to_str().unwrap()])
        .output()
        .unwrap();
    let so = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{so}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        so.contains("SparseStructureFlowModelMaskAsCondWeighted"),
        "{so}"
    );
    assert!(so.contains("tensors     113"), "{so}");
    assert!(so.contains("layout      OK"), "{so}");

    let stem = copy("tiny_flow", "weights_bad_cli");
    edit_header(&stem, |h| {
        h.replace(
            "\"blocks.3.mlp.mlp.2.bias\"",
            "\"blocks.3.mlp.mlp.2.bogus\"",
        )
    });
    let out = std::process::Command::new(bin)
        .args(["inspect", stem.to_str().unwrap()])
        .output()
        .unwrap();
    let se = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{se}");
    assert!(
        se.contains("tiny_flow.safetensors: missing tensor blocks.3.mlp.mlp.2.bias"),
        "{se}"
    );
    assert!(
        se.contains("unexpected tensor blocks.3.mlp.mlp.2.bogus"),
        "{se}"
    );

    // a file that cannot be parsed: the error on stderr, exit 1
    let p = st_path(&stem);
    std::fs::write(&p, b"abc").unwrap();
    let out = std::process::Command::new(bin)
        .args(["inspect", p.to_str().unwrap()])
        .output()
        .unwrap();
    let se = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{se}");
    assert!(
        se.contains("tiny_flow.safetensors") && se.contains("shorter than the 8-byte"),
        "{se}"
    );
}
