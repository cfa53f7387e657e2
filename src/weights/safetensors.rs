//! The safetensors container: `u64 LE header length N` ‖ `N bytes of JSON header` ‖ data.
//!
//! The header maps each tensor name to `{"dtype", "shape", "data_offsets": [begin, end]}` (offsets
//! relative to the start of the data section) plus an optional `"__metadata__"` object of strings.
//! Files are memory-mapped and fully validated on open (header JSON, dtypes, offsets inside the
//! file, no overlaps, `end − begin = numel · element size`); tensors are handed out as borrowed byte
//! slices and converted per tensor ([`TensorView::to_f32`], [`TensorView::to_host`]), so a 1.1 GB
//! checkpoint never sits in memory twice. Data offsets need not be aligned: every decode goes
//! through `from_le_bytes` on byte chunks, never through a pointer cast.

use crate::{Error, HostData, Result};
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

/// The floating-point element types a checkpoint tensor may be read as.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum FileDType {
    F16,
    BF16,
    F32,
}

impl FileDType {
    /// The header spelling ("F16", "BF16", "F32").
    pub fn name(self) -> &'static str {
        match self {
            FileDType::F16 => "F16",
            FileDType::BF16 => "BF16",
            FileDType::F32 => "F32",
        }
    }
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            FileDType::F16 | FileDType::BF16 => 2,
            FileDType::F32 => 4,
        }
    }
    pub fn parse(s: &str) -> Option<FileDType> {
        match s {
            "F16" => Some(FileDType::F16),
            "BF16" => Some(FileDType::BF16),
            "F32" => Some(FileDType::F32),
            _ => None,
        }
    }
}

impl std::fmt::Display for FileDType {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Element size of every dtype the safetensors format defines (so offsets of tensors we cannot
/// read as floats are still validated), `None` for an unknown spelling.
fn any_dtype_size(s: &str) -> Option<usize> {
    Some(match s {
        "BOOL" | "U8" | "I8" | "F8_E5M2" | "F8_E4M3" => 1,
        "I16" | "U16" | "F16" | "BF16" => 2,
        "I32" | "U32" | "F32" => 4,
        "I64" | "U64" | "F64" => 8,
        _ => return None,
    })
}

/// A borrowed tensor: its name, dtype, shape and the little-endian bytes inside the mapped file.
#[derive(Clone, Copy, Debug)]
pub struct TensorView<'a> {
    pub name: &'a str,
    pub dtype: FileDType,
    pub shape: &'a [usize],
    pub bytes: &'a [u8],
}

/// A tensor's data converted out of the file: F16 stays F16 (the GPU reads it as is); F32 and
/// BF16 (converted exactly, since no kernel reads BF16) become F32.
#[derive(Clone, Debug, PartialEq)]
pub enum HostTensor {
    F32(Vec<f32>),
    F16(Vec<half::f16>),
}

impl HostTensor {
    pub fn as_host_data(&self) -> HostData<'_> {
        match self {
            HostTensor::F32(v) => HostData::F32(v),
            HostTensor::F16(v) => HostData::F16(v),
        }
    }
    pub fn len(&self) -> usize {
        match self {
            HostTensor::F32(v) => v.len(),
            HostTensor::F16(v) => v.len(),
        }
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

impl TensorView<'_> {
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }

    /// All elements as f32 (exact for F16, BF16 and F32).
    pub fn to_f32(&self) -> Vec<f32> {
        match self.dtype {
            FileDType::F32 => self
                .bytes
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            FileDType::F16 => self
                .bytes
                .chunks_exact(2)
                .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            FileDType::BF16 => self
                .bytes
                .chunks_exact(2)
                .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
        }
    }

    /// The data for an upload: F16 kept as f16, F32 and BF16 as f32.
    pub fn to_host(&self) -> HostTensor {
        match self.dtype {
            FileDType::F16 => HostTensor::F16(
                self.bytes
                    .chunks_exact(2)
                    .map(|c| half::f16::from_le_bytes([c[0], c[1]]))
                    .collect(),
            ),
            FileDType::F32 | FileDType::BF16 => HostTensor::F32(self.to_f32()),
        }
    }
}

