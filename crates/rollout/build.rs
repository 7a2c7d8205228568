//! ale-sys builds ALE 0.6 as a static C++ library but does not link the C++
//! runtime it needs; add it (and zlib, which ALE's state code uses).
fn main() {
    println!("cargo:rustc-link-lib=dylib=stdc++");
    println!("cargo:rustc-link-lib=dylib=z");
    println!("cargo:rerun-if-changed=build.rs");
}
