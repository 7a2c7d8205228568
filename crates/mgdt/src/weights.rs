//! The weights file: a safetensors file whose tensors carry the reference's
//! Haiku names verbatim (`module/param`, e.g.
//! `decision_transformer/~/sequence/h0_attn/query/w`) and whose metadata
//! carries the [`Config`].

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use safetensors::{Dtype, SafeTensors};

use crate::config::Config;
use crate::error::{Error, Result};

/// Module prefix of the reference's top-level Haiku module.
pub const ROOT: &str = "decision_transformer";
/// Module prefix of the transformer stack.
pub const SEQUENCE: &str = "decision_transformer/~/sequence";
/// Module prefix of the input embeddings.
pub const EMBED: &str = "decision_transformer/~_embed_inputs";

/// Every parameter name the config implies, with its shape, in the
/// checkpoint's own layout (Haiku: linear weights `[in, out]`, conv kernels
/// `[kh, kw, in, out]`).
pub fn expected_shapes(c: &Config) -> Vec<(String, Vec<usize>)> {
    let d = c.d_model;
    let a = c.attn_size();
    let mut v: Vec<(String, Vec<usize>)> = vec![
        (
            format!("{ROOT}/image_pos_enc"),
            vec![1, 1, c.num_patches(), d],
        ),
        (
            format!("{ROOT}/positional_embeddings"),
            vec![c.num_tokens(), d],
        ),
        (format!("{ROOT}/act_linear/b"), vec![c.num_actions]),
        (format!("{ROOT}/act_linear/w"), vec![d, c.num_actions]),
        (format!("{ROOT}/ret_linear/b"), vec![c.num_returns]),
        (format!("{ROOT}/ret_linear/w"), vec![d, c.num_returns]),
        (format!("{EMBED}/embed/embeddings"), vec![c.num_returns, d]),
        (
            format!("{EMBED}/embed_1/embeddings"),
            vec![c.num_actions, d],
        ),
        (format!("{EMBED}/image_emb/b"), vec![d]),
        (
            format!("{EMBED}/image_emb/w"),
            vec![c.patch_size, c.patch_size, c.image_channels, d],
        ),
        (format!("{SEQUENCE}/ln_f/offset"), vec![d]),
        (format!("{SEQUENCE}/ln_f/scale"), vec![d]),
    ];
    if c.predict_reward {
        v.push((format!("{ROOT}/rew_linear/b"), vec![c.num_rewards]));
        v.push((format!("{ROOT}/rew_linear/w"), vec![d, c.num_rewards]));
        v.push((
            format!("{EMBED}/embed_2/embeddings"),
            vec![c.num_rewards, d],
        ));
    }
    for i in 0..c.num_layers {
        let h = format!("{SEQUENCE}/h{i}");
        for p in ["query", "key", "value"] {
            v.push((format!("{h}_attn/{p}/b"), vec![a]));
            v.push((format!("{h}_attn/{p}/w"), vec![d, a]));
        }
        v.push((format!("{h}_attn/linear/b"), vec![d]));
        v.push((format!("{h}_attn/linear/w"), vec![a, d]));
        for ln in ["ln_1", "ln_2"] {
            v.push((format!("{h}_{ln}/offset"), vec![d]));
            v.push((format!("{h}_{ln}/scale"), vec![d]));
        }
        v.push((format!("{h}_mlp/linear/b"), vec![c.mlp_size()]));
        v.push((format!("{h}_mlp/linear/w"), vec![d, c.mlp_size()]));
        v.push((format!("{h}_mlp/linear_1/b"), vec![d]));
        v.push((format!("{h}_mlp/linear_1/w"), vec![c.mlp_size(), d]));
    }
    v
}

impl Config {
    /// Parameter count implied by the config (here, next to the parameter
    /// list it counts, so that the config does not depend on the weights).
    pub fn num_parameters(&self) -> usize {
        expected_shapes(self)
            .iter()
            .map(|(_, s)| s.iter().product::<usize>())
            .sum()
    }
}

/// The parameters of one model, checked against its config.
#[derive(Debug, Clone)]
pub struct Weights {
    config: Config,
    tensors: HashMap<String, Tensor>,
    source: Option<PathBuf>,
}