/// One header entry, validated.
#[derive(Clone, Debug)]
struct Entry {
    name: String,
    /// The header spelling of the dtype (may be one we cannot read, e.g. "I64").
    dtype: String,
    shape: Vec<usize>,
    /// Absolute byte range in the file.
    begin: usize,
    end: usize,
}

enum Storage {
    Mmap(memmap2::Mmap),
    Owned(Vec<u8>),
}

impl Storage {
    fn bytes(&self) -> &[u8] {
        match self {
            Storage::Mmap(m) => m,
            Storage::Owned(v) => v,
        }
    }
}

/// A parsed, validated safetensors file (memory-mapped, or owned bytes for small files/tests).
pub struct SafeTensors {
    path: PathBuf,
    data: Storage,
    /// Sorted by name.
    entries: Vec<Entry>,
    index: HashMap<String, usize>,
    metadata: Option<serde_json::Map<String, serde_json::Value>>,
    header_len: usize,
}

impl std::fmt::Debug for SafeTensors {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SafeTensors")
            .field("path", &self.path)
            .field("tensors", &self.entries.len())
            .field("bytes", &self.data.bytes().len())
            .finish()
    }
}

impl SafeTensors {
    /// Memory-map and validate `path` (the header fully; no tensor data is copied).
    pub fn open(path: &Path) -> Result<SafeTensors> {
        let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
        let meta = file.metadata().map_err(|e| Error::io(path, e))?;
        if !meta.is_file() {
            return Err(Error::format(path, "is not a regular file"));
        }
        // SAFETY: the map is read-only; the checkpoint must not be truncated while we hold it
        // (the same contract as every mmap-based safetensors reader).
        let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| Error::io(path, e))?;
        Self::build(path, Storage::Mmap(map))
    }

    /// Parse and validate an in-memory file; `path_for_msgs` only names it in errors.
    pub fn from_bytes(path_for_msgs: &Path, bytes: Vec<u8>) -> Result<SafeTensors> {
        Self::build(path_for_msgs, Storage::Owned(bytes))
    }

    fn build(path: &Path, data: Storage) -> Result<SafeTensors> {
        let (entries, metadata, header_len) = parse_header(path, data.bytes())?;
        let index = entries
            .iter()
            .enumerate()
            .map(|(i, e)| (e.name.clone(), i))
            .collect();
        Ok(SafeTensors {
            path: path.to_path_buf(),
            data,
            entries,
            index,
            metadata,
            header_len,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Tensor names, sorted.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.entries.iter().map(|e| e.name.as_str())
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    pub fn contains(&self, name: &str) -> bool {
        self.index.contains_key(name)
    }

    /// The `__metadata__` object, if the file has one.
    pub fn metadata(&self) -> Option<&serde_json::Map<String, serde_json::Value>> {
        self.metadata.as_ref()
    }

    /// Total file size in bytes.
    pub fn file_len(&self) -> u64 {
        self.data.bytes().len() as u64
    }

    /// Length of the JSON header (without the 8-byte prefix), padding included.
    pub fn header_len(&self) -> usize {
        self.header_len
    }

    /// Header dtype spelling and shape of `name` (works for every dtype, readable or not).
    pub fn info(&self, name: &str) -> Result<(&str, &[usize])> {
        let e = self.entry(name)?;
        Ok((e.dtype.as_str(), e.shape.as_slice()))
    }

    fn entry(&self, name: &str) -> Result<&Entry> {
        match self.index.get(name) {
            Some(&i) => Ok(&self.entries[i]),
            None => Err(Error::format(
                &self.path,
                format!("no tensor named {name:?} in the file"),
            )),
        }
    }

    /// A float tensor (F16 / BF16 / F32). A missing name or any other dtype is an error naming
    /// the file and the tensor.
    pub fn tensor(&self, name: &str) -> Result<TensorView<'_>> {
        let e = self.entry(name)?;
        let dtype = FileDType::parse(&e.dtype).ok_or_else(|| {
            Error::format(
                &self.path,
                format!(
                    "unsupported dtype {} for tensor {name} (only F16, BF16, F32 are read)",
                    e.dtype
                ),
            )
        })?;
        Ok(TensorView {
            name: &e.name,
            dtype,
            shape: &e.shape,
            bytes: &self.data.bytes()[e.begin..e.end],
        })
    }

    /// Drop the mapped pages of tensor `name` from the resident set (`MADV_DONTNEED` on the
    /// read-only file mapping: the kernel discards them and reads them from the file again if
    /// they are touched later, so views stay valid). The loaders call it once a tensor has been
    /// copied into the backend, so that loading peaks at the backend's copy plus about one
    /// tensor instead of the copy plus the whole mapped file. No-op for owned bytes, an unknown
    /// name or a system that refuses the advice (it is only a hint).
    pub fn release(&self, name: &str) {
        let (Storage::Mmap(m), Some(&i)) = (&self.data, self.index.get(name)) else {
            return;
        };
        let e = &self.entries[i];
        if e.end > e.begin {
            // SAFETY: the mapping is a read-only, file-backed (shared) one, for which DONTNEED
            // only discards clean pages that are re-read from the file on the next access; no
            // data can be lost and no reference is invalidated.
            let _ = unsafe {
                m.unchecked_advise_range(
                    memmap2::UncheckedAdvice::DontNeed,
                    e.begin,
                    e.end - e.begin,
                )
            };
        }
    }

    /// The raw little-endian bytes, dtype spelling and shape of any tensor.
    pub fn raw(&self, name: &str) -> Result<(&str, &[usize], &[u8])> {
        let e = self.entry(name)?;
        Ok((&e.dtype, &e.shape, &self.data.bytes()[e.begin..e.end]))
    }

    /// Any numeric tensor converted to f64 (F64/F32/F16/BF16, signed/unsigned ints, BOOL as 0/1);
    /// F8 types are refused. Convenient for the small F64/U8 tensors of test fixtures.
    pub fn to_f64(&self, name: &str) -> Result<Vec<f64>> {
        let (dt, _, b) = self.raw(name)?;
        let v: Vec<f64> = match dt {
            "F64" => b
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])))
                .collect(),
            "I64" => b
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().unwrap_or([0; 8])) as f64)
                .collect(),
            "U64" => b
                .chunks_exact(8)
                .map(|c| u64::from_le_bytes(c.try_into().unwrap_or([0; 8])) as f64)
                .collect(),
            "I32" => b
                .chunks_exact(4)
                .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f64)
                .collect(),
            "U32" => b
                .chunks_exact(4)
                .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f64)
                .collect(),
            "I16" => b
                .chunks_exact(2)
                .map(|c| i16::from_le_bytes([c[0], c[1]]) as f64)
                .collect(),
            "U16" => b
                .chunks_exact(2)
                .map(|c| u16::from_le_bytes([c[0], c[1]]) as f64)
                .collect(),
            "I8" => b.iter().map(|&x| x as i8 as f64).collect(),
            "U8" | "BOOL" => b.iter().map(|&x| x as f64).collect(),
            _ => self
                .tensor(name)?
                .to_f32()
                .into_iter()
                .map(|x| x as f64)
                .collect(),
        };
        Ok(v)
    }
}

