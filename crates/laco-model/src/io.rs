//! Reading and writing a Hugging Face style model folder: `config.json` plus
//! `model.safetensors` (or shards listed in `model.safetensors.index.json`).
//!
//! The weights file is read into memory and parsed by the `safetensors` crate, which
//! validates the header and offsets; every tensor the configuration needs is then checked
//! for presence, dtype and shape before anything is built, so a bad file gives a typed
//! error naming the file and tensor, never a panic. Extra tensors are ignored.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::safetensors::Load;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use safetensors::tensor::{Dtype as StDtype, SafeTensorError, SafeTensors};

use crate::config::ModelConfig;
use crate::error::{ModelError, Result};
use crate::model::{Model, TensorSpec, tensor_specs};

/// How to load a checkpoint.
#[derive(Clone, Copy, Debug)]
pub struct LoadOptions {
    /// Compute dtype: F32 (default) or F16. Stored F32/F16/BF16/F64 weights are converted.
    pub dtype: DType,
}

impl Default for LoadOptions {
    fn default() -> Self {
        LoadOptions { dtype: DType::F32 }
    }
}

const CONFIG: &str = "config.json";
const WEIGHTS: &str = "model.safetensors";
const INDEX: &str = "model.safetensors.index.json";

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> ModelError + '_ {
    move |error| ModelError::Io {
        path: path.to_path_buf(),
        error,
    }
}

/// The files holding the weights, and which file holds which tensor when sharded.
struct WeightFiles {
    files: Vec<(PathBuf, Vec<u8>)>,
    /// Tensor name → index into `files`; `None` means every tensor is in `files[0]`.
    routing: Option<HashMap<String, usize>>,
}

impl WeightFiles {
    fn open(dir: &Path) -> Result<Self> {
        let single = dir.join(WEIGHTS);
        let index = dir.join(INDEX);
        if !single.exists() && index.exists() {
            return Self::open_sharded(dir, &index);
        }
        let bytes = std::fs::read(&single).map_err(io_err(&single))?;
        Ok(WeightFiles {
            files: vec![(single, bytes)],
            routing: None,
        })
    }

    fn open_sharded(dir: &Path, index: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(index).map_err(io_err(index))?;
        let doc: serde_json::Value = serde_json::from_str(&text).map_err(|e| ModelError::Json {
            path: index.to_path_buf(),
            field: ".".into(),
            message: e.to_string(),
        })?;
        let map = doc
            .get("weight_map")
            .and_then(|m| m.as_object())
            .ok_or_else(|| ModelError::Config {
                path: index.to_path_buf(),
                field: "weight_map".into(),
                reason: "missing or not an object".into(),
            })?;
        let mut files: Vec<(PathBuf, Vec<u8>)> = Vec::new();
        let mut by_file: HashMap<String, usize> = HashMap::new();
        let mut routing = HashMap::new();
        for (name, file) in map {
            let file = file.as_str().ok_or_else(|| ModelError::Config {
                path: index.to_path_buf(),
                field: format!("weight_map.{name}"),
                reason: "not a file name".into(),
            })?;
            if file.contains('/') || file.contains('\\') || file.starts_with('.') {
                return Err(ModelError::Config {
                    path: index.to_path_buf(),
                    field: format!("weight_map.{name}"),
                    reason: format!("`{file}` is not a plain file name in the model folder"),
                });
            }
            let i = match by_file.get(file) {
                Some(&i) => i,
                None => {
                    let p = dir.join(file);
                    let bytes = std::fs::read(&p).map_err(io_err(&p))?;
                    files.push((p, bytes));
                    by_file.insert(file.to_string(), files.len() - 1);
                    files.len() - 1
                }
            };
            routing.insert(name.clone(), i);
        }
        if files.is_empty() {
            return Err(ModelError::Config {
                path: index.to_path_buf(),
                field: "weight_map".into(),
                reason: "lists no tensor".into(),
            });
        }
        Ok(WeightFiles {
            files,
            routing: Some(routing),
        })
    }

