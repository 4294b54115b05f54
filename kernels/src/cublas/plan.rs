//! The arguments of one `cublasGemmStridedBatchedEx` call for a row-major batched product, worked out from
//! the operands' shapes and strides alone (no CUDA here, so the tests run anywhere: `rustc --edition 2024
//! --test kernels/src/cublas/plan.rs`).
//!
//! burn's tensors are row-major and cuBLAS is column-major. A row-major `C = op(A) · op(B)` (`[M, N]`,
//! leading dimension `N`) is the column-major `Cᵀ = op(B)ᵀ · op(A)ᵀ` (`N × M`), and the buffer of a
//! row-major `[r, c]` matrix read column-major with leading dimension `c` is its transpose. So cuBLAS is
//! called with the operands swapped (`B` first), `m = N`, `n = M`, and each operand transposed by cuBLAS
//! exactly when the product wants it transposed xor it is stored column-major (a transposed view).

/// How one operand, a `[slots, rows, cols]` tensor, lies in memory, as cuBLAS can read it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Layout {
    pub slots: usize,
    pub rows: usize,
    pub cols: usize,
    /// Stored column by column (a transposed view of a row-major tensor).
    pub col_major: bool,
    /// Elements between consecutive rows (row-major) or columns (column-major).
    pub ld: usize,
    /// Elements between consecutive slots (0: one slot, or one matrix broadcast over the slots).
    pub slot_stride: usize,
}

impl Layout {
    /// The layout of a tensor of `shape` and `strides` (in elements), or `None` where cuBLAS cannot read it
    /// as it is (neither its rows nor its columns are contiguous): it is made contiguous first.
    pub fn of(shape: [usize; 3], strides: [usize; 3]) -> Option<Layout> {
        let [slots, rows, cols] = shape;
        let [ss, rs, cs] = strides;
        let slot_stride = if slots == 1 { 0 } else { ss };
        // a dimension of size 1 has no meaningful stride
        if (cs == 1 || cols == 1) && (rows == 1 || rs >= cols) {
            let ld = if rows == 1 { cols } else { rs };
            return Some(Layout { slots, rows, cols, col_major: false, ld: ld.max(1), slot_stride });
        }
        if (rs == 1 || rows == 1) && (cols == 1 || cs >= rows) {
            let ld = if cols == 1 { rows } else { cs };
            return Some(Layout { slots, rows, cols, col_major: true, ld: ld.max(1), slot_stride });
        }
        None
    }

    /// `(rows, cols)` of the operand as the product reads it (transposed where `trans`).
    fn op_dims(&self, trans: bool) -> (usize, usize) {
        if trans { (self.cols, self.rows) } else { (self.rows, self.cols) }
    }
}

/// One strided batched GEMM in cuBLAS's terms: `C = op_x(X) · op_y(Y)` column-major, `m × n`, inner
/// dimension `k`, `batch` times; `X` is the product's `B` operand and `Y` its `A` (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Gemm {
    /// `CUBLAS_OP_T` for the first operand (the product's `B`).
    pub trans_x: bool,
    /// `CUBLAS_OP_T` for the second operand (the product's `A`).
    pub trans_y: bool,
    pub m: usize,
    pub n: usize,
    pub k: usize,
    pub ld_x: usize,
    pub stride_x: usize,
    pub ld_y: usize,
    pub stride_y: usize,
    pub ld_c: usize,
    pub stride_c: usize,
    pub batch: usize,
}

