//! Named `f32` tensors and their safetensors form: weight files, checkpoints and the weights on
//! the wire all go through here, so a file written by one process loads in every other (and in
//! PyTorch's `safetensors.torch.load_file`).

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::path::Path;

use safetensors::{Dtype, SafeTensors, View};

use super::{NetError, Result};

/// A row-major `f32` tensor.
#[derive(Clone, Debug, PartialEq)]
pub struct Array {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

impl Array {
    /// `data` laid out as `shape`; `None` when the two do not agree.
    pub fn new(shape: Vec<usize>, data: Vec<f32>) -> Option<Self> {
        (shape.iter().product::<usize>() == data.len()).then_some(Self { shape, data })
    }

    pub fn all_finite(&self) -> bool {
        self.data.iter().all(|x| x.is_finite())
    }
}

/// Named tensors: a network's weights, an optimizer's moments, a replay buffer.
pub type Weights = BTreeMap<String, Array>;

impl View for &Array {
    fn dtype(&self) -> Dtype {
        Dtype::F32
    }

    fn shape(&self) -> &[usize] {
        &self.shape
    }

    fn data(&self) -> Cow<'_, [u8]> {
        // safetensors is little-endian on every platform.
        Cow::Owned(self.data.iter().flat_map(|v| v.to_le_bytes()).collect())
    }

    fn data_len(&self) -> usize {
        self.data.len() * 4
    }
}

/// A row-major `u8` tensor: pictures in a replay buffer, a quarter of their `f32` size.
#[derive(Clone, Debug, PartialEq)]
pub struct ByteArray {
    pub shape: Vec<usize>,
    pub data: Vec<u8>,
}

pub type ByteWeights = BTreeMap<String, ByteArray>;

/// Either kind of tensor, for files that hold both.
enum Any<'a> {
    F32(&'a Array),
    U8(&'a ByteArray),
}

impl View for Any<'_> {
    fn dtype(&self) -> Dtype {
        match self {
            Any::F32(_) => Dtype::F32,
            Any::U8(_) => Dtype::U8,
        }
    }

    fn shape(&self) -> &[usize] {
        match self {
            Any::F32(a) => &a.shape,
            Any::U8(b) => &b.shape,
        }
    }

    fn data(&self) -> Cow<'_, [u8]> {
        match self {
            Any::F32(a) => a.data(),
            Any::U8(b) => Cow::Borrowed(&b.data),
        }
    }

    fn data_len(&self) -> usize {
        match self {
            Any::F32(a) => a.data_len(),
            Any::U8(b) => b.data.len(),
        }
    }
}

/// The safetensors bytes of `weights`.
pub fn to_bytes(weights: &Weights) -> Result<Vec<u8>> {
    safetensors::serialize(weights.iter(), None).map_err(|e| NetError::Format(e.to_string()))
}

/// Writes `f32s` and `u8s` as one safetensors file (whole, or not at all).
pub fn save_mixed(f32s: &Weights, u8s: &ByteWeights, path: &Path) -> Result<()> {
    if let Some(name) = f32s.keys().find(|k| u8s.contains_key(*k)) {
        return Err(NetError::Format(format!("tensor '{name}' is given twice")));
    }
    let all = f32s.iter().map(|(k, v)| (k, Any::F32(v))).chain(u8s.iter().map(|(k, v)| (k, Any::U8(v))));
    let bytes = safetensors::serialize(all, None).map_err(|e| NetError::Format(e.to_string()))?;
    std::fs::write(path, bytes).map_err(|e| NetError::Io(format!("{}: {e}", path.display())))
}

/// Every tensor of a file [`save_mixed`] wrote: the `f32` ones and the `u8` ones; any other
/// type is refused by name.
pub fn load_mixed(path: &Path) -> Result<(Weights, ByteWeights)> {
    let at = |e: NetError| NetError::Io(format!("{}: {e}", path.display()));
    let bytes = std::fs::read(path).map_err(|e| NetError::Io(format!("{}: {e}", path.display())))?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| at(NetError::Format(e.to_string())))?;
    let (mut f32s, mut u8s) = (Weights::new(), ByteWeights::new());
    for (name, view) in st.iter() {
        let shape = view.shape().to_vec();
        match view.dtype() {
            Dtype::F32 => {
                let data = view.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
                f32s.insert(name.to_string(), Array { shape, data });
            }
            Dtype::U8 => {
                u8s.insert(name.to_string(), ByteArray { shape, data: view.data().to_vec() });
            }
            other => return Err(at(NetError::Format(format!("tensor '{name}' is {other:?}, only F32 and U8 are read")))),
        }
    }
    Ok((f32s, u8s))
}

/// Every tensor of a safetensors buffer; anything but `f32` is refused by name.
pub fn from_bytes(bytes: &[u8]) -> Result<Weights> {
    let st = SafeTensors::deserialize(bytes).map_err(|e| NetError::Format(e.to_string()))?;
    let mut out = Weights::new();
    for (name, view) in st.iter() {
        if view.dtype() != Dtype::F32 {
            return Err(NetError::Format(format!("tensor '{name}' is {:?}, only F32 is read", view.dtype())));
        }
        let data = view.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
        out.insert(name.to_string(), Array { shape: view.shape().to_vec(), data });
    }
    Ok(out)
}

/// Writes `weights` to `path` (whole, or not at all if serialising fails).
pub fn save(weights: &Weights, path: &Path) -> Result<()> {
    let bytes = to_bytes(weights)?;
    std::fs::write(path, bytes).map_err(|e| NetError::Io(format!("{}: {e}", path.display())))
}

pub fn load(path: &Path) -> Result<Weights> {
    let bytes = std::fs::read(path).map_err(|e| NetError::Io(format!("{}: {e}", path.display())))?;
    from_bytes(&bytes).map_err(|e| NetError::Io(format!("{}: {e}", path.display())))
}

/// The tensor `name` with `shape`, refused when missing, misshapen or (with `check_finite`) not finite.
pub fn take<'a>(weights: &'a Weights, name: &str, shape: &[usize], check_finite: bool) -> Result<&'a Array> {
    let t = weights.get(name).ok_or_else(|| NetError::Missing(name.to_string()))?;
    if t.shape != shape {
        return Err(NetError::Shape { name: name.to_string(), got: t.shape.clone(), expected: shape.to_vec() });
    }
    if check_finite && !t.all_finite() {
        return Err(NetError::NotFinite(name.to_string()));
    }
    Ok(t)
}
