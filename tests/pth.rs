//! The PyTorch `.pth` reader against the same state dict stored as safetensors.

mod common;

use contactgen::weights::pth::{read_pth, read_pth_bytes, PthData};
use std::collections::HashMap;
use std::path::Path;

/// A tiny F32-only safetensors reader (8-byte LE header length, JSON header, offsets relative to
/// the end of the header), in file order of the data offsets.
fn read_st(path: &Path) -> HashMap<String, (Vec<usize>, Vec<f32>)> {
    let bytes = std::fs::read(path).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let base = 8 + n;
    let mut out = HashMap::new();
    for (k, v) in header.as_object().unwrap() {
        if k == "__metadata__" {
            continue;
        }
        assert_eq!(v["dtype"], "F32", "{k}");
        let shape = v["shape"]
            .as_array()
            .unwrap()
            .iter()
            .map(|d| d.as_u64().unwrap() as usize)
            .collect();
        let off = v["data_offsets"].as_array().unwrap();
        let (a, b) = (
            off[0].as_u64().unwrap() as usize,
            off[1].as_u64().unwrap() as usize,
        );
        let data = bytes[base + a..base + b]
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect();
        out.insert(k.clone(), (shape, data));
    }
    out
}

#[test]
fn hub_pth_equals_safetensors() {
    let pth = read_pth(&common::fixture("dinov2_tiny_hub.pth")).unwrap();
    let st = read_st(&common::fixture("dinov2_tiny_hub.safetensors"));
    assert_eq!(pth.len(), 36);
    assert_eq!(pth.len(), st.len());
    for t in &pth {
        let (shape, data) = st
            .get(&t.name)
            .unwrap_or_else(|| panic!("{} not in the safetensors file", t.name));
        assert_eq!(&t.shape, shape, "{}", t.name);
        let PthData::F32(v) = &t.data else {
            panic!("{} is not F32", t.name)
        };
        assert_eq!(v, data, "{}", t.name);
    }
    assert_eq!(pth[0].name, "cls_token");
    let qkv = pth
        .iter()
        .find(|t| t.name == "blocks.0.attn.qkv.weight")
        .unwrap();
    assert_eq!(qkv.shape, vec![192, 64]);
}

#[test]
fn truncated_and_corrupt_files_are_errors() {
    let path = common::fixture("dinov2_tiny_hub.pth");
    let bytes = std::fs::read(&path).unwrap();
    // Truncations: the zip directory is at the end, so every proper prefix must fail cleanly.
    let mut cuts: Vec<usize> = (0..64).collect();
    cuts.extend((64..bytes.len()).step_by(4099));
    cuts.push(bytes.len() - 1);
    for n in cuts {
        assert!(
            read_pth_bytes(&bytes[..n]).is_err(),
            "prefix of {n} bytes accepted"
        );
    }
    // Byte flips in the pickle (entry 0, stored at the start): Ok or Err, never a panic.
    let mut n_err = 0;
    for i in 0..3100 {
        let mut b = bytes.clone();
        b[40 + i] ^= 0x5a;
        if read_pth_bytes(&b).is_err() {
            n_err += 1;
        }
    }
    assert!(n_err > 100, "only {n_err} corruptions detected");
    // Other inputs.
    let e = read_pth_bytes(b"hello").unwrap_err();
    assert!(e.contains("not a PyTorch"), "{e}");
    let e = read_pth_bytes(&[0x80, 0x02, b'}', b'.']).unwrap_err();
    assert!(e.contains("legacy"), "{e}");
    let dir = common::scratch_dir("pth_bad");
    let p = dir.join("bad.pth");
    std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
    let e = read_pth(&p).unwrap_err().to_string();
    assert!(e.contains("bad.pth"), "{e}");
}

