//! PyTorch `.pth` (zip + pickle) state-dict reader, for files written by `torch.save(state_dict)`
//! since PyTorch 1.6 (e.g. the torch-hub `dinov2_vitl14_reg4_pretrain.pth`).
//!
//! Layout: a zip archive (entries STORED, i.e. uncompressed, as `torch.save` writes them; zip64
//! records are understood) holding `<prefix>/data.pkl`, a pickle (protocol 2; the protocol-4
//! opcodes are understood too) of a dict (or `collections.OrderedDict`) name → tensor, and one
//! file `<prefix>/data/<key>` of raw little-endian elements per storage. A tensor is pickled as
//! `torch._utils._rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad,
//! backward_hooks)` where `storage` is the persistent id `('storage', torch.<T>Storage, key,
//! location, numel)`.
//!
//! Element types: `FloatStorage` → [`PthData::F32`], `HalfStorage` → [`PthData::F16`],
//! `BFloat16Storage` → F32 (exact), `DoubleStorage` → F32 (rounded). Other types, compressed
//! entries, big-endian files, the legacy (pre-1.6) format and anything malformed are errors that
//! name the file and what is wrong; no input makes the reader panic.

use crate::{Error, Result};
use std::cell::RefCell;
use std::collections::HashMap;
use std::path::Path;
use std::rc::Rc;

/// One tensor of a state dict: row-major (contiguous) data of `shape`.
#[derive(Clone, Debug, PartialEq)]
pub struct PthTensor {
    pub name: String,
    pub shape: Vec<usize>,
    pub data: PthData,
}

/// Tensor elements: F16 stays F16; BF16 and F64 are converted to F32.
#[derive(Clone, Debug, PartialEq)]
pub enum PthData {
    F32(Vec<f32>),
    F16(Vec<half::f16>),
}

impl PthData {
    pub fn len(&self) -> usize {
        match self {
            PthData::F32(v) => v.len(),
            PthData::F16(v) => v.len(),
        }
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// A borrowed view for [`crate::Backend::upload_weight`].
    pub fn host_data(&self) -> crate::HostData<'_> {
        match self {
            PthData::F32(v) => crate::HostData::F32(v),
            PthData::F16(v) => crate::HostData::F16(v),
        }
    }
    /// The elements as f32 (exact for F16).
    pub fn to_f32(&self) -> Vec<f32> {
        match self {
            PthData::F32(v) => v.clone(),
            PthData::F16(v) => v.iter().map(|x| x.to_f32()).collect(),
        }
    }
}

/// Read every tensor of a `torch.save` state dict, in the file's order.
pub fn read_pth(path: &Path) -> Result<Vec<PthTensor>> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    // SAFETY: the map is read-only and only lives for this call; a file truncated by another
    // process meanwhile is the usual mmap caveat, as for the safetensors reader.
    let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| Error::io(path, e))?;
    // After each tensor is copied out, the mapped pages leave the resident set (see
    // `SafeTensors::release`), so reading peaks at the copies plus about one tensor rather
    // than at the copies plus the whole file.
    let mut release = || {
        // SAFETY: read-only file-backed mapping: DONTNEED only discards clean pages, which are
        // re-read from the file if touched again.
        let _ = unsafe { map.unchecked_advise(memmap2::UncheckedAdvice::DontNeed) };
    };
    read_pth_bytes_with(&map, &mut release).map_err(|m| Error::format(path, m))
}

/// [`read_pth`] on the bytes of a file; the error is a message without the file name.
pub fn read_pth_bytes(bytes: &[u8]) -> std::result::Result<Vec<PthTensor>, String> {
    read_pth_bytes_with(bytes, &mut || {})
}