type Parsed = (
    Vec<Entry>,
    Option<serde_json::Map<String, serde_json::Value>>,
    usize,
);

fn parse_header(path: &Path, bytes: &[u8]) -> Result<Parsed> {
    let fe = |msg: String| Error::format(path, msg);
    if bytes.len() < 8 {
        return Err(fe(format!(
            "file is {} bytes, shorter than the 8-byte safetensors header length",
            bytes.len()
        )));
    }
    let mut n8 = [0u8; 8];
    n8.copy_from_slice(&bytes[..8]);
    let n = u64::from_le_bytes(n8);
    let avail = (bytes.len() - 8) as u64;
    if n > avail {
        return Err(fe(format!(
            "header length {n} runs past the end of the file ({} bytes; at most {avail} after the 8-byte prefix); not a safetensors file or truncated",
            bytes.len()
        )));
    }
    let n = n as usize;
    let header = std::str::from_utf8(&bytes[8..8 + n])
        .map_err(|e| fe(format!("header is not valid UTF-8: {e}")))?;
    let json: serde_json::Value =
        serde_json::from_str(header).map_err(|e| fe(format!("header is not valid JSON: {e}")))?;
    let serde_json::Value::Object(obj) = json else {
        return Err(fe("header JSON is not an object".into()));
    };
    let data_start = 8 + n;
    let data_len = bytes.len() - data_start;
    let mut metadata = None;
    let mut entries = Vec::with_capacity(obj.len());
    for (name, v) in obj {
        if name == "__metadata__" {
            match v {
                serde_json::Value::Object(m) => metadata = Some(m),
                _ => return Err(fe("header __metadata__ is not an object".into())),
            }
            continue;
        }
        let te = |msg: &str| fe(format!("tensor {name}: {msg}"));
        let serde_json::Value::Object(t) = &v else {
            return Err(te("header entry is not an object"));
        };
        let dtype = t
            .get("dtype")
            .and_then(|d| d.as_str())
            .ok_or_else(|| te("header entry has no string \"dtype\""))?
            .to_string();
        let esize = any_dtype_size(&dtype)
            .ok_or_else(|| te(&format!("unknown dtype {dtype:?} in the header")))?;
        let shape = t
            .get("shape")
            .and_then(|s| s.as_array())
            .ok_or_else(|| te("header entry has no \"shape\" array"))?
            .iter()
            .map(|d| d.as_u64().and_then(|d| usize::try_from(d).ok()))
            .collect::<Option<Vec<usize>>>()
            .ok_or_else(|| te("shape has an entry that is not a non-negative integer"))?;
        let offs = t
            .get("data_offsets")
            .and_then(|s| s.as_array())
            .ok_or_else(|| te("header entry has no \"data_offsets\" array"))?;
        let offs = offs
            .iter()
            .map(|d| d.as_u64())
            .collect::<Option<Vec<u64>>>()
            .filter(|o| o.len() == 2)
            .ok_or_else(|| te("data_offsets is not two non-negative integers"))?;
        let (b, e) = (offs[0], offs[1]);
        if b > e {
            return Err(te(&format!("data_offsets [{b}, {e}] run backwards")));
        }
        if e > data_len as u64 {
            return Err(te(&format!(
                "data_offsets [{b}, {e}] run past the end of the data section ({data_len} bytes); file truncated?"
            )));
        }
        let nbytes = shape
            .iter()
            .try_fold(1usize, |a, &d| a.checked_mul(d))
            .and_then(|n| n.checked_mul(esize));
        if nbytes != Some((e - b) as usize) {
            return Err(te(&format!(
                "data_offsets [{b}, {e}] hold {} bytes but shape {shape:?} of {dtype} needs {}",
                e - b,
                nbytes.map_or("more than usize".to_string(), |n| n.to_string())
            )));
        }
        entries.push(Entry {
            name,
            dtype,
            shape,
            begin: data_start + b as usize,
            end: data_start + e as usize,
        });
    }
    // Overlap check on non-empty ranges, in file order.
    let mut order: Vec<&Entry> = entries.iter().filter(|e| e.end > e.begin).collect();
    order.sort_by_key(|e| (e.begin, e.end));
    for w in order.windows(2) {
        if w[1].begin < w[0].end {
            return Err(fe(format!(
                "tensors {} and {} overlap in the data section ([{}, {}) and [{}, {}))",
                w[0].name,
                w[1].name,
                w[0].begin - data_start,
                w[0].end - data_start,
                w[1].begin - data_start,
                w[1].end - data_start
            )));
        }
    }
    // serde_json's map without preserve_order iterates sorted, but do not rely on it.
    entries.sort_by(|a, b| a.name.cmp(&b.name));
    Ok((entries, metadata, n))
}

