//! A small, strict reader of NumPy `.npy` files (format versions 1, 2 and 3)
//! for the dtypes of the DQN Replay Dataset's reward, terminal and
//! add_count arrays. Errors name the file.

use std::path::Path;

use super::StatsError;

/// The element type of an array (little-endian or single-byte only).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    /// `<f4`
    F32,
    /// `<f8`
    F64,
    /// `|u1`
    U8,
    /// `|b1`
    Bool,
    /// `<i4`
    I32,
    /// `<i8`
    I64,
    /// `<u4`
    U32,
    /// `<u8`
    U64,
}

impl Dtype {
    fn parse(descr: &str) -> Option<Dtype> {
        Some(match descr {
            "<f4" => Dtype::F32,
            "<f8" => Dtype::F64,
            "|u1" | "<u1" => Dtype::U8,
            "|b1" => Dtype::Bool,
            "<i4" => Dtype::I32,
            "<i8" => Dtype::I64,
            "<u4" => Dtype::U32,
            "<u8" => Dtype::U64,
            _ => return None,
        })
    }

    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            Dtype::U8 | Dtype::Bool => 1,
            Dtype::F32 | Dtype::I32 | Dtype::U32 => 4,
            Dtype::F64 | Dtype::I64 | Dtype::U64 => 8,
        }
    }

    /// NumPy's name of the dtype, for messages.
    pub fn numpy_name(self) -> &'static str {
        match self {
            Dtype::F32 => "float32",
            Dtype::F64 => "float64",
            Dtype::U8 => "uint8",
            Dtype::Bool => "bool",
            Dtype::I32 => "int32",
            Dtype::I64 => "int64",
            Dtype::U32 => "uint32",
            Dtype::U64 => "uint64",
        }
    }
}

/// A parsed `.npy` file: header fields and the raw little-endian data.
#[derive(Debug, Clone)]
pub struct NpyArray {
    /// Element type.
    pub dtype: Dtype,
    /// Shape (empty for a 0-d array).
    pub shape: Vec<usize>,
    /// The data bytes (exactly `product(shape) * dtype.size()`).
    pub data: Vec<u8>,
}

