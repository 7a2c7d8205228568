//! [`PackedLinear`]: a linear layer packed once for one kernel, and its one
//! entry point [`PackedLinear::run`].

use std::fmt;

#[cfg(target_arch = "x86_64")]
use crate::amx::{Input as AmxInput, Output as AmxOutput};
use crate::bf16::round_to_bf16;
use crate::cpu::cpu_features;
use crate::int8::QuantLinear;
use crate::kind::{Epilogue, Kernel, KernelError, Precision};
use crate::pool::Pool;
use crate::scratch::AVec;
use crate::{amx, avx2, avx512, portable, util};

enum Weights {
    /// `[panel][k][32]` f32 (rounded to bf16 values for `Bf16Avx512`).
    Avx512(AVec<f32>),
    /// `[panel][k][16]` f32 (rounded to bf16 values for `Bf16Avx2`).
    Avx2(AVec<f32>),
    /// `[k, n]` row-major f32 (rounded for `Bf16Portable`).
    RowMajor(Vec<f32>),
    /// AMX B-tile layout, bf16 bits (three parts per weight for
    /// `F32AmxSplit`).
    Amx(AVec<u16>),
    /// int8 per output channel, in the int8 kernels' panels (they read
    /// f32 rows and quantize them per row on the way in).
    Int8(QuantLinear),
}

/// A linear layer `x @ w + b` with its weights packed once for one kernel.
///
/// Packing happens at construction; [`PackedLinear::run`] then allocates
/// nothing (its scratch space lives in the [`crate::Pool`] and only grows).
pub struct PackedLinear {
    k: usize,
    n: usize,
    kernel: Kernel,
    weights: Weights,
    /// `n` values, zero padded to a multiple of 32 (zeros without a bias).
    bias: Vec<f32>,
    has_bias: bool,
}

impl fmt::Debug for PackedLinear {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("PackedLinear")
            .field("k", &self.k)
            .field("n", &self.n)
            .field("kernel", &self.kernel)
            .field("has_bias", &self.has_bias)
            .finish()
    }
}

impl PackedLinear {
    /// Packs `w` (`[k, n]` row-major: the Haiku layout, `x @ w + b`) and the
    /// optional bias `b` (`n` values) for the best kernel of `precision` on
    /// this CPU ([`crate::CpuFeatures::kernel_for`]).
    ///
    /// # Panics
    /// If `k == 0`, `n == 0`, `w.len() != k * n` or `b.len() != n`
    /// (programmer errors: the shapes come from the model's config).
    pub fn new(w: &[f32], b: Option<&[f32]>, k: usize, n: usize, precision: Precision) -> Self {
        let kernel = cpu_features().kernel_for(precision);
        Self::build(w, b, k, n, kernel)
    }

    /// As [`PackedLinear::new`], but with an explicit kernel.
    ///
    /// # Errors
    /// [`KernelError::Unsupported`] if this CPU cannot run `kernel`.
    ///
    /// # Panics
    /// As [`PackedLinear::new`].
    pub fn with_kernel(
        w: &[f32],
        b: Option<&[f32]>,
        k: usize,
        n: usize,
        kernel: Kernel,
    ) -> Result<Self, KernelError> {
        cpu_features()
            .supports(kernel)
            .map_err(|reason| KernelError::Unsupported { kernel, reason })?;
        Ok(Self::build(w, b, k, n, kernel))
    }

