//! Compiles the shipped driving model (weights/config.json + weights/model.safetensors)
//! into the crate when it is present (see `vla::builtin`), and the ego-only model
//! (weights/ego-only/, see `vla::ego_only_files`) likewise.

fn main() {
    println!("cargo::rustc-check-cfg=cfg(laco_builtin_model)");
    println!("cargo::rustc-check-cfg=cfg(laco_ego_only_model)");
    for f in ["weights/config.json", "weights/model.safetensors", "weights/ego-only/config.json", "weights/ego-only/model.safetensors"] {
        println!("cargo::rerun-if-changed={f}");
    }
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("weights");
    let has = |d: &std::path::Path| d.join("config.json").is_file() && d.join("model.safetensors").is_file();
    if has(&dir) {
        println!("cargo::rustc-cfg=laco_builtin_model");
    }
    if has(&dir.join("ego-only")) {
        println!("cargo::rustc-cfg=laco_ego_only_model");
    }
}
