//! The model configuration, read from the weights file's metadata.

use std::collections::HashMap;
use std::path::Path;

use crate::error::{Error, Result};

/// Key size of every attention head in the public model, which builds
/// `d_model / 64` heads (see [`Config::follows_head_rule`]).
pub const HEAD_KEY_SIZE: usize = 64;

/// Hyper-parameters of one Multi-Game Decision Transformer.
///
/// Nothing in the engine is tied to the released sizes: every shape is derived
/// from these fields, which the converter stores in the safetensors metadata
/// (keys `mgdt.<field>`) and [`Config::from_metadata`] reads back.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Config {
    /// Width of the residual stream.
    pub d_model: usize,
    /// Number of transformer blocks.
    pub num_layers: usize,
    /// Attention heads per block.
    pub num_heads: usize,
    /// Size of each head's query/key/value (64 in the released model).
    pub key_size: usize,
    /// Side of the square patches the frame is cut into.
    pub patch_size: usize,
    /// Frame height in pixels (84).
    pub image_height: usize,
    /// Frame width in pixels (84).
    pub image_width: usize,
    /// Frame channels (1: grayscale).
    pub image_channels: usize,
    /// Timesteps per window (4).
    pub window: usize,
    /// Size of the action vocabulary (18: the full Atari action set).
    pub num_actions: usize,
    /// Size of the reward vocabulary (4).
    pub num_rewards: usize,
    /// Number of return classes (120).
    pub num_returns: usize,
    /// The return of class 0 (-20); class k stands for `return_min + k`.
    pub return_min: i32,
    /// Only the window's first return token is kept (true in the released model).
    pub single_return_token: bool,
    /// Whether timesteps carry a reward token and the model has a reward head.
    pub predict_reward: bool,
}

impl Config {
    /// The released 200M-parameter checkpoint (`checkpoint_38274228.pkl`).
    pub fn released() -> Self {
        Self {
            d_model: 1280,
            num_layers: 10,
            num_heads: 20,
            ..Self::tiny()
        }
    }

    /// A tiny model of the released architecture (d_model 128, 2 layers), for
    /// tests and smoke runs.
    pub fn tiny() -> Self {
        Self {
            d_model: 128,
            num_layers: 2,
            num_heads: 2,
            key_size: 64,
            patch_size: 14,
            image_height: 84,
            image_width: 84,
            image_channels: 1,
            window: 4,
            num_actions: 18,
            num_rewards: 4,
            num_returns: 120,
            return_min: -20,
            single_return_token: true,
            predict_reward: true,
        }
    }

    /// Patch tokens per frame (36 for 84 x 84 frames and 14 x 14 patches).
    pub fn num_patches(&self) -> usize {
        (self.image_height / self.patch_size) * (self.image_width / self.patch_size)
    }

    /// Tokens per timestep: the patches, then return, action and (optionally) reward.
    pub fn tokens_per_step(&self) -> usize {
        self.num_patches() + 2 + usize::from(self.predict_reward)
    }

    /// Tokens in one window (156 in the released model).
    pub fn num_tokens(&self) -> usize {
        self.tokens_per_step() * self.window
    }

    /// Whether the heads are the public model's: `d_model / 64` heads of key
    /// size 64. The weights' shapes only show `num_heads * key_size`, so a
    /// file with other heads must say so (metadata `mgdt.head_rule =
    /// "override"`, see [`Config::from_metadata`]).
    pub fn follows_head_rule(&self) -> bool {
        self.key_size == HEAD_KEY_SIZE && self.num_heads * HEAD_KEY_SIZE == self.d_model
    }

    /// Width of the concatenated heads (`num_heads * key_size`).
    pub fn attn_size(&self) -> usize {
        self.num_heads * self.key_size
    }

    /// Hidden width of the MLP (4 x d_model).
    pub fn mlp_size(&self) -> usize {
        4 * self.d_model
    }

    /// Pixels of one frame.
    pub fn frame_len(&self) -> usize {
        self.image_height * self.image_width * self.image_channels
    }

    /// One past the largest representable return (`return_min + num_returns`, 100).
    pub fn return_max(&self) -> i32 {
        self.return_min + self.num_returns as i32
    }

    /// The embedding row of a return: `clip(R, min, max) - min`, then clamped to the
    /// table, as the reference does, so `R = return_max` behaves like `return_max - 1`.
    pub fn return_token(&self, ret: i32) -> usize {
        let clipped = ret.clamp(self.return_min, self.return_max()) - self.return_min;
        (clipped as usize).min(self.num_returns - 1)
    }

    /// The reward token: encoded by sign only (r > 0 -> 1, r < 0 -> 3, else 0).
    pub fn reward_token(reward: f32) -> usize {
        if reward > 0.0 {
            1
        } else if reward < 0.0 {
            3
        } else {
            0
        }
    }