    fn build(w: &[f32], b: Option<&[f32]>, k: usize, n: usize, kernel: Kernel) -> Self {
        assert!(
            k > 0 && n > 0,
            "PackedLinear needs k > 0 and n > 0, got k={k} n={n}"
        );
        assert_eq!(
            w.len(),
            k * n,
            "PackedLinear weights: expected k*n = {k}*{n} = {} values, got {}",
            k * n,
            w.len()
        );
        if let Some(b) = b {
            assert_eq!(
                b.len(),
                n,
                "PackedLinear bias: expected n = {n} values, got {}",
                b.len()
            );
        }
        let mut bias = vec![0.0f32; n.div_ceil(32) * 32];
        if let Some(b) = b {
            bias[..n].copy_from_slice(b);
        }
        // The bias stays f32 in every precision: it is added, not multiplied.
        let weights = match kernel {
            Kernel::F32Avx512 => Weights::Avx512(util::pack_panels(w, k, n, avx512::NR, false)),
            Kernel::Bf16Avx512 => Weights::Avx512(util::pack_panels(w, k, n, avx512::NR, true)),
            Kernel::F32Avx2 => Weights::Avx2(util::pack_panels(w, k, n, avx2::NR, false)),
            Kernel::Bf16Avx2 => Weights::Avx2(util::pack_panels(w, k, n, avx2::NR, true)),
            Kernel::F32Portable => Weights::RowMajor(w.to_vec()),
            Kernel::Bf16Portable => {
                Weights::RowMajor(w.iter().map(|&v| round_to_bf16(v)).collect())
            }
            Kernel::Bf16Amx => Weights::Amx(amx::pack_weights::<1>(w, k, n)),
            Kernel::F32AmxSplit => Weights::Amx(amx::pack_weights::<3>(w, k, n)),
            Kernel::Int8Amx
            | Kernel::Int8Avx512Vnni
            | Kernel::Int8AvxVnni
            | Kernel::Int8Avx2
            | Kernel::Int8Neon
            | Kernel::Int8Portable => Weights::Int8(QuantLinear::new(w, b, k, n, kernel)),
        };
        PackedLinear {
            k,
            n,
            kernel,
            weights,
            bias,
            has_bias: b.is_some(),
        }
    }

    /// Input width (rows of `w`).
    pub fn k(&self) -> usize {
        self.k
    }

    /// Output width (columns of `w`).
    pub fn n(&self) -> usize {
        self.n
    }

    /// The kernel this layer was packed for.
    pub fn kernel(&self) -> Kernel {
        self.kernel
    }

    /// The precision it computes in.
    pub fn precision(&self) -> Precision {
        self.kernel.precision()
    }

    /// Bytes held by the packed weights (padding included).
    pub fn weight_bytes(&self) -> usize {
        match &self.weights {
            Weights::Avx512(v) | Weights::Avx2(v) => v.len() * 4,
            Weights::RowMajor(v) => v.len() * 4,
            Weights::Amx(v) => v.len() * 2,
            Weights::Int8(q) => q.weight_bytes(),
        }
    }

