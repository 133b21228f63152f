//! Generates the messages from protocol/cocarry.proto (prost-build, needs `protoc`: Debian's
//! protobuf-compiler, installed by `make setup`) and the C header from src/ffi.rs (cbindgen).
use std::path::PathBuf;

fn main() {
    let manifest = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap());
    let proto_dir = manifest.join("../../protocol");
    let proto = proto_dir.join("cocarry.proto");
    println!("cargo:rerun-if-changed={}", proto.display());
    println!("cargo:rerun-if-changed=src/ffi.rs");
    println!("cargo:rerun-if-changed=cbindgen.toml");
    println!("cargo:rerun-if-env-changed=COCARRY_UPDATE_HEADER");
    println!("cargo:rerun-if-env-changed=PROTOC");

    if std::env::var_os("PROTOC").is_none() && which("protoc").is_none() {
        panic!(
            "protoc (the protobuf compiler) is not installed: run `make setup` (it installs Debian's \
             protobuf-compiler) or `apt-get install protobuf-compiler`, or set PROTOC to its path"
        );
    }
    if let Err(e) = prost_build::compile_protos(&[&proto], &[&proto_dir]) {
        panic!("generating the messages from {}: {e}", proto.display());
    }

    let out = PathBuf::from(std::env::var("OUT_DIR").unwrap()).join("cocarry.h");
    let config = cbindgen::Config::from_file(manifest.join("cbindgen.toml")).expect("cbindgen.toml");
    cbindgen::Builder::new()
        .with_config(config)
        .with_src(manifest.join("src/ffi.rs"))
        .generate()
        .expect("cbindgen could not generate cocarry.h from src/ffi.rs")
        .write_to_file(&out);
    if std::env::var_os("COCARRY_UPDATE_HEADER").is_some() {
        std::fs::copy(&out, manifest.join("include/cocarry.h")).expect("writing include/cocarry.h");
    }
}

fn which(cmd: &str) -> Option<PathBuf> {
    std::env::var_os("PATH")?.to_str()?.split(':').map(|d| PathBuf::from(d).join(cmd)).find(|p| p.is_file())
}