/// One tensor to serialise: name, shape, header dtype spelling, little-endian bytes.
struct Out<'a> {
    name: &'a str,
    shape: &'a [usize],
    dtype: FileDType,
    nbytes: usize,
}

/// The header bytes (8-byte length prefix excluded, space padding to a multiple of 8 included)
/// and the write order of `tensors` (indices), following the reference safetensors writer: F32
/// before BF16 before F16, then by name; no `__metadata__`.
fn header_and_order(items: &[Out<'_>]) -> Result<(Vec<u8>, Vec<usize>)> {
    let rank = |d: FileDType| match d {
        FileDType::F32 => 0,
        FileDType::BF16 => 1,
        FileDType::F16 => 2,
    };
    let mut order: Vec<usize> = (0..items.len()).collect();
    order.sort_by(|&a, &b| {
        rank(items[a].dtype)
            .cmp(&rank(items[b].dtype))
            .then(items[a].name.cmp(items[b].name))
    });
    for w in order.windows(2) {
        if items[w[0]].name == items[w[1]].name {
            return Err(Error::invalid(format!(
                "safetensors write: tensor name {} given twice",
                items[w[0]].name
            )));
        }
    }
    let mut h = String::from("{");
    let mut off = 0usize;
    for (k, &i) in order.iter().enumerate() {
        let it = &items[i];
        if k > 0 {
            h.push(',');
        }
        let name = serde_json::to_string(it.name)
            .map_err(|e| Error::invalid(format!("safetensors write: {e}")))?;
        let shape: Vec<String> = it.shape.iter().map(|d| d.to_string()).collect();
        h.push_str(&format!(
            "{name}:{{\"dtype\":\"{}\",\"shape\":[{}],\"data_offsets\":[{off},{}]}}",
            it.dtype.name(),
            shape.join(","),
            off + it.nbytes
        ));
        off += it.nbytes;
    }
    h.push('}');
    while !h.len().is_multiple_of(8) {
        h.push(' ');
    }
    Ok((h.into_bytes(), order))
}

/// The exact size of the file [`write`] would produce for tensors of these names, shapes and
/// dtypes (8 + padded header + data).
pub fn file_size(tensors: &[(&str, &[usize], FileDType)]) -> Result<u64> {
    let items: Vec<Out<'_>> = tensors
        .iter()
        .map(|&(name, shape, dtype)| Out {
            name,
            shape,
            dtype,
            nbytes: shape.iter().product::<usize>() * dtype.size(),
        })
        .collect();
    let (h, _) = header_and_order(&items)?;
    Ok(8 + h.len() as u64 + items.iter().map(|i| i.nbytes as u64).sum::<u64>())
}

/// Write F32 tensors (`data.len()` must equal the product of the shape).
pub fn write_f32(path: &Path, tensors: &[(&str, &[usize], &[f32])]) -> Result<()> {
    let t: Vec<(&str, &[usize], HostData<'_>)> = tensors
        .iter()
        .map(|&(n, s, d)| (n, s, HostData::F32(d)))
        .collect();
    write(path, &t)
}

/// Serialise mixed F16/F32 tensors to bytes in the layout of the reference writer.
pub fn to_bytes(tensors: &[(&str, &[usize], HostData<'_>)]) -> Result<Vec<u8>> {
    let mut items = Vec::with_capacity(tensors.len());
    for &(name, shape, data) in tensors {
        let numel: usize = shape.iter().product();
        if numel != data.len() {
            return Err(Error::invalid(format!(
                "safetensors write: tensor {name} has shape {shape:?} ({numel} elements) but {} values",
                data.len()
            )));
        }
        let dtype = match data {
            HostData::F32(_) => FileDType::F32,
            HostData::F16(_) => FileDType::F16,
        };
        items.push(Out {
            name,
            shape,
            dtype,
            nbytes: numel * dtype.size(),
        });
    }
    let (h, order) = header_and_order(&items)?;
    let total = 8 + h.len() + items.iter().map(|i| i.nbytes).sum::<usize>();
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(&(h.len() as u64).to_le_bytes());
    out.extend_from_slice(&h);
    for i in order {
        match tensors[i].2 {
            HostData::F32(d) => d
                .iter()
                .for_each(|v| out.extend_from_slice(&v.to_le_bytes())),
            HostData::F16(d) => d
                .iter()
                .for_each(|v| out.extend_from_slice(&v.to_le_bytes())),
        }
    }
    Ok(out)
}

/// Write mixed F16/F32 tensors to `path` (F32 first, then by name, as the reference writer).
pub fn write(path: &Path, tensors: &[(&str, &[usize], HostData<'_>)]) -> Result<()> {
    let bytes = to_bytes(tensors)?;
    let mut f = std::fs::File::create(path).map_err(|e| Error::io(path, e))?;
    f.write_all(&bytes).map_err(|e| Error::io(path, e))?;
    Ok(())
}