/// [`read_pth_bytes`], calling `after_each` once each tensor has been copied out.
fn read_pth_bytes_with(
    bytes: &[u8],
    after_each: &mut dyn FnMut(),
) -> std::result::Result<Vec<PthTensor>, String> {
    if bytes.len() >= 2 && bytes[0] == 0x80 && bytes[1] <= 5 {
        return Err(
            "legacy (pre-1.6, non-zip) torch serialization is not supported; re-save it \
                    with a current torch.save"
                .into(),
        );
    }
    if bytes.len() < 4 || bytes[..4] != *b"PK\x03\x04" {
        return Err("not a PyTorch .pth checkpoint (no zip signature)".into());
    }
    let zip = Zip::parse(bytes)?;
    let pkls: Vec<&Entry> = zip
        .entries
        .iter()
        .filter(|e| e.name == "data.pkl" || e.name.ends_with("/data.pkl"))
        .collect();
    let pkl = match pkls.as_slice() {
        [one] => *one,
        [] => return Err("zip archive has no data.pkl: not a torch.save checkpoint".into()),
        _ => {
            return Err(format!(
                "zip archive has {} data.pkl entries (one expected)",
                pkls.len()
            ))
        }
    };
    let prefix = &pkl.name[..pkl.name.len() - "data.pkl".len()];
    if let Some(bo) = zip.find(&format!("{prefix}byteorder")) {
        let bo = zip.data(bo)?;
        if bo != b"little" {
            return Err(format!(
                "byteorder is {:?}; only little-endian checkpoints are supported",
                String::from_utf8_lossy(bo)
            ));
        }
    }
    let top = Unpickler::new(zip.data(pkl)?).run()?;
    let items = match &top {
        V::Dict(d) => d.borrow().clone(),
        other => {
            return Err(format!(
                "data.pkl holds {}, not a dict of tensors (a state dict)",
                other.kind()
            ))
        }
    };
    let mut out = Vec::with_capacity(items.len());
    for (k, v) in items {
        let V::Str(name) = k else {
            return Err(format!("state-dict key is {}, not a string", k.kind()));
        };
        let V::Tensor(t) = v else {
            return Err(format!(
                "entry {name:?} is {}, not a tensor (only flat state dicts name → tensor are read)",
                v.kind()
            ));
        };
        let data = materialise(&zip, prefix, &name, &t)?;
        after_each();
        out.push(PthTensor {
            name,
            shape: t.shape.clone(),
            data,
        });
    }
    Ok(out)
}

// ---------------------------------------------------------------------------------------------
// zip

struct Entry {
    name: String,
    method: u16,
    comp_size: u64,
    size: u64,
    local_offset: u64,
}

struct Zip<'a> {
    bytes: &'a [u8],
    entries: Vec<Entry>,
    by_name: HashMap<String, usize>,
}

