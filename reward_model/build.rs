//! Embeds an rpath to the torch wheel's `lib/` (from torch-sys, `DEP_TCH_LIBTORCH_LIB`): the
//! demo reader lives in `rollout`, which links libtorch, so this crate's test executables need it
//! at run time. The crates under crates/ share build/link.rs for this; its `rerun-if-changed`
//! path is relative to crates/<name>/, which this folder is not.
fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    if let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        // Canonical, as in build/link.rs: libtorch finds its CUDA wheels through $ORIGIN rpaths.
        let lib = std::fs::canonicalize(&lib).unwrap_or_else(|_| lib.into());
        println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib.display());
    }
}