/// A stored (method 0, or `method` as given) zip of `(name, bytes)` entries; CRCs are left 0
/// (the reader does not check them).
fn zip(entries: &[(&str, Vec<u8>)], method: u16) -> Vec<u8> {
    let mut out = Vec::new();
    let mut cd = Vec::new();
    for (name, data) in entries {
        let off = out.len() as u32;
        let mut hdr = Vec::new();
        hdr.extend_from_slice(&0x0403_4b50u32.to_le_bytes());
        hdr.extend_from_slice(&[20, 0, 0, 0]);
        hdr.extend_from_slice(&method.to_le_bytes());
        hdr.extend_from_slice(&[0; 8]); // time, date, crc
        hdr.extend_from_slice(&(data.len() as u32).to_le_bytes());
        hdr.extend_from_slice(&(data.len() as u32).to_le_bytes());
        hdr.extend_from_slice(&(name.len() as u16).to_le_bytes());
        hdr.extend_from_slice(&0u16.to_le_bytes());
        out.extend_from_slice(&hdr);
        out.extend_from_slice(name.as_bytes());
        out.extend_from_slice(data);
        cd.extend_from_slice(&0x0201_4b50u32.to_le_bytes());
        cd.extend_from_slice(&[20, 0, 20, 0, 0, 0]);
        cd.extend_from_slice(&method.to_le_bytes());
        cd.extend_from_slice(&[0; 8]);
        cd.extend_from_slice(&(data.len() as u32).to_le_bytes());
        cd.extend_from_slice(&(data.len() as u32).to_le_bytes());
        cd.extend_from_slice(&(name.len() as u16).to_le_bytes());
        cd.extend_from_slice(&[0; 12]); // extra, comment, disk, int attr, ext attr
        cd.extend_from_slice(&off.to_le_bytes());
        cd.extend_from_slice(name.as_bytes());
    }
    let cd_off = out.len() as u32;
    out.extend_from_slice(&cd);
    out.extend_from_slice(&0x0605_4b50u32.to_le_bytes());
    out.extend_from_slice(&[0; 4]);
    out.extend_from_slice(&(entries.len() as u16).to_le_bytes());
    out.extend_from_slice(&(entries.len() as u16).to_le_bytes());
    out.extend_from_slice(&(cd.len() as u32).to_le_bytes());
    out.extend_from_slice(&cd_off.to_le_bytes());
    out.extend_from_slice(&[0, 0]);
    out
}

/// Pickle opcodes for the tests.
fn s(out: &mut Vec<u8>, v: &str) {
    out.push(b'X');
    out.extend_from_slice(&(v.len() as u32).to_le_bytes());
    out.extend_from_slice(v.as_bytes());
}
fn int(out: &mut Vec<u8>, v: u32) {
    out.push(b'J');
    out.extend_from_slice(&v.to_le_bytes());
}
fn tup(out: &mut Vec<u8>, v: &[u32]) {
    out.push(b'(');
    for &x in v {
        int(out, x);
    }
    out.push(b't');
}

/// One `_rebuild_tensor_v2` call: storage `key` of `ty`, `numel`, offset, size, stride.
fn tensor(out: &mut Vec<u8>, ty: &str, key: &str, numel: u32, off: u32, size: &[u32], st: &[u32]) {
    out.extend_from_slice(b"ctorch._utils\n_rebuild_tensor_v2\n(");
    out.push(b'(');
    s(out, "storage");
    out.extend_from_slice(format!("ctorch\n{ty}\n").as_bytes());
    s(out, key);
    s(out, "cpu");
    int(out, numel);
    out.extend_from_slice(b"tQ");
    int(out, off);
    tup(out, size);
    tup(out, st);
    out.push(0x89);
    out.extend_from_slice(b"ccollections\nOrderedDict\n)R");
    out.extend_from_slice(b"tR");
}