    /// Checks the internal consistency of the config.
    pub fn validate(&self) -> Result<()> {
        let positive = [
            ("d_model", self.d_model),
            ("num_layers", self.num_layers),
            ("num_heads", self.num_heads),
            ("key_size", self.key_size),
            ("patch_size", self.patch_size),
            ("image_height", self.image_height),
            ("image_width", self.image_width),
            ("image_channels", self.image_channels),
            ("window", self.window),
            ("num_actions", self.num_actions),
            ("num_returns", self.num_returns),
        ];
        for (name, v) in positive {
            if v == 0 {
                return Err(Error::Config(format!("{name} must be positive, found 0")));
            }
        }
        if !self.image_height.is_multiple_of(self.patch_size)
            || !self.image_width.is_multiple_of(self.patch_size)
        {
            return Err(Error::Config(format!(
                "patch_size {} must divide the frame size {}x{}",
                self.patch_size, self.image_height, self.image_width
            )));
        }
        if self.predict_reward && self.num_rewards < 4 {
            return Err(Error::Config(format!(
                "predict_reward needs at least 4 reward classes (sign encoding uses 0, 1, 3), found {}",
                self.num_rewards
            )));
        }
        Ok(())
    }

    /// Reads the config from safetensors metadata (`mgdt.*` keys, as written by
    /// `tools/convert_checkpoint.py`). `path` only names the file in errors.
    ///
    /// Heads: `mgdt.head_rule` is `"reference"` (`d_model / 64` heads of key
    /// size 64, checked) or `"override"` (the converter was told the key
    /// size explicitly). Files written before the key existed are read as
    /// `"reference"`: they load when their heads follow the rule and are
    /// refused otherwise, because a wrong key size passes every shape check.
    pub fn from_metadata(meta: &HashMap<String, String>, path: &Path) -> Result<Self> {
        let get = |key: &str| -> Result<&String> {
            meta.get(&format!("mgdt.{key}"))
                .ok_or_else(|| Error::Metadata {
                    path: path.to_path_buf(),
                    key: format!("mgdt.{key}"),
                    problem: "is missing".into(),
                })
        };
        let num = |key: &str| -> Result<usize> {
            let v = get(key)?;
            v.parse().map_err(|_| Error::Metadata {
                path: path.to_path_buf(),
                key: format!("mgdt.{key}"),
                problem: format!("should be a non-negative integer, found {v:?}"),
            })
        };
        let flag = |key: &str| -> Result<bool> {
            match get(key)?.as_str() {
                "true" => Ok(true),
                "false" => Ok(false),
                v => Err(Error::Metadata {
                    path: path.to_path_buf(),
                    key: format!("mgdt.{key}"),
                    problem: format!("should be \"true\" or \"false\", found {v:?}"),
                }),
            }
        };
        let version = get("format_version")?;
        if version != "1" {
            return Err(Error::Metadata {
                path: path.to_path_buf(),
                key: "mgdt.format_version".into(),
                problem: format!("should be \"1\" (this engine's format), found {version:?}"),
            });
        }
        let return_min_s = get("return_min")?;
        let return_min = return_min_s.parse().map_err(|_| Error::Metadata {
            path: path.to_path_buf(),
            key: "mgdt.return_min".into(),
            problem: format!("should be an integer, found {return_min_s:?}"),
        })?;
        let config = Self {
            d_model: num("d_model")?,
            num_layers: num("num_layers")?,
            num_heads: num("num_heads")?,
            key_size: num("key_size")?,
            patch_size: num("patch_size")?,
            image_height: num("image_height")?,
            image_width: num("image_width")?,
            image_channels: num("image_channels")?,
            window: num("window")?,
            num_actions: num("num_actions")?,
            num_rewards: num("num_rewards")?,
            num_returns: num("num_returns")?,
            return_min,
            single_return_token: flag("single_return_token")?,
            predict_reward: flag("predict_reward")?,
        };
        config.validate()?;
        let rule = meta.get("mgdt.head_rule").map(String::as_str);
        let head_error = |problem: String| Error::Metadata {
            path: path.to_path_buf(),
            key: "mgdt.head_rule".into(),
            problem,
        };
        match rule {
            Some("override") => {}
            Some("reference") | None if config.follows_head_rule() => {}
            Some("reference") | None => {
                return Err(head_error(format!(
                    "{} (the heads must be d_model / {HEAD_KEY_SIZE} = {} of key size {HEAD_KEY_SIZE}), \
                     but the file has {} heads of key size {}; if the model was built that way, \
                     re-convert it with `--key-size {} --override-head-rule`",
                    if rule.is_some() {
                        "is \"reference\""
                    } else {
                        "is missing, which means \"reference\""
                    },
                    config.d_model as f64 / HEAD_KEY_SIZE as f64,
                    config.num_heads,
                    config.key_size,
                    config.key_size
                )))
            }
            Some(v) => {
                return Err(head_error(format!(
                    "should be \"reference\" or \"override\", found {v:?}"
                )))
            }
        }
        Ok(config)
    }

