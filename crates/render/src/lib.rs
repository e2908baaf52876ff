//! terramesh-render (being written).