fn rd_u16(b: &[u8], at: usize) -> std::result::Result<u16, String> {
    b.get(at..at + 2)
        .map(|s| u16::from_le_bytes([s[0], s[1]]))
        .ok_or_else(|| "zip structure truncated".to_string())
}
fn rd_u32(b: &[u8], at: usize) -> std::result::Result<u32, String> {
    b.get(at..at + 4)
        .map(|s| u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
        .ok_or_else(|| "zip structure truncated".to_string())
}
fn rd_u64(b: &[u8], at: usize) -> std::result::Result<u64, String> {
    b.get(at..at + 8)
        .map(|s| u64::from_le_bytes(s.try_into().unwrap_or([0; 8])))
        .ok_or_else(|| "zip structure truncated".to_string())
}

impl<'a> Zip<'a> {
    fn parse(bytes: &'a [u8]) -> std::result::Result<Self, String> {
        let trunc = || "zip archive truncated or corrupt (no end-of-central-directory record)";
        // End of central directory: 22 bytes + a comment of at most 65535.
        let lo = bytes.len().saturating_sub(22 + 65535);
        let eocd = (lo..=bytes.len().saturating_sub(22))
            .rev()
            .find(|&i| bytes[i..i + 4] == [0x50, 0x4b, 0x05, 0x06])
            .ok_or_else(trunc)?;
        let mut n_entries = rd_u16(bytes, eocd + 10)? as u64;
        let mut cd_off = rd_u32(bytes, eocd + 16)? as u64;
        if n_entries == 0xffff || cd_off == 0xffff_ffff {
            // zip64: locator 20 bytes before the EOCD.
            let loc = eocd.checked_sub(20).ok_or_else(trunc)?;
            if rd_u32(bytes, loc)? != 0x0706_4b50 {
                return Err("zip64 end-of-central-directory locator missing".into());
            }
            let z = usize::try_from(rd_u64(bytes, loc + 8)?).map_err(|_| trunc())?;
            if rd_u32(bytes, z)? != 0x0606_4b50 {
                return Err("zip64 end-of-central-directory record missing".into());
            }
            n_entries = rd_u64(bytes, z + 32)?;
            cd_off = rd_u64(bytes, z + 48)?;
        }
        if n_entries > bytes.len() as u64 / 46 {
            return Err(format!("zip central directory claims {n_entries} entries"));
        }
        let mut at = usize::try_from(cd_off).map_err(|_| trunc())?;
        let mut entries = Vec::with_capacity(n_entries as usize);
        let mut by_name = HashMap::new();
        for _ in 0..n_entries {
            if rd_u32(bytes, at)? != 0x0201_4b50 {
                return Err("zip central directory corrupt (bad entry signature)".into());
            }
            let method = rd_u16(bytes, at + 10)?;
            let mut comp_size = rd_u32(bytes, at + 20)? as u64;
            let mut size = rd_u32(bytes, at + 24)? as u64;
            let n = rd_u16(bytes, at + 28)? as usize;
            let m = rd_u16(bytes, at + 30)? as usize;
            let k = rd_u16(bytes, at + 32)? as usize;
            let mut local_offset = rd_u32(bytes, at + 42)? as u64;
            let name_b = bytes
                .get(at + 46..at + 46 + n)
                .ok_or("zip central directory truncated")?;
            let name = String::from_utf8_lossy(name_b).into_owned();
            let extra = bytes
                .get(at + 46 + n..at + 46 + n + m)
                .ok_or("zip central directory truncated")?;
            // zip64 extended information: the 0xffffffff fields, in order.
            let mut e = 0;
            while e + 4 <= extra.len() {
                let id = rd_u16(extra, e)?;
                let len = rd_u16(extra, e + 2)? as usize;
                if id == 1 {
                    let mut f = e + 4;
                    for v in [&mut size, &mut comp_size, &mut local_offset] {
                        if *v == 0xffff_ffff {
                            *v = rd_u64(extra, f)?;
                            f += 8;
                        }
                    }
                }
                e += 4 + len;
            }
            by_name.insert(name.clone(), entries.len());
            entries.push(Entry {
                name,
                method,
                comp_size,
                size,
                local_offset,
            });
            at += 46 + n + m + k;
        }
        Ok(Zip {
            bytes,
            entries,
            by_name,
        })
    }

    fn find(&self, name: &str) -> Option<&Entry> {
        self.by_name.get(name).map(|&i| &self.entries[i])
    }

    fn data(&self, e: &Entry) -> std::result::Result<&'a [u8], String> {
        if e.method != 0 {
            return Err(format!(
                "zip entry {} is compressed (method {}{}); only stored (uncompressed) entries, as \
                 torch.save writes them, are supported",
                e.name,
                e.method,
                if e.method == 8 { ", deflate" } else { "" }
            ));
        }
        let lo = usize::try_from(e.local_offset).map_err(|_| "zip offset too large")?;
        if rd_u32(self.bytes, lo)? != 0x0403_4b50 {
            return Err(format!("zip entry {}: bad local header", e.name));
        }
        let n = rd_u16(self.bytes, lo + 26)? as usize;
        let m = rd_u16(self.bytes, lo + 28)? as usize;
        let start = lo + 30 + n + m;
        let len = usize::try_from(e.size.min(e.comp_size)).map_err(|_| "zip size too large")?;
        if e.size != e.comp_size {
            return Err(format!("zip entry {}: stored sizes disagree", e.name));
        }
        start
            .checked_add(len)
            .and_then(|end| self.bytes.get(start..end))
            .ok_or_else(|| {
                format!(
                    "zip entry {} ({len} bytes) runs past the end of the file (truncated?)",
                    e.name
                )
            })
    }
}

// ---------------------------------------------------------------------------------------------
// pickle

