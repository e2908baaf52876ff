//! terramesh-loss (being written).