    /// The metadata entries [`Config::from_metadata`] reads, for writing weights files.
    pub fn to_metadata(&self) -> HashMap<String, String> {
        let mut m = HashMap::new();
        let mut put = |k: &str, v: String| {
            m.insert(format!("mgdt.{k}"), v);
        };
        put("format_version", "1".into());
        put("d_model", self.d_model.to_string());
        put("num_layers", self.num_layers.to_string());
        put("num_heads", self.num_heads.to_string());
        put("key_size", self.key_size.to_string());
        let rule = if self.follows_head_rule() {
            "reference"
        } else {
            "override"
        };
        put("head_rule", rule.into());
        put("patch_size", self.patch_size.to_string());
        put("image_height", self.image_height.to_string());
        put("image_width", self.image_width.to_string());
        put("image_channels", self.image_channels.to_string());
        put("window", self.window.to_string());
        put("num_actions", self.num_actions.to_string());
        put("num_rewards", self.num_rewards.to_string());
        put("num_returns", self.num_returns.to_string());
        put("return_min", self.return_min.to_string());
        put("single_return_token", self.single_return_token.to_string());
        put("predict_reward", self.predict_reward.to_string());
        m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn released_sizes_follow_the_spec() {
        let c = Config::released();
        assert_eq!(c.num_patches(), 36);
        assert_eq!(c.num_tokens(), 156);
        assert_eq!(c.attn_size(), 1280);
    }

    #[test]
    fn return_tokens_clip_and_clamp() {
        let c = Config::released();
        assert_eq!(c.return_token(-100), 0);
        assert_eq!(c.return_token(-20), 0);
        assert_eq!(c.return_token(0), 20);
        assert_eq!(c.return_token(99), 119);
        assert_eq!(c.return_token(100), 119);
        assert_eq!(c.return_token(5000), 119);
    }

    #[test]
    fn heads_follow_the_rule_unless_the_file_overrides_it() {
        let path = Path::new("w.safetensors");
        let c = Config::tiny();
        assert!(c.follows_head_rule() && Config::released().follows_head_rule());
        let mut m = c.to_metadata();
        assert_eq!(m["mgdt.head_rule"], "reference");
        // Files from before the key: the rule is checked.
        m.remove("mgdt.head_rule");
        assert_eq!(Config::from_metadata(&m, path).unwrap(), c);
        // 4 heads of 32 instead of 2 of 64: the same shapes, other heads.
        m.insert("mgdt.num_heads".into(), "4".into());
        m.insert("mgdt.key_size".into(), "32".into());
        let msg = Config::from_metadata(&m, path).unwrap_err().to_string();
        assert!(
            msg.contains("w.safetensors")
                && msg.contains("mgdt.head_rule")
                && msg.contains("is missing")
                && msg.contains("4 heads of key size 32")
                && msg.contains("--key-size 32 --override-head-rule"),
            "{msg}"
        );
        m.insert("mgdt.head_rule".into(), "reference".into());
        let msg = Config::from_metadata(&m, path).unwrap_err().to_string();
        assert!(msg.contains("is \"reference\""), "{msg}");
        m.insert("mgdt.head_rule".into(), "override".into());
        let other = Config::from_metadata(&m, path).unwrap();
        assert_eq!((other.num_heads, other.key_size), (4, 32));
        assert!(!other.follows_head_rule());
        assert_eq!(other.to_metadata()["mgdt.head_rule"], "override");
        m.insert("mgdt.head_rule".into(), "maybe".into());
        let msg = Config::from_metadata(&m, path).unwrap_err().to_string();
        assert!(msg.contains("\"maybe\""), "{msg}");
    }

    #[test]
    fn metadata_round_trips_and_rejects_bad_values() {
        let c = Config::tiny();
        let mut m = c.to_metadata();
        assert_eq!(Config::from_metadata(&m, Path::new("x")).unwrap(), c);
        m.insert("mgdt.d_model".into(), "big".into());
        let e = Config::from_metadata(&m, Path::new("w.safetensors")).unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains("w.safetensors")
                && msg.contains("mgdt.d_model")
                && msg.contains("\"big\""),
            "{msg}"
        );
        m.remove("mgdt.d_model");
        let msg = Config::from_metadata(&m, Path::new("w"))
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("mgdt.d_model") && msg.contains("missing"),
            "{msg}"
        );
    }
}
