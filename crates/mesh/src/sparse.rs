//! A minimal compressed-sparse-row matrix, enough to hand the grid Laplacian to a solver crate.

/// A sparse matrix in CSR form with sorted column indices in every row.
#[derive(Clone, Debug, PartialEq)]
pub struct CsrMatrix {
    /// Number of rows.
    pub nrows: usize,
    /// Number of columns.
    pub ncols: usize,
    /// Row `r` owns entries `row_ptr[r]..row_ptr[r + 1]`.
    pub row_ptr: Vec<usize>,
    /// Column of every stored entry.
    pub col_idx: Vec<u32>,
    /// Value of every stored entry.
    pub values: Vec<f64>,
}

impl CsrMatrix {
    /// Builds a matrix from (row, col, value) triplets; duplicates are summed.
    ///
    /// # Panics
    /// If a triplet lies outside `nrows` x `ncols` (the triplets are built by code, never read from input).
    pub fn from_triplets(nrows: usize, ncols: usize, mut triplets: Vec<(u32, u32, f64)>) -> Self {
        triplets.sort_unstable_by_key(|&(r, c, _)| (r, c));
        let mut row_ptr = vec![0usize; nrows + 1];
        let mut col_idx = Vec::with_capacity(triplets.len());
        let mut values: Vec<f64> = Vec::with_capacity(triplets.len());
        let mut last: Option<(u32, u32)> = None;
        for (r, c, v) in triplets {
            assert!((r as usize) < nrows && (c as usize) < ncols, "triplet ({r}, {c}) outside {nrows} x {ncols}");
            if last == Some((r, c)) {
                *values.last_mut().expect("a previous entry exists") += v;
            } else {
                col_idx.push(c);
                values.push(v);
                row_ptr[r as usize + 1] += 1;
                last = Some((r, c));
            }
        }
        for r in 0..nrows {
            row_ptr[r + 1] += row_ptr[r];
        }
        Self { nrows, ncols, row_ptr, col_idx, values }
    }

    /// Number of stored entries.
    pub fn nnz(&self) -> usize {
        self.values.len()
    }

    /// The (column, value) entries of one row.
    pub fn row(&self, r: usize) -> impl Iterator<Item = (usize, f64)> + '_ {
        let range = self.row_ptr[r]..self.row_ptr[r + 1];
        self.col_idx[range.clone()].iter().map(|&c| c as usize).zip(self.values[range].iter().copied())
    }

    /// y = A x for a vector x of length `ncols`.
    ///
    /// # Panics
    /// If `x.len() != ncols`.
    pub fn mul_vec(&self, x: &[f64]) -> Vec<f64> {
        assert_eq!(x.len(), self.ncols, "vector length must equal the column count");
        (0..self.nrows).map(|r| self.row(r).map(|(c, v)| v * x[c]).sum()).collect()
    }

    /// Y = A X for a matrix X given as one 3-vector per column index (e.g. vertex positions).
    ///
    /// # Panics
    /// If `x.len() != ncols`.
    pub fn mul_vec3(&self, x: &[glam::DVec3]) -> Vec<glam::DVec3> {
        assert_eq!(x.len(), self.ncols, "vector length must equal the column count");
        (0..self.nrows).map(|r| self.row(r).map(|(c, v)| x[c] * v).sum()).collect()
    }

    /// The transpose.
    pub fn transpose(&self) -> CsrMatrix {
        let triplets = (0..self.nrows).flat_map(|r| self.row(r).map(move |(c, v)| (c as u32, r as u32, v))).collect();
        CsrMatrix::from_triplets(self.ncols, self.nrows, triplets)
    }

    /// The value at (r, c), 0 if not stored.
    pub fn get(&self, r: usize, c: usize) -> f64 {
        let range = self.row_ptr[r]..self.row_ptr[r + 1];
        match self.col_idx[range.clone()].binary_search(&(c as u32)) {
            Ok(k) => self.values[range.start + k],
            Err(_) => 0.0,
        }
    }
}
