//! Helpers shared by the integration tests: fixture paths and a small
//! reader of the fixtures' safetensors files.
#![allow(dead_code)]

use std::collections::HashMap;
use std::path::PathBuf;

use safetensors::{Dtype, SafeTensors};

/// `tests/fixtures/<name>`.
pub fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

/// One tensor of a fixture file.
pub struct Array {
    pub shape: Vec<usize>,
    pub dtype: Dtype,
    pub bytes: Vec<u8>,
}

impl Array {
    pub fn f32(&self) -> Vec<f32> {
        assert_eq!(self.dtype, Dtype::F32);
        self.bytes
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect()
    }
    pub fn f64(&self) -> Vec<f64> {
        assert_eq!(self.dtype, Dtype::F64);
        self.bytes
            .chunks_exact(8)
            .map(|b| f64::from_le_bytes(b.try_into().unwrap()))
            .collect()
    }
    pub fn i32(&self) -> Vec<i32> {
        assert_eq!(self.dtype, Dtype::I32);
        self.bytes
            .chunks_exact(4)
            .map(|b| i32::from_le_bytes(b.try_into().unwrap()))
            .collect()
    }
    pub fn u8(&self) -> Vec<u8> {
        assert_eq!(self.dtype, Dtype::U8);
        self.bytes.clone()
    }
}

/// Every tensor of a safetensors file.
pub fn read(path: &std::path::Path) -> HashMap<String, Array> {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let st = SafeTensors::deserialize(&bytes).unwrap();
    st.tensors()
        .into_iter()
        .map(|(n, v)| {
            (
                n,
                Array {
                    shape: v.shape().to_vec(),
                    dtype: v.dtype(),
                    bytes: v.data().to_vec(),
                },
            )
        })
        .collect()
}

/// Max abs difference of two equally long vectors.
pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "length mismatch");
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}
