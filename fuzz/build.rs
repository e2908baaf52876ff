//! Links libtorch into the one fuzz target that needs it (`refiner_config`, through terramesh-refine),
//! with an rpath, as crates/refine/build.rs does for the workspace's binaries; the other targets stay
//! free of it.
//!
//! `torch-sys` (a dependency only with the `refine` feature) exports the library folder as
//! `DEP_TCH_LIBTORCH_LIB` to crates that depend on it directly.

fn main() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    if let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        for arg in [format!("-Wl,-rpath={lib}"), "-Wl,--no-as-needed".to_string(), "-ltorch".to_string()] {
            println!("cargo:rustc-link-arg-bin=refiner_config={arg}");
        }
    }
}