    /// `epi(x @ w + b)` for every row of `input`, into `output`; runs on
    /// `pool`. The one entry point of the matmul:
    ///
    /// - [`Input::Rows`] / [`Output::Rows`]: plain `m x k` and `m x n`
    ///   row-major f32 rows;
    /// - [`Input::Fill`]: rows made by a function as they are needed (the
    ///   model's LayerNorm), laid out into a [`Staged`] that a second layer
    ///   of the same kernel can read again as [`Input::Staged`];
    /// - [`Output::Staged`]: the output laid out as the next layer's input
    ///   (on AMX rounded straight into its tiles, with no f32 copy).
    ///
    /// [`Epilogue::Store`] stores `x @ w + b`, [`Epilogue::Gelu`]
    /// `gelu_tanh(x @ w + b)`, [`Epilogue::AddTo`] `out + (x @ w + b)` (an
    /// f32 row output only). Every combination gives the numbers of the
    /// plain rows-to-rows product followed by the same element-wise
    /// operation, bitwise identical for every thread count of `pool`.
    ///
    /// # Panics
    /// If the input is not whole rows of `k` values, the output does not
    /// hold `m x n` values, a staged input was laid out for another kernel
    /// or width, `next` does not read `n` values, `AddTo` goes to a staged
    /// output, or when called from inside a job of `pool`.
    ///
    /// ```
    /// use mgdt_kernels::{gelu_tanh, Epilogue, Input, Output, PackedLinear, Pool, Precision, Staged};
    /// let pool = Pool::new(1)?;
    /// let layer = PackedLinear::new(&[2.0, -1.0], Some(&[0.25, 0.5]), 1, 2, Precision::F32);
    /// let mut h = [10.0f32, 20.0];
    /// layer.run(Input::Rows(&[1.0]), Output::Rows(&mut h), Epilogue::AddTo, &pool);
    /// assert_eq!(h, [12.25, 19.5]);
    /// layer.run(Input::Rows(&[1.0]), Output::Rows(&mut h), Epilogue::Gelu, &pool);
    /// assert_eq!(h, [gelu_tanh(2.25), gelu_tanh(-0.5)]);
    ///
    /// // Rows made on the fly ([i, 1]), an MLP's hidden layer staged for the next layer.
    /// let up = PackedLinear::new(&[1.0, 0.0, 0.0, 1.0], None, 2, 2, Precision::Bf16);
    /// let down = PackedLinear::new(&[2.0, 3.0], None, 2, 1, Precision::Bf16);
    /// let (mut x, mut hidden) = (Staged::default(), Staged::default());
    /// let fill = |i: usize, row: &mut [f32]| row.copy_from_slice(&[i as f32, 1.0]);
    /// let input = Input::Fill { rows: 3, fill: &fill, staged: &mut x };
    /// let output = Output::Staged { next: &down, staged: &mut hidden };
    /// up.run(input, output, Epilogue::Store, &pool);
    /// let mut out = [0.0f32; 3];
    /// down.run(Input::Staged(&hidden), Output::Rows(&mut out), Epilogue::Store, &pool);
    /// assert_eq!(out, [3.0, 5.0, 7.0]);
    /// # Ok::<(), mgdt_kernels::KernelError>(())
    /// ```
    pub fn run(&self, input: Input<'_>, output: Output<'_>, epi: Epilogue, pool: &Pool) {
        let staged = match input {
            Input::Rows(x) => {
                let k = self.k;
                assert!(
                    x.len().is_multiple_of(k),
                    "PackedLinear::run input: {} values are not rows of k = {k}",
                    x.len()
                );
                let m = x.len() / k;
                return match output {
                    Output::Rows(out) => self.rows_to_rows(x, m, out, pool, epi),
                    Output::Staged { next, staged } => {
                        self.rows_to_staged(x, m, next, staged, pool, epi)
                    }
                };
            }
            Input::Fill { rows, fill, staged } => {
                self.stage_fill(rows, staged, pool, fill);
                &*staged
            }
            Input::Staged(x) => x,
        };
        match output {
            Output::Rows(out) => self.staged_to_rows(staged, out, pool, epi),
            Output::Staged { next, staged: out } => {
                self.staged_to_staged(staged, next, out, pool, epi)
            }
        }
    }

    /// f32 rows in, f32 rows out.
    fn rows_to_rows(&self, x: &[f32], m: usize, out: &mut [f32], pool: &Pool, epi: Epilogue) {
        let (k, n) = (self.k, self.n);
        assert_eq!(
            x.len(),
            m * k,
            "PackedLinear::run input: expected m*k = {m}*{k} = {} values, got {}",
            m * k,
            x.len()
        );
        assert_eq!(
            out.len(),
            m * n,
            "PackedLinear::run output: expected m*n = {m}*{n} = {} values, got {}",
            m * n,
            out.len()
        );
        if m == 0 {
            return;
        }
        match (&self.weights, self.kernel) {
            (Weights::Int8(q), _) => q.forward(x, m, out, pool, epi),
            #[cfg(target_arch = "x86_64")]
            (Weights::Avx512(p), kernel) => {
                let round = kernel == Kernel::Bf16Avx512;
                avx512::forward(p, &self.bias, k, n, x, m, out, pool, round, epi)
            }
            #[cfg(target_arch = "x86_64")]
            (Weights::Avx2(p), kernel) => {
                let round = kernel == Kernel::Bf16Avx2;
                avx2::forward(p, &self.bias, k, n, x, m, out, pool, round, epi)
            }
            #[cfg(target_arch = "x86_64")]
            (Weights::Amx(_), _) => self.amx(AmxInput::Rows(x), m, AmxOutput::Rows(out), pool, epi),
            (Weights::RowMajor(w), kernel) => {
                let round = kernel == Kernel::Bf16Portable;
                portable::forward(w, &self.bias[..n], k, n, x, m, out, pool, round, epi)
            }
            #[cfg(not(target_arch = "x86_64"))]
            _ => unreachable!("x86 kernels are never selected on this architecture"),
        }
    }
}

