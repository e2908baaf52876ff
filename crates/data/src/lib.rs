//! terramesh-data (being written).
