//! Reading and writing the small safetensors files of `mgdt-forward` (and of
//! the parity fixtures), with errors that name the tensor, the expected and
//! the found dtype and shape.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{bail, Context, Result};
use safetensors::{Dtype, SafeTensors};

/// The values of one tensor, by dtype.
#[derive(Debug, Clone, PartialEq)]
pub enum TensorData {
    /// uint8 values.
    U8(Vec<u8>),
    /// int32 values.
    I32(Vec<i32>),
    /// float32 values.
    F32(Vec<f32>),
}

impl TensorData {
    fn dtype_name(&self) -> &'static str {
        match self {
            TensorData::U8(_) => "U8",
            TensorData::I32(_) => "I32",
            TensorData::F32(_) => "F32",
        }
    }
}

/// A named tensor with its shape.
#[derive(Debug, Clone, PartialEq)]
pub struct NamedTensor {
    /// The tensor's name in the file.
    pub name: String,
    /// Its shape.
    pub shape: Vec<usize>,
    /// Its values, row-major.
    pub data: TensorData,
}

impl NamedTensor {
    /// Copies a candle tensor (converted to f32).
    pub fn from_tensor(name: &str, t: &candle_core::Tensor) -> Result<Self> {
        let v: Vec<f32> = t
            .to_dtype(candle_core::DType::F32)?
            .flatten_all()?
            .to_vec1()?;
        Ok(Self {
            name: name.to_string(),
            shape: t.dims().to_vec(),
            data: TensorData::F32(v),
        })
    }

    fn check_shape(&self, want: &[usize]) -> Result<()> {
        if self.shape != want {
            bail!("expected shape {want:?}, found {:?}", self.shape);
        }
        Ok(())
    }

    fn wrong_dtype<T>(&self, want: &str) -> Result<T> {
        bail!("expected dtype {want}, found {}", self.data.dtype_name())
    }

    /// The values as u8, if the dtype is U8 and the shape is `want`.
    pub fn as_u8(&self, want: &[usize]) -> Result<&[u8]> {
        match &self.data {
            TensorData::U8(v) => self.check_shape(want).map(|_| v.as_slice()),
            _ => self.wrong_dtype("U8"),
        }
    }

    /// The values as i32, if the dtype is I32 and the shape is `want`.
    pub fn as_i32(&self, want: &[usize]) -> Result<&[i32]> {
        match &self.data {
            TensorData::I32(v) => self.check_shape(want).map(|_| v.as_slice()),
            _ => self.wrong_dtype("I32"),
        }
    }

    /// The values as f32, if the dtype is F32 and the shape is `want`.
    pub fn as_f32(&self, want: &[usize]) -> Result<&[f32]> {
        match &self.data {
            TensorData::F32(v) => self.check_shape(want).map(|_| v.as_slice()),
            _ => self.wrong_dtype("F32"),
        }
    }
}

/// All tensors of a file, by name.
#[derive(Debug, Clone, Default)]
pub struct TensorFile {
    tensors: BTreeMap<String, NamedTensor>,
}

impl TensorFile {
    /// One tensor; an error lists the names the file has.
    pub fn get(&self, name: &str) -> Result<&NamedTensor> {
        self.tensors.get(name).with_context(|| {
            format!(
                "missing (the file has: {})",
                self.tensors.keys().cloned().collect::<Vec<_>>().join(", ")
            )
        })
    }
}

/// Reads a safetensors file of U8, I32 and F32 tensors.
pub fn read_tensors(path: &Path) -> Result<TensorFile> {
    let bytes = std::fs::read(path).context("cannot read the file")?;
    let st = SafeTensors::deserialize(&bytes)
        .map_err(|e| anyhow::anyhow!("not a valid safetensors file: {e}"))?;
    let mut tensors = BTreeMap::new();
    for (name, view) in st.tensors() {
        let raw = view.data();
        let data = match view.dtype() {
            Dtype::U8 => TensorData::U8(raw.to_vec()),
            Dtype::I32 => TensorData::I32(
                raw.chunks_exact(4)
                    .map(|b| i32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect(),
            ),
            Dtype::F32 => TensorData::F32(
                raw.chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect(),
            ),
            other => bail!("tensor `{name}` has dtype {other:?}; only U8, I32 and F32 are read"),
        };
        let shape = view.shape().to_vec();
        tensors.insert(name.clone(), NamedTensor { name, shape, data });
    }
    Ok(TensorFile { tensors })
}

/// Writes tensors to a safetensors file (atomically: a temporary file, then a rename).
pub fn write_tensors(path: &Path, tensors: &[NamedTensor]) -> Result<()> {
    let bytes: Vec<(String, Vec<u8>, Vec<usize>, Dtype)> = tensors
        .iter()
        .map(|t| {
            let (raw, dtype) = match &t.data {
                TensorData::U8(v) => (v.clone(), Dtype::U8),
                TensorData::I32(v) => {
                    (v.iter().flat_map(|x| x.to_le_bytes()).collect(), Dtype::I32)
                }
                TensorData::F32(v) => {
                    (v.iter().flat_map(|x| x.to_le_bytes()).collect(), Dtype::F32)
                }
            };
            (t.name.clone(), raw, t.shape.clone(), dtype)
        })
        .collect();
    let views = bytes
        .iter()
        .map(|(n, raw, shape, dtype)| {
            safetensors::tensor::TensorView::new(*dtype, shape.clone(), raw).map(|v| (n.clone(), v))
        })
        .collect::<std::result::Result<Vec<_>, _>>()?;
    let buf = safetensors::serialize(views, None)?;
    crate::write_atomic(path, &buf)
}