impl PackedLinear {
    /// The AMX kernels' driver for this layer's part count.
    #[cfg(target_arch = "x86_64")]
    fn amx(
        &self,
        input: AmxInput<'_>,
        m: usize,
        output: AmxOutput<'_>,
        pool: &Pool,
        epi: Epilogue,
    ) {
        let Weights::Amx(p) = &self.weights else {
            unreachable!("only AMX layers have tiles")
        };
        let (k, n) = (self.k, self.n);
        match self.kernel {
            Kernel::F32AmxSplit => {
                amx::forward::<3>(p, &self.bias, k, n, input, m, output, pool, epi)
            }
            _ => amx::forward::<1>(p, &self.bias, k, n, input, m, output, pool, epi),
        }
    }

    /// Panics unless `x` was staged for this layer's kernel and width
    /// (`what`: the calling method, for the message).
    fn check_staged(&self, x: &Staged, what: &str) {
        assert!(
            x.k == self.k && x.parts == self.input_parts(),
            "PackedLinear::{what}: input staged as {} values x {} part(s), this layer reads {} x {}",
            x.k,
            x.parts,
            self.k,
            self.input_parts()
        );
    }

    /// Panics unless `next` reads this layer's output width and `epi`
    /// needs no f32 residual (a staged output has none).
    fn check_next(&self, next: &PackedLinear, epi: Epilogue, what: &str) {
        assert_eq!(
            next.k, self.n,
            "PackedLinear::{what}: the next layer reads {} values per row, this one writes {}",
            next.k, self.n
        );
        assert_ne!(
            epi,
            Epilogue::AddTo,
            "PackedLinear::{what} cannot add to a residual"
        );
    }

    /// bf16 parts per value of this layer's packed input (0: f32 rows).
    fn input_parts(&self) -> usize {
        match self.kernel {
            Kernel::Bf16Amx => 1,
            Kernel::F32AmxSplit => 3,
            _ => 0,
        }
    }

    /// Lays out `x` (`m x k` row-major) as this layer's input.
    // Only the AMX packers use the pool.
    #[cfg_attr(not(target_arch = "x86_64"), allow(unused_variables))]
    fn stage_rows(&self, x: &[f32], m: usize, out: &mut Staged, pool: &Pool) {
        let k = self.k;
        assert_eq!(
            x.len(),
            m * k,
            "PackedLinear::run staged input: expected m*k = {m}*{k} = {} values, got {}",
            m * k,
            x.len()
        );
        out.set(m, k, self.input_parts());
        match out.parts {
            0 => out.rows[..m * k].copy_from_slice(x),
            #[cfg(target_arch = "x86_64")]
            1 => amx::pack_input::<1>(x, m, k, out.tiles_mut(), pool),
            #[cfg(target_arch = "x86_64")]
            3 => amx::pack_input::<3>(x, m, k, out.tiles_mut(), pool),
            p => unreachable!("no kernel packs {p} parts"),
        }
    }

    /// Lays out the `m` rows that `fill` writes as this layer's input, 16
    /// rows at a time per thread, so the `m x k` f32 matrix is never written
    /// whole; the numbers are those of [`Self::stage_rows`] on the same rows.
    fn stage_fill(
        &self,
        m: usize,
        out: &mut Staged,
        pool: &Pool,
        fill: &(dyn Fn(usize, &mut [f32]) + Sync),
    ) {
        let k = self.k;
        out.set(m, k, self.input_parts());
        match out.parts {
            0 => {
                let rows = util::SendPtr::new(out.rows.as_mut_ptr());
                pool.run(m.div_ceil(16), |t| {
                    for i in t * 16..((t + 1) * 16).min(m) {
                        // SAFETY: rows holds m * k values (set above) and
                        // row i belongs to this part alone.
                        fill(i, unsafe {
                            std::slice::from_raw_parts_mut(rows.get().add(i * k), k)
                        });
                    }
                });
            }
            #[cfg(target_arch = "x86_64")]
            1 => amx::stage_with::<1>(m, k, out.tiles_mut(), pool, fill),
            #[cfg(target_arch = "x86_64")]
            3 => amx::stage_with::<3>(m, k, out.tiles_mut(), pool, fill),
            p => unreachable!("no kernel packs {p} parts"),
        }
    }