#[derive(Clone, Copy, Debug, PartialEq)]
enum Elem {
    F32,
    F16,
    Bf16,
    F64,
}

impl Elem {
    fn size(self) -> usize {
        match self {
            Elem::F32 => 4,
            Elem::F16 | Elem::Bf16 => 2,
            Elem::F64 => 8,
        }
    }
}

#[derive(Debug)]
struct StorageRef {
    /// `Err(type name)` for an element type the reader does not support.
    elem: std::result::Result<Elem, String>,
    key: String,
    numel: u64,
}

#[derive(Debug)]
struct TensorRef {
    storage: Rc<StorageRef>,
    offset: u64,
    shape: Vec<usize>,
    stride: Vec<u64>,
}

#[derive(Clone, Debug)]
enum V {
    None,
    Bool(bool),
    Int(i64),
    Float,
    Str(String),
    Bytes,
    Tuple(Rc<Vec<V>>),
    List(Rc<RefCell<Vec<V>>>),
    Dict(Rc<RefCell<Vec<(V, V)>>>),
    Global(Rc<(String, String)>),
    Storage(Rc<StorageRef>),
    Tensor(Rc<TensorRef>),
    /// The result of calling something the reader does not model.
    Opaque(Rc<String>),
}

impl V {
    fn kind(&self) -> String {
        match self {
            V::None => "None".into(),
            V::Bool(_) => "a bool".into(),
            V::Int(_) => "an int".into(),
            V::Float => "a float".into(),
            V::Str(_) => "a string".into(),
            V::Bytes => "bytes".into(),
            V::Tuple(_) => "a tuple".into(),
            V::List(_) => "a list".into(),
            V::Dict(_) => "a dict".into(),
            V::Global(g) => format!("the class {}.{}", g.0, g.1),
            V::Storage(_) => "a storage".into(),
            V::Tensor(_) => "a tensor".into(),
            V::Opaque(s) => format!("a {s} object"),
        }
    }
}

struct Unpickler<'a> {
    b: &'a [u8],
    pos: usize,
    stack: Vec<V>,
    marks: Vec<usize>,
    memo: HashMap<u64, V>,
}

type R<T> = std::result::Result<T, String>;

impl<'a> Unpickler<'a> {
    fn new(b: &'a [u8]) -> Self {
        Unpickler {
            b,
            pos: 0,
            stack: Vec::new(),
            marks: Vec::new(),
            memo: HashMap::new(),
        }
    }

    fn err<T>(&self, msg: impl std::fmt::Display) -> R<T> {
        Err(format!("data.pkl at byte {}: {msg}", self.pos))
    }