/// The output shape `[slots, M, N]` of `op(a) · op(b)` (`op`: transposed where the flag says), with
/// `a` `[Sa, .., ..]` and `b` `[Sb, .., ..]`: equal slot counts, or one of them 1 (broadcast).
///
/// # Panics
/// Where the inner dimensions or the slot counts do not agree.
pub fn output_dims(a: [usize; 3], b: [usize; 3], trans_a: bool, trans_b: bool) -> [usize; 3] {
    let (m, k) = if trans_a { (a[2], a[1]) } else { (a[1], a[2]) };
    let (kb, n) = if trans_b { (b[2], b[1]) } else { (b[1], b[2]) };
    assert_eq!(k, kb, "cublas gemm: inner dimensions differ ({a:?}, {b:?}, transposed: {trans_a}, {trans_b})");
    assert!(a[0] == b[0] || a[0] == 1 || b[0] == 1, "cublas gemm: slot counts {} and {} do not broadcast", a[0], b[0]);
    [a[0].max(b[0]), m, n]
}

/// The call for `c = op(a) · op(b)` into a row-major `c` of leading dimension `ld_c` and slot stride
/// `stride_c`. Every dimension must be at least 1 (an empty product is no call).
pub fn gemm(a: &Layout, b: &Layout, trans_a: bool, trans_b: bool, ld_c: usize, stride_c: usize) -> Gemm {
    let [batch, m, n] = output_dims([a.slots, a.rows, a.cols], [b.slots, b.rows, b.cols], trans_a, trans_b);
    let k = a.op_dims(trans_a).1;
    Gemm {
        trans_x: trans_b ^ b.col_major,
        trans_y: trans_a ^ a.col_major,
        m: n,
        n: m,
        k,
        ld_x: b.ld,
        stride_x: if b.slots == 1 { 0 } else { b.slot_stride },
        ld_y: a.ld,
        stride_y: if a.slots == 1 { 0 } else { a.slot_stride },
        ld_c,
        stride_c,
        batch,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// cuBLAS's definition, on the host: `C[i + j·ldc] = Σ_p op_x(X)[i, p] · op_y(Y)[p, j]`, column-major,
    /// `op(Z)[i, p] = Z[i + p·ld]` or, transposed, `Z[p + i·ld]`.
    fn run(g: &Gemm, x: &[f64], y: &[f64], c: &mut [f64]) {
        // cuBLAS refuses (CUBLAS_STATUS_INVALID_VALUE) a leading dimension below the stored matrix's rows
        assert!(g.ld_x >= if g.trans_x { g.k } else { g.m }.max(1), "{g:?}");
        assert!(g.ld_y >= if g.trans_y { g.n } else { g.k }.max(1), "{g:?}");
        assert!(g.ld_c >= g.m.max(1), "{g:?}");
        let at = |z: &[f64], base: usize, ld: usize, trans: bool, i: usize, p: usize| {
            if trans { z[base + p + i * ld] } else { z[base + i + p * ld] }
        };
        for s in 0..g.batch {
            for i in 0..g.m {
                for j in 0..g.n {
                    let v: f64 = (0..g.k)
                        .map(|p| at(x, s * g.stride_x, g.ld_x, g.trans_x, i, p) * at(y, s * g.stride_y, g.ld_y, g.trans_y, p, j))
                        .sum();
                    c[s * g.stride_c + i + j * g.ld_c] = v;
                }
            }
        }
    }

    /// A `[slots, rows, cols]` operand stored row-major, or column-major (as a transposed view of a
    /// row-major tensor is), with `pad` unused elements after each row or column; its buffer and layout.
    fn store(slots: usize, rows: usize, cols: usize, col_major: bool, pad: usize, seed: f64) -> (Vec<f64>, Layout, Vec<f64>) {
        let value = |s: usize, i: usize, j: usize| ((s * 97 + i * 13 + j * 7) as f64 * 0.37 + seed).sin();
        let (lines, len) = if col_major { (cols, rows) } else { (rows, cols) };
        let ld = len + pad;
        let per_slot = lines * ld;
        let mut buf = vec![f64::NAN; slots * per_slot];
        for s in 0..slots {
            for i in 0..rows {
                for j in 0..cols {
                    let at = if col_major { j * ld + i } else { i * ld + j };
                    buf[s * per_slot + at] = value(s, i, j);
                }
            }
        }
        let strides = if col_major { [per_slot, 1, ld] } else { [per_slot, ld, 1] };
        let layout = Layout::of([slots, rows, cols], strides).expect("a row- or column-major operand");
        let logical = (0..slots).flat_map(|s| (0..rows).flat_map(move |i| (0..cols).map(move |j| value(s, i, j)))).collect();
        (buf, layout, logical)
    }

    #[test]
    fn every_layout_and_transposition_gives_the_row_major_product() {
        // (one output column: a critic's last layer; one row: a single-row product)
        for (m, k, n) in [(3, 4, 5), (3, 4, 1), (1, 4, 5), (3, 1, 5)] {
            for (sa, sb) in [(2, 2), (3, 1), (1, 2), (1, 1)] {
                for trans_a in [false, true] {
                    for trans_b in [false, true] {
                        for a_col in [false, true] {
                            for b_col in [false, true] {
                                let (ra, ca) = if trans_a { (k, m) } else { (m, k) };
                                let (rb, cb) = if trans_b { (n, k) } else { (k, n) };
                                // (padded rows or columns, as a narrowed view has them, in half the cases)
                                let pad = (sa + m) % 2;
                                let (abuf, la, alog) = store(sa, ra, ca, a_col, pad, 0.1);
                                let (bbuf, lb, blog) = store(sb, rb, cb, b_col, 2 * pad, 0.7);
                                let s = sa.max(sb);
                                assert_eq!(output_dims([sa, ra, ca], [sb, rb, cb], trans_a, trans_b), [s, m, n]);
                                let g = gemm(&la, &lb, trans_a, trans_b, n, m * n);
                                let mut c = vec![f64::NAN; s * m * n];
                                run(&g, &bbuf, &abuf, &mut c);
                                for q in 0..s {
                                    let (qa, qb) = (if sa == 1 { 0 } else { q }, if sb == 1 { 0 } else { q });
                                    for i in 0..m {
                                        for j in 0..n {
                                            let av = |i: usize, p: usize| {
                                                if trans_a { alog[(qa * ra + p) * ca + i] } else { alog[(qa * ra + i) * ca + p] }
                                            };
                                            let bv = |p: usize, j: usize| {
                                                if trans_b { blog[(qb * rb + j) * cb + p] } else { blog[(qb * rb + p) * cb + j] }
                                            };
                                            let want: f64 = (0..k).map(|p| av(i, p) * bv(p, j)).sum();
                                            let got = c[(q * m + i) * n + j];
                                            assert!(
                                                (got - want).abs() < 1e-12,
                                                "{m}x{k}x{n}, slots {sa}/{sb}, trans {trans_a}/{trans_b}, col-major {a_col}/{b_col}: c[{q},{i},{j}] = {got}, want {want}"
                                            );
                                        }
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn a_layout_is_read_from_strides_and_refused_where_neither_rows_nor_columns_are_contiguous() {
        // contiguous [2, 3, 4], its transposed view (swap_dims(1, 2)) and a broadcast one
        let row = Layout::of([2, 3, 4], [12, 4, 1]).unwrap();
        assert_eq!((row.col_major, row.ld, row.slot_stride), (false, 4, 12));
        let col = Layout::of([2, 4, 3], [12, 1, 4]).unwrap();
        assert_eq!((col.col_major, col.ld, col.slot_stride), (true, 4, 12));
        let expanded = Layout::of([5, 3, 4], [0, 4, 1]).unwrap();
        assert_eq!(expanded.slot_stride, 0);
        // a column vector and a row vector, whatever the strides of their size-1 dims say
        assert_eq!(Layout::of([1, 7, 1], [7, 1, 99]).unwrap().ld, 1);
        assert_eq!(Layout::of([1, 1, 7], [7, 99, 1]).unwrap().ld, 7);
        // every second element of each row: neither layout
        assert_eq!(Layout::of([1, 3, 4], [24, 8, 2]), None);
    }
}