fn bad(path: &Path, reason: impl Into<String>) -> StatsError {
    StatsError::Npy {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

impl NpyArray {
    /// Parses the bytes of a `.npy` file; `path` is only used in errors.
    pub fn parse(bytes: Vec<u8>, path: &Path) -> Result<NpyArray, StatsError> {
        const MAGIC: &[u8] = b"\x93NUMPY";
        if bytes.len() < 10 || &bytes[..6] != MAGIC {
            return Err(bad(
                path,
                "not a .npy array: expected the magic bytes \\x93NUMPY at the start",
            ));
        }
        let (major, minor) = (bytes[6], bytes[7]);
        let (header_len, start) = match major {
            1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10usize),
            2 | 3 => {
                if bytes.len() < 12 {
                    return Err(bad(path, "truncated .npy header"));
                }
                (
                    u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
                    12,
                )
            }
            _ => {
                return Err(bad(
                    path,
                    format!(
                    "unsupported .npy format version {major}.{minor} (expected 1.x, 2.x or 3.x)"
                ),
                ))
            }
        };
        let end = start
            .checked_add(header_len)
            .filter(|&e| e <= bytes.len())
            .ok_or_else(|| {
                bad(
                    path,
                    format!(
                        "truncated .npy header: it claims {header_len} bytes, the file has {}",
                        bytes.len() - start
                    ),
                )
            })?;
        let header = std::str::from_utf8(&bytes[start..end])
            .map_err(|_| bad(path, "the .npy header is not text"))?;
        let (descr, fortran, shape) = parse_header(header)
            .map_err(|e| bad(path, format!("bad .npy header {header:?}: {e}")))?;
        let dtype = Dtype::parse(&descr).ok_or_else(|| StatsError::Dtype {
            path: path.to_path_buf(),
            expected: "one of <f4, <f8, |u1, |b1, <i4, <i8, <u4, <u8".into(),
            found: descr.clone(),
        })?;
        if fortran && shape.len() > 1 {
            return Err(bad(
                path,
                "Fortran-ordered arrays of 2 or more dimensions are not supported",
            ));
        }
        let count = shape
            .iter()
            .try_fold(1usize, |a, &d| a.checked_mul(d))
            .ok_or_else(|| bad(path, "the shape overflows"))?;
        let want = count
            .checked_mul(dtype.size())
            .ok_or_else(|| bad(path, "the shape overflows"))?;
        let have = bytes.len() - end;
        if have != want {
            return Err(bad(
                path,
                format!(
                    "data length mismatch: shape {shape:?} of {} needs {want} bytes, the file has {have}",
                    dtype.numpy_name()
                ),
            ));
        }
        let mut data = bytes;
        data.drain(..end);
        Ok(NpyArray { dtype, shape, data })
    }

    /// The number of elements.
    pub fn len(&self) -> usize {
        self.data.len() / self.dtype.size()
    }

    /// Whether the array has no element.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    fn expect_1d(&self, path: &Path) -> Result<(), StatsError> {
        if self.shape.len() != 1 {
            return Err(StatsError::Shape {
                path: path.to_path_buf(),
                expected: "a 1-d array".into(),
                found: format!("{:?}", self.shape),
            });
        }
        Ok(())
    }

    /// The elements of a 1-d float32 array.
    pub fn into_f32_1d(self, path: &Path) -> Result<Vec<f32>, StatsError> {
        if self.dtype != Dtype::F32 {
            return Err(StatsError::Dtype {
                path: path.to_path_buf(),
                expected: "float32 (<f4)".into(),
                found: self.dtype.numpy_name().into(),
            });
        }
        self.expect_1d(path)?;
        Ok(self
            .data
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    }

    /// The elements of a 1-d uint8 (or bool) array.
    pub fn into_u8_1d(self, path: &Path) -> Result<Vec<u8>, StatsError> {
        if !matches!(self.dtype, Dtype::U8 | Dtype::Bool) {
            return Err(StatsError::Dtype {
                path: path.to_path_buf(),
                expected: "uint8 (|u1) or bool (|b1)".into(),
                found: self.dtype.numpy_name().into(),
            });
        }
        self.expect_1d(path)?;
        Ok(self.data)
    }

    /// The value of a 0-d integer array (int32, int64, uint32 or uint64).
    pub fn into_int_scalar(self, path: &Path) -> Result<i128, StatsError> {
        if !self.shape.is_empty() {
            return Err(StatsError::Shape {
                path: path.to_path_buf(),
                expected: "a 0-d array (a single integer)".into(),
                found: format!("{:?}", self.shape),
            });
        }
        let d = &self.data;
        Ok(match self.dtype {
            Dtype::I32 => i32::from_le_bytes([d[0], d[1], d[2], d[3]]) as i128,
            Dtype::U32 => u32::from_le_bytes([d[0], d[1], d[2], d[3]]) as i128,
            Dtype::I64 => i64::from_le_bytes(d[..8].try_into().expect("8 bytes")) as i128,
            Dtype::U64 => u64::from_le_bytes(d[..8].try_into().expect("8 bytes")) as i128,
            other => {
                return Err(StatsError::Dtype {
                    path: path.to_path_buf(),
                    expected: "an integer (int32, int64, uint32 or uint64)".into(),
                    found: other.numpy_name().into(),
                })
            }
        })
    }
}

/// Parses `{'descr': '<f4', 'fortran_order': False, 'shape': (3,), }`.
fn parse_header(h: &str) -> Result<(String, bool, Vec<usize>), String> {
    let mut p = Parser {
        s: h.trim_end().as_bytes(),
        i: 0,
    };
    let mut descr = None;
    let mut fortran = None;
    let mut shape = None;
    p.expect(b'{')?;
    loop {
        p.ws();
        if p.eat(b'}') {
            break;
        }
        let key = p.string()?;
        p.ws();
        p.expect(b':')?;
        p.ws();
        match key.as_str() {
            "descr" => descr = Some(p.string()?),
            "fortran_order" => fortran = Some(p.boolean()?),
            "shape" => shape = Some(p.tuple()?),
            other => return Err(format!("unexpected key {other:?}")),
        }
        p.ws();
        if !p.eat(b',') {
            p.ws();
            p.expect(b'}')?;
            break;
        }
    }
    p.ws();
    if p.i != p.s.len() {
        return Err("text after the closing brace".into());
    }
    Ok((
        descr.ok_or("missing 'descr'")?,
        fortran.ok_or("missing 'fortran_order'")?,
        shape.ok_or("missing 'shape'")?,
    ))
}

struct Parser<'a> {
    s: &'a [u8],
    i: usize,
}