    /// f32 rows in, `next`'s input out: where both layers run the same AMX
    /// kernel the finished blocks are rounded straight into `next`'s tiles.
    fn rows_to_staged(
        &self,
        x: &[f32],
        m: usize,
        next: &PackedLinear,
        out: &mut Staged,
        pool: &Pool,
        epi: Epilogue,
    ) {
        let (k, n) = (self.k, self.n);
        assert_eq!(
            x.len(),
            m * k,
            "PackedLinear::run input: expected m*k = {m}*{k} = {} values, got {}",
            m * k,
            x.len()
        );
        self.check_next(next, epi, "run");
        let parts = next.input_parts();
        if m > 0 && parts > 0 && parts == self.input_parts() {
            out.set(m, n, parts);
            #[cfg(target_arch = "x86_64")]
            self.amx(
                AmxInput::Rows(x),
                m,
                AmxOutput::Tiles(out.tiles_mut()),
                pool,
                epi,
            );
            return;
        }
        if parts == 0 {
            // `next` reads f32 rows: write them in place.
            out.set(m, n, 0);
            self.rows_to_rows(x, m, &mut out.rows[..m * n], pool, epi);
            return;
        }
        self.stage_via_rows(m, next, out, pool, |rows| {
            self.rows_to_rows(x, m, rows, pool, epi)
        });
    }

    /// Staged input in, `next`'s input out.
    fn staged_to_staged(
        &self,
        x: &Staged,
        next: &PackedLinear,
        out: &mut Staged,
        pool: &Pool,
        epi: Epilogue,
    ) {
        let (m, k, n) = (x.m, self.k, self.n);
        self.check_staged(x, "run");
        if x.parts == 0 {
            return self.rows_to_staged(&x.rows[..m * k], m, next, out, pool, epi);
        }
        self.check_next(next, epi, "run");
        let parts = next.input_parts();
        if m > 0 && parts == self.input_parts() {
            out.set(m, n, parts);
            #[cfg(target_arch = "x86_64")]
            self.amx(
                AmxInput::Tiles(x.tiles()),
                m,
                AmxOutput::Tiles(out.tiles_mut()),
                pool,
                epi,
            );
            return;
        }
        self.stage_via_rows(m, next, out, pool, |rows| {
            self.staged_to_rows(x, rows, pool, epi)
        });
    }

    /// The staged forwards' route where `next` reads another layout:
    /// `write` computes this layer's `m x n` output rows into `out`'s f32
    /// scratch, then `next` stages them.
    fn stage_via_rows(
        &self,
        m: usize,
        next: &PackedLinear,
        out: &mut Staged,
        pool: &Pool,
        write: impl FnOnce(&mut [f32]),
    ) {
        let mut rows = std::mem::take(&mut out.scratch);
        rows.resize(m * self.n, 0.0);
        write(&mut rows);
        next.stage_rows(&rows, m, out, pool);
        out.scratch = rows;
    }

    /// Staged input in, f32 rows out.
    fn staged_to_rows(&self, x: &Staged, out: &mut [f32], pool: &Pool, epi: Epilogue) {
        let (m, k, n) = (x.m, self.k, self.n);
        self.check_staged(x, "run");
        assert_eq!(
            out.len(),
            m * n,
            "PackedLinear::run output: expected m*n = {m}*{n} = {} values, got {}",
            m * n,
            out.len()
        );
        if m == 0 {
            return;
        }
        match x.parts {
            0 => self.rows_to_rows(&x.rows[..m * k], m, out, pool, epi),
            #[cfg(target_arch = "x86_64")]
            _ => self.amx(
                AmxInput::Tiles(x.tiles()),
                m,
                AmxOutput::Rows(out),
                pool,
                epi,
            ),
            #[cfg(not(target_arch = "x86_64"))]
            _ => unreachable!("x86 kernels are never selected on this architecture"),
        }
    }
}

