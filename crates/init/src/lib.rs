//! terramesh-init (being written).
