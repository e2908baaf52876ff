//! Links libtorch so that test and bench binaries run without `LD_LIBRARY_PATH` and keep `libtorch_cuda`.
//!
//! tch's own build gives binaries no rpath and lets the linker drop `libtorch_cuda` (tch-rs #907, #980);
//! `torch-sys` exports the library folder as `DEP_TCH_LIBTORCH_LIB` to crates that depend on it directly.

fn main() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    if let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath={lib}");
        println!("cargo:rustc-link-arg=-Wl,--no-as-needed");
        println!("cargo:rustc-link-arg=-ltorch");
    }
}