impl Weights {
    /// Loads and checks a weights file written by `tools/convert_checkpoint.py`
    /// (or [`Weights::save`]).
    ///
    /// Every error names the file; shape errors also name the tensor with the
    /// expected and found shapes.
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|source| Error::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_bytes(&bytes, path)
    }

    /// Parses a weights file held in memory; `path` only names it in errors.
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<Self> {
        let format = |e: safetensors::SafeTensorError| Error::Format {
            path: path.to_path_buf(),
            reason: e.to_string(),
        };
        let (_, header) = SafeTensors::read_metadata(bytes).map_err(format)?;
        let st = SafeTensors::deserialize(bytes).map_err(format)?;
        let empty = HashMap::new();
        let meta = header.metadata().as_ref().unwrap_or(&empty);
        let config = Config::from_metadata(meta, path)?;
        let expected: BTreeMap<String, Vec<usize>> = expected_shapes(&config).into_iter().collect();
        for name in st.names() {
            if !expected.contains_key(name) {
                return Err(Error::UnexpectedTensor {
                    path: path.to_path_buf(),
                    name: name.to_string(),
                });
            }
        }
        let mut tensors = HashMap::with_capacity(expected.len());
        for (name, shape) in expected {
            let view = st.tensor(&name).map_err(|_| Error::MissingTensor {
                name: name.clone(),
                expected: shape.clone(),
            })?;
            if view.dtype() != Dtype::F32 {
                return Err(Error::TensorDtype {
                    name,
                    found: format!("{:?}", view.dtype()),
                });
            }
            if view.shape() != shape.as_slice() {
                return Err(Error::TensorShape {
                    name,
                    expected: shape,
                    found: view.shape().to_vec(),
                });
            }
            let data: Vec<f32> = view
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            tensors.insert(name, Tensor::from_vec(data, shape, &Device::Cpu)?);
        }
        Ok(Self {
            config,
            tensors,
            source: Some(path.to_path_buf()),
        })
    }

    /// A randomly initialised model of the given config (uniform weights scaled
    /// by 1/sqrt(fan_in), non-zero biases and LayerNorm offsets), for smoke runs
    /// and benchmarks. Its scores mean nothing.
    ///
    /// ```
    /// let w = mgdt::Weights::random(&mgdt::Config::tiny(), 0).unwrap();
    /// assert_eq!(w.config().d_model, 128);
    /// ```
    pub fn random(config: &Config, seed: u64) -> Result<Self> {
        config.validate()?;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut tensors = HashMap::new();
        for (name, shape) in expected_shapes(config) {
            let n: usize = shape.iter().product();
            let leaf = name.rsplit('/').next().unwrap_or("");
            let (center, half_width) = match leaf {
                "scale" => (1.0, 0.2),
                "offset" | "b" => (0.0, 0.1),
                "w" => {
                    let fan_in: usize = shape[..shape.len() - 1].iter().product();
                    (0.0, (3.0 / fan_in as f32).sqrt())
                }
                _ => (0.0, 0.5),
            };
            let data: Vec<f32> = (0..n)
                .map(|_| center + half_width * (2.0 * rng.random::<f32>() - 1.0))
                .collect();
            tensors.insert(name, Tensor::from_vec(data, shape, &Device::Cpu)?);
        }
        Ok(Self {
            config: config.clone(),
            tensors,
            source: None,
        })
    }

    /// Writes the weights as a safetensors file with the config in its metadata.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        let mut data: Vec<(String, Vec<u8>, Vec<usize>)> = Vec::new();
        for (name, t) in &self.tensors {
            let v: Vec<f32> = t.flatten_all()?.to_vec1()?;
            let bytes = v.iter().flat_map(|x| x.to_le_bytes()).collect();
            data.push((name.clone(), bytes, t.dims().to_vec()));
        }
        let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = data
            .iter()
            .map(|(n, b, s)| {
                safetensors::tensor::TensorView::new(Dtype::F32, s.clone(), b)
                    .map(|v| (n.clone(), v))
            })
            .collect::<std::result::Result<_, _>>()
            .map_err(|e| Error::Format {
                path: path.to_path_buf(),
                reason: e.to_string(),
            })?;
        safetensors::serialize_to_file(views, Some(self.config.to_metadata()), path).map_err(|e| {
            Error::Format {
                path: path.to_path_buf(),
                reason: e.to_string(),
            }
        })
    }

    /// The config the weights were checked against.
    pub fn config(&self) -> &Config {
        &self.config
    }

    /// The file the weights came from, if any.
    pub fn source(&self) -> Option<&Path> {
        self.source.as_deref()
    }

    /// One parameter by its reference name.
    pub fn get(&self, name: &str) -> Result<&Tensor> {
        self.tensors.get(name).ok_or_else(|| Error::MissingTensor {
            name: name.to_string(),
            expected: expected_shapes(&self.config)
                .into_iter()
                .find(|(n, _)| n == name)
                .map(|(_, s)| s)
                .unwrap_or_default(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn released_parameter_count_follows_the_spec() {
        let c = Config::released();
        // mgdt-200m-params.tsv: 197,638,542 parameters in 175 arrays.
        assert_eq!(c.num_parameters(), 197_638_542);
        assert_eq!(expected_shapes(&c).len(), 175);
    }
}