    fn take(&mut self, n: usize) -> R<&'a [u8]> {
        match self
            .pos
            .checked_add(n)
            .and_then(|e| self.b.get(self.pos..e))
        {
            Some(s) => {
                self.pos += n;
                Ok(s)
            }
            None => self.err("pickle truncated"),
        }
    }
    fn u8(&mut self) -> R<u8> {
        Ok(self.take(1)?[0])
    }
    fn u16(&mut self) -> R<u16> {
        let s = self.take(2)?;
        Ok(u16::from_le_bytes([s[0], s[1]]))
    }
    fn u32(&mut self) -> R<u32> {
        let s = self.take(4)?;
        Ok(u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
    }
    fn u64(&mut self) -> R<u64> {
        let s = self.take(8)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(s);
        Ok(u64::from_le_bytes(a))
    }
    fn line(&mut self) -> R<String> {
        let rest = &self.b[self.pos.min(self.b.len())..];
        let Some(n) = rest.iter().position(|&c| c == b'\n') else {
            return self.err("pickle truncated (GLOBAL without newline)");
        };
        let s = String::from_utf8_lossy(&rest[..n]).into_owned();
        self.pos += n + 1;
        Ok(s)
    }
    fn utf8(&mut self, n: usize) -> R<V> {
        let s = self.take(n)?;
        match std::str::from_utf8(s) {
            Ok(s) => Ok(V::Str(s.to_owned())),
            Err(_) => self.err("string is not UTF-8"),
        }
    }
    fn len_of(&mut self, n: u64) -> R<usize> {
        match usize::try_from(n) {
            Ok(n) if n <= self.b.len() => Ok(n),
            _ => self.err(format!("length {n} exceeds the pickle")),
        }
    }

    fn pop(&mut self) -> R<V> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return self.err("pickle stack underflow");
        }
        Ok(self.stack.pop().unwrap_or(V::None))
    }
    fn pop_mark(&mut self) -> R<Vec<V>> {
        let Some(m) = self.marks.pop() else {
            return self.err("pickle MARK missing");
        };
        if m > self.stack.len() {
            return self.err("pickle MARK past the stack");
        }
        Ok(self.stack.split_off(m))
    }
    fn top(&mut self) -> R<&mut V> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return self.err("pickle stack underflow");
        }
        let n = self.stack.len();
        Ok(&mut self.stack[n - 1])
    }

    fn setitems(&mut self, kv: Vec<V>) -> R<()> {
        if !kv.len().is_multiple_of(2) {
            return self.err("SETITEMS with an odd number of values");
        }
        let pos = self.pos;
        let V::Dict(d) = self.top()? else {
            return Err(format!("data.pkl at byte {pos}: SETITEM(S) on a non-dict"));
        };
        let d = d.clone();
        let mut d = d.borrow_mut();
        let mut it = kv.into_iter();
        while let (Some(k), Some(v)) = (it.next(), it.next()) {
            // Keys in state dicts are strings; a repeated key replaces the value, as in Python.
            if let V::Str(ks) = &k {
                if let Some(slot) = d
                    .iter_mut()
                    .find(|(k2, _)| matches!(k2, V::Str(s) if s == ks))
                {
                    slot.1 = v;
                    continue;
                }
            }
            d.push((k, v));
        }
        Ok(())
    }

    fn int_of(&self, v: &V, what: &str) -> R<u64> {
        match v {
            V::Int(i) if *i >= 0 => Ok(*i as u64),
            V::Bool(b) => Ok(*b as u64),
            _ => self.err(format!("{what} is {}, not a non-negative int", v.kind())),
        }
    }

    fn reduce(&mut self, f: V, args: V) -> R<V> {
        let V::Global(g) = &f else {
            return Ok(V::Opaque(Rc::new(format!("call of {}", f.kind()))));
        };
        let args: Vec<V> = match &args {
            V::Tuple(t) => t.as_ref().clone(),
            _ => return self.err("REDUCE arguments are not a tuple"),
        };
        match (g.0.as_str(), g.1.as_str()) {
            ("torch._utils", "_rebuild_tensor_v2") | ("torch._utils", "_rebuild_tensor") => {
                if args.len() < 4 {
                    return self.err(format!("{} with {} arguments", g.1, args.len()));
                }
                let V::Storage(s) = &args[0] else {
                    return self.err(format!("tensor storage is {}", args[0].kind()));
                };
                let offset = self.int_of(&args[1], "storage offset")?;
                let dims = |v: &V, what: &str| -> R<Vec<u64>> {
                    match v {
                        V::Tuple(t) => t.iter().map(|d| self.int_of(d, what)).collect(),
                        _ => self.err(format!("tensor {what} is {}, not a tuple", v.kind())),
                    }
                };
                let shape = dims(&args[2], "size")?;
                let stride = dims(&args[3], "stride")?;
                if shape.len() != stride.len() {
                    return self.err("tensor size and stride have different lengths");
                }
                let shape = shape
                    .into_iter()
                    .map(usize::try_from)
                    .collect::<std::result::Result<Vec<_>, _>>()
                    .map_err(|_| "tensor dimension too large".to_string())?;
                Ok(V::Tensor(Rc::new(TensorRef {
                    storage: s.clone(),
                    offset,
                    shape,
                    stride,
                })))
            }
            ("torch._utils", "_rebuild_parameter")
            | ("torch._utils", "_rebuild_parameter_with_state") => match args.first() {
                Some(t @ V::Tensor(_)) => Ok(t.clone()),
                _ => self.err("_rebuild_parameter without a tensor"),
            },
            ("collections", "OrderedDict") | ("builtins", "dict") | ("__builtin__", "dict") => {
                let d = Rc::new(RefCell::new(Vec::new()));
                // OrderedDict([(k, v), ...]) also appears.
                if let Some(V::List(l)) = args.first() {
                    for p in l.borrow().iter() {
                        if let V::Tuple(t) = p {
                            if t.len() == 2 {
                                d.borrow_mut().push((t[0].clone(), t[1].clone()));
                            }
                        }
                    }
                }
                Ok(V::Dict(d))
            }
            (m, n) => Ok(V::Opaque(Rc::new(format!("{m}.{n}")))),
        }
    }

    fn persistent(&mut self, pid: V) -> R<V> {
        let V::Tuple(t) = &pid else {
            return self.err(format!("persistent id is {}, not a tuple", pid.kind()));
        };
        if t.len() < 5 || !matches!(&t[0], V::Str(s) if s == "storage") {
            return self.err("persistent id is not ('storage', type, key, location, numel)");
        }
        let elem = match &t[1] {
            V::Global(g) if g.0 == "torch" => match g.1.as_str() {
                "FloatStorage" => Ok(Elem::F32),
                "HalfStorage" => Ok(Elem::F16),
                "BFloat16Storage" => Ok(Elem::Bf16),
                "DoubleStorage" => Ok(Elem::F64),
                other => Err(other.to_string()),
            },
            other => Err(other.kind()),
        };
        let key = match &t[2] {
            V::Str(s) => s.clone(),
            other => return self.err(format!("storage key is {}", other.kind())),
        };
        let numel = self.int_of(&t[4], "storage size")?;
        Ok(V::Storage(Rc::new(StorageRef { elem, key, numel })))
    }

    fn run(mut self) -> R<V> {
        loop {
            let op = self.u8()?;
            match op {
                0x80 => {
                    let p = self.u8()?;
                    if p > 5 {
                        return self.err(format!("unsupported pickle protocol {p}"));
                    }
                }
                0x95 => {
                    self.u64()?; // FRAME
                }
                b'.' => return self.pop(),
                b'(' => self.marks.push(self.stack.len()),
                b'}' => self.stack.push(V::Dict(Rc::new(RefCell::new(Vec::new())))),
                b']' => self.stack.push(V::List(Rc::new(RefCell::new(Vec::new())))),
                b')' => self.stack.push(V::Tuple(Rc::new(Vec::new()))),
                b'N' => self.stack.push(V::None),
                0x88 => self.stack.push(V::Bool(true)),
                0x89 => self.stack.push(V::Bool(false)),
                b'K' => {
                    let v = self.u8()? as i64;
                    self.stack.push(V::Int(v))
                }
                b'M' => {
                    let v = self.u16()? as i64;
                    self.stack.push(V::Int(v))
                }
                b'J' => {
                    let v = self.u32()? as i32 as i64;
                    self.stack.push(V::Int(v))
                }
                0x8a | 0x8b => {
                    let n = if op == 0x8a {
                        self.u8()? as u64
                    } else {
                        self.u32()? as u64
                    };
                    if n > 8 {
                        return self.err(format!("integer of {n} bytes is too large"));
                    }
                    let s = self.take(n as usize)?;
                    let mut a = [0u8; 8];
                    a[..s.len()].copy_from_slice(s);
                    if s.last().is_some_and(|&b| b & 0x80 != 0) {
                        a[s.len()..].fill(0xff);
                    }
                    self.stack.push(V::Int(i64::from_le_bytes(a)))
                }
                b'G' => {
                    self.take(8)?;
                    self.stack.push(V::Float)
                }
                b'X' => {
                    let n = self.u32()? as u64;
                    let n = self.len_of(n)?;
                    let v = self.utf8(n)?;
                    self.stack.push(v)
                }
                0x8c => {
                    let n = self.u8()? as usize;
                    let v = self.utf8(n)?;
                    self.stack.push(v)
                }
                0x8d => {
                    let n = self.u64()?;
                    let n = self.len_of(n)?;
                    let v = self.utf8(n)?;
                    self.stack.push(v)
                }
                b'T' | b'U' => {
                    let n = if op == b'T' {
                        self.u32()? as u64
                    } else {
                        self.u8()? as u64
                    };
                    let n = self.len_of(n)?;
                    let s = self.take(n)?;
                    self.stack
                        .push(V::Str(s.iter().map(|&c| c as char).collect()))
                }
                b'B' | b'C' | 0x8e => {
                    let n = match op {
                        b'B' => self.u32()? as u64,
                        b'C' => self.u8()? as u64,
                        _ => self.u64()?,
                    };
                    let n = self.len_of(n)?;
                    self.take(n)?;
                    self.stack.push(V::Bytes)
                }
                b't' => {
                    let items = self.pop_mark()?;
                    self.stack.push(V::Tuple(Rc::new(items)))
                }
                0x85..=0x87 => {
                    let n = (op - 0x84) as usize;
                    let mut items = Vec::with_capacity(n);
                    for _ in 0..n {
                        items.push(self.pop()?);
                    }
                    items.reverse();
                    self.stack.push(V::Tuple(Rc::new(items)))
                }
                b'l' => {
                    let items = self.pop_mark()?;
                    self.stack.push(V::List(Rc::new(RefCell::new(items))))
                }
                b'd' => {
                    let items = self.pop_mark()?;
                    self.stack.push(V::Dict(Rc::new(RefCell::new(Vec::new()))));
                    self.setitems(items)?
                }
                b'a' | b'e' => {
                    let items = if op == b'a' {
                        vec![self.pop()?]
                    } else {
                        self.pop_mark()?
                    };
                    let pos = self.pos;
                    match self.top()? {
                        V::List(l) => l.borrow_mut().extend(items),
                        _ => return Err(format!("data.pkl at byte {pos}: APPEND on a non-list")),
                    }
                }
                b's' => {
                    let v = self.pop()?;
                    let k = self.pop()?;
                    self.setitems(vec![k, v])?
                }
                b'u' => {
                    let items = self.pop_mark()?;
                    self.setitems(items)?
                }
                b'c' => {
                    let m = self.line()?;
                    let n = self.line()?;
                    self.stack.push(V::Global(Rc::new((m, n))))
                }
                0x93 => {
                    let n = self.pop()?;
                    let m = self.pop()?;
                    match (m, n) {
                        (V::Str(m), V::Str(n)) => self.stack.push(V::Global(Rc::new((m, n)))),
                        _ => return self.err("STACK_GLOBAL of non-strings"),
                    }
                }
                b'R' | 0x81 => {
                    let args = self.pop()?;
                    let f = self.pop()?;
                    let v = self.reduce(f, args)?;
                    self.stack.push(v)
                }
                b'Q' => {
                    let pid = self.pop()?;
                    let v = self.persistent(pid)?;
                    self.stack.push(v)
                }
                b'b' => {
                    // BUILD: object state (e.g. a state dict's `_metadata`) is not needed.
                    self.pop()?;
                    self.top()?;
                }
                b'q' | b'r' | 0x94 => {
                    let idx = match op {
                        b'q' => self.u8()? as u64,
                        b'r' => self.u32()? as u64,
                        _ => self.memo.len() as u64,
                    };
                    let v = self.top()?.clone();
                    self.memo.insert(idx, v);
                }
                b'h' | b'j' => {
                    let idx = if op == b'h' {
                        self.u8()? as u64
                    } else {
                        self.u32()? as u64
                    };
                    match self.memo.get(&idx) {
                        Some(v) => {
                            let v = v.clone();
                            self.stack.push(v)
                        }
                        None => return self.err(format!("memo {idx} used before it was set")),
                    }
                }
                b'0' => {
                    self.pop()?;
                }
                b'1' => {
                    self.pop_mark()?;
                }
                b'2' => {
                    let v = self.top()?.clone();
                    self.stack.push(v)
                }
                other => {
                    return self.err(format!("unsupported pickle opcode 0x{other:02x}"));
                }
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// tensor data

fn materialise(zip: &Zip, prefix: &str, name: &str, t: &TensorRef) -> R<PthData> {
    let s = &t.storage;
    let elem = match &s.elem {
        Ok(e) => *e,
        Err(ty) => {
            return Err(format!(
                "tensor {name:?} has element type {ty}; only Float, Half, BFloat16 and Double \
                 storages are supported"
            ))
        }
    };
    let entry_name = format!("{prefix}data/{}", s.key);
    let entry = zip
        .find(&entry_name)
        .ok_or_else(|| format!("tensor {name:?}: storage file {entry_name} is missing"))?;
    let raw = zip.data(entry)?;
    let es = elem.size() as u64;
    if (raw.len() as u64) < s.numel.saturating_mul(es) {
        return Err(format!(
            "tensor {name:?}: storage {entry_name} has {} bytes, its {} elements need {}",
            raw.len(),
            s.numel,
            s.numel.saturating_mul(es)
        ));
    }
    let numel = t
        .shape
        .iter()
        .try_fold(1u64, |a, &d| a.checked_mul(d as u64))
        .ok_or_else(|| format!("tensor {name:?}: shape {:?} overflows", t.shape))?;
    if numel > s.numel {
        return Err(format!(
            "tensor {name:?}: shape {:?} has {numel} elements but its storage only {} \
             (overlapping strides are not supported)",
            t.shape, s.numel
        ));
    }
    // Element indices into the storage, row-major over the shape.
    let mut idx: Vec<u64> = Vec::new();
    if numel > 0 {
        let last = t
            .shape
            .iter()
            .zip(&t.stride)
            .try_fold(t.offset, |a, (&d, &st)| {
                (d as u64 - 1)
                    .checked_mul(st)
                    .and_then(|x| a.checked_add(x))
            });
        match last {
            Some(l) if l < s.numel => {}
            _ => {
                return Err(format!(
                    "tensor {name:?}: shape {:?} stride {:?} offset {} reaches past its storage \
                     of {} elements",
                    t.shape, t.stride, t.offset, s.numel
                ))
            }
        }
        let mut contiguous = true;
        let mut expect = 1u64;
        for (&d, &st) in t.shape.iter().zip(&t.stride).rev() {
            if d != 1 && st != expect {
                contiguous = false;
            }
            expect *= d as u64;
        }
        if !contiguous {
            let n = numel as usize;
            idx.reserve(n);
            let mut counter = vec![0usize; t.shape.len()];
            for _ in 0..n {
                let off: u64 = t.offset
                    + counter
                        .iter()
                        .zip(&t.stride)
                        .map(|(&c, &st)| c as u64 * st)
                        .sum::<u64>();
                idx.push(off);
                for ax in (0..counter.len()).rev() {
                    counter[ax] += 1;
                    if counter[ax] < t.shape[ax] {
                        break;
                    }
                    counter[ax] = 0;
                }
            }
        }
    }
    let n = numel as usize;
    let at = |i: usize| -> usize {
        if idx.is_empty() {
            (t.offset as usize + i) * elem.size()
        } else {
            idx[i] as usize * elem.size()
        }
    };
    let b2 = |i: usize| u16::from_le_bytes([raw[at(i)], raw[at(i) + 1]]);
    Ok(match elem {
        Elem::F32 => PthData::F32(
            (0..n)
                .map(|i| {
                    let p = at(i);
                    f32::from_le_bytes([raw[p], raw[p + 1], raw[p + 2], raw[p + 3]])
                })
                .collect(),
        ),
        Elem::F16 => PthData::F16((0..n).map(|i| half::f16::from_bits(b2(i))).collect()),
        Elem::Bf16 => PthData::F32(
            (0..n)
                .map(|i| half::bf16::from_bits(b2(i)).to_f32())
                .collect(),
        ),
        Elem::F64 => PthData::F32(
            (0..n)
                .map(|i| {
                    let p = at(i);
                    let mut a = [0u8; 8];
                    a.copy_from_slice(&raw[p..p + 8]);
                    f64::from_le_bytes(a) as f32
                })
                .collect(),
        ),
    })
}
