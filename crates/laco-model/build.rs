//! Compiles the shipped driving model (weights/config.json + weights/model.safetensors)
//! into the crate when it is present (see `vla::builtin`).

fn main() {
    println!("cargo::rustc-check-cfg=cfg(laco_builtin_model)");
    println!("cargo::rerun-if-changed=weights/config.json");
    println!("cargo::rerun-if-changed=weights/model.safetensors");
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("weights");
    if dir.join("config.json").is_file() && dir.join("model.safetensors").is_file() {
        println!("cargo::rustc-cfg=laco_builtin_model");
    }
}