impl Parser<'_> {
    fn ws(&mut self) {
        while self.i < self.s.len() && self.s[self.i].is_ascii_whitespace() {
            self.i += 1;
        }
    }
    fn eat(&mut self, c: u8) -> bool {
        if self.s.get(self.i) == Some(&c) {
            self.i += 1;
            true
        } else {
            false
        }
    }
    fn expect(&mut self, c: u8) -> Result<(), String> {
        if self.eat(c) {
            Ok(())
        } else {
            Err(format!("expected '{}' at offset {}", c as char, self.i))
        }
    }
    fn string(&mut self) -> Result<String, String> {
        let q = match self.s.get(self.i) {
            Some(&q @ (b'\'' | b'"')) => q,
            _ => return Err(format!("expected a quoted string at offset {}", self.i)),
        };
        self.i += 1;
        let start = self.i;
        while self.i < self.s.len() && self.s[self.i] != q {
            self.i += 1;
        }
        if self.i == self.s.len() {
            return Err("unterminated string".into());
        }
        let out = String::from_utf8_lossy(&self.s[start..self.i]).into_owned();
        self.i += 1;
        Ok(out)
    }
    fn boolean(&mut self) -> Result<bool, String> {
        let rest = &self.s[self.i..];
        if rest.starts_with(b"True") {
            self.i += 4;
            Ok(true)
        } else if rest.starts_with(b"False") {
            self.i += 5;
            Ok(false)
        } else {
            Err(format!("expected True or False at offset {}", self.i))
        }
    }
    fn tuple(&mut self) -> Result<Vec<usize>, String> {
        self.expect(b'(')?;
        let mut out = Vec::new();
        loop {
            self.ws();
            if self.eat(b')') {
                break;
            }
            let start = self.i;
            while self.i < self.s.len() && self.s[self.i].is_ascii_digit() {
                self.i += 1;
            }
            if start == self.i {
                return Err(format!("expected a dimension at offset {}", self.i));
            }
            let v: usize = std::str::from_utf8(&self.s[start..self.i])
                .expect("ascii digits")
                .parse()
                .map_err(|_| "dimension too large".to_string())?;
            out.push(v);
            self.ws();
            if !self.eat(b',') {
                self.ws();
                self.expect(b')')?;
                break;
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_forms() {
        assert_eq!(
            parse_header("{'descr': '<f4', 'fortran_order': False, 'shape': (3,), }  \n").unwrap(),
            ("<f4".to_string(), false, vec![3])
        );
        assert_eq!(
            parse_header("{'descr': '<i8', 'fortran_order': False, 'shape': ()}").unwrap(),
            ("<i8".to_string(), false, vec![])
        );
        assert_eq!(
            parse_header("{'shape': (2, 5), 'fortran_order': True, 'descr': '|u1'}").unwrap(),
            ("|u1".to_string(), true, vec![2, 5])
        );
        assert!(parse_header("{'descr': '<f4', 'shape': (3,)}").is_err());
        assert!(parse_header("{'descr': '<f4', 'fortran_order': Maybe, 'shape': (3,)}").is_err());
        assert!(parse_header("{'descr': '<f4', 'fortran_order': False, 'shape': (x,)}").is_err());
        assert!(parse_header("{'descr': '<f4', 'fortran_order': False, 'shape': (3,)} x").is_err());
    }
}
