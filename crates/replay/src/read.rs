//! One replay file: gzip, its SHA-256, and the `.npy` array inside (parsed
//! by `npyz`, which reads the dataset's 0-d add_count arrays and its dtypes;
//! tried on logs written by dopamine's own buffer, `tests/data/dopamine`).

use std::fs::File;
use std::io::{BufReader, Cursor, Read};
use std::path::Path;

use flate2::read::MultiGzDecoder;
use npyz::{DType, NpyFile, NpyHeader, TypeChar};
use sha2::{Digest, Sha256};

use crate::ReplayError;

/// A file's SHA-256 (lower-case hex) and size on disk.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct SourceDigest {
    pub sha256: String,
    pub bytes: u64,
}

struct HashingReader<R> {
    inner: R,
    hasher: Sha256,
    bytes: u64,
}

impl<R: Read> Read for HashingReader<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.inner.read(buf)?;
        self.hasher.update(&buf[..n]);
        self.bytes += n as u64;
        Ok(n)
    }
}

/// Reads a whole file through gzip: the decompressed bytes, and the file's
/// own SHA-256 and size.
fn read_gz(path: &Path) -> Result<(Vec<u8>, SourceDigest), ReplayError> {
    let io = |source| ReplayError::Io {
        path: path.into(),
        source,
    };
    let f = File::open(path).map_err(io)?;
    let mut hashing = HashingReader {
        inner: BufReader::new(f),
        hasher: Sha256::new(),
        bytes: 0,
    };
    let mut out = Vec::new();
    MultiGzDecoder::new(&mut hashing)
        .read_to_end(&mut out)
        .map_err(|source| {
            use std::io::ErrorKind::*;
            if matches!(source.kind(), InvalidInput | InvalidData | UnexpectedEof) {
                ReplayError::Gzip {
                    path: path.into(),
                    source,
                }
            } else {
                io(source)
            }
        })?;
    // the decoder stops at the end of the last gzip member: hash any rest too
    std::io::copy(&mut hashing, &mut std::io::sink()).map_err(io)?;
    let sha256 = hashing
        .hasher
        .finalize()
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    Ok((
        out,
        SourceDigest {
            sha256,
            bytes: hashing.bytes,
        },
    ))
}

/// The element kind a replay array must have.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Kind {
    /// float32, 1-d (rewards).
    F32,
    /// uint8 or bool, 1-d (terminals).
    U8,
    /// A 0-d integer of 4 or 8 bytes (add_count).
    IntScalar,
}

/// A parsed replay array.
pub(crate) enum Array {
    F32(Vec<f32>),
    U8(Vec<u8>),
    Int(i128),
}

fn npy_err(path: &Path, e: std::io::Error) -> ReplayError {
    ReplayError::Npy {
        path: path.into(),
        reason: format!("not a valid .npy array: {e}"),
    }
}

/// Reads one gzipped `.npy` file of the given kind.
pub(crate) fn read_array(path: &Path, kind: Kind) -> Result<(Array, SourceDigest), ReplayError> {
    let (bytes, digest) = read_gz(path)?;
    let total = bytes.len() as u64;
    let mut cur = Cursor::new(bytes);
    let header = NpyHeader::from_reader(&mut cur).map_err(|e| npy_err(path, e))?;
    let data_len = total - cur.position();
    let shape = header.shape().to_vec();
    let dtype = header.dtype();
    // npyz reads exactly the elements the header announces: check the rest
    if let Some(need) = dtype
        .num_bytes()
        .and_then(|b| shape.iter().try_fold(b as u64, |a, &d| a.checked_mul(d)))
    {
        if need != data_len {
            return Err(ReplayError::Npy {
                path: path.into(),
                reason: format!(
                    "data length mismatch: shape {shape:?} of {} needs {need} bytes, the file has {data_len}",
                    dtype.descr()
                ),
            });
        }
    }
    let npy = NpyFile::with_header(header, &mut cur);
    let descr = dtype.descr();
    let ts = match &dtype {
        DType::Plain(ts) => ts.clone(),
        _ => {
            return Err(ReplayError::Dtype {
                path: path.into(),
                expected: expected(kind).into(),
                found: descr,
            })
        }
    };
    let (tc, size) = (ts.type_char(), ts.size_field());
    let wrong = || ReplayError::Dtype {
        path: path.into(),
        expected: expected(kind).into(),
        found: descr.clone(),
    };
    let want_dims = match kind {
        Kind::F32 | Kind::U8 => 1,
        Kind::IntScalar => 0,
    };
    if shape.len() != want_dims {
        return Err(ReplayError::Shape {
            path: path.into(),
            expected: if want_dims == 1 {
                "a 1-d array".into()
            } else {
                "a 0-d array (a single integer)".into()
            },
            found: format!("{shape:?}"),
        });
    }
    let e = |err| npy_err(path, err);
    let array = match (kind, tc, size) {
        (Kind::F32, TypeChar::Float, 4) => Array::F32(npy.into_vec::<f32>().map_err(e)?),
        (Kind::U8, TypeChar::Uint, 1) => Array::U8(npy.into_vec::<u8>().map_err(e)?),
        (Kind::U8, TypeChar::Bool, 1) => Array::U8(
            npy.into_vec::<bool>()
                .map_err(e)?
                .into_iter()
                .map(u8::from)
                .collect(),
        ),
        (Kind::IntScalar, TypeChar::Int, 4) => {
            Array::Int(npy.into_vec::<i32>().map_err(e)?[0].into())
        }
        (Kind::IntScalar, TypeChar::Int, 8) => {
            Array::Int(npy.into_vec::<i64>().map_err(e)?[0].into())
        }
        (Kind::IntScalar, TypeChar::Uint, 4) => {
            Array::Int(npy.into_vec::<u32>().map_err(e)?[0].into())
        }
        (Kind::IntScalar, TypeChar::Uint, 8) => {
            Array::Int(npy.into_vec::<u64>().map_err(e)?[0].into())
        }
        _ => return Err(wrong()),
    };
    Ok((array, digest))
}

fn expected(kind: Kind) -> &'static str {
    match kind {
        Kind::F32 => "float32 (<f4)",
        Kind::U8 => "uint8 (|u1) or bool (|b1)",
        Kind::IntScalar => "an integer (int32, int64, uint32 or uint64)",
    }
}
