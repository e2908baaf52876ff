//! Links libtorch into the extension module so that it loads the libtorch of the `torch` package installed
//! beside it, and keeps `libtorch_cuda`.
//!
//! tch's build gives no rpath and lets the linker drop `libtorch_cuda` (tch-rs #907, #980). The wheel
//! installs `terramesh/_native.abi3.so` into the same `site-packages` as `torch/`, so the rpath is
//! `$ORIGIN/../torch/lib`; the build folder's libtorch comes second, for a module loaded from the tree.

fn main() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    println!("cargo:rustc-link-arg-cdylib=-Wl,-rpath=$ORIGIN/../torch/lib");
    if let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg-cdylib=-Wl,-rpath={lib}");
        println!("cargo:rustc-link-arg-cdylib=-Wl,--no-as-needed");
        println!("cargo:rustc-link-arg-cdylib=-ltorch");
    }
}
