//! terramesh-map (being written).
