//! The four upstream fixture checkpoints open, their layouts equal the expected layout exactly,
//! and the released-size layouts reproduce the spec's counts and file sizes.

mod common;

use common::fixture;
use contactgen::weights::config::ModelConfig;
use contactgen::weights::layout::{expected_layout, predicted_file_size, Expected};
use contactgen::weights::safetensors::{self as st, FileDType, HostTensor, SafeTensors};
use contactgen::weights::{Checkpoint, FlowConfig, VaeConfig};
use contactgen::HostData;
use serde_json::json;
use std::path::Path;

const NAMES: [&str; 4] = ["tiny_flow", "tiny_amodal_flow", "tiny_dec", "tiny_enc"];

fn cfg(v: serde_json::Value) -> ModelConfig {
    ModelConfig::from_json(Path::new("test.json"), &v).unwrap()
}

#[test]
fn fixtures_open_and_match_layout_exactly() {
    for name in NAMES {
        let ck = Checkpoint::open(&fixture(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
        let exp = expected_layout(&ck.config);
        assert_eq!(exp.len(), ck.st.len(), "{name}: tensor count");
        for e in &exp {
            let t = ck.get(&e.key).unwrap();
            assert_eq!(t.shape, e.shape.as_slice(), "{name}: {}", e.key);
            assert_eq!(t.dtype, e.dtype, "{name}: dtype of {}", e.key);
            assert_eq!(t.bytes.len(), e.numel() * e.dtype.size());
        }
        // The writer's layout rule (F32 first, then by name) reproduces the fixture size.
        let size = std::fs::metadata(fixture(&format!("{name}.safetensors")))
            .unwrap()
            .len();
        assert_eq!(predicted_file_size(&exp), size, "{name}: predicted size");
        assert_eq!(ck.bytes(), size);
        let (f16, bf16, f32) = ck.dtype_mix();
        assert_eq!(bf16, 0);
        assert_eq!(f16 + f32, ck.param_count());
        assert!(f16 > 0 && f32 > 0, "{name}: mixed dtypes expected");
    }
}

#[test]
fn fixture_configs_parse() {
    let ck = Checkpoint::open(&fixture("tiny_amodal_flow")).unwrap();
    let ModelConfig::Flow(f) = &ck.config else {
        panic!("not a flow")
    };
    assert!(f.amodal);
    assert_eq!(
        (f.model_channels, f.cond_channels, f.num_blocks, f.num_heads),
        (64, 32, 4, 4)
    );
    assert_eq!((f.head_dim(), f.mlp_hidden(), f.tokens()), (16, 256, 4096));
    assert!(f.qk_rms_norm && !f.qk_rms_norm_cross && f.use_fp16);
    // extension forms are accepted
    let ck2 = Checkpoint::open(&fixture("tiny_dec.json")).unwrap();
    let ModelConfig::Decoder(v) = &ck2.config else {
        panic!("not a decoder")
    };
    assert_eq!((v.in_channels, v.out_channels), (8, 1));
    assert_eq!(v.channels, vec![32, 16, 8]);
    let ck3 = Checkpoint::open(&fixture("tiny_enc.safetensors")).unwrap();
    let ModelConfig::Encoder(v) = &ck3.config else {
        panic!("not an encoder")
    };
    assert_eq!(
        (v.in_channels, v.out_channels, v.norm_type.as_str()),
        (1, 16, "layer")
    );
}

#[test]
fn tensor_conversion_f16_kept_f32_exact() {
    let ck = Checkpoint::open(&fixture("tiny_flow")).unwrap();
    let t = ck.get("blocks.0.mlp.mlp.0.weight").unwrap();
    assert_eq!(t.dtype, FileDType::F16);
    let HostTensor::F16(h) = t.to_host() else {
        panic!("F16 must stay F16")
    };
    let f = t.to_f32();
    assert_eq!(h.len(), 256 * 64);
    assert!(h.iter().zip(&f).all(|(a, b)| a.to_f32() == *b));
    assert!(f.iter().any(|v| *v != 0.0));
    let p = ck.get("pos_emb").unwrap();
    let HostTensor::F32(pv) = p.to_host() else {
        panic!("F32 must be F32")
    };
    // APE row 0 = coordinate (0,0,0): per axis 10 sines (0) then 10 cosines (1), then 4 zero pads.
    let mut row0 = Vec::new();
    for _ in 0..3 {
        row0.extend([0.0f32; 10]);
        row0.extend([1.0f32; 10]);
    }
    row0.extend([0.0f32; 4]);
    assert_eq!(&pv[..64], row0.as_slice());
}

#[test]
fn writer_roundtrips_fixture_byte_for_byte() {
    for name in NAMES {
        let path = fixture(&format!("{name}.safetensors"));
        let orig = std::fs::read(&path).unwrap();
        let s = SafeTensors::open(&path).unwrap();
        let names: Vec<String> = s.names().map(String::from).collect();
        let hosts: Vec<(String, Vec<usize>, HostTensor)> = names
            .iter()
            .map(|n| {
                let t = s.tensor(n).unwrap();
                (n.clone(), t.shape.to_vec(), t.to_host())
            })
            .collect();
        let list: Vec<(&str, &[usize], HostData<'_>)> = hosts
            .iter()
            .map(|(n, sh, h)| (n.as_str(), sh.as_slice(), h.as_host_data()))
            .collect();
        let bytes = st::to_bytes(&list).unwrap();
        assert!(
            bytes == orig,
            "{name}: rewritten file differs from the fixture"
        );
    }
}

#[test]
fn bf16_reads_as_exact_f32_and_write_f32_roundtrips() {
    let dir = common::scratch_dir("weights_bf16");
    // hand-built BF16 file: values 1.0, -2.5, 3.140625 (exact in bf16)
    let vals = [1.0f32, -2.5, 3.140625];
    let mut data = Vec::new();
    for v in vals {
        data.extend_from_slice(&half::bf16::from_f32(v).to_le_bytes());
    }
    let h = r#"{"x":{"dtype":"BF16","shape":[3],"data_offsets":[0,6]}}"#;
    let mut f = (h.len() as u64).to_le_bytes().to_vec();
    f.extend_from_slice(h.as_bytes());
    f.extend_from_slice(&data);
    let s = SafeTensors::from_bytes(&dir.join("b.safetensors"), f).unwrap();
    let t = s.tensor("x").unwrap();
    assert_eq!(t.dtype, FileDType::BF16);
    assert_eq!(t.to_host(), HostTensor::F32(vals.to_vec()));

    let p = dir.join("o.safetensors");
    st::write_f32(&p, &[("b", &[2, 1], &[5.0, 6.0]), ("a", &[3], &vals)]).unwrap();
    let s = SafeTensors::open(&p).unwrap();
    assert_eq!(s.names().collect::<Vec<_>>(), vec!["a", "b"]);
    assert_eq!(s.tensor("b").unwrap().to_f32(), vec![5.0, 6.0]);
    assert_eq!(s.tensor("a").unwrap().shape, &[3]);
    assert!(s.metadata().is_none());
    assert!(
        st::write_f32(&p, &[("a", &[2], &[1.0])]).is_err(),
        "length mismatch"
    );
    assert!(st::write_f32(&p, &[("a", &[1], &[1.0]), ("a", &[1], &[1.0])]).is_err());
}

#[test]
fn unsupported_dtype_is_named_but_file_opens() {
    let s = SafeTensors::open(&fixture("tiny_sampler_io.safetensors")).unwrap();
    let e = s.tensor("t_seq").unwrap_err().to_string();
    assert!(e.contains("unsupported dtype F64 for tensor t_seq"), "{e}");
    let t = s.to_f64("t_seq").unwrap();
    assert_eq!(t.len(), 13);
    assert!((t[0] - 1.0).abs() < 1e-12 && t[12].abs() < 1e-12, "{t:?}");
    let e = s.tensor("nope").unwrap_err().to_string();
    assert!(
        e.contains("tiny_sampler_io.safetensors") && e.contains("nope"),
        "{e}"
    );
}

fn count(l: &[Expected], dt: FileDType) -> usize {
    l.iter().filter(|e| e.dtype == dt).map(|e| e.numel()).sum()
}

fn released_flow(class: &str) -> FlowConfig {
    let ModelConfig::Flow(f) = cfg(json!({"name": class, "args": {
        "resolution": 16, "in_channels": 8, "out_channels": 8, "model_channels": 1024,
        "cond_channels": 1024, "num_blocks": 24, "num_heads": 16, "mlp_ratio": 4,
        "patch_size": 1, "pe_mode": "ape", "qk_rms_norm": true, "use_fp16": true}}))
    else {
        panic!()
    };
    f
}

#[test]
fn released_flow_layout_counts_and_size() {
    let f = released_flow("SparseStructureFlowModel");
    let l = expected_layout(&ModelConfig::Flow(f.clone()));
    assert_eq!(l.len(), 489);
    let total: usize = l.iter().map(|e| e.numel()).sum();
    assert_eq!(total, 555_543_560 + 4_194_304);
    let blk: Vec<&Expected> = l
        .iter()
        .filter(|e| e.key.starts_with("blocks.3."))
        .collect();
    assert_eq!(blk.len(), 20);
    let b16: usize = blk
        .iter()
        .filter(|e| e.dtype == FileDType::F16)
        .map(|e| e.numel())
        .sum();
    let b32: usize = blk
        .iter()
        .filter(|e| e.dtype == FileDType::F32)
        .map(|e| e.numel())
        .sum();
    assert_eq!((b16, b32), (23_088_128, 4_096));
    assert_eq!(predicted_file_size(&l), 1_130_770_840);

    let a = released_flow("SparseStructureFlowModelMaskAsCondWeighted");
    let la = expected_layout(&ModelConfig::Flow(a));
    let ta: usize = la.iter().map(|e| e.numel()).sum();
    assert_eq!(ta - total, 24 * 4_198_400);
    assert_eq!(la.len(), 489 + 24 * 6);
}

#[test]
fn released_vae_layout_counts_and_size() {
    let dec = cfg(
        json!({"name": "SparseStructureDecoder", "args": {"out_channels": 1,
        "latent_channels": 8, "num_res_blocks": 2, "num_res_blocks_middle": 2,
        "channels": [512, 128, 32], "use_fp16": true}}),
    );
    let l = expected_layout(&dec);
    assert_eq!(l.len(), 74);
    assert_eq!(count(&l, FileDType::F16), 73_549_696);
    assert_eq!(count(&l, FileDType::F32), 121_505);
    assert_eq!(predicted_file_size(&l), 147_591_972);

    let enc = cfg(
        json!({"name": "SparseStructureEncoder", "args": {"in_channels": 1,
        "latent_channels": 8, "num_res_blocks": 2, "num_res_blocks_middle": 2,
        "channels": [32, 128, 512], "use_fp16": true}}),
    );
    let l = expected_layout(&enc);
    assert_eq!(l.len(), 74);
    assert_eq!(count(&l, FileDType::F16), 59_065_600);
    assert_eq!(count(&l, FileDType::F32), 232_592);
    assert_eq!(predicted_file_size(&l), 119_068_016);
    let ModelConfig::Encoder(VaeConfig { out_channels, .. }) = enc else {
        panic!()
    };
    assert_eq!(out_channels, 16);
}

#[test]
fn fp32_config_and_cross_rms_norm_layout() {
    let ModelConfig::Flow(mut f) = cfg(json!({"name": "SparseStructureFlowModel", "args": {
        "resolution": 8, "in_channels": 8, "out_channels": 8, "model_channels": 128,
        "cond_channels": 64, "num_blocks": 1, "patch_size": 1, "qk_rms_norm_cross": true}}))
    else {
        panic!()
    };
    // defaults: num_heads from num_head_channels 64, qk_rms_norm false, fp32, mlp_ratio 4
    assert_eq!((f.num_heads, f.head_dim(), f.mlp_hidden()), (2, 64, 512));
    assert!(!f.use_fp16 && !f.qk_rms_norm && f.qk_rms_norm_cross);
    let l = expected_layout(&ModelConfig::Flow(f.clone()));
    assert!(l.iter().all(|e| e.dtype == FileDType::F32));
    let g: Vec<&Expected> = l.iter().filter(|e| e.key.contains("rms_norm")).collect();
    assert_eq!(g.len(), 2);
    assert_eq!(g[0].key, "blocks.0.cross_attn.q_rms_norm.gamma");
    assert_eq!(g[0].shape, vec![2, 64]);
    assert!(l
        .iter()
        .any(|e| e.key == "pos_emb" && e.shape == vec![512, 128]));
    f.use_fp16 = true;
    let l = expected_layout(&ModelConfig::Flow(f));
    let k = l
        .iter()
        .find(|e| e.key == "blocks.0.cross_attn.to_kv.weight")
        .unwrap();
    assert_eq!((k.shape.clone(), k.dtype), (vec![256, 64], FileDType::F16));
}

fn cfg_err(v: serde_json::Value) -> String {
    ModelConfig::from_json(Path::new("m.json"), &v)
        .unwrap_err()
        .to_string()
}

#[test]
fn bad_configs_are_refused_clearly() {
    let base = json!({"resolution": 16, "in_channels": 8, "out_channels": 8, "model_channels": 64,
        "cond_channels": 32, "num_blocks": 2, "num_heads": 4, "patch_size": 1});
    let with = |k: &str, v: serde_json::Value| {
        let mut a = base.clone();
        a[k] = v;
        json!({"name": "SparseStructureFlowModel", "args": a})
    };
    let e = cfg_err(with("patch_size", json!(2)));
    assert!(
        e.contains("m.json") && e.contains("patch_size 2 not supported"),
        "{e}"
    );
    let mut no_patch = base.clone();
    no_patch.as_object_mut().unwrap().remove("patch_size");
    let e = cfg_err(json!({"name": "SparseStructureFlowModel", "args": no_patch}));
    assert!(
        e.contains("patch_size 2 not supported"),
        "default patch 2: {e}"
    );
    assert!(cfg_err(with("pe_mode", json!("rope"))).contains("pe_mode \"rope\" not supported"));
    assert!(cfg_err(with("share_mod", json!(true))).contains("share_mod"));
    assert!(cfg_err(with("num_heads", json!(5))).contains("not divisible"));
    assert!(cfg_err(with("num_blocks", json!("x"))).contains("num_blocks"));
    assert!(cfg_err(with("bogus", json!(1))).contains("unknown argument \"bogus\""));
    let mut a = base.clone();
    a.as_object_mut().unwrap().remove("model_channels");
    let e = cfg_err(json!({"name": "SparseStructureFlowModel", "args": a}));
    assert!(
        e.contains("missing required argument \"model_channels\""),
        "{e}"
    );
    let e = cfg_err(json!({"name": "SLatFlowModel", "args": base}));
    assert!(
        e.contains("m.json") && e.contains("unknown model class \"SLatFlowModel\""),
        "{e}"
    );
    assert!(cfg_err(json!({"args": {}})).contains("\"name\""));
    assert!(cfg_err(json!({"name": "SparseStructureDecoder"})).contains("\"args\""));
    // Amodal3R accepts its unused mask_cond_type; TRELLIS does not know it.
    let mut a = base.clone();
    a["mask_cond_type"] = json!("weighted");
    let ok = ModelConfig::from_json(
        Path::new("m.json"),
        &json!({"name": "SparseStructureFlowModelMaskAsCondWeighted", "args": a.clone()}),
    );
    assert!(ok.is_ok());
    assert!(
        cfg_err(json!({"name": "SparseStructureFlowModel", "args": a})).contains("mask_cond_type")
    );
    let e = cfg_err(
        json!({"name": "SparseStructureDecoder", "args": {"out_channels": 1,
        "latent_channels": 8, "num_res_blocks": 2, "channels": [], "norm_type": "layer"}}),
    );
    assert!(e.contains("channels"), "{e}");
    let e = cfg_err(
        json!({"name": "SparseStructureEncoder", "args": {"in_channels": 1,
        "latent_channels": 8, "num_res_blocks": 2, "channels": [8], "norm_type": "group"}}),
    );
    assert!(e.contains("norm_type \"group\" not supported"), "{e}");
}