    /// Parses every file's header, then fetches and checks each tensor in `specs`.
    fn read(
        &self,
        specs: impl Iterator<Item = TensorSpec>,
        dtype: DType,
        device: &Device,
    ) -> Result<HashMap<String, Tensor>> {
        let parsed = self
            .files
            .iter()
            .map(|(path, bytes)| {
                SafeTensors::deserialize(bytes).map_err(|e| ModelError::Safetensors {
                    path: path.clone(),
                    message: e.to_string(),
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let mut out = HashMap::new();
        for spec in specs {
            let spec = &spec;
            let i = match &self.routing {
                None => 0,
                Some(r) => match r.get(&spec.name) {
                    Some(&i) => i,
                    None => {
                        return Err(ModelError::MissingTensor {
                            path: self.files[0].0.with_file_name(INDEX),
                            name: spec.name.clone(),
                        });
                    }
                },
            };
            let path = &self.files[i].0;
            let view = parsed[i].tensor(&spec.name).map_err(|e| match e {
                SafeTensorError::TensorNotFound(_) => ModelError::MissingTensor {
                    path: path.clone(),
                    name: spec.name.clone(),
                },
                other => ModelError::Safetensors {
                    path: path.clone(),
                    message: format!("tensor `{}`: {other}", spec.name),
                },
            })?;
            if !matches!(
                view.dtype(),
                StDtype::F32 | StDtype::F16 | StDtype::BF16 | StDtype::F64
            ) {
                return Err(ModelError::UnsupportedDtype {
                    path: path.clone(),
                    name: spec.name.clone(),
                    dtype: format!("{:?}", view.dtype()),
                });
            }
            if view.shape() != spec.shape.as_slice() {
                return Err(ModelError::ShapeMismatch {
                    path: path.clone(),
                    name: spec.name.clone(),
                    expected: spec.shape.clone(),
                    found: view.shape().to_vec(),
                });
            }
            let t = view
                .load(device)
                .and_then(|t| t.to_dtype(dtype))
                .map_err(|e| ModelError::Safetensors {
                    path: path.clone(),
                    message: format!("tensor `{}`: {e}", spec.name),
                })?;
            out.insert(spec.name.clone(), t);
        }
        Ok(out)
    }
}

/// Reads the tensors `specs` names from a folder's weights, checking each.
pub(crate) fn read_named_tensors(
    dir: &Path,
    specs: impl Iterator<Item = TensorSpec>,
    dtype: DType,
) -> Result<HashMap<String, Tensor>> {
    WeightFiles::open(dir)?.read(specs, dtype, &Device::Cpu)
}

/// The same from the bytes of one safetensors file (`path` only names it in errors).
pub(crate) fn weights_from_bytes(
    path: PathBuf,
    bytes: Vec<u8>,
    specs: impl Iterator<Item = TensorSpec>,
    dtype: DType,
) -> Result<HashMap<String, Tensor>> {
    WeightFiles {
        files: vec![(path, bytes)],
        routing: None,
    }
    .read(specs, dtype, &Device::Cpu)
}

/// Writes named tensors as one safetensors file (PyTorch-compatible metadata).
pub(crate) fn write_safetensors(path: &Path, named: &[(String, Tensor)]) -> Result<()> {
    let tensors: Vec<(String, Tensor)> = named
        .iter()
        .map(|(n, t)| Ok((n.clone(), t.detach().contiguous()?)))
        .collect::<Result<_>>()?;
    let metadata = HashMap::from([("format".to_string(), "pt".to_string())]);
    safetensors::tensor::serialize_to_file(tensors, Some(metadata), path).map_err(|e| {
        ModelError::Safetensors {
            path: path.to_path_buf(),
            message: e.to_string(),
        }
    })
}

fn read_checkpoint(dir: &Path, dtype: DType) -> Result<(ModelConfig, HashMap<String, Tensor>)> {
    let cfg = ModelConfig::from_file(&dir.join(CONFIG))?;
    let tensors = WeightFiles::open(dir)?.read(tensor_specs(&cfg), dtype, &Device::Cpu)?;
    Ok((cfg, tensors))
}

impl Model {
    /// Loads `dir/config.json` and `dir/model.safetensors` (f32, CPU).
    pub fn load(dir: impl AsRef<Path>) -> Result<Model> {
        Self::load_with(dir, &LoadOptions::default())
    }

    /// Loads a model folder with explicit options.
    pub fn load_with(dir: impl AsRef<Path>, opts: &LoadOptions) -> Result<Model> {
        if !matches!(opts.dtype, DType::F32 | DType::F16) {
            return Err(ModelError::Input(format!(
                "model dtype {:?} is not supported on CPU (use F32 or F16)",
                opts.dtype
            )));
        }
        let (cfg, tensors) = read_checkpoint(dir.as_ref(), opts.dtype)?;
        Model::from_tensors(cfg, &tensors, opts.dtype)
    }

    /// Loads a model folder as trainable f32 variables (to fine-tune it, then [`Model::save`]).
    pub fn load_trainable(dir: impl AsRef<Path>) -> Result<(Model, VarMap)> {
        let (cfg, tensors) = read_checkpoint(dir.as_ref(), DType::F32)?;
        Model::trainable_from_tensors(cfg, tensors)
    }

    /// Writes `dir/config.json` and `dir/model.safetensors` under the Hugging Face names
    /// (creating `dir`), in the model dtype; [`Model::load`] and transformers read it back.
    pub fn save(&self, dir: impl AsRef<Path>) -> Result<()> {
        let dir = dir.as_ref();
        std::fs::create_dir_all(dir).map_err(io_err(dir))?;
        let cfg_path = dir.join(CONFIG);
        let text = serde_json::to_string_pretty(&self.config().to_hf_json()).map_err(|e| {
            ModelError::Json {
                path: cfg_path.clone(),
                field: ".".into(),
                message: e.to_string(),
            }
        })?;
        std::fs::write(&cfg_path, text + "\n").map_err(io_err(&cfg_path))?;
        write_safetensors(&dir.join(WEIGHTS), self.named_parameters())
    }
}