/// The input of [`PackedLinear::run`].
pub enum Input<'a> {
    /// `m x k` f32 rows, row-major and contiguous (`m` = length / `k`).
    Rows(&'a [f32]),
    /// `rows` rows of `k` values that `fill(i, row)` writes into `row`, laid
    /// out into `staged` as they are made (each thread 16 rows at a time),
    /// so the f32 matrix is never written whole; afterwards `staged` holds
    /// the input for another layer of the same kernel ([`Input::Staged`]).
    /// `fill` runs on the pool's threads, each row once, in no fixed
    /// order; a panic of `fill` is re-raised.
    Fill {
        /// Number of rows.
        rows: usize,
        /// Writes row `i`.
        fill: &'a (dyn Fn(usize, &mut [f32]) + Sync),
        /// Where the laid-out input goes.
        staged: &'a mut Staged,
    },
    /// An input already laid out for this layer's kernel and width (by
    /// [`Input::Fill`] or a previous layer's [`Output::Staged`]).
    Staged(&'a Staged),
}

/// The output of [`PackedLinear::run`].
pub enum Output<'a> {
    /// `m x n` f32 rows, row-major and contiguous (holding the residual on
    /// entry for [`Epilogue::AddTo`]).
    Rows(&'a mut [f32]),
    /// The output laid out as the input of `next` (whose `k` is this
    /// layer's `n`), for `next` to read as [`Input::Staged`].
    Staged {
        /// The layer that reads the output.
        next: &'a PackedLinear,
        /// Where the laid-out output goes.
        staged: &'a mut Staged,
    },
}

/// A matmul input laid out once for the kernel that reads it
/// ([`Input::Fill`], [`Output::Staged`], read as [`Input::Staged`]): f32
/// rows for the FMA and int8 kernels (int8 quantizes each row as it packs
/// it), bf16 AMX tiles for the AMX ones. Its buffers only grow, so a reused
/// `Staged` allocates nothing in the steady state.
///
/// ```
/// use mgdt_kernels::{Epilogue, Input, Output, PackedLinear, Pool, Precision, Staged};
/// let up = PackedLinear::new(&[1.0, -1.0], None, 1, 2, Precision::Bf16);
/// let down = PackedLinear::new(&[2.0, 3.0], None, 2, 1, Precision::Bf16);
/// let pool = Pool::new(1)?;
/// let mut hidden = Staged::default();
/// let staged = Output::Staged { next: &down, staged: &mut hidden };
/// up.run(Input::Rows(&[1.5]), staged, Epilogue::Store, &pool);
/// let mut out = [0.0f32];
/// down.run(Input::Staged(&hidden), Output::Rows(&mut out), Epilogue::Store, &pool);
/// assert_eq!(out, [1.5 * 2.0 - 1.5 * 3.0]);
/// # Ok::<(), mgdt_kernels::KernelError>(())
/// ```
#[derive(Default)]
pub struct Staged {
    m: usize,
    k: usize,
    /// bf16 parts per value in `tiles`; 0: the values are f32 `rows`.
    parts: usize,
    rows: Vec<f32>,
    #[cfg(target_arch = "x86_64")]
    tiles: Option<AVec<u16>>,
    /// f32 output of a layer whose kernel cannot write tiles directly.
    scratch: Vec<f32>,
}

impl fmt::Debug for Staged {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Staged")
            .field("m", &self.m)
            .field("k", &self.k)
            .field("parts", &self.parts)
            .finish()
    }
}

impl Staged {
    /// Rows staged.
    pub fn rows(&self) -> usize {
        self.m
    }

    /// Values per row.
    pub fn width(&self) -> usize {
        self.k
    }

    fn set(&mut self, m: usize, k: usize, parts: usize) {
        (self.m, self.k, self.parts) = (m, k, parts);
        if parts == 0 {
            if self.rows.len() < m * k {
                self.rows.resize(m * k, 0.0);
            }
        } else {
            #[cfg(target_arch = "x86_64")]
            {
                let need = match parts {
                    1 => amx::tile_values::<1>(m, k),
                    _ => amx::tile_values::<3>(m, k),
                };
                if self.tiles.as_ref().is_none_or(|t| t.len() < need) {
                    self.tiles = Some(AVec::zeroed(need.next_power_of_two()));
                }
            }
        }
    }

    #[cfg(target_arch = "x86_64")]
    fn tiles(&self) -> &[u16] {
        self.tiles.as_ref().map(|t| t.as_slice()).unwrap_or(&[])
    }

    #[cfg(target_arch = "x86_64")]
    fn tiles_mut(&mut self) -> &mut [u16] {
        self.tiles
            .as_mut()
            .map(|t| t.as_mut_slice())
            .unwrap_or(&mut [])
    }
}