#[test]
fn dtypes_strides_and_ordered_dict() {
    // OrderedDict with: a transposed F32 view, an F16 tensor with an offset, a BF16 tensor; then
    // BUILD with a `_metadata`-like state, as model.state_dict() pickles.
    let mut p = vec![0x80, 2];
    p.extend_from_slice(b"ccollections\nOrderedDict\n)Rq\x00(");
    s(&mut p, "a.t");
    tensor(&mut p, "FloatStorage", "0", 6, 0, &[3, 2], &[1, 3]);
    s(&mut p, "b.half");
    tensor(&mut p, "HalfStorage", "1", 5, 1, &[2, 2], &[2, 1]);
    s(&mut p, "c.bf16");
    tensor(&mut p, "BFloat16Storage", "2", 3, 0, &[3], &[1]);
    p.push(b'u');
    p.push(b'}');
    s(&mut p, "_metadata");
    p.push(b'}');
    p.extend_from_slice(b"sb.");
    let f32s: Vec<u8> = [0f32, 1., 2., 3., 4., 5.]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let f16s: Vec<u8> = [9f32, 1.5, -2., 0.25, 7.]
        .iter()
        .flat_map(|&v| half::f16::from_f32(v).to_bits().to_le_bytes())
        .collect();
    let bf16s: Vec<u8> = [1f32, -3., 0.5]
        .iter()
        .flat_map(|&v| half::bf16::from_f32(v).to_bits().to_le_bytes())
        .collect();
    let file = zip(
        &[
            ("m/data.pkl", p.clone()),
            ("m/byteorder", b"little".to_vec()),
            ("m/data/0", f32s.clone()),
            ("m/data/1", f16s.clone()),
            ("m/data/2", bf16s.clone()),
        ],
        0,
    );
    let t = read_pth_bytes(&file).unwrap();
    let names: Vec<&str> = t.iter().map(|t| t.name.as_str()).collect();
    assert_eq!(names, ["a.t", "b.half", "c.bf16"]);
    // [3,2] with stride [1,3] over 0..6: rows (0,3), (1,4), (2,5).
    assert_eq!(t[0].shape, vec![3, 2]);
    assert_eq!(t[0].data, PthData::F32(vec![0., 3., 1., 4., 2., 5.]));
    assert_eq!(t[1].data.to_f32(), vec![1.5, -2., 0.25, 7.]);
    assert!(matches!(t[1].data, PthData::F16(_)));
    assert_eq!(t[1].data.host_data().dtype(), contactgen::DType::F16);
    assert_eq!(t[1].data.host_data().len(), 4);
    assert_eq!(t[2].data, PthData::F32(vec![1., -3., 0.5]));

    // A compressed entry, a big-endian file, a missing storage, a storage too small.
    let deflated = zip(&[("m/data.pkl", p.clone()), ("m/data/0", f32s.clone())], 8);
    let e = read_pth_bytes(&deflated).unwrap_err();
    assert!(e.contains("compressed") && e.contains("deflate"), "{e}");
    let be = zip(
        &[("m/data.pkl", p.clone()), ("m/byteorder", b"big".to_vec())],
        0,
    );
    assert!(read_pth_bytes(&be).unwrap_err().contains("byteorder"));
    let missing = zip(&[("m/data.pkl", p.clone()), ("m/data/0", f32s.clone())], 0);
    let e = read_pth_bytes(&missing).unwrap_err();
    assert!(e.contains("m/data/1") && e.contains("missing"), "{e}");
    let small = zip(
        &[
            ("m/data.pkl", p.clone()),
            ("m/data/0", f32s[..20].to_vec()),
            ("m/data/1", f16s.clone()),
            ("m/data/2", bf16s.clone()),
        ],
        0,
    );
    let e = read_pth_bytes(&small).unwrap_err();
    assert!(e.contains("\"a.t\"") && e.contains("bytes"), "{e}");
    // Unsupported element type.
    let mut q = vec![0x80, 2, b'}', b'('];
    s(&mut q, "n");
    tensor(&mut q, "LongStorage", "0", 1, 0, &[1], &[1]);
    q.extend_from_slice(b"u.");
    let long = zip(&[("m/data.pkl", q), ("m/data/0", vec![0; 8])], 0);
    let e = read_pth_bytes(&long).unwrap_err();
    assert!(e.contains("LongStorage"), "{e}");
    // A stride that reaches past the storage.
    let mut q = vec![0x80, 2, b'}', b'('];
    s(&mut q, "x");
    tensor(&mut q, "FloatStorage", "0", 6, 2, &[3, 2], &[2, 1]);
    q.extend_from_slice(b"u.");
    let past = zip(&[("m/data.pkl", q), ("m/data/0", f32s)], 0);
    let e = read_pth_bytes(&past).unwrap_err();
    assert!(e.contains("past its storage"), "{e}");
}
